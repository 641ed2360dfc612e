"""`roverd run` never imports the heavy stacks only replay and benches need; `--help` imports no numpy nor zeroconf."""

from __future__ import annotations

import re
import subprocess
import sys
import time

from tests.daemon import ROOT, DaemonProcess

# numba and its kernels (~110 MB resident), scipy.stats (~40 MB), matplotlib (~11 MB): replay and benches only
HEAVY = ("numba", "matplotlib", "scipy.stats")
# `python -X importtime` writes one line per module the interpreter imports, the moment it imports it
IMPORTED = re.compile(r"^import time:\s+\d+ \|\s+\d+ \|\s*(\S+)$")


# What a daemon on the rover itself (its Arduino and phone, no simulator inside) adds to that: pyproj
# (~11 MB; the simulator's world keeps it) and any of scipy (scipy.special ~18 MB, scipy.linalg ~7 MB).
LIVE_HEAVY = (*HEAVY, "pyproj", "scipy")


def _within(module: str, packages: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def _heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if _within(m, HEAVY))


def _live_heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if _within(m, LIVE_HEAVY))


def test_roverd_run_imports_no_numba_matplotlib_or_scipy_stats() -> None:
    with DaemonProcess(["-X", "importtime", "-m", "roverd", "run", "--port", "0"]) as d:
        d.url()
        # past READY: fusion steps, WebSocket state and the simulator have all run (lazy imports included)
        d.wait_for(r"event=build", 5.0)
        time.sleep(1.5)
        modules = {m.group(1) for line in list(d.lines) if (m := IMPORTED.match(line))}
    assert "roverd.nodes.fusion" in modules and "aiohttp" in modules  # the log really lists the imports
    assert not _heavy(modules), _heavy(modules)


def test_live_daemon_imports_no_pyproj_and_no_scipy() -> None:
    # `roverd run` on its serial link and phone stream, the simulator in a process of its own (as on the rover)
    with DaemonProcess(["-m", "roverd", "sim"]) as sim:
        serial = sim.wait_for(r"^serial (\S+)", 30.0).group(1)
        phone = sim.wait_for(r"^phone (\S+)", 30.0).group(1)
        with DaemonProcess(["-X", "importtime", "-m", "roverd", "run", "--port", "0", "--serial", serial,
                            "--phone", phone]) as d:
            d.url()
            # phone fixes (navsat's projection), IMU samples (the phone rotations) and fusion steps have run
            d.wait_for(r"event=phone_connected", 10.0)
            time.sleep(2.5)
            modules = {m.group(1) for line in list(d.lines) if (m := IMPORTED.match(line))}
    assert {"roverd.core.navsat", "roverd.core.phone", "roverd.links.arduino"} <= modules  # the live path ran
    assert "roverd.sim.world" not in modules
    assert not _live_heavy(modules), _live_heavy(modules)
    assert "segno" not in modules  # its log is a pipe, not a terminal: no QR code is drawn


def test_help_and_config_check_import_no_numeric_stack() -> None:
    probe = ("import sys, contextlib, io\n"
             "from roverd import cli\n"
             "with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
             "    cli.main(['--help'])\n"
             "    cli.main(['config', 'check', 'etc/roverd.toml'])\n"
             "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in ('numpy', 'scipy', 'aiohttp', "
             "'numba', 'matplotlib', 'pyproj', 'mcap', 'zeroconf', 'ifaddr'))))\n")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         check=True)
    assert out.stdout.strip() == "", out.stdout  # the modules of those stacks that were imported
