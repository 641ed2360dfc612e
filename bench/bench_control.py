"""Control-loop period jitter of the drive node, the daemon idle vs busy, side by side in one run.

The whole daemon runs against the simulator over its pty (Arduino link, odometry, fusion, sonar, recorder,
HTTP API). Idle: nobody connected. Busy: a separate process holds WebSocket clients on /api/ws (state pushed at
20 Hz each) and polls /api/state and /metrics as fast as the daemon answers. No cmd/vel is sent in either phase, so
every period is a timer tick of the 50 Hz loop (a command would step the loop at once, shortening a period).
Jitter is |period - 1 / rate_hz|.
"""

from __future__ import annotations

import asyncio
import statistics
import subprocess
import sys
import time

from roverd import config as config_mod
from roverd.app import Daemon
from roverd.config import Config
from roverd.host import RunOptions

LOAD_SCRIPT = r"""
import asyncio, sys, aiohttp
url, token, clients = sys.argv[1], sys.argv[2], int(sys.argv[3])
async def ws_client(s):
    async with s.ws_connect(url + "api/ws?token=" + token) as ws:
        async for _ in ws:
            pass
async def poller(s, path):
    headers = {"Authorization": "Bearer " + token}
    while True:
        async with s.get(url + path, headers=headers) as r:
            await r.read()
async def main():
    async with aiohttp.ClientSession() as s:
        await asyncio.gather(*[ws_client(s) for _ in range(clients)], poller(s, "api/state"), poller(s, "metrics"))
asyncio.run(main())
"""


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


async def _measure(daemon: Daemon, phase_s: float, clients: int) -> dict[str, list[float]]:
    assert daemon.components is not None  # the measurement runs as a service of what build made
    drive = daemon.components.drive
    await asyncio.sleep(1.0)  # the link and the phone connect, the fusion starts
    out: dict[str, list[float]] = {}
    for phase in ("idle", "busy"):
        load = None
        if phase == "busy":
            assert daemon.url is not None
            argv = [sys.executable, "-c", LOAD_SCRIPT, daemon.url, daemon.runtime.token, str(clients)]
            load = await asyncio.to_thread(subprocess.Popen, argv)
            await asyncio.sleep(1.0)  # let the clients connect
        try:
            start = len(drive.periods)
            lag_max = 0.0
            t_end = time.monotonic() + phase_s
            while time.monotonic() < t_end:
                await asyncio.sleep(0.1)
                lag_max = max(lag_max, daemon.runtime.loop_lag_s)
            out[phase] = list(drive.periods[start:])
            out[phase + "_lag"] = [lag_max]
        finally:
            if load is not None:
                load.terminate()
                await asyncio.to_thread(load.wait, 5)
    return out


async def _in_daemon(cfg: Config, phase_s: float, clients: int) -> dict[str, list[float]]:
    """The whole daemon (HTTP API included) with the measurement as one more service; stopped when it ends."""
    daemon = Daemon(cfg, RunOptions(sim=True))
    out: dict[str, list[float]] = {}

    async def measure() -> None:
        try:
            out.update(await _measure(daemon, phase_s, clients))
        finally:
            daemon.request_stop("bench_done")

    daemon.add_service("bench_control", measure, restart=False)
    await daemon.run()
    if not out:
        raise RuntimeError("the daemon stopped before the measurement finished")
    return out


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Drive-loop period jitter p50/p99 (ms) idle and busy, and the busy/idle p99 ratio."""
    phase_s = 4.0 if quick else 15.0
    clients = 8
    cfg = config_mod.load(None, overrides={"api.port": 0, "log.level": "warning"})

    periods = asyncio.run(_in_daemon(cfg, phase_s, clients))
    nominal = 1.0 / cfg.drive.rate_hz
    result: dict[str, float | int | str] = {"rate_hz": cfg.drive.rate_hz, "busy_ws_clients": clients}
    for phase in ("idle", "busy"):
        jitter_ms = [abs(p - nominal) * 1000.0 for p in periods[phase]]
        result[f"{phase}_periods"] = len(jitter_ms)
        result[f"{phase}_period_p50_ms"] = round(statistics.median(periods[phase]) * 1000.0, 3)
        result[f"{phase}_jitter_p50_ms"] = round(_percentile(jitter_ms, 0.50), 3)
        result[f"{phase}_jitter_p99_ms"] = round(_percentile(jitter_ms, 0.99), 3)
        result[f"{phase}_jitter_max_ms"] = round(max(jitter_ms), 3)
        result[f"{phase}_loop_lag_max_ms"] = round(periods[phase + "_lag"][0] * 1000.0, 1)
    idle99 = float(result["idle_jitter_p99_ms"])
    result["busy_over_idle_p99"] = round(float(result["busy_jitter_p99_ms"]) / idle99, 2) if idle99 > 0 else "inf"
    return result


if __name__ == "__main__":
    for k, v in run(quick="--quick" in sys.argv).items():
        print(f"{k}: {v}")
