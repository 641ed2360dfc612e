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


def _heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if any(m == h or m.startswith(h + ".") for h in HEAVY))


def test_roverd_run_imports_no_numba_matplotlib_or_scipy_stats() -> None:
    with DaemonProcess(["-X", "importtime", "-m", "roverd", "run", "--port", "0"]) as d:
        d.url()
        # past READY: fusion steps, WebSocket state and the simulator have all run (lazy imports included)
        d.wait_for(r"event=build", 5.0)
        time.sleep(1.5)
        modules = {m.group(1) for line in list(d.lines) if (m := IMPORTED.match(line))}
    assert "roverd.nodes.fusion" in modules and "aiohttp" in modules  # the log really lists the imports
    assert not _heavy(modules), _heavy(modules)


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
