"""Phone stream decoding throughput on one core: SensorServer JSON, the IMU pipeline, NMEA, clock sync."""

from __future__ import annotations

import asyncio
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path

from roverd.bus import Bus
from roverd.config import PhoneConfig
from roverd.core.clocksync import ClockSync
from roverd.core.phone import ImuConfig, ImuConverter
from roverd.links.phone_conversion import PhoneConversion, PhoneStats
from roverd.protocol.nmea import NmeaStream, sentence
from roverd.protocol.sensorserver import SensorReading, SensorServerDecoder, decode, encode_sensor_event
from roverd.topics import PHONE_IMU

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "phone" / "sensorserver_multi_flat_east.json"
NMEA_LOG = ROOT.parent / "shared" / "data" / "nmea" / "ublox-neo-m8n.log"


def _rate(fn: Callable[[], int], repeats: int) -> float:
    """Median items per second over `repeats` runs of fn (which returns how many items it handled)."""
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def _us_per_item(fn: Callable[[], int], repeats: int) -> float:
    """Median CPU microseconds of this process per item over `repeats` runs of fn (which returns how many
    items it handled): on a shared machine, time spent waiting for a core is not counted."""
    costs = []
    for _ in range(repeats):
        t0 = time.process_time()
        n = fn()
        costs.append((time.process_time() - t0) / n * 1e6)
    return statistics.median(costs)


EXPORT_EVERY = 8  # the link exports (clock statistics included) every 50 ms: 1 in 7.5 messages at 150/s


def per_message(quick: bool = False) -> dict[str, float]:
    """Per-message CPU of the live phone path, in microseconds (medians): the whole decode -> conversion ->
    publish path as the WebSocket reader runs it, the clock sync alone (update, and the statistics at the
    export cadence), and the read loop's time-out bookkeeping alone (a timeout per read, against the link's
    one watchdog per socket). Used by `python -m bench.bench_phone --per-message`."""
    repeats = 5 if quick else 15
    doc = json.loads(FIXTURE.read_text())
    texts = [str(m["text"]) for m in doc["messages"]]
    arrivals = [float(m["t"]) for m in doc["messages"]]
    span = arrivals[-1] - arrivals[0] + 0.02
    loops = 10 if quick else 40

    def link_path() -> int:
        bus = Bus()
        bus.get(PHONE_IMU).subscribe("bench", policy="latest")
        stats = PhoneStats(streams={"ws://phone": True})
        conv = PhoneConversion(bus, PhoneConfig(), stats)
        decoder = SensorServerDecoder()
        out: dict[str, object] = {}
        n = 0
        for k in range(loops):
            shift = k * span
            for text, arrival in zip(texts, arrivals, strict=True):
                reading = decoder.feed(text)
                if reading is not None:
                    conv.on_reading(reading, arrival + shift)
                n += 1
                if n % EXPORT_EVERY == 0:
                    stats.export(out, conv.clock)
        return n

    def clock_path() -> int:
        clock = ClockSync()
        n = 5000 if quick else 20000
        for i in range(n):
            clock.update(1000.0 + i * 0.005, 9000.0 + i * 0.005 + (i * 7919 % 13) * 0.001)
            if i % EXPORT_EVERY == 0:
                clock.stats()
        return n

    n_reads = 5000 if quick else 20000

    async def reads(watchdog: bool) -> int:
        # Frames already buffered, as at 150 messages a second: the read returns without waiting.
        queue: asyncio.Queue[int] = asyncio.Queue()
        for i in range(n_reads):
            queue.put_nowait(i)
        if watchdog:
            from roverd.links.phone import SilenceWatchdog

            async with asyncio.timeout(None) as deadline:
                with SilenceWatchdog(deadline, 5.0) as dog:
                    for _ in range(n_reads):
                        dog.restart()
                        await queue.get()
        else:
            for _ in range(n_reads):
                async with asyncio.timeout(5.0):
                    await queue.get()
        return n_reads

    result = {
        "phone_message_us": round(_us_per_item(link_path, repeats), 2),
        "clocksync_message_us": round(_us_per_item(clock_path, repeats), 2),
        "read_timeout_per_read_us": round(_us_per_item(lambda: asyncio.run(reads(False)), repeats), 3),
    }
    try:
        result["read_watchdog_us"] = round(_us_per_item(lambda: asyncio.run(reads(True)), repeats), 3)
    except ImportError:
        pass  # a tree without the watchdog
    return result


def _nmea_bytes() -> bytes:
    if NMEA_LOG.exists():
        return NMEA_LOG.read_bytes()
    # Fallback without the shared data: one epoch of a typical receiver, 20 s of it.
    lines = []
    for s in range(20):
        tod = f"1719{s:02d}.00"
        lines.append(sentence(f"GNRMC,{tod},A,4404.14063,N,12118.85478,W,0.117,,180315,,,A"))
        lines.append(sentence(f"GNGGA,{tod},4404.14063,N,12118.85478,W,1,12,0.91,1147.2,M,-21.3,M,,"))
        lines += [sentence("GPGSV,4,1,13,01,53,280,36,03,29,301,24,04,55,223,37,08,38,166,16")] * 6
    return ("\r\n".join(lines) + "\r\n").encode()


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Measure decode rates (messages or lines per second, medians) for the phone stream codecs."""
    repeats = 3 if quick else 7
    doc = json.loads(FIXTURE.read_text())
    texts = [str(m["text"]) for m in doc["messages"]]
    arrivals = [float(m["t"]) for m in doc["messages"]]
    loops = 4 if quick else 40
    batch = texts * loops

    def json_decode() -> int:
        for t in batch:
            decode(t)
        return len(batch)

    readings = [r for r in (decode(t) for t in texts) if isinstance(r, SensorReading)]

    def json_encode() -> int:
        for _ in range(loops):
            for r in readings:
                encode_sensor_event(r, multi=True)
        return loops * len(readings)

    def imu_pipeline() -> int:
        # What the link and node do per message: decode, stamp, convert and group.
        n = 0
        for k in range(loops):
            clock = ClockSync()
            conv = ImuConverter(ImuConfig())
            shift = k * 1.0
            for text, arrival in zip(texts, arrivals, strict=True):
                r = decode(text)
                n += 1
                if not isinstance(r, SensorReading):
                    continue
                t = clock.update(r.device_t_s, arrival + shift)
                if r.kind == "accelerometer":
                    conv.on_accelerometer(t, r.device_t_s, r.xyz)
                elif r.kind == "gyroscope":
                    conv.on_gyroscope(t, r.device_t_s, r.xyz)
                elif r.kind == "rotation_vector":
                    conv.on_rotation_vector(t, r.device_t_s, r.values, r.heading_accuracy_rad)
            conv.flush()
        return n

    nmea = _nmea_bytes()
    nmea_lines = nmea.count(b"\n")
    nmea_loops = 2 if quick else 10
    position_lines = sum(1 for ln in nmea.splitlines() if ln[3:6] in (b"GGA", b"RMC", b"GNS"))

    def nmea_all() -> int:
        for _ in range(nmea_loops):
            NmeaStream().feed(nmea, 0.0)
        return nmea_loops * nmea_lines

    def nmea_positions() -> int:
        only = b"\r\n".join(ln for ln in nmea.splitlines() if ln[3:6] in (b"GGA", b"RMC", b"GNS")) + b"\r\n"
        for _ in range(nmea_loops):
            NmeaStream().feed(only, 0.0)
        return nmea_loops * position_lines

    def clock_updates() -> int:
        clock = ClockSync()
        n = 20000 if quick else 200000
        for i in range(n):
            clock.update(1000.0 + i * 0.005, 9000.0 + i * 0.005 + (i * 7919 % 13) * 0.001)
        return n

    return {
        "sensorserver_json_decode_msgs_per_s": round(_rate(json_decode, repeats)),
        "sensorserver_json_encode_msgs_per_s": round(_rate(json_encode, repeats)),
        "phone_imu_pipeline_msgs_per_s": round(_rate(imu_pipeline, repeats)),
        "nmea_log_lines_per_s": round(_rate(nmea_all, repeats)),
        "nmea_position_sentences_per_s": round(_rate(nmea_positions, repeats)),
        "clocksync_updates_per_s": round(_rate(clock_updates, repeats)),
        "nmea_source": NMEA_LOG.name if NMEA_LOG.exists() else "synthetic",
        "cores": 1,
    }


if __name__ == "__main__":
    import sys

    quick = "--quick" in sys.argv
    for k, v in (per_message(quick) if "--per-message" in sys.argv else run(quick)).items():
        print(f"{k}: {v}")
