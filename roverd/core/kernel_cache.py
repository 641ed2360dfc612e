"""Where the compiled filter kernels are kept, found without importing numba: the digest of the kernel files'
contents that names their cache directory, the directories themselves, the kernels' return codes.

numba keys a cached kernel by its own file's time stamp only: a kernel in planar_jit.py that calls `ab` from
jit_kernels.py would keep its compiled copy of the old `ab` after that file changed. So the cache lives in a
directory named after the contents of every kernel file, and any edit to one of them compiles them all afresh;
the kernels compiled ahead of time (core/kernels_aot.py) are kept in the same directory, so an edit leaves a
stale module unread.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path

# The files whose contents the compiled code is made of (kernels_aot.py compiles planar_jit's and ekf_jit's
# functions and signatures, so its own edits change no compiled code).
KERNEL_FILES = ("jit_kernels.py", "planar_jit.py", "ekf_jit.py")
# What a compiled correct (or process) returns: accepted; gated out (or nothing finite was measured); accepted
# but P failed the Cholesky check (the caller runs the eigenvalue repair); S not positive definite (nothing
# changed: the caller takes the numpy path, which falls back to LU)
ACCEPTED, GATED, REPAIR, SINGULAR = 1, 0, 2, -1


def kernel_fingerprint(directory: Path = Path(__file__).parent) -> str:
    """A digest of the kernel files' contents: the name of their numba cache directory."""
    digest = hashlib.sha256()
    for name in KERNEL_FILES:
        digest.update(name.encode() + b"\0" + (directory / name).read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def cache_dir(fingerprint: str, env: Mapping[str, str] = os.environ,
              module_dir: Path = Path(__file__).parent) -> Path | None:
    """Where the kernels are cached: beside this module when it is writable (a checkout), else the user's cache
    (an installed daemon's user cannot write its package); None when neither can be written (compiled at each
    start). A NUMBA_CACHE_DIR the user set gets the same per-contents subdirectory."""
    name = f"numba-{fingerprint}"
    in_tree = module_dir / "__pycache__"
    for parent in _parents(env, module_dir):
        try:
            (parent / name).mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(parent / name, os.W_OK):
            if parent == in_tree:  # a checkout's caches of earlier sources are never read again
                for old in parent.glob("numba-*"):
                    if old.name != name:
                        shutil.rmtree(old, ignore_errors=True)
            return parent / name
    return None


def cache_dirs(fingerprint: str, env: Mapping[str, str] = os.environ,
               module_dir: Path = Path(__file__).parent) -> Iterator[Path]:
    """The cache directories of these kernel sources that exist, nothing created: cache_dir's choice first,
    then the others (an installer builds beside the package what a service with its own NUMBA_CACHE_DIR
    reads)."""
    parents = _parents(env, module_dir)
    parents += [p for p in _parents({k: v for k, v in env.items() if k != "NUMBA_CACHE_DIR"}, module_dir)
                if p not in parents]
    for parent in parents:
        if (parent / f"numba-{fingerprint}").is_dir():
            yield parent / f"numba-{fingerprint}"


def _parents(env: Mapping[str, str], module_dir: Path) -> list[Path]:
    if env.get("NUMBA_CACHE_DIR"):
        return [Path(env["NUMBA_CACHE_DIR"]) / "roverd"]
    user = Path(env["XDG_CACHE_HOME"]) if env.get("XDG_CACHE_HOME") else Path.home() / ".cache"
    return [module_dir / "__pycache__", user / "roverd"]
