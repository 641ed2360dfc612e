"""What the live daemon costs on a small computer: RSS and CPU against a bare aiohttp server, start-up times.

- `roverd run --serial PTY --phone URL` against `roverd sim` in its own process (the thesis rates: 50 Hz
  encoders, 50 Hz IMU, 1 Hz GPS; 30 Hz fusion of the local and the global configuration), with 2 WebSocket
  clients taking the state document, for 60 s (10 s with --quick) after a warm-up: the daemon's RSS at the end
  and its CPU over the window, medians of 3 (1 with --quick);
- side by side, a bare `import asyncio, aiohttp` process (BASELINE below) holding the same 2 WebSocket
  connections and sending each a JSON text of the size and at the rate the daemon's clients received: the
  ratio is what the rover's code costs above the web stack it stands on; of the daemon's CPU, the fusion node's
  own share (the CPU it logs per 30 s period, so not with --quick's 10 s) and the rest;
- start to READY: from spawning `roverd run` to its `event=serving` line (the HTTP server starts last);
- `roverd --help` and `roverd config check etc/roverd.toml`: wall time of the whole process, as from a shell;
  beside each start-up time the CPU seconds it took (`*_cpu_s`; READY's: what the daemon had used when its line
  was read): on a shared machine the wall time follows the load, the CPU time much less. `python -m
  bench.bench_daemon --startup` measures these three alone (READY over 5 starts against one `roverd sim`), with
  the machine's load beside them;
- `roverd replay` of the 333 s field loop: wall time of the whole process (imports and all) as from a shell,
  with its CPU time (user + system, its forked workers' included) and the 1-minute load average beside it;
- with --tasks alone: the daemon's event-loop CPU per task and per plain callback (bench/daemon_tasks.py),
  percent of one core, wake-ups a second and CPU per wake-up: where the CPU goes;
- the live fusion's CPU: the local and the global configuration fed the messages of a headless field loop and
  stepped at their 30 Hz, on the numpy planar filter (the daemon's) and the compiled one (replay's), as
  percent of one core.

roverd is byte-compiled first, as installing it does: in a checkout whose bytecode is stale or missing (sources
edited since, PYTHONDONTWRITEBYTECODE set) every start compiles each such module from source again, which no
installed daemon does (a checkout with 65 of 91 modules so: READY took 0.76 s of CPU against 0.66 s compiled).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import re
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import aiohttp

from tests.daemon import ROOT, DaemonProcess

CLIENTS = 2
WARMUP_S = 3.0  # the Arduino link connects, the phone streams, fusion initialises
GOALS = {"rss_mb": 90.0, "cpu_pct_of_core": 3.0, "ready_s": 1.5, "help_s": 0.3, "config_check_s": 0.3,
         "replay_x_real_time": 200.0}

# The baseline: nothing but asyncio and aiohttp, one ticker sending the same text to every WebSocket.
BASELINE = """
import asyncio, socket, sys
from aiohttp import web

size, rate_hz = int(sys.argv[1]), float(sys.argv[2])
text = '{"type":"state","pad":"' + "x" * max(0, size - 26) + '"}'
sockets = set()

async def ws(request):
    sock = web.WebSocketResponse(heartbeat=10.0)
    await sock.prepare(request)
    sockets.add(sock)
    try:
        async for _ in sock:
            pass
    finally:
        sockets.discard(sock)
    return sock

async def tick(app):
    async def run():
        while True:
            await asyncio.sleep(1.0 / rate_hz)
            for sock in list(sockets):
                if not sock.closed:
                    await sock.send_str(text)
    task = asyncio.create_task(run())
    yield
    task.cancel()

async def main():
    app = web.Application()
    app.router.add_get("/ws", ws)
    app.cleanup_ctx.append(tick)
    runner = web.AppRunner(app)
    await runner.setup()
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    await web.SockSite(runner, sock).start()
    print(f"event=serving url=http://127.0.0.1:{sock.getsockname()[1]}/", flush=True)
    await asyncio.Event().wait()

asyncio.run(main())
"""


def cpu_s(pid: int) -> float:
    """User + system CPU seconds a process has used (from /proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    """Resident set size of a process, MB (VmRSS from /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise ValueError(f"no VmRSS for {pid}")


async def _hold(ws_url: str, seconds: float, pid: int,
                on_window: Callable[[], None] | None = None) -> dict[str, float]:
    """CLIENTS WebSockets reading for WARMUP_S + seconds; the server's CPU and RSS over the last `seconds`
    (on_window: called as that window opens)."""
    received = [0] * CLIENTS
    sizes: list[int] = []
    window = [False]

    async def read(ws: aiohttp.ClientWebSocketResponse, i: int) -> None:
        async for msg in ws:
            if msg.type == aiohttp.WSMsgType.TEXT and window[0]:
                received[i] += 1
                if len(sizes) < 2000:
                    sizes.append(len(msg.data))

    async with aiohttp.ClientSession() as http:
        sockets = [await http.ws_connect(ws_url, max_msg_size=0) for _ in range(CLIENTS)]
        readers = [asyncio.create_task(read(ws, i)) for i, ws in enumerate(sockets)]
        await asyncio.sleep(WARMUP_S)
        window[0] = True
        if on_window is not None:
            on_window()
        cpu0, t0 = cpu_s(pid), time.monotonic()
        await asyncio.sleep(seconds)
        cpu1, wall = cpu_s(pid), time.monotonic() - t0
        memory = rss_mb(pid)
        window[0] = False
        for ws in sockets:
            await ws.close()
        for task in readers:
            task.cancel()
        await asyncio.gather(*readers, return_exceptions=True)
    return {"cpu_pct": 100.0 * (cpu1 - cpu0) / wall, "rss_mb": memory,
            "msg_hz": sum(received) / CLIENTS / wall, "msg_bytes": statistics.median(sizes) if sizes else 0.0}


@contextmanager
def _against_sim(launcher: list[str]) -> Iterator[tuple[DaemonProcess, str, float, float]]:
    """`roverd run` (started as `python LAUNCHER run ...`) against a `roverd sim` of its own: the daemon, its
    state WebSocket's URL, and the seconds from its spawn to READY with the CPU it had used by then."""
    with DaemonProcess(["-m", "roverd", "sim"]) as sim:
        serial = sim.wait_for(r"^serial (\S+)", 30.0).group(1)
        phone = sim.wait_for(r"^phone (\S+)", 30.0).group(1)
        started = time.monotonic()
        with DaemonProcess([*launcher, "run", "--port", "0", "--serial", serial, "--phone", phone]) as daemon:
            hit = daemon.wait_for(r"event=serving url=(\S+?)#token=(\S+)", 30.0)
            ready_s, ready_cpu_s = time.monotonic() - started, cpu_s(daemon.proc.pid)
            ws_url = f"{hit.group(1).replace('http', 'ws', 1)}api/ws?token={hit.group(2)}"
            yield daemon, ws_url, ready_s, ready_cpu_s


def _daemon_once(seconds: float) -> dict[str, float]:
    with _against_sim(["-m", "roverd"]) as (daemon, ws_url, ready_s, ready_cpu_s):
        out = asyncio.run(_hold(ws_url, seconds, daemon.proc.pid))
        out["ready_s"], out["ready_cpu_s"] = ready_s, ready_cpu_s
        # the fusion node's own CPU (its thread's, over each of its 30 s count periods): the share of the total
        # that is the filters' work, the rest being links, nodes, API and the event loop
        shares = [float(m.group(1)) for line in daemon.lines
                  if (m := re.search(r"event=fusion_counts .*cpu_pct=(\S+)", line))]
        out["fusion_cpu_pct"] = statistics.median(shares) if shares else math.nan
        return out


def tasks(seconds: float = 20.0) -> dict[str, float | int | str]:
    """The daemon's CPU per task (bench/daemon_tasks.py), against `roverd sim` with CLIENTS clients, over
    `seconds` after the warm-up: percent of one core, wake-ups a second and CPU per wake-up, per row."""
    _compile_bytecode()
    with tempfile.TemporaryDirectory(prefix="bench_tasks_") as tmp:
        report = Path(tmp) / "tasks.json"
        with _against_sim([str(ROOT / "bench" / "daemon_tasks.py"), str(report)]) as (daemon, ws_url, _, _):
            # the count starts afresh as the window opens
            held = asyncio.run(_hold(ws_url, seconds, daemon.proc.pid,
                                     on_window=lambda: daemon.proc.send_signal(signal.SIGUSR1)))
            daemon.proc.send_signal(signal.SIGINT)  # the launcher writes its report at exit
            daemon.proc.wait(30)
        process_cpu = held["cpu_pct"]
        data = json.loads(report.read_text())
    wall = data["wall_s"]
    out: dict[str, float | int | str] = {
        "window_s": round(wall, 1),
        "process_cpu_pct_of_core": round(process_cpu, 2),
        "loop_thread_cpu_pct_of_core": round(100.0 * data["thread_cpu_s"] / wall, 2),
        "callbacks_cpu_pct_of_core": round(100.0 * sum(r["cpu_s"] for r in data["rows"].values()) / wall, 2),
    }
    rows = sorted(data["rows"].items(), key=lambda kv: -kv[1]["cpu_s"])
    for name, row in rows[:25]:
        out[name] = (f"{100.0 * row['cpu_s'] / wall:5.2f} %  {row['wakes'] / wall:6.1f}/s  "
                     f"{1e6 * row['cpu_s'] / max(row['wakes'], 1):6.1f} us")
    return out


def _baseline_once(seconds: float, size: int, rate_hz: float) -> dict[str, float]:
    with DaemonProcess(["-c", BASELINE, str(size), str(rate_hz)]) as base:
        url = base.wait_for(r"event=serving url=(\S+)", 30.0).group(1)
        return asyncio.run(_hold(url.replace("http", "ws", 1) + "ws", seconds, base.proc.pid))


def _compile_bytecode() -> None:
    """Byte-compile roverd (into its __pycache__ directories), as `pip install` does."""
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(ROOT / "roverd")], cwd=ROOT, check=True,
                   capture_output=True, timeout=300)


def _ready_s(serial: str, phone: str) -> tuple[float, float]:
    """Seconds from spawning `roverd run --serial SERIAL --phone PHONE` to its event=serving line, and the CPU
    seconds the daemon had used when that line was read (the share of a busy machine's cores it got aside)."""
    started = time.monotonic()
    with DaemonProcess(["-m", "roverd", "run", "--port", "0", "--serial", serial, "--phone", phone]) as daemon:
        daemon.wait_for(r"event=serving url=", 30.0)
        return time.monotonic() - started, cpu_s(daemon.proc.pid)


def startup(repeats: int = 5) -> dict[str, float | int | str]:
    """Start-up times alone: READY against one `roverd sim`, `--help`, `config check` (medians of repeats)."""
    _compile_bytecode()
    out: dict[str, float | int | str] = {"repeats": repeats, "load_1min_before": round(os.getloadavg()[0], 2)}
    with DaemonProcess(["-m", "roverd", "sim"]) as sim:
        serial = sim.wait_for(r"^serial (\S+)", 30.0).group(1)
        phone = sim.wait_for(r"^phone (\S+)", 30.0).group(1)
        ready = [_ready_s(serial, phone) for _ in range(repeats)]
    out["ready_s"] = round(statistics.median(r[0] for r in ready), 3)
    out["ready_cpu_s"] = round(statistics.median(r[1] for r in ready), 3)
    for key, argv in (("help", ["--help"]), ("config_check", ["config", "check", "etc/roverd.toml"])):
        wall, cpu = _wall_cpu_s(["-m", "roverd", *argv], repeats)
        out[f"{key}_s"], out[f"{key}_cpu_s"] = round(wall, 3), round(cpu, 3)
    out["load_1min_after"] = round(os.getloadavg()[0], 2)
    for key in ("ready_s", "help_s", "config_check_s"):
        out[f"goal_{key}"] = f"<= {GOALS[key]:g}: {'met' if float(out[key]) <= GOALS[key] else 'missed'}"
    return out


def _wall_cpu_s(argv: list[str], repeats: int) -> tuple[float, float]:
    """Median wall time of `python ARGV` as from a shell (interpreter start-up included), and its median CPU time."""
    walls, cpus = [], []
    for _ in range(repeats):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, *argv], cwd=ROOT, check=True, capture_output=True, timeout=300)
        walls.append(time.perf_counter() - t0)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    return statistics.median(walls), statistics.median(cpus)


def _record_loop(path: Path, quick: bool) -> Any:
    from roverd import config as config_mod
    from roverd.bus import Bus
    from roverd.sim.headless import run_headless
    from roverd.sim.scenarios import field_loop
    from roverd.topics import ODOM_WHEEL, PHONE_GPS, PHONE_IMU

    scenario = field_loop(long_leg_m=12.0, short_leg_m=7.0, duration_s=60.0) if quick else field_loop()
    fed: list[tuple[str, Any]] = []

    def watch(bus: Bus) -> None:
        for spec in (ODOM_WHEEL, PHONE_IMU, PHONE_GPS):
            bus.get(spec).listen("bench", lambda m, name=spec.name: fed.append((name, m)))

    run = run_headless(config_mod.Config(), scenario, record=path, watch=watch)
    return run, fed


def _fusion_cpu_pct(fed: list[tuple[str, Any]], duration_s: float, compiled: bool, repeats: int) -> float:
    """CPU of the live fusion node's work (local + global configuration, 30 Hz steps), % of one core."""
    from roverd import config as config_mod
    from roverd.nodes.fusion import build_engines

    cfg = config_mod.Config()
    names = [cfg.fusion.local, cfg.fusion.global_name]
    costs = []
    for _ in range(repeats):
        engines = build_engines(cfg, names, compiled=compiled)
        periods = {n: 1.0 / e.cfg.frequency_hz for n, e in engines.items()}
        ticks: dict[str, float] = {}
        t0 = time.process_time()
        for topic, msg in fed:
            for name, engine in engines.items():
                tick = ticks.setdefault(name, msg.t)
                while tick < msg.t:
                    engine.step(tick)
                    tick += periods[name]
                ticks[name] = tick
                if topic in engine.sources():
                    engine.add(topic, msg)
        costs.append(time.process_time() - t0)
    return 100.0 * statistics.median(costs) / duration_s


def run(quick: bool = False) -> dict[str, float | int | str]:
    """The daemon against the baseline (medians), start-up times, replay from the shell, fusion CPU."""
    seconds, repeats = (10.0, 1) if quick else (60.0, 3)
    _compile_bytecode()
    load_before = round(os.getloadavg()[0], 2)
    daemon_runs, base_runs = [], []
    for _ in range(repeats):
        d = _daemon_once(seconds)
        daemon_runs.append(d)
        # the baseline serves what the daemon's clients received, in size and rate, in the same minute
        base_runs.append(_baseline_once(seconds, int(d["msg_bytes"]), max(d["msg_hz"], 1.0)))

    def med(runs: list[dict[str, float]], key: str) -> float:
        return statistics.median(r[key] for r in runs)

    out: dict[str, float | int | str] = {
        "load_1min_before": load_before,
        "window_s": seconds,
        "repeats": repeats,
        "daemon_rss_mb": round(med(daemon_runs, "rss_mb"), 1),
        "baseline_rss_mb": round(med(base_runs, "rss_mb"), 1),
        "ratio_rss_daemon_to_baseline": round(med(daemon_runs, "rss_mb") / med(base_runs, "rss_mb"), 2),
        "daemon_cpu_pct_of_core": round(med(daemon_runs, "cpu_pct"), 2),
        "baseline_cpu_pct_of_core": round(med(base_runs, "cpu_pct"), 2),
        "ratio_cpu_daemon_to_baseline": round(med(daemon_runs, "cpu_pct") / max(med(base_runs, "cpu_pct"), 1e-3),
                                              1),
        "daemon_fusion_cpu_pct_of_core": round(med(daemon_runs, "fusion_cpu_pct"), 2),
        "daemon_other_cpu_pct_of_core": round(med(daemon_runs, "cpu_pct") - med(daemon_runs, "fusion_cpu_pct"), 2),
        "state_msg_hz_per_client": round(med(daemon_runs, "msg_hz"), 1),
        "state_msg_bytes": int(med(daemon_runs, "msg_bytes")),
        "ready_s": round(med(daemon_runs, "ready_s"), 3),
        "ready_cpu_s": round(med(daemon_runs, "ready_cpu_s"), 3),
    }
    for key, argv in (("help", ["--help"]), ("config_check", ["config", "check", "etc/roverd.toml"])):
        wall, cpu = _wall_cpu_s(["-m", "roverd", *argv], 3 if quick else 5)
        out[f"{key}_s"], out[f"{key}_cpu_s"] = round(wall, 3), round(cpu, 3)
    with tempfile.TemporaryDirectory(prefix="bench_daemon_") as tmp:
        path = Path(tmp) / "loop.mcap"
        rec, fed = _record_loop(path, quick)
        replay_s, replay_cpu_s = _wall_cpu_s(["-m", "roverd", "replay", str(path)], 1 if quick else 3)
    out["replay_loop_s"] = round(rec.duration_s, 1)
    out["replay_shell_wall_s"] = round(replay_s, 3)
    out["replay_shell_cpu_s"] = round(replay_cpu_s, 3)
    out["replay_shell_load_avg_1min"] = round(os.getloadavg()[0], 1)
    out["replay_x_real_time"] = round(rec.duration_s / replay_s, 1)
    out["replay_cpu_x_real_time"] = round(rec.duration_s / replay_cpu_s, 1)
    numpy_pct = _fusion_cpu_pct(fed, rec.duration_s, compiled=False, repeats=1 if quick else 3)
    compiled_pct = _fusion_cpu_pct(fed, rec.duration_s, compiled=True, repeats=1 if quick else 3)
    out["fusion_2_configs_30hz_numpy_pct_of_core"] = round(numpy_pct, 2)
    out["fusion_2_configs_30hz_compiled_pct_of_core"] = round(compiled_pct, 2)
    out["ratio_fusion_numpy_to_compiled"] = round(numpy_pct / compiled_pct, 1)
    checks = {"rss_mb": out["daemon_rss_mb"], "cpu_pct_of_core": out["daemon_cpu_pct_of_core"],
              "ready_s": out["ready_s"], "help_s": out["help_s"], "config_check_s": out["config_check_s"]}
    for key, value in checks.items():
        out[f"goal_{key}"] = f"<= {GOALS[key]:g}: {'met' if float(value) <= GOALS[key] else 'missed'}"
    replay_met = float(out["replay_x_real_time"]) >= GOALS["replay_x_real_time"]
    out["goal_replay_x_real_time"] = f">= {GOALS['replay_x_real_time']:g}: {'met' if replay_met else 'missed'}"
    return out


if __name__ == "__main__":
    cli = argparse.ArgumentParser(prog="python -m bench.bench_daemon", description=(__doc__ or "").split("\n\n")[0])
    cli.add_argument("--startup", action="store_true", help="only the start-up times (READY, --help, config check)")
    cli.add_argument("--quick", action="store_true", help="short windows, one repeat")
    cli.add_argument("--tasks", action="store_true", help="only the daemon's CPU per task (bench/daemon_tasks.py)")
    args = cli.parse_args()
    if args.tasks:
        numbers = tasks(10.0 if args.quick else 30.0)
    else:
        numbers = startup(3 if args.quick else 5) if args.startup else run(quick=args.quick)
    for k, v in numbers.items():
        print(f"{k:48s} {v}")
