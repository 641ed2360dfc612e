"""Simulator runs that several test files read, made once per test session and shared by the xdist workers.

A headless 333 s field loop costs about 20 s of CPU. The README's recording line, the Table 6.1 tests and
the replay tests all need one, so whichever worker needs it first makes it (under a file lock) and the others
read the same file. A run is kept in its own directory under the session's shared temporary root: readers
must treat it as read-only (write outputs beside their own tmp_path, never into it).
"""

from __future__ import annotations

import fcntl
import os
import pickle
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

import pytest

from roverd.config import Config
from roverd.sim.headless import HeadlessRun, run_headless
from roverd.sim.scenarios import Scenario, field_loop
from tests.daemon import ROOT

T = TypeVar("T")

# The README's recording line, as written; tests/test_docs_commands.py checks the README still says it.
FIELD_LOOP_LINE = "roverd sim --scenario field_loop --record loop.mcap"
FIELD_LOOP_FILE = "loop.mcap"


def session_root(factory: pytest.TempPathFactory) -> Path:
    """A directory every worker of this session sees: the parent of the workers' own roots under xdist."""
    base = factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    with path.open("w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def made_once(factory: pytest.TempPathFactory, name: str, make: Callable[[Path], T]) -> tuple[Path, T]:
    """`make(directory)` run once per session for `name`; every caller gets that directory and what it returned."""
    root = session_root(factory) / "shared-runs"
    root.mkdir(exist_ok=True)
    directory, done = root / name, root / f"{name}.pickle"
    with _locked(root / f"{name}.lock"):
        if not done.exists():
            directory.mkdir(exist_ok=True)
            value = make(directory)
            partial = done.with_suffix(".partial")
            partial.write_bytes(pickle.dumps(value))
            partial.rename(done)  # a maker that failed leaves no result: the next caller tries again
    return directory, pickle.loads(done.read_bytes())


def shell_env() -> dict[str, str]:
    """The environment of a shell after `. .venv/bin/activate`: the venv's bin first on PATH."""
    env = dict(os.environ)
    env.pop("ROVERD_TOKEN", None)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def _record_field_loop(directory: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", "-c", FIELD_LOOP_LINE], cwd=directory, env=shell_env(), capture_output=True,
                          text=True, timeout=300, check=False, stdin=subprocess.DEVNULL)


def field_loop_recording(factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    """The README's `roverd sim --scenario field_loop --record loop.mcap` (the thesis loop, default config),
    run from a shell once per session: the recording's path and how the command ended."""
    directory, done = made_once(factory, "readme-field-loop", _record_field_loop)
    return directory / FIELD_LOOP_FILE, done


def _drive_60s(directory: Path) -> HeadlessRun:
    return run_headless(Config(), short_field_loop(), record=directory / "drive.mcap")


def short_field_loop() -> Scenario:
    """A 60 s version of the field loop (a 9 m x 5 m rectangle, the same turns and pauses)."""
    return field_loop(long_leg_m=9.0, short_leg_m=5.0, duration_s=60.0)


def short_drive_recording(factory: pytest.TempPathFactory) -> tuple[Path, HeadlessRun]:
    """`short_field_loop` headless with the default config, recorded once per session: its path and the run."""
    directory, run = made_once(factory, "drive-60s", _drive_60s)
    return directory / "drive.mcap", run
