"""The API under load, end to end on loopback: teleop-to-motor-frame latency, state push latency, daemon CPU, jitter.

Three processes, so that the daemon's CPU is its own and nothing in production code is instrumented:
- the simulator (`python -m bench.bench_api --sim-child OUT`): roverd's own `Simulator` (pty Arduino and
  SensorServer phone), with `SimArduino`'s frame handler wrapped *in that process only* to note when each
  MOTOR frame arrives at the simulated Arduino (CLOCK_MONOTONIC is system-wide, so its stamps and ours compare);
- the daemon (`python -m roverd run --port 0 --serial PTY --phone URL`), unmodified;
- this process: N WebSocket clients receiving state at 20 Hz, one teleop client, a /metrics scraper.

Teleop latency. The teleop client sends at 20 Hz, in cycles of four messages: one "go" (alternately forward-left
and backward-right, so the rover stays put) and three zeros. With a zero command the drive node's output is a
hard zero once the limiter has ramped down, so every MOTOR frame is (0, 0) before a go; the first non-zero
frame after a go is the frame carrying it (its right wheel's sign is checked against the go's). Latency is that
frame's arrival at the simulated Arduino minus the instant just before the WebSocket send. It includes the
client's send, the daemon's WebSocket handling, the bus, the drive node's step, the serial write and the
simulator's read (the simulator's event loop also steps physics, so this is an upper bound). "first frame" is
the first MOTOR frame of any content after the send (a lower bound: it may be a periodic frame that left
before the command arrived).

State push latency: client receive time minus the document's `t` (time.monotonic() in the daemon when it was
built). "age" is what each client sees (the document is shared and rebuilt at most at 30 Hz, so it includes up
to a build period); "first" is, per document, the earliest receipt over all clients (the transport part).

Vanished teleop: after the main phase the teleop client holds a go for 0.5 s and then falls silent with its
socket open; the time from its last message to the first zero MOTOR frame (the deadman, 0.5 s by default).

Control-loop jitter: during the main phase each drive step (the 50 Hz tick, or a wake-up on a command) sends
one MOTOR frame, so the gaps between frames are the control periods ("teleop_control_period_*"). In a last
phase the teleop client is silent (only the 50 Hz periodic drive steps make MOTOR
frames, while the state clients keep loading the daemon); the deviation of MOTOR frame intervals from the
nominal period, as seen at the simulated Arduino. The daemon's own event-loop lag gauge
(roverd_loop_lag_seconds, scraped at 2 Hz over the main phase) is reported too.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np

# The same subprocess-with-log-reader the integration tests use (tests/daemon.py is tooling, not a test).
from tests.daemon import DaemonProcess

STATE_PREFIX = '{"type":"state","t":'
GO = (0.5, 2.0)  # m/s, rad/s: both wheels get a non-zero target (and the obstacle hold cannot zero turning)
TELEOP_HZ = 20.0
CYCLE = 4  # messages per cycle: one go, then zeros until the output is a hard zero again
DRIVE_PERIOD_S = 0.02  # the drive node's default 50 Hz


# --- processes ---------------------------------------------------------------------------------------------




def cpu_s(pid: int) -> float:
    """User + system CPU seconds a process has used (from /proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# --- the simulator child -----------------------------------------------------------------------------------


async def _sim_child() -> list[tuple[float, int, int]]:
    """Run roverd's simulator until SIGTERM; returns (arrival time, left, right) of each MOTOR frame."""
    from roverd.config import parse
    from roverd.protocol import wire
    from roverd.sim.arduino import SimArduino
    from roverd.sim.service import Simulator

    frames: list[tuple[float, int, int]] = []
    read_t = [0.0]
    on_readable, on_frame = SimArduino._on_readable, SimArduino._on_frame

    def stamped_readable(self: SimArduino) -> None:
        read_t[0] = time.monotonic()  # when the bytes reached the simulated board's UART
        on_readable(self)

    def noted_frame(self: SimArduino, decoded: wire.DecodedFrame) -> None:
        if isinstance(decoded.frame, wire.Motor):
            frames.append((read_t[0], decoded.frame.left_permille, decoded.frame.right_permille))
        on_frame(self, decoded)

    SimArduino._on_readable = stamped_readable  # type: ignore[method-assign]
    SimArduino._on_frame = noted_frame  # type: ignore[method-assign]

    sim = Simulator(parse({}).sim)
    print(f"serial {sim.serial_path}", flush=True)
    print(f"phone {sim.phone_url}", flush=True)
    task = asyncio.create_task(sim.run())
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    await asyncio.wait({task, asyncio.create_task(stop.wait())}, return_when=asyncio.FIRST_COMPLETED)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    await sim.aclose()
    return frames


# --- the clients -------------------------------------------------------------------------------------------


class Measurement:
    """What the clients saw inside the measurement window [start, end)."""

    def __init__(self) -> None:
        self.start = self.end = self.quiet_end = self.last_send = float("inf")
        self.state: list[tuple[float, float]] = []  # (doc t, receive t)
        self.per_client: list[int] = []
        self.sends: list[tuple[float, int]] = []  # (send t, go sign: +1/-1, 0 for a zero command)
        self.loop_lag_s: list[float] = []

    def inside(self, t: float) -> bool:
        """True while t is in the measurement window."""
        return self.start <= t < self.end


async def _receiver(ws: aiohttp.ClientWebSocketResponse, m: Measurement, index: int) -> None:
    async for msg in ws:
        if msg.type != aiohttp.WSMsgType.TEXT:
            continue
        now = time.monotonic()
        data: str = msg.data
        if m.inside(now) and data.startswith(STATE_PREFIX):
            # The document's t is its first field: read it without parsing all of it (the client's CPU is
            # part of the machine's load, and 100 clients at 20 Hz would spend it on json.loads).
            t = float(data[len(STATE_PREFIX):data.index(",", len(STATE_PREFIX))])
            m.state.append((t, now))
            m.per_client[index] += 1


async def _teleop(ws: aiohttp.ClientWebSocketResponse, m: Measurement, end: float) -> None:
    go = 1
    k = 0
    next_t = time.monotonic()
    while time.monotonic() < end:
        if k % CYCLE == 0:
            text = json.dumps({"type": "cmd_vel", "linear": go * GO[0], "angular": go * GO[1]})
            sign, go = go, -go
        else:
            text, sign = '{"type":"cmd_vel","linear":0.0,"angular":0.0}', 0
        t = time.monotonic()
        await ws.send_str(text)
        m.sends.append((t, sign))
        k += 1
        next_t += 1.0 / TELEOP_HZ
        await asyncio.sleep(max(0.0, next_t - time.monotonic()))


async def _scrape_lag(http: aiohttp.ClientSession, url: str, m: Measurement) -> None:
    rx = re.compile(r"^roverd_loop_lag_seconds ([0-9.eE+-]+)$", re.M)
    while True:
        async with http.get(url + "metrics") as resp:
            if (hit := rx.search(await resp.text())) and m.inside(time.monotonic()):
                m.loop_lag_s.append(float(hit.group(1)))
        await asyncio.sleep(0.5)


async def _drive(url: str, token: str, clients: int, main_s: float, quiet_s: float,
                 daemon_pid: int, sim_pid: int) -> tuple[Measurement, dict[str, float]]:
    m = Measurement()
    m.per_client = [0] * clients
    ws_url = f"{url.replace('http', 'ws', 1)}api/ws?token={token}"
    connector = aiohttp.TCPConnector(limit=0)  # the default pool of 100 would queue the 101st WebSocket
    async with aiohttp.ClientSession(connector=connector) as http:
        # The daemon drives only with fresh wheel odometry: wait until the Arduino link is up and reporting.
        for _ in range(100):
            async with http.get(url + "api/state", headers={"Authorization": f"Bearer {token}"}) as resp:
                doc = await resp.json()
            if doc["links"]["arduino"]["connected"] and doc["links"]["arduino"]["frames"] > 50:
                break
            await asyncio.sleep(0.1)
        sockets = [await http.ws_connect(ws_url, max_msg_size=0) for _ in range(clients)]
        teleop_ws = await http.ws_connect(ws_url)
        tasks = [asyncio.create_task(_receiver(ws, m, i)) for i, ws in enumerate(sockets)]
        tasks.append(asyncio.create_task(_receiver(teleop_ws, Measurement(), 0)))  # drain its state pushes
        tasks.append(asyncio.create_task(_scrape_lag(http, url, m)))
        await asyncio.sleep(1.0)  # every client has settled into its 20 Hz
        m.start = time.monotonic()
        m.end = m.start + main_s
        cpu0 = {"daemon": cpu_s(daemon_pid), "sim": cpu_s(sim_pid), "clients": time.process_time()}
        await _teleop(teleop_ws, m, m.end)
        cpu1 = {"daemon": cpu_s(daemon_pid), "sim": cpu_s(sim_pid), "clients": time.process_time()}
        wall = time.monotonic() - m.start
        # Vanishing teleop: hold a go for half a second, then fall silent with the socket open (a phone that
        # lost its Wi-Fi); the deadman must zero the motors 0.5 s after the last message.
        hold = json.dumps({"type": "cmd_vel", "linear": GO[0], "angular": GO[1]})
        for _ in range(int(TELEOP_HZ / 2)):
            m.last_send = time.monotonic()
            await teleop_ws.send_str(hold)
            await asyncio.sleep(1.0 / TELEOP_HZ)
        # Quiet phase for the jitter: no teleop (the deadman expires), the state clients go on.
        await asyncio.sleep(quiet_s)
        m.quiet_end = time.monotonic()  # closing the teleop socket below makes one more (zero) frame
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for ws in [*sockets, teleop_ws]:
            await ws.close()
    cpu = {k: 100.0 * (cpu1[k] - cpu0[k]) / wall for k in cpu0}
    return m, cpu


# --- analysis ----------------------------------------------------------------------------------------------


def _pct(values: Sequence[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


def teleop_latencies(sends: Sequence[tuple[float, int]], frames: np.ndarray) -> dict[str, Any]:
    """Per go: seconds to the first frame after it and to the first non-zero frame (its carrier)."""
    t, right = frames[:, 0], frames[:, 2]
    nonzero = (frames[:, 1] != 0) | (frames[:, 2] != 0)
    first, carried = [], []
    not_quiet = missed = wrong_sign = 0
    for ts, sign in sends:
        if sign == 0:
            continue
        i = int(np.searchsorted(t, ts, side="right"))
        before = (t > ts - 0.03) & (t <= ts)
        if i >= len(t) or nonzero[before].any():
            not_quiet += 1  # the output was not a clean zero before this go: it cannot be attributed
            continue
        first.append(t[i] - ts)
        later = np.nonzero(nonzero[i:] & (t[i:] <= ts + 0.1))[0]
        if len(later) == 0:
            missed += 1
            continue
        j = i + int(later[0])
        if np.sign(right[j]) != sign:
            wrong_sign += 1
            continue
        carried.append(t[j] - ts)
    return {"first": first, "carried": carried, "not_quiet": not_quiet, "missed": missed,
            "wrong_sign": wrong_sign}


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Run the load (100 clients, 30 s; quick: 10 clients, 5 s) and return latency, CPU and jitter numbers."""
    clients, main_s, quiet_s = (10, 5.0, 2.0) if quick else (100, 30.0, 4.0)
    with tempfile.TemporaryDirectory(prefix="bench_api_") as tmp:
        out = Path(tmp) / "motor_frames.json"
        sim = DaemonProcess(["-m", "bench.bench_api", "--sim-child", str(out)])
        daemon: DaemonProcess | None = None
        try:
            serial = sim.wait_for(r"^serial (\S+)", 20.0).group(1)
            phone = sim.wait_for(r"^phone (\S+)", 20.0).group(1)
            daemon = DaemonProcess(["-m", "roverd", "run", "--port", "0", "--serial", serial, "--phone", phone])
            hit = daemon.wait_for(r"event=serving url=(\S+?)#token=(\S+)", 20.0)
            url, token = hit.group(1), hit.group(2)
            m, cpu = asyncio.run(_drive(url, token, clients, main_s, quiet_s, daemon.proc.pid, sim.proc.pid))
        finally:
            if daemon is not None:
                daemon.stop()
            sim.stop()
        frames = np.asarray(json.loads(out.read_text()), dtype=float).reshape(-1, 3)

    lat = teleop_latencies(m.sends, frames)
    carried_ms = np.asarray(lat["carried"]) * 1e3
    first_ms = np.asarray(lat["first"]) * 1e3
    state = np.asarray(m.state).reshape(-1, 2)
    age_ms = (state[:, 1] - state[:, 0]) * 1e3
    earliest: dict[float, float] = {}
    for doc_t, recv_t in m.state:
        earliest[doc_t] = min(recv_t, earliest.get(doc_t, recv_t))
    push_ms = np.asarray([r - d for d, r in earliest.items()]) * 1e3
    rates = np.asarray(m.per_client) / main_s
    # Jitter: MOTOR intervals in the quiet phase, after the deadman has expired (teleop silent >= 0.6 s).
    quiet = frames[(frames[:, 0] > m.last_send + 0.6) & (frames[:, 0] < m.quiet_end), 0]
    # Under teleop every drive step (periodic or woken by a command) sends one frame: the gaps are its periods.
    gaps_ms = np.diff(frames[(frames[:, 0] >= m.start) & (frames[:, 0] < m.end), 0]) * 1e3
    after = frames[frames[:, 0] > m.last_send]
    zero = np.nonzero((after[:, 1] == 0) & (after[:, 2] == 0))[0]
    held = bool(len(zero)) and bool(np.all((after[: zero[0], 1] != 0) | (after[: zero[0], 2] != 0)))
    vanished_stop_ms = (after[zero[0], 0] - m.last_send) * 1e3 if len(zero) and held else float("nan")
    dev_ms = np.abs(np.diff(quiet) - DRIVE_PERIOD_S) * 1e3
    return {
        "ws_clients": clients,
        "duration_s": main_s,
        "cpu_cores": os.cpu_count() or 0,
        "teleop_gos": len(lat["carried"]) + lat["missed"] + lat["wrong_sign"] + lat["not_quiet"],
        "teleop_to_motor_p50_ms": _pct(carried_ms, 50),
        "teleop_to_motor_p99_ms": _pct(carried_ms, 99),
        "teleop_to_motor_max_ms": float(carried_ms.max()) if len(carried_ms) else float("nan"),
        "teleop_to_motor_goal_p99_ms": 5.0,
        "teleop_to_first_frame_p50_ms": _pct(first_ms, 50),
        "teleop_to_first_frame_p99_ms": _pct(first_ms, 99),
        "teleop_samples": len(carried_ms),
        "teleop_unattributed": lat["missed"] + lat["wrong_sign"] + lat["not_quiet"],
        "state_age_p50_ms": _pct(age_ms, 50),
        "state_age_p99_ms": _pct(age_ms, 99),
        "state_push_first_p50_ms": _pct(push_ms, 50),
        "state_push_first_p99_ms": _pct(push_ms, 99),
        "state_rate_min_hz": float(rates.min()) if len(rates) else 0.0,
        "state_rate_median_hz": float(np.median(rates)) if len(rates) else 0.0,
        "daemon_cpu_pct_of_core": cpu["daemon"],
        "sim_cpu_pct_of_core": cpu["sim"],
        "clients_cpu_pct_of_core": cpu["clients"],
        "vanished_teleop_to_zero_motor_ms": vanished_stop_ms,
        "loop_lag_median_ms": _pct(m.loop_lag_s, 50) * 1e3,
        "loop_lag_max_ms": float(max(m.loop_lag_s)) * 1e3 if m.loop_lag_s else float("nan"),
        "teleop_motor_frames_per_s": (len(gaps_ms) + 1) / main_s,
        "teleop_control_period_p50_ms": _pct(gaps_ms, 50),
        "teleop_control_period_p99_ms": _pct(gaps_ms, 99),
        "teleop_control_period_max_ms": float(gaps_ms.max()) if len(gaps_ms) else float("nan"),
        "control_period_dev_p50_ms": _pct(dev_ms, 50),
        "control_period_dev_p99_ms": _pct(dev_ms, 99),
        "control_period_dev_max_ms": float(dev_ms.max()) if len(dev_ms) else float("nan"),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m bench.bench_api [--quick]` runs the benchmark; `--sim-child OUT` is the simulator process."""
    p = argparse.ArgumentParser(prog="python -m bench.bench_api")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--sim-child", metavar="OUT", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.sim_child:
        Path(args.sim_child).write_text(json.dumps(asyncio.run(_sim_child())))
        return 0
    for key, value in run(quick=args.quick).items():
        print(f"{key:<36} {value:,.4g}" if isinstance(value, float) else f"{key:<36} {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
