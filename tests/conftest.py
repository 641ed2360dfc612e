"""Test infrastructure shared by every test.

- Every asyncio loop runs in debug mode with slow_callback_duration = 50 ms, and any task or callback that
  held the loop longer fails the test: a blocking call inside a coroutine would make the PID loop jitter on
  the rover. Steps of the test coroutine itself are not counted (they are the test's own code).
  Tests that block on purpose (the watchdog test) mark themselves `allow_blocking`. A callback that was
  preempted (the thread lost its core: another worker or a simulator had it) and spent less CPU than the limit
  did not block the loop and is not counted; one that waited on its own (a sleep, a synchronous read) is.
- An async test that leaves tasks running fails: every coroutine must have an owner that ends it.
- `require_tool()` skips when a Debian tool is missing, except under CI=true where it fails.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import math
import os
import re
import resource
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"
BLOCK_LIMIT_S = 0.05


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "allow_blocking: the test blocks the event loop on purpose")
    config.addinivalue_line("markers", "blocking_limit_s(seconds): a looser blocked-step limit for this test")


def _debug_loop() -> asyncio.AbstractEventLoop:
    loop = asyncio.new_event_loop()
    loop.set_debug(True)
    loop.slow_callback_duration = BLOCK_LIMIT_S
    return loop


def pytest_collection_finish(session: pytest.Session) -> None:
    """Freeze what importing the tests built, as the daemon does after start-up (roverd/app.py).

    numba, hypothesis, pydantic and the rest leave ~200k objects; a full collection then takes ~65 ms here,
    over the blocked-loop limit, whenever one lands inside a test's event loop. Frozen, they are never scanned:
    a collection costs what the tests themselves allocate.
    """
    gc.collect()
    gc.freeze()


_frozen_module: list[str] = [""]


def pytest_runtest_setup(item: pytest.Item) -> None:
    """At each new test file, freeze again what the files before it left (their imports, caches, fixtures).

    A worker runs many files; what they leave behind (lazily imported modules, caches, recorded runs) regrows the
    heap a full collection scans, and such a collection lands inside whatever callback is running when it comes.
    Only what was allocated since the last freeze is collected here, so this costs little.
    """
    module = str(item.path)
    if module != _frozen_module[0]:
        _frozen_module[0] = module
        gc.collect()
        gc.freeze()


# The files that take longest, longest first (as `--durations` measured them on 2 cores). `make test`'s xdist
# hands whole files to the two workers in collection order (`--dist loadfile --no-loadscope-reorder`), the next
# file to a worker whose current one has two tests or fewer left: with the long ones first, the last files to
# start are short ones and both workers end within seconds of each other. xdist's own order (most tests first)
# starts these last, where one of them alone outlasts the other worker. The thesis loop (test_fusion_sim) and
# the GPS families (test_gps_families_sim), the two longest, start at once, one on each worker.
# test_docs_commands comes some files later: its README recording is the one test_fusion_sim makes first
# (tests/helpers/shared_runs.py), so by then it is on disk rather than being waited for.
LONGEST_FIRST = (
    "test_fusion_sim.py", "test_gps_families_sim.py", "test_page.py", "test_record_replay.py",
    "test_record_reader_fast.py", "test_ekf.py", "test_docs_commands.py", "test_record.py",
    "test_heading_align_sim.py", "test_fusion_history.py", "test_fusion_node.py", "test_ekf_jit.py",
    "test_gps_model_heading.py", "test_sim_scenarios.py", "test_gps_model.py", "test_sonar_sim.py",
    "test_calibrate.py", "test_replay.py", "test_lean.py", "test_planar_jit.py", "test_lifecycle.py",
    "test_api_security.py", "test_estop_release.py", "test_replay_gps.py", "test_config_input.py",
    "test_progress.py", "test_mdns.py", "test_fusion_lag.py", "test_phone_link.py", "test_api_hostile.py",
    "test_doctor.py", "test_arduino_link.py", "test_hil_link.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    missing = [name for name in LONGEST_FIRST if not (ROOT / "tests" / name).exists()]
    if missing:  # a renamed or split file would otherwise fall back to the end of the order unnoticed
        raise pytest.UsageError(f"tests/conftest.py LONGEST_FIRST names files that do not exist: {missing}")
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    # stable: a file's tests keep their order, and the files not named keep theirs after the named ones
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def pytest_asyncio_loop_factories(config: pytest.Config, item: pytest.Item) -> dict[str, object]:
    return {"debug": _debug_loop}


_last_run = threading.local()  # the CPU time and context switches of the handle that just ran
_handle_run = asyncio.events.Handle._run
_gc_cpu = threading.local()  # CPU seconds this thread has spent in garbage collections


def _count_gc(phase: str, info: dict[str, int]) -> None:
    if phase == "start":
        _gc_cpu.started = time.thread_time()
    elif hasattr(_gc_cpu, "started"):
        _gc_cpu.total = getattr(_gc_cpu, "total", 0.0) + time.thread_time() - _gc_cpu.started


gc.callbacks.append(_count_gc)


def _measured_run(self: asyncio.Handle) -> None:
    # asyncio's debug check times a callback on the wall clock, so a thread that lost its core looks blocked.
    # What the callback itself cost: its thread's CPU time less the collections of the test process's heap
    # (far larger than a daemon's, and not the callback's doing), and how it lost the core: preempted by the
    # kernel (an involuntary switch), or not running while the VM's CPU was taken by the host (no switch at
    # all), against waiting on its own in a blocking call (a voluntary switch: what the check is for).
    usage = resource.getrusage(resource.RUSAGE_THREAD)
    cpu0, gc0 = time.thread_time(), getattr(_gc_cpu, "total", 0.0)
    try:
        _handle_run(self)
    finally:
        _last_run.cpu_s = time.thread_time() - cpu0 - (getattr(_gc_cpu, "total", 0.0) - gc0)
        after = resource.getrusage(resource.RUSAGE_THREAD)
        _last_run.preempted = after.ru_nivcsw > usage.ru_nivcsw or after.ru_nvcsw == usage.ru_nvcsw


asyncio.events.Handle._run = _measured_run  # type: ignore[method-assign]


class _SlowCallbacks(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.hits: list[tuple[str, float, bool]] = []  # (asyncio's message, CPU s, preempted)

    def emit(self, record: logging.LogRecord) -> None:
        # asyncio logs right after the handle returns, on the loop's thread: _last_run is that handle's
        msg = record.getMessage()
        if msg.startswith("Executing") and " took " in msg and not _asyncio_internal(msg):
            self.hits.append((msg, getattr(_last_run, "cpu_s", math.inf), getattr(_last_run, "preempted", False)))


def _asyncio_internal(message: str) -> bool:
    """True for a handle whose callback is asyncio's own (asyncio.sleep waking its future, say).

    Such a callback does a few microseconds of fixed work: when one "took" 110 ms (seen once in CI), the
    thread was simply not running (the machine is shared). Only our tasks and callbacks can block the loop.
    """
    if not message.startswith(("Executing <Handle ", "Executing <TimerHandle ")):
        return False
    callback = message.split(" created at ", 1)[0]  # "<Handle cb(args) at FILE:LINE" (+ " created at ...")
    where = callback.rsplit(" at ", 1)[-1]
    return _ASYNCIO_FILE.search(where) is not None


_ASYNCIO_FILE = re.compile(r"/asyncio/\w+\.py:\d+")


@pytest.fixture(autouse=True)
def _fail_on_blocked_loop(request: pytest.FixtureRequest) -> Iterator[None]:
    handler = _SlowCallbacks()
    logger = logging.getLogger("asyncio")
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)
    # A step of the test coroutine itself (its own synchronous set-up, pytest.raises formatting a traceback
    # on a loaded machine) is not a blocking call in the daemon: only other tasks and callbacks count.
    own = f"coro=<{request.node.originalname}()" if hasattr(request.node, "originalname") else None
    # Likewise the synchronous part of an async fixture's set-up or tear-down (building the app under test before
    # it serves): the tasks that fixture starts are separate tasks and still count.
    harness = ("_wrap_asyncgen_fixture.<locals>._asyncgen_fixture_wrapper.<locals>.setup()",
               "_wrap_asyncgen_fixture.<locals>._asyncgen_fixture_wrapper.<locals>.finalizer.<locals>.async_finalizer()",
               "_wrap_async_fixture.<locals>._async_fixture_wrapper.<locals>.setup()")
    # `blocking_limit_s(x)`: a looser bound for tests that share the machine with a simulator running flat out
    # (simavr): a preempted step is allowed, a truly blocking call (say a synchronous read) still is not.
    marker = request.node.get_closest_marker("blocking_limit_s")
    limit = float(marker.args[0]) if marker is not None else BLOCK_LIMIT_S
    # preempted and under the limit in CPU: the machine was busy, the callback was not blocking
    hits = [h for h, cpu_s, preempted in handler.hits
            if (own is None or own not in h) and not any(f"coro=<{name}" in h for name in harness)
            and _took_s(h) > limit and not (preempted and cpu_s <= limit)]
    if hits and request.node.get_closest_marker("allow_blocking") is None:
        pytest.fail(f"event loop blocked for more than {limit * 1000:.0f} ms:\n" + "\n".join(hits))


def _took_s(message: str) -> float:
    """The duration asyncio's slow-callback warning reports ("... took 0.058 seconds")."""
    try:
        return float(message.rsplit(" took ", 1)[1].split()[0])
    except (IndexError, ValueError):
        return math.inf


@pytest.fixture(autouse=True)
def _own_state_directory(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    # The daemon keeps its API token in the state directory: tests (and the daemons they start, which inherit
    # the environment) must not read or write the user's own.
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path_factory.mktemp("state")))
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    # A command run in-process (cli.main) installs roverd's log handler on the stream of that moment (capsys's,
    # a test's pty): it must not outlive the test.
    root = logging.getLogger()
    level = root.level
    yield
    for handler in [h for h in root.handlers if getattr(h, "_roverd", False)]:
        root.removeHandler(handler)
    root.setLevel(level)


@pytest.fixture(autouse=True)
def _fail_on_leaked_threads() -> Iterator[None]:
    before = {t.ident for t in threading.enumerate()}
    yield
    # asyncio_N are the loop's default executor threads, joined when pytest-asyncio closes the loop.
    leaked = [
        t
        for t in threading.enumerate()
        if t.ident not in before and t.is_alive() and not t.daemon and not t.name.startswith("asyncio_")
    ]
    if leaked:
        pytest.fail(f"test leaked threads: {[t.name for t in leaked]}")


@pytest.fixture(autouse=True)
async def _fail_on_leaked_tasks() -> object:
    yield
    me = asyncio.current_task()
    leaked = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
    if leaked:
        for t in leaked:
            t.cancel()
        await asyncio.gather(*leaked, return_exceptions=True)
        pytest.fail(f"test leaked tasks: {[t.get_name() + ' ' + repr(t.get_coro()) for t in leaked]}")


def require_tool(*names: str) -> None:
    """Skip when a tool is missing; under CI=true a missing tool is a failure, never a skip."""
    missing = [n for n in names if shutil.which(n) is None]
    if missing:
        message = f"missing tools: {', '.join(missing)} (installed by `make test` when run as root)"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
