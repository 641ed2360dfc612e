"""The planar filter's kernels (core/planar_jit.py) compiled ahead of time into an extension module, which runs
without numba: the live daemon's Ekf2d takes it (numba and its JIT hold ~110 MB and take ~0.7 s to import,
which a daemon fusing 100 measurements a second does not earn back), and so does a replay of planar
configurations, which then starts without numba too.

`python -m roverd.core.planar_aot` builds the module (numba's AOT compiler and a C compiler; `make` runs it
whenever the kernel files change). It goes into the kernels' cache directory (core/kernel_cache.py: named after
the kernel files' contents, so edited sources leave it unread), under a subdirectory named after numpy's
version (the module is built against its headers); the file name carries the interpreter's ABI. `load()` finds
and imports it without numba, or says None, and Ekf2d then runs numba's JIT (when asked for compiled kernels)
or numpy. The module is compiled from the same functions as the JIT kernels by the same compiler:
tests/test_planar_aot.py holds its results bit-identical to the JIT's, and test_planar_jit.py the JIT's equal
to numpy's.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.machinery
import importlib.util
import os
import sys
import tempfile
import warnings
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from roverd.core.kernel_cache import cache_dir, cache_dirs, kernel_fingerprint

MODULE = "roverd_planar_kernels"  # the extension's own name (its init function's)


def _file(directory: Path) -> Path:
    return directory / f"aot-numpy-{np.__version__}" / (MODULE + importlib.machinery.EXTENSION_SUFFIXES[0])


def built_path(fingerprint: str | None = None) -> Path | None:
    """The built module for these kernel sources, this numpy and this interpreter, when there is one."""
    for directory in cache_dirs(fingerprint or kernel_fingerprint()):
        path = _file(directory)
        if path.is_file():
            return path
    return None


@cache
def load() -> ModuleType | None:
    """The compiled kernels (predict, correct, process as planar_jit's), or None when they were not built."""
    path = built_path()
    if path is None:
        return None
    spec = importlib.util.spec_from_file_location(MODULE, path)
    if spec is None or spec.loader is None:
        return None
    try:
        module = importlib.util.module_from_spec(spec)  # an extension module is loaded here
        spec.loader.exec_module(module)
    except (ImportError, OSError):  # built for another platform or libc, or a damaged file: as if not built
        return None
    if not all(callable(getattr(module, name, None)) for name in ("predict", "correct", "process")):
        return None
    return module


def build(directory: Path | None = None) -> Path:
    """Compile the kernels into `directory` (default: the kernels' cache directory); the module's path.

    Written beside and renamed into place, so a process loading it never sees half a file.
    """
    if directory is None:
        directory = cache_dir(kernel_fingerprint())
        if directory is None:
            raise OSError("no writable cache directory for the compiled kernels")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba announces that pycc will move to another package
        pycc: Any = importlib.import_module("numba.pycc")

        from roverd.core import planar_jit
    target = _file(directory)
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as work:
        cc = pycc.CC(MODULE)
        cc.output_dir = work
        cc.verbose = False
        for name, signature in planar_jit.SIGNATURES.items():
            cc.export(name, signature)(planar_jit.PYTHON[name])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cc.compile()
        os.replace(Path(work) / target.name, target)
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roverd.core.planar_aot",
                                     description="Compile the planar filter's kernels ahead of time.")
    parser.add_argument("--if-missing", action="store_true", help="do nothing when they are built already")
    args = parser.parse_args(argv)
    path = built_path()
    if path is not None and args.if_missing:
        print(f"planar kernels: {path}")
        return 0
    try:
        path = build()
    except Exception as exc:  # no numba, no C compiler or no Python headers: Ekf2d runs numba's JIT or numpy
        print(f"planar kernels: not built ({type(exc).__name__}: {exc})", file=sys.stderr)
        return 0
    print(f"planar kernels: built {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
