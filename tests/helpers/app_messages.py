"""The real phone apps' messages, built as their own source builds them, for tests/fixtures/phone/apps/.

SensorServer v6.4.0 (github.com/umer0586/SensorServer, SensorWebSocketServer.kt) and SensaGram v1.5.0
(github.com/umer0586/SensaGram, SensorStreamer.kt) fill a Kotlin `mutableMapOf` (a LinkedHashMap: keys in
insertion order) and write it with Jackson 2.10's ObjectMapper: no spaces; a Kotlin Float (sensor values,
bearing, accuracy, speed and the other accuracies) as Float.toString, a Double (latitude, longitude, altitude,
elapsedRealtimeUncertaintyNanos) as Double.toString, a Long or Int as its digits. Java's toString gives the
shortest digits that read back to the same float or double, plain for 1e-3 <= |x| < 1e7 and with at least one
digit after the point ("0.0", "9.80665"), else d.dddE[-]n ("6.1809167E-4", "1.2345678E7").

The apps' key orders, from the source:
- SensorServer /sensor/connect?type=T: values, timestamp, accuracy. The map is one shared companion object,
  cleared once per sensor event and then filled for each client in turn, so a single-sensor client that
  comes after a /sensors/connect client in the same event also gets that client's "type" (last).
- SensorServer /sensors/connect?types=[...]: values, timestamp, accuracy, type.
- SensorServer /gps, Location.toJson: longitude, latitude, altitude, bearing, accuracy, speed, time,
  lastKnowLocation; Android 8+ (API 26) adds speedAccuracyMetersPerSecond, bearingAccuracyDegrees,
  elapsedRealtimeNanos, verticalAccuracyMeters; 13+ (API 33) elapsedRealtimeAgeMillis; then 10+ (API 29)
  elapsedRealtimeUncertaintyNanos (the Q block comes after the TIRAMISU block in the source).
- SensaGram sensor datagram: timestamp, values (values.toList()), type. GPS datagram: type "android.gps",
  then Location.toJson's keys without lastKnowLocation.
Android's Location getters return 0.0 for an altitude, bearing or speed it does not have (and 0.0 for their
accuracies); those messages are in the set too.

Regenerate with `python -m tests.helpers.app_messages` (writes tests/fixtures/phone/apps/*.json). The
formatting below is written apart from roverd.protocol.sensorserver's encoders, so the tests can check those
against it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

OUT = Path(__file__).resolve().parent.parent / "fixtures" / "phone" / "apps"
SENSORSERVER = "umer0586/SensorServer v6.4.0 app/src/main/java/github/umer0586/sensorserver/websocketserver/" \
               "SensorWebSocketServer.kt"
SENSAGRAM = "umer0586/SensaGram v1.5.0 app/src/main/java/com/github/umer0586/sensagram/data/streamer/" \
            "SensorStreamer.kt"


def _shortest(x: float, single: bool) -> tuple[str, int]:
    """The fewest significant digits (as a digit string) and the decimal exponent that read back to x."""
    target = np.float32(x) if single else float(x)
    for precision in range(0, 17):
        text = f"{float(target):.{precision}e}"
        if (np.float32(float(text)) if single else float(text)) == target:
            mantissa, exp = text.split("e")
            return mantissa.replace(".", "").lstrip("-").rstrip("0") or "0", int(exp)
    raise AssertionError(x)


def java(x: float, single: bool) -> str:
    """Float.toString / Double.toString of x."""
    if x == 0.0:
        return "-0.0" if math.copysign(1.0, x) < 0 else "0.0"
    sign = "-" if x < 0 else ""
    digits, exp = _shortest(abs(x), single)
    if 1e-3 <= abs(float(np.float32(x) if single else x)) < 1e7:
        if exp >= 0:
            whole = digits[: exp + 1].ljust(exp + 1, "0")
            frac = digits[exp + 1:] or "0"
        else:
            whole, frac = "0", "0" * (-exp - 1) + digits
        return f"{sign}{whole}.{frac}"
    return f"{sign}{digits[0]}.{digits[1:] or '0'}E{exp}"


def f32(x: float) -> float:
    """x as the app holds it: a Kotlin Float."""
    return float(np.float32(x))


def _obj(pairs: list[tuple[str, str]]) -> str:
    return "{" + ",".join(f'"{k}":{v}' for k, v in pairs) + "}"


def _floats(values: list[float]) -> str:
    return "[" + ",".join(java(v, True) for v in values) + "]"


# --- the scene: a phone on a rover turning at 0.1 rad/s, top edge toward magnetic azimuth 30 deg at first,
# tilted 1.5 deg in roll and -2 deg in pitch (a holder is never quite level) -----------------------------------

RATE_S = 0.2  # the app's default samplingRate, 200000 us
OFFSETS_S = {"accelerometer": 0.0, "gyroscope": 0.037, "magnetic_field": 0.071, "game_rotation_vector": 0.101,
             "rotation_vector": 0.113, "geomagnetic_rotation_vector": 0.089}
BOOT_NS = 273_611_250_000_000  # elapsedRealtimeNanos of the first accelerometer event (76 h after boot)
GAME_REFERENCE_DEG = 47.0  # where the game rotation vector's y axis points, from magnetic north


def _azimuth_deg(t_s: float) -> float:
    return 30.0 - math.degrees(0.1 * t_s)  # turning left (counter-clockwise from above) at 0.1 rad/s


def _values(kind: str, t_s: float) -> list[float]:
    r_mag_phone = Rotation.from_euler("zyx", [-_azimuth_deg(t_s), -2.0, 1.5], degrees=True)
    if kind == "accelerometer":
        return [f32(v) for v in r_mag_phone.inv().apply([0.0, 0.0, 9.80665]) + [0.0123, -0.0456, 0.0021]]
    if kind == "gyroscope":
        return [f32(v) for v in (0.0007, -0.0011, 0.1)]
    if kind == "magnetic_field":
        return [f32(v) for v in r_mag_phone.inv().apply([0.0, 25.0, -38.0])]
    if kind == "game_rotation_vector":
        q = (Rotation.from_euler("z", GAME_REFERENCE_DEG, degrees=True) * r_mag_phone).as_quat()
        return [f32(v) for v in q]
    q = r_mag_phone.as_quat()
    return [f32(v) for v in q] + [f32(math.radians(10.0) if kind == "rotation_vector" else math.radians(25.0))]


def _events(kinds: list[str], seconds: float) -> list[tuple[str, int, list[float]]]:
    out = []
    for kind in kinds:
        for k in range(round(seconds / RATE_S)):
            t_s = OFFSETS_S[kind] + k * RATE_S
            out.append((kind, BOOT_NS + round(t_s * 1e9), _values(kind, t_s)))
    return sorted(out, key=lambda e: e[1])


def _sensor_expect(kind: str, ts: int, values: list[float], accuracy: int | None) -> dict[str, Any]:
    return {"kind": kind, "timestamp_ns": ts, "values": values, "accuracy": accuracy}


def sensorserver_multi() -> dict[str, Any]:
    kinds = ["accelerometer", "gyroscope", "rotation_vector", "game_rotation_vector", "magnetic_field",
             "geomagnetic_rotation_vector"]
    messages = []
    for kind, ts, values in _events(kinds, 1.0):
        text = _obj([("values", _floats(values)), ("timestamp", str(ts)), ("accuracy", "3"),
                     ("type", f'"android.sensor.{kind}"')])
        messages.append({"text": text, "expect": _sensor_expect(kind, ts, values, 3)})
    return {"source": SENSORSERVER, "path": "/sensors/connect?types=[...]", "rate_hz": 1.0 / RATE_S,
            "messages": messages}


def sensorserver_single() -> dict[str, Any]:
    messages = []
    for i, (kind, ts, values) in enumerate(_events(["gyroscope"], 1.0)):
        pairs = [("values", _floats(values)), ("timestamp", str(ts)), ("accuracy", "2")]
        if i == 2:
            # a /sensors/connect client earlier in the same event left "type" in the shared map
            pairs.append(("type", '"android.sensor.gyroscope"'))
        messages.append({"text": _obj(pairs), "expect": _sensor_expect(kind, ts, values, 2)})
    return {"source": SENSORSERVER, "path": "/sensor/connect?type=android.sensor.gyroscope",
            "sensor_type": "android.sensor.gyroscope", "messages": messages}


def _location_pairs(loc: dict[str, Any], api: int, last_known: bool | None) -> list[tuple[str, str]]:
    pairs = [("longitude", java(loc["lon"], False)), ("latitude", java(loc["lat"], False)),
             ("altitude", java(loc["alt"], False)), ("bearing", java(loc["bearing"], True)),
             ("accuracy", java(loc["accuracy"], True)), ("speed", java(loc["speed"], True)),
             ("time", str(loc["time_ms"]))]
    if last_known is not None:
        pairs.append(("lastKnowLocation", "true" if last_known else "false"))
    if api >= 26:
        pairs += [("speedAccuracyMetersPerSecond", java(loc["speed_acc"], True)),
                  ("bearingAccuracyDegrees", java(loc["bearing_acc"], True)),
                  ("elapsedRealtimeNanos", str(loc["ert_ns"])),
                  ("verticalAccuracyMeters", java(loc["v_acc"], True))]
    if api >= 33:
        pairs.append(("elapsedRealtimeAgeMillis", str(loc["age_ms"])))
    if api >= 29:
        pairs.append(("elapsedRealtimeUncertaintyNanos", java(loc["unc_ns"], False)))
    return pairs


def _location_expect(loc: dict[str, Any], api: int, last_known: bool) -> dict[str, Any]:
    """What the fix means: unknown (None) where Android wrote 0.0 for a value it had not."""
    with_acc = api >= 26
    alt_known = loc["alt"] != 0.0 or (with_acc and loc["v_acc"] != 0.0)
    speed = None if loc["speed"] == 0.0 and not (with_acc and loc["speed_acc"]) else f32(loc["speed"])
    bearing = None if loc["bearing"] == 0.0 and not (with_acc and loc["bearing_acc"]) else f32(loc["bearing"])
    return {"latitude_deg": loc["lat"], "longitude_deg": loc["lon"], "altitude_m": loc["alt"] if alt_known else None,
            "accuracy_m": f32(loc["accuracy"]), "speed_mps": speed,
            "bearing_deg": None if speed == 0.0 else bearing, "time_ms": loc["time_ms"],
            "elapsed_realtime_ns": loc["ert_ns"] if with_acc else None, "last_known": last_known}


LOCATIONS: list[tuple[int, dict[str, Any]]] = [
    # (Android API level, the Location's values): moving, standing without bearing/speed, no altitude yet,
    # an old Android without the accuracy fields
    (34, {"lat": 27.3858331, "lon": -82.5572104, "alt": 5.300000190734863, "bearing": 271.5, "accuracy": 3.9,
          "speed": 0.62, "time_ms": 1765900000000, "speed_acc": 0.25, "bearing_acc": 12.5,
          "ert_ns": 273611180000000, "v_acc": 4.8, "age_ms": 2, "unc_ns": 215283.0}),
    (34, {"lat": 27.3858384, "lon": -82.5572163, "alt": 0.0, "bearing": 0.0, "accuracy": 11.2, "speed": 0.0,
          "time_ms": 1765900001000, "speed_acc": 0.0, "bearing_acc": 0.0, "ert_ns": 273612180000000,
          "v_acc": 0.0, "age_ms": 0, "unc_ns": 0.0}),
    (30, {"lat": 51.5007292, "lon": -0.1246254, "alt": 61.8, "bearing": 0.0, "accuracy": 4.5, "speed": 1.5,
          "time_ms": 1700000000000, "speed_acc": 0.3, "bearing_acc": 6.0, "ert_ns": 98765432100000,
          "v_acc": 6.0, "age_ms": 0, "unc_ns": 1.0E7}),  # due north, with its accuracy: a real 0.0
    (25, {"lat": 48.1372619, "lon": 11.5754849, "alt": 563.4000244140625, "bearing": 45.3, "accuracy": 8.0,
          "speed": 0.97, "time_ms": 1765715000000}),
]


def sensorserver_gps() -> dict[str, Any]:
    messages = []
    for api, loc in LOCATIONS:
        messages.append({"api": api, "text": _obj(_location_pairs(loc, api, False)),
                         "expect": _location_expect(loc, api, False)})
    api, loc = LOCATIONS[0]  # the answer to "getLastKnownLocation"
    messages.append({"api": api, "text": _obj(_location_pairs(loc, api, True)),
                     "expect": _location_expect(loc, api, True)})
    return {"source": SENSORSERVER, "path": "/gps", "messages": messages}


def sensagram_udp() -> dict[str, Any]:
    messages = []
    for kind, ts, values in _events(["accelerometer", "gyroscope", "rotation_vector", "magnetic_field"], 0.6):
        text = _obj([("timestamp", str(ts)), ("values", _floats(values)), ("type", f'"android.sensor.{kind}"')])
        messages.append({"text": text, "expect": _sensor_expect(kind, ts, values, None)})
    for api, loc in LOCATIONS[:2]:
        text = _obj([("type", '"android.gps"'), *_location_pairs(loc, api, None)])
        messages.append({"api": api, "text": text, "expect": _location_expect(loc, api, False)})
    # SensaGram's default samplingRate is 20000 us (50 Hz), set in its settings screen
    return {"source": SENSAGRAM, "path": "udp", "messages": messages}


FIXTURES = {"sensorserver_v6.4.0_multi.json": sensorserver_multi,
            "sensorserver_v6.4.0_single.json": sensorserver_single,
            "sensorserver_v6.4.0_gps.json": sensorserver_gps,
            "sensagram_v1.5.0_udp.json": sensagram_udp}


def main() -> None:
    """Write every fixture file."""
    OUT.mkdir(parents=True, exist_ok=True)
    for name, make in FIXTURES.items():
        (OUT / name).write_text(json.dumps(make(), indent=1) + "\n")


if __name__ == "__main__":
    main()
