"""Run every benchmark module (bench/bench_*.py): each has `run(quick=False) -> dict` of named numbers.

usage: python -m bench [--quick] [--json OUT.json] [NAME ...]   (NAME: e.g. bus, wire)
Numbers are medians of repeated runs; comparisons are measured side by side in the same run, because these
machines are shared and noisy.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import time
import traceback
from pathlib import Path

import bench


def main(argv: list[str] | None = None) -> int:
    """Run the selected benchmarks and print a table; non-zero exit if one failed."""
    p = argparse.ArgumentParser(prog="python -m bench")
    p.add_argument("--quick", action="store_true", help="small sizes (used by the test suite)")
    p.add_argument("--json", metavar="OUT", help="also write all results as JSON")
    p.add_argument("names", nargs="*", help="benchmark names (default: all)")
    args = p.parse_args(argv)
    names = sorted(m.name.removeprefix("bench_") for m in pkgutil.iter_modules(bench.__path__)
                   if m.name.startswith("bench_"))
    selected = args.names or names
    unknown = set(selected) - set(names)
    if unknown:
        p.error(f"unknown benchmarks: {', '.join(sorted(unknown))} (have: {', '.join(names)})")
    results: dict[str, dict[str, object]] = {}
    failed = False
    for name in selected:
        started = time.perf_counter()
        print(f"== {name}", flush=True)
        try:
            module = importlib.import_module(f"bench.bench_{name}")
            numbers = module.run(quick=args.quick)
        except Exception:
            traceback.print_exc()
            failed = True
            continue
        for key, value in numbers.items():
            shown = f"{value:,.4g}" if isinstance(value, float) else str(value)
            print(f"   {key:<48} {shown}")
        print(f"   ({time.perf_counter() - started:.1f} s)", flush=True)
        results[name] = numbers
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=str))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
