"""The daemon under a phone-input flood, end to end on loopback: event-loop lag and e-stop latency.

Three kinds of processes, so that the daemon's CPU is its own and nothing in production code is instrumented:
- the simulator (`python -m roverd sim`): the pty Arduino and the SensorServer phone;
- the daemon (`python -m roverd run --port 0 --serial PTY --phone SIM --phone nmea+udp://127.0.0.1:P1
  --phone sensagram+udp://127.0.0.1:P2`), unmodified;
- a flood sender per phase (`python -m bench.bench_phone_flood --flood KIND PORT RATE SECONDS`): valid GGA
  lines of distinct epochs (one per datagram) or SensaGram accelerometer messages, paced every 5 ms;
- this process: POSTs /api/estop {"engaged": true} at 20 Hz (round-trip time of each) and scrapes the daemon's
  own roverd_loop_lag_seconds gauge (a decaying maximum of a 50 ms sleep probe) from /metrics at 10 Hz.

Phases, each a few seconds: idle, NMEA at 16,000 lines/s, SensaGram at 5,000 msgs/s, both at once. Everything is
on 127.0.0.1 and every flood stops by itself after its phase.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import aiohttp
import numpy as np

from bench.bench_api import cpu_s
from roverd.protocol.nmea import sentence
from roverd.protocol.sensorserver import SensorReading, encode_sensagram_event
from tests.daemon import DaemonProcess

ROOT = Path(__file__).resolve().parents[1]
NMEA_RATE = 16_000.0  # lines/s, one per datagram: 1.1 MB/s
SENSAGRAM_RATE = 5_000.0  # msgs/s
PACE_S = 0.005
GOAL_MS = 20.0
LAG_RX = re.compile(r"^roverd_loop_lag_seconds ([0-9.eE+-]+)$", re.M)
VALUE_RX = re.compile(r'^roverd_link_value\{link="phone",name="(\w+)"\} ([0-9.eE+-]+)$', re.M)


# --- the flood sender --------------------------------------------------------------------------------------


def _payloads(kind: str, n: int) -> list[bytes]:
    if kind == "nmea":
        out = []
        for i in range(n):
            s = i % 86400
            tod = f"{s // 3600:02d}{s // 60 % 60:02d}{s % 60:02d}.00"
            out.append((sentence(f"GPGGA,{tod},4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,") + "\r\n").encode())
        return out
    return [encode_sensagram_event(SensorReading("accelerometer", (0.1, 0.2, 9.8), 10**12 + i * 200_000)).encode()
            for i in range(n)]


def _flood(kind: str, port: int, rate: float, seconds: float) -> int:
    """Send `rate` datagrams/s of `kind` to 127.0.0.1:port for `seconds`; returns how many were sent."""
    payloads = _payloads(kind, min(int(rate * seconds) + 1, 200_000))
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind(("127.0.0.1", 0))
        tx.connect(("127.0.0.1", port))
        print("flooding", flush=True)
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < seconds:
            due = int(elapsed * rate) + 1
            while sent < due:
                try:
                    tx.send(payloads[sent % len(payloads)])
                except (BlockingIOError, ConnectionRefusedError):
                    pass  # the daemon's socket buffer is full (or it is not up yet): the datagram is lost
                sent += 1
            time.sleep(PACE_S)
    return sent


# --- measuring ---------------------------------------------------------------------------------------------


async def _phase(http: aiohttp.ClientSession, url: str, token: str, seconds: float) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {"estop_ms": [], "lag_ms": []}
    end = time.monotonic() + seconds
    auth = {"Authorization": f"Bearer {token}"}

    async def estop() -> None:
        while time.monotonic() < end:
            t0 = time.perf_counter()
            async with http.post(url + "api/estop", json={"engaged": True}, headers=auth) as resp:
                await resp.read()
            out["estop_ms"].append((time.perf_counter() - t0) * 1e3)
            await asyncio.sleep(0.05)

    async def lag() -> None:
        while time.monotonic() < end:
            async with http.get(url + "metrics") as resp:
                if hit := LAG_RX.search(await resp.text()):
                    out["lag_ms"].append(float(hit.group(1)) * 1e3)
            await asyncio.sleep(0.1)

    await asyncio.gather(estop(), lag())
    return out


async def _phone_values(http: aiohttp.ClientSession, url: str, token: str) -> dict[str, float]:
    # with the token: the link's overrun counter is not on the public view of /metrics
    async with http.get(url + "metrics", headers={"Authorization": f"Bearer {token}"}) as resp:
        return {k: float(v) for k, v in VALUE_RX.findall(await resp.text())}


def _start_flood(kind: str, port: int, rate: float, seconds: float) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "bench.bench_phone_flood", "--flood", kind, str(port), str(rate),
                             str(seconds)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    proc.stdout.readline()  # "flooding": its payloads are built, the clock runs
    return proc


async def _measure(url: str, token: str, ports: dict[str, int], phase_s: float,
                   daemon_pid: int) -> dict[str, dict[str, float]]:
    phases: dict[str, list[tuple[str, float]]] = {
        "idle": [],
        "nmea": [("nmea", NMEA_RATE)],
        "sensagram": [("sensagram", SENSAGRAM_RATE)],
        "both": [("nmea", NMEA_RATE), ("sensagram", SENSAGRAM_RATE)],
    }
    results: dict[str, dict[str, float]] = {}
    async with aiohttp.ClientSession() as http:
        for _ in range(100):  # the daemon is up and its phone inputs are listening
            async with http.get(url + "api/health") as resp:
                if (await resp.json())["links"].get("phone", {}).get("connected"):
                    break
            await asyncio.sleep(0.1)
        await asyncio.sleep(1.0)
        for name, floods in phases.items():
            before = await _phone_values(http, url, token)
            procs = [_start_flood(kind, ports[kind], rate, phase_s + 0.5) for kind, rate in floods]
            await asyncio.sleep(0.5 if procs else 0.0)  # measure the steady state of the flood
            cpu0, t0 = cpu_s(daemon_pid), time.monotonic()
            got = await _phase(http, url, token, phase_s)
            cpu = 100.0 * (cpu_s(daemon_pid) - cpu0) / (time.monotonic() - t0)
            sent = 0
            for p in procs:
                out, _ = await asyncio.to_thread(p.communicate, timeout=30)
                sent += int(out.strip().splitlines()[-1])
            await asyncio.sleep(1.0)  # the decaying lag gauge settles before the next phase
            after = await _phone_values(http, url, token)
            results[name] = {
                "loop_lag_p50_ms": float(np.median(got["lag_ms"])),
                "loop_lag_p99_ms": float(np.percentile(got["lag_ms"], 99)),
                "estop_p50_ms": float(np.median(got["estop_ms"])),
                "estop_p99_ms": float(np.percentile(got["estop_ms"], 99)),
                "estop_posts": float(len(got["estop_ms"])),
                "daemon_cpu_pct_of_core": cpu,
                "datagrams_sent": float(sent),
                **{f"phone_{k}": after.get(k, 0.0) - before.get(k, 0.0)
                   for k in ("gps_fixes", "imu_samples", "rejected", "overrun")},
            }
        async with http.post(url + "api/estop", json={"engaged": False},
                             headers={"Authorization": f"Bearer {token}"}) as resp:
            await resp.read()
    return results


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Idle, NMEA flood, SensaGram flood, both: median and p99 of loop lag and e-stop latency per phase."""
    phase_s = 2.0 if quick else 5.0
    ports = {"nmea": _free_udp_port(), "sensagram": _free_udp_port()}
    sim = DaemonProcess(["-m", "roverd", "sim"])
    daemon: DaemonProcess | None = None
    try:
        serial = sim.wait_for(r"^serial (\S+)", 20.0).group(1)
        phone = sim.wait_for(r"^phone (\S+)", 20.0).group(1)
        daemon = DaemonProcess(["-m", "roverd", "run", "--port", "0", "--serial", serial, "--phone", phone,
                                "--phone", f"nmea+udp://127.0.0.1:{ports['nmea']}",
                                "--phone", f"sensagram+udp://127.0.0.1:{ports['sensagram']}"])
        hit = daemon.wait_for(r"event=serving url=(\S+?)#token=(\S+)", 20.0)
        results = asyncio.run(_measure(hit.group(1), hit.group(2), ports, phase_s, daemon.proc.pid))
    finally:
        if daemon is not None:
            daemon.stop()
        sim.stop()
    out: dict[str, float | int | str] = {"phase_s": phase_s, "nmea_lines_per_s": NMEA_RATE,
                                         "sensagram_msgs_per_s": SENSAGRAM_RATE, "goal_ms": GOAL_MS}
    # metric first, then the phases side by side
    for metric in next(iter(results.values())):
        for name, numbers in results.items():
            out[f"{metric}[{name}]"] = numbers[metric]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m bench.bench_phone_flood [--quick]`; `--flood KIND PORT RATE SECONDS` is the sender process."""
    p = argparse.ArgumentParser(prog="python -m bench.bench_phone_flood")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--flood", nargs=4, metavar=("KIND", "PORT", "RATE", "SECONDS"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.flood:
        kind, port, rate, seconds = args.flood
        print(_flood(kind, int(port), float(rate), float(seconds)), flush=True)
        return 0
    print(json.dumps(run(quick=args.quick), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
