"""The filters' kernels compiled ahead of time into extension modules that run without numba: the planar
filter's (core/planar_jit.py, for Ekf2d) and the 15-state filter's (core/ekf_jit.py, for Ekf). numba and its
JIT hold ~110 MB and take ~0.7-1.4 s to import (the 15-state kernels pull in scipy's BLAS too), which neither
a live daemon fusing 100 measurements a second nor a replay of a one-minute bag earns back: both take these
modules, and start without numba.

`python -m roverd.core.kernels_aot` builds them (numba's AOT compiler and a C compiler; `make` runs it whenever
the kernel files change). They go into the kernels' cache directory (core/kernel_cache.py: named after the
kernel files' contents, so edited sources leave a module unread), under a subdirectory named after numpy's
version (a module is built against its headers); the file name carries the interpreter's ABI. `load(kind)`
finds and imports one without numba, or says None, and the filter then runs numba's JIT (when asked for
compiled kernels) or numpy. Each module is compiled from the same functions as the JIT kernels by the same
compiler: tests/test_kernels_aot.py holds their results bit-identical to the JIT's, and test_planar_jit.py /
test_ekf_jit.py the JIT's equal to numpy's.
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
from typing import Any, Literal

import numpy as np

from roverd.core.kernel_cache import cache_dir, cache_dirs, kernel_fingerprint

Kind = Literal["planar", "ekf"]
# Each kind: the extension's own name (its init function's), the module whose SIGNATURES and PYTHON functions
# it is compiled from, and how `main` names it.
KINDS: dict[Kind, tuple[str, str, str]] = {
    "planar": ("roverd_planar_kernels", "roverd.core.planar_jit", "planar kernels"),
    "ekf": ("roverd_ekf_kernels", "roverd.core.ekf_jit", "15-state kernels"),
}
EXPORTS = ("predict", "correct", "process")  # what each module must hold, as its JIT module does


def _file(directory: Path, kind: Kind) -> Path:
    return directory / f"aot-numpy-{np.__version__}" / (KINDS[kind][0] + importlib.machinery.EXTENSION_SUFFIXES[0])


def built_path(kind: Kind, fingerprint: str | None = None) -> Path | None:
    """The built module of this kind for these kernel sources, this numpy and this interpreter, if there is one."""
    for directory in cache_dirs(fingerprint or kernel_fingerprint()):
        path = _file(directory, kind)
        if path.is_file():
            return path
    return None


@cache
def load(kind: Kind) -> ModuleType | None:
    """The compiled kernels of this kind (predict, correct, process as its JIT module's), or None when not built."""
    path = built_path(kind)
    if path is None:
        return None
    spec = importlib.util.spec_from_file_location(KINDS[kind][0], path)
    if spec is None or spec.loader is None:
        return None
    try:
        module = importlib.util.module_from_spec(spec)  # an extension module is loaded here
        spec.loader.exec_module(module)
    except (ImportError, OSError):  # built for another platform or libc, or a damaged file: as if not built
        return None
    if not all(callable(getattr(module, name, None)) for name in EXPORTS):
        return None
    return module


def build(kind: Kind, directory: Path | None = None) -> Path:
    """Compile the kernels of this kind into `directory` (default: the kernels' cache directory); the path.

    Written beside and renamed into place, so a process loading it never sees half a file.
    """
    if directory is None:
        directory = cache_dir(kernel_fingerprint())
        if directory is None:
            raise OSError("no writable cache directory for the compiled kernels")
    name, source, _ = KINDS[kind]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba announces that pycc will move to another package
        pycc: Any = importlib.import_module("numba.pycc")
        jit: Any = importlib.import_module(source)
    target = _file(directory, kind)
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as work:
        cc = pycc.CC(name)
        cc.output_dir = work
        cc.verbose = False
        for export, signature in jit.SIGNATURES.items():
            cc.export(export, signature)(jit.PYTHON[export])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cc.compile()
        os.replace(Path(work) / target.name, target)
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roverd.core.kernels_aot",
                                     description="Compile the filters' kernels ahead of time.")
    parser.add_argument("--if-missing", action="store_true", help="build only the modules not built already")
    args = parser.parse_args(argv)
    for kind, (_, _, label) in KINDS.items():
        path = built_path(kind)
        if path is not None and args.if_missing:
            print(f"{label}: {path}")
            continue
        try:
            path = build(kind)
        except Exception as exc:  # no numba, no C compiler or no Python headers: the filter runs the JIT or numpy
            print(f"{label}: not built ({type(exc).__name__}: {exc})", file=sys.stderr)
            continue
        print(f"{label}: built {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
