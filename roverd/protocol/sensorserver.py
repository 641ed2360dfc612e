"""SensorServer (WebSocket) and SensaGram (UDP) JSON <-> typed raw phone readings. Pure: text in, objects out.

Shapes, as the apps' sources write them (Jackson, no spaces, insertion order):
- SensorServer `/sensor/connect?type=T`: {"values":[...],"timestamp":ns,"accuracy":0..3}
- SensorServer `/sensors/connect?types=[...]`: the same plus "type":"android.sensor.*"
- SensorServer `/gps` (5 and later) and `/location` (3.x-4.0, which answer `/gps` with 4002; may add
  "provider"): longitude, latitude, altitude (WGS84 ellipsoid), bearing, accuracy (68 % radius), speed, time
  (UTC ms), lastKnowLocation [sic], and on Android 8+ speedAccuracyMetersPerSecond, bearingAccuracyDegrees,
  elapsedRealtimeNanos, verticalAccuracyMeters (13+: elapsedRealtimeAgeMillis; 10+:
  elapsedRealtimeUncertaintyNanos).
- SensaGram datagrams: {"timestamp":ns,"values":[...],"type":"android.sensor.*"} (no accuracy), and GPS as
  {"type":"android.gps", ...same location keys without lastKnowLocation}.
`timestamp` and `elapsedRealtimeNanos` are on the phone's elapsedRealtimeNanos clock. Extra keys are ignored.
Jackson writes a NaN float as the string "NaN", which is rejected as non-finite. Android reports altitude, bearing
and speed as 0.0 when it has none (and their accuracies as 0.0): those decode as unknown (NaN / None).
Values are range-checked here, so nothing downstream sees what no phone can measure: sensor values beyond
`SENSOR_LIMITS`, device times outside a Java long, altitudes outside `ALT_RANGE_M`, negative or absurd
accuracies, speeds and bearings are rejected as out_of_range.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from typing import Literal

import numpy as np

from roverd.core.phone import GpsConfig, gps_fix_from_location
from roverd.messages import GpsFix

MAX_MESSAGE_BYTES = 64 * 1024

SensorKind = Literal["accelerometer", "gyroscope", "rotation_vector", "magnetic_field",
                     "geomagnetic_rotation_vector", "game_rotation_vector"]
# Android's rotation vectors: the fused one (gyroscope, accelerometer, magnetometer) and the one AOSP offers on
# phones without a gyroscope (accelerometer and magnetometer); both in the same frame, heading accuracy 5th.
ROTATION_VECTORS: frozenset[str] = frozenset({"rotation_vector", "geomagnetic_rotation_vector"})
# The game rotation vector (gyroscope and accelerometer, no magnetometer) is a unit quaternion too, but its
# world frame's y axis points wherever the phone started, not north, and it has no heading accuracy.
QUATERNIONS: frozenset[str] = ROTATION_VECTORS | {"game_rotation_vector"}

SENSOR_TYPES: dict[str, SensorKind] = {
    "android.sensor.accelerometer": "accelerometer",
    "android.sensor.gyroscope": "gyroscope",
    "android.sensor.rotation_vector": "rotation_vector",
    "android.sensor.geomagnetic_rotation_vector": "geomagnetic_rotation_vector",
    "android.sensor.magnetic_field": "magnetic_field",
    "android.sensor.game_rotation_vector": "game_rotation_vector",
}
TYPE_OF_KIND: dict[SensorKind, str] = {v: k for k, v in SENSOR_TYPES.items()}
GPS_TYPE = "android.gps"
_MIN_VALUES: dict[SensorKind, int] = {
    "accelerometer": 3,
    "gyroscope": 3,
    "magnetic_field": 3,
    "rotation_vector": 3,  # API < 18 sends x, y, z only
    "geomagnetic_rotation_vector": 3,
    "game_rotation_vector": 3,
}
_NON_FINITE_STRINGS = frozenset({"NaN", "Infinity", "-Infinity", "+Infinity"})
# |value| limits per sensor, well above any phone's full scale (accelerometers: 16-32 g, gyroscopes: 2000-4000
# deg/s, magnetometers: ~5000 uT); the rotation vector is a unit quaternion, its 5th value an angle (or -1).
SENSOR_LIMITS: dict[SensorKind, float] = {
    "accelerometer": 2000.0,  # m/s^2
    "gyroscope": 200.0,  # rad/s
    "magnetic_field": 1e4,  # uT
    "rotation_vector": 1.01,  # rounding of float32 components
    "geomagnetic_rotation_vector": 1.01,
    "game_rotation_vector": 1.01,
}
MAX_HEADING_ACCURACY_RAD = 2.0 * math.pi
MAX_VALUES = 16  # no Android sensor sends more; a long array would only cost time to check
MAX_JAVA_LONG = 2**63 - 1  # Android stamps and times are Java longs
ALT_RANGE_M = (-1000.0, 20000.0)
MAX_ACCURACY_M = 1e6  # cell-tower fixes report kilometres; beyond this (and its square) nothing is usable
MAX_SPEED_MPS = 500.0


class RejectReason(StrEnum):
    """Why a message produced no reading (label values for the rejected-messages counter)."""

    TOO_LARGE = "too_large"
    NOT_UTF8 = "not_utf8"
    BAD_JSON = "bad_json"  # includes truncated messages
    NOT_OBJECT = "not_object"
    NON_FINITE = "non_finite"
    MISSING_FIELD = "missing_field"
    WRONG_TYPE = "wrong_type"
    BAD_LENGTH = "bad_length"
    OUT_OF_RANGE = "out_of_range"
    UNKNOWN_SENSOR = "unknown_sensor"


@dataclass(frozen=True, slots=True)
class Rejected:
    """A message that was not accepted: the reason (for counters) and a short detail (for the log)."""

    reason: RejectReason
    detail: str


@dataclass(frozen=True, slots=True)
class SensorReading:
    """One Android SensorEvent in the phone frame; values as sent (rotation vector: x, y, z[, w[, heading acc]])."""

    kind: SensorKind
    values: tuple[float, ...]
    timestamp_ns: int  # elapsedRealtimeNanos clock
    accuracy: int | None = None  # SensorManager.SENSOR_STATUS_*: -1..3; None when not sent (SensaGram)

    @property
    def device_t_s(self) -> float:
        """Device time of the measurement, s."""
        return self.timestamp_ns * 1e-9

    @property
    def xyz(self) -> tuple[float, float, float]:
        """The first three values (m/s^2, rad/s, uT, or the rotation vector's vector part)."""
        return (self.values[0], self.values[1], self.values[2])

    @property
    def heading_accuracy_rad(self) -> float | None:
        """Rotation vector's estimated heading accuracy (rad), None when absent or unavailable (-1)."""
        if self.kind not in ROTATION_VECTORS or len(self.values) < 5 or self.values[4] < 0.0:
            return None
        return self.values[4]


@dataclass(frozen=True, slots=True)
class LocationReading:
    """One Android Location; altitude is above the WGS84 ellipsoid, accuracies are 68 % levels."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    accuracy_m: float | None = None
    bearing_deg: float | None = None
    speed_mps: float | None = None
    time_ms: int | None = None  # UTC, ms since the Unix epoch
    elapsed_realtime_ns: int | None = None  # Android 8+: fix time on the elapsedRealtimeNanos clock
    vertical_accuracy_m: float | None = None
    speed_accuracy_mps: float | None = None
    bearing_accuracy_deg: float | None = None
    elapsed_realtime_age_ms: int | None = None
    elapsed_realtime_uncertainty_ns: float | None = None
    provider: str | None = None  # SensorServer v5 `/location`
    last_known: bool = False  # answer to "getLastKnownLocation": an old fix, not a new one

    @property
    def device_t_s(self) -> float | None:
        """Device time of the fix (s) on the elapsedRealtimeNanos clock, None on Android < 8."""
        return None if self.elapsed_realtime_ns is None else self.elapsed_realtime_ns * 1e-9


Reading = SensorReading | LocationReading


def fix_from_location(loc: LocationReading, t: float, cfg: GpsConfig, source: str = "phone") -> GpsFix | None:
    """`GpsFix` stamped t (laptop monotonic s) from a location; None if unusable or a last-known answer
    (an old fix replayed on request is not a new measurement)."""
    if loc.last_known:
        return None
    values = gps_fix_from_location(
        t,
        loc.latitude_deg,
        loc.longitude_deg,
        loc.altitude_m,
        loc.accuracy_m,
        cfg,
        vertical_accuracy_m=loc.vertical_accuracy_m,
        speed_mps=loc.speed_mps,
        bearing_deg=loc.bearing_deg,
        utc_ms=loc.time_ms,
        source=source,
    )
    return None if values is None else GpsFix(**values._asdict())


def connect_path(kinds: Sequence[SensorKind]) -> str:
    """WebSocket path for the sensors: /sensor/connect?type=T for one, /sensors/connect?types=[...] for
    several (SensorServer refuses a one-element list there); the GPS socket is "/gps"."""
    types = [TYPE_OF_KIND[k] for k in dict.fromkeys(kinds)]
    if not types:
        raise ValueError("no sensor kinds")
    if len(types) == 1:
        return f"/sensor/connect?type={types[0]}"
    return "/sensors/connect?types=" + json.dumps(types, separators=(",", ":"))


# --- close codes: SensorServer (v6.4.0) completes the WebSocket handshake, then closes with one of these ----


class CloseCode(IntEnum):
    """The app's own close codes (SensorWebSocketServer's CLOSE_CODE_*)."""

    SENSOR_NOT_FOUND = 4001  # a requested type is not on this phone (the reason names it)
    UNSUPPORTED_REQUEST = 4002  # a path this app version does not serve
    PARAMETER_MISSING = 4003  # no type= / types= in the query
    SERVER_STOPPED = 4004  # Stop pressed in the app, or the app closed
    CLOSED_BY_APP_USER = 4005  # the user closed this connection from the app
    INVALID_JSON_ARRAY = 4006  # types= is not a JSON array
    TOO_FEW_SENSORS = 4007  # types= names a single sensor (use /sensor/connect?type= for one)
    NO_SENSOR_SPECIFIED = 4008  # an empty type= or types=[]
    PERMISSION_DENIED = 4009  # /gps without the location permission


def missing_sensor(reason: str) -> SensorKind | None:
    """The sensor a 4001 close names ("sensor of type android.sensor.gyroscope not found"), if roverd knows it."""
    words = reason.lower().split()
    for w in words:
        kind = SENSOR_TYPES.get(w.strip(".,:;\"'"))
        if kind is not None:
            return kind
    return None


class _Bad(Exception):
    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


def _reject_constant(name: str) -> float:
    raise _Bad(RejectReason.NON_FINITE, f"literal {name}")


# json.loads with any keyword builds a JSONDecoder (and its scanner) per call; the phone sends ~150 messages a
# second, so one decoder is kept. Stateless between calls: the same as json.loads(text, parse_constant=...).
_JSON = json.JSONDecoder(parse_constant=_reject_constant)


def _json_value(text: str) -> object:
    """_JSON.decode(text): the same value, or the same exception. The apps write no whitespace around the
    object, and for such a text decode's two whitespace scans find nothing: raw_decode from 0 is what decode
    calls, and a text it does not consume to the end is handed to decode itself (which then says why)."""
    if text[:1] == "{" and text[-1:] == "}":
        obj, end = _JSON.raw_decode(text)
        if end == len(text):
            return obj
    return _JSON.decode(text)


def _number(obj: dict[str, object], key: str) -> float:
    v = obj[key]
    if isinstance(v, bool):
        raise _Bad(RejectReason.WRONG_TYPE, f"{key} is a boolean")
    if isinstance(v, int | float):
        f = float(v)
        if not math.isfinite(f):
            raise _Bad(RejectReason.NON_FINITE, f"{key} is not finite")
        return f
    if isinstance(v, str) and v in _NON_FINITE_STRINGS:
        raise _Bad(RejectReason.NON_FINITE, f"{key} is {v}")
    raise _Bad(RejectReason.WRONG_TYPE, f"{key} is {type(v).__name__}")


def _opt_number(obj: dict[str, object], key: str) -> float | None:
    return _number(obj, key) if obj.get(key) is not None else None


def _opt_ranged(obj: dict[str, object], key: str, lo: float, hi: float) -> float | None:
    v = _opt_number(obj, key)
    if v is not None and not lo <= v <= hi:
        raise _Bad(RejectReason.OUT_OF_RANGE, f"{key} {v:.6g} outside [{lo:g}, {hi:g}]")
    return v


def _opt_long(obj: dict[str, object], key: str) -> int | None:
    v = _opt_integer(obj, key)
    if v is not None and not 0 <= v <= MAX_JAVA_LONG:
        raise _Bad(RejectReason.OUT_OF_RANGE, f"{key} is not a non-negative Java long")
    return v


def _integer(obj: dict[str, object], key: str) -> int:
    v = obj[key]
    if isinstance(v, bool):
        raise _Bad(RejectReason.WRONG_TYPE, f"{key} is a boolean")
    if isinstance(v, int):
        return v
    f = _number(obj, key)
    if not f.is_integer():
        raise _Bad(RejectReason.WRONG_TYPE, f"{key} is not an integer")
    return int(f)


def _opt_integer(obj: dict[str, object], key: str) -> int | None:
    return _integer(obj, key) if obj.get(key) is not None else None


def _parse(data: bytes | str) -> dict[str, object]:
    if len(data) > MAX_MESSAGE_BYTES:
        raise _Bad(RejectReason.TOO_LARGE, f"{len(data)} > {MAX_MESSAGE_BYTES} bytes")
    if isinstance(data, bytes | bytearray | memoryview):
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise _Bad(RejectReason.NOT_UTF8, str(exc)) from None
    else:
        text = data
        # A character is at most 4 UTF-8 bytes: only long texts need the exact count.
        if len(text) * 4 > MAX_MESSAGE_BYTES and len(text.encode("utf-8", "surrogatepass")) > MAX_MESSAGE_BYTES:
            raise _Bad(RejectReason.TOO_LARGE, f"over {MAX_MESSAGE_BYTES} bytes")
    try:
        obj = _json_value(text)
    except _Bad:
        raise
    except (ValueError, RecursionError) as exc:
        raise _Bad(RejectReason.BAD_JSON, str(exc)[:120]) from None
    if not isinstance(obj, dict):
        raise _Bad(RejectReason.NOT_OBJECT, f"top level is {type(obj).__name__}")
    return obj


def _kind_of(type_name: object) -> SensorKind | Literal["gps"]:
    if not isinstance(type_name, str):
        raise _Bad(RejectReason.WRONG_TYPE, "type is not a string")
    t = type_name.lower()
    if t == GPS_TYPE or t == "gps":
        return "gps"
    kind = SENSOR_TYPES.get(t)
    if kind is None:
        raise _Bad(RejectReason.UNKNOWN_SENSOR, type_name[:80])
    return kind


def _sensor(obj: dict[str, object], kind: SensorKind) -> SensorReading:
    for key in ("values", "timestamp"):
        if key not in obj:
            raise _Bad(RejectReason.MISSING_FIELD, key)
    raw = obj["values"]
    if not isinstance(raw, list):
        raise _Bad(RejectReason.WRONG_TYPE, "values is not an array")
    if len(raw) < _MIN_VALUES[kind]:
        raise _Bad(RejectReason.BAD_LENGTH, f"{kind} needs {_MIN_VALUES[kind]} values, got {len(raw)}")
    if len(raw) > MAX_VALUES:
        raise _Bad(RejectReason.BAD_LENGTH, f"{len(raw)} values, at most {MAX_VALUES}")
    # The common message: JSON floats only, all finite (their sum is then finite unless it overflows, which
    # takes the careful path below and gives the same values).
    if all(type(v) is float for v in raw) and math.isfinite(sum(raw)):
        vals: list[float] = raw
    else:
        vals = []
        for i, v in enumerate(raw):
            if isinstance(v, bool) or not isinstance(v, int | float):
                if isinstance(v, str) and v in _NON_FINITE_STRINGS:
                    raise _Bad(RejectReason.NON_FINITE, f"values[{i}] is {v}")
                raise _Bad(RejectReason.WRONG_TYPE, f"values[{i}] is {type(v).__name__}")
            f = float(v)
            if not math.isfinite(f):
                raise _Bad(RejectReason.NON_FINITE, f"values[{i}]")
            vals.append(f)
    limit = SENSOR_LIMITS[kind]
    checked = vals[:4] if kind in QUATERNIONS else vals[:3]
    if any(abs(v) > limit for v in checked):
        raise _Bad(RejectReason.OUT_OF_RANGE, f"{kind} value beyond {limit:g}")
    if kind in ROTATION_VECTORS and len(vals) >= 5 and not -1.0 <= vals[4] <= MAX_HEADING_ACCURACY_RAD:
        raise _Bad(RejectReason.OUT_OF_RANGE, f"heading accuracy {vals[4]:.6g}")
    ts = _integer(obj, "timestamp")
    if ts < 0:
        raise _Bad(RejectReason.OUT_OF_RANGE, "negative timestamp")
    if ts > MAX_JAVA_LONG:
        raise _Bad(RejectReason.OUT_OF_RANGE, "timestamp beyond a Java long")
    acc = _opt_integer(obj, "accuracy")
    if acc is not None and not -1 <= acc <= 3:
        raise _Bad(RejectReason.OUT_OF_RANGE, f"accuracy {acc}")
    return SensorReading(kind=kind, values=tuple(vals), timestamp_ns=ts, accuracy=acc)


def _location(obj: dict[str, object]) -> LocationReading:
    for key in ("latitude", "longitude"):
        if key not in obj:
            raise _Bad(RejectReason.MISSING_FIELD, key)
    lat = _number(obj, "latitude")
    lon = _number(obj, "longitude")
    if abs(lat) > 90.0 or abs(lon) > 180.0:
        raise _Bad(RejectReason.OUT_OF_RANGE, f"position {lat}, {lon}")
    alt = _opt_ranged(obj, "altitude", *ALT_RANGE_M)
    provider = obj.get("provider")
    last = obj.get("lastKnowLocation", obj.get("lastKnownLocation", False))
    if provider is not None and not isinstance(provider, str):
        raise _Bad(RejectReason.WRONG_TYPE, "provider is not a string")
    if not isinstance(last, bool):
        raise _Bad(RejectReason.WRONG_TYPE, "lastKnowLocation is not a boolean")
    accuracy = _opt_ranged(obj, "accuracy", 0.0, MAX_ACCURACY_M)
    v_acc = _opt_ranged(obj, "verticalAccuracyMeters", 0.0, MAX_ACCURACY_M)
    s_acc = _opt_ranged(obj, "speedAccuracyMetersPerSecond", 0.0, MAX_SPEED_MPS)
    b_acc = _opt_ranged(obj, "bearingAccuracyDegrees", 0.0, 360.0)
    speed = _unknown_if_zero(_opt_ranged(obj, "speed", 0.0, MAX_SPEED_MPS), s_acc)
    bearing = _unknown_if_zero(_opt_ranged(obj, "bearing", 0.0, 360.0), b_acc)
    if speed == 0.0:
        bearing = None  # standing still: a course means nothing, whatever the chipset wrote
    alt = _unknown_if_zero(alt, v_acc)
    return LocationReading(
        latitude_deg=lat,
        longitude_deg=lon,
        altitude_m=alt if alt is not None else math.nan,
        accuracy_m=accuracy,
        bearing_deg=bearing,
        speed_mps=speed,
        time_ms=_opt_long(obj, "time"),
        elapsed_realtime_ns=_opt_long(obj, "elapsedRealtimeNanos"),
        vertical_accuracy_m=v_acc or None,
        speed_accuracy_mps=s_acc or None,
        bearing_accuracy_deg=b_acc or None,
        elapsed_realtime_age_ms=_opt_long(obj, "elapsedRealtimeAgeMillis"),
        elapsed_realtime_uncertainty_ns=_opt_ranged(obj, "elapsedRealtimeUncertaintyNanos", 0.0, 1e18),
        provider=provider,
        last_known=last,
    )


def _unknown_if_zero(value: float | None, accuracy: float | None) -> float | None:
    """None for a value Android did not have. The apps write Location's getters unconditionally, and those
    return exactly 0.0 without hasAltitude()/hasBearing()/hasSpeed(); a measured value comes with its own
    accuracy on Android 8+ (0.0 again when there is none). A measured value of exactly 0.0 without an
    accuracy cannot be told from "none", so it is taken as unknown: an unknown value must never pass as a
    real altitude of 0 m, a course due north or a standstill."""
    if value == 0.0 and not accuracy:
        return None
    return value


def decode(data: bytes | str, sensor_type: str | None = None) -> Reading | Rejected:
    """Decode one SensorServer message or SensaGram datagram; `sensor_type` names the stream of a
    single-sensor socket ("android.sensor.accelerometer", "android.gps"), a "type" key wins over it."""
    try:
        obj = _parse(data)
        type_name = obj.get("type", sensor_type)
        if type_name is None:
            if "latitude" in obj and "values" not in obj:
                return _location(obj)
            raise _Bad(RejectReason.MISSING_FIELD, "type (not given by the socket either)")
        kind = _kind_of(type_name)
        if kind == "gps":
            return _location(obj)
        return _sensor(obj, kind)
    except _Bad as bad:
        return Rejected(bad.reason, bad.detail)


def decode_sensagram(datagram: bytes) -> Reading | Rejected:
    """Decode one SensaGram UDP datagram (every datagram names its "type")."""
    try:
        obj = _parse(datagram)
    except _Bad as bad:
        return Rejected(bad.reason, bad.detail)
    if "type" not in obj:
        return Rejected(RejectReason.MISSING_FIELD, "type")
    return decode(datagram)


class SensorServerDecoder:
    """`decode` with counters: accepted readings per kind, rejected messages per reason, the last rejection."""

    def __init__(self, sensor_type: str | None = None) -> None:
        """`sensor_type`: the stream of a single-sensor socket, None for multi-sensor sockets and SensaGram."""
        self.sensor_type = sensor_type
        self.accepted: Counter[str] = Counter()
        self.rejected: Counter[RejectReason] = Counter()
        self.last_rejected: Rejected | None = None

    def feed(self, data: bytes | str) -> Reading | None:
        """Decode one message; None (and a counted rejection) when it is unusable."""
        r = decode(data, self.sensor_type)
        if isinstance(r, Rejected):
            self.rejected[r.reason] += 1
            self.last_rejected = r
            return None
        self.accepted[r.kind if isinstance(r, SensorReading) else "gps"] += 1
        return r

    @property
    def rejected_total(self) -> int:
        """Messages rejected so far."""
        return sum(self.rejected.values())


# --- encoders: the exact text the Android apps send, for the simulated phone --------------------------------


def java_number(x: float, single: bool) -> str:
    """Format a number as Jackson does for a Java float (single=True) or double: Float/Double.toString,
    i.e. shortest round-trip digits, plain for 1e-3 <= |x| < 1e7, else d.dddE[-]n; NaN/inf as strings."""
    if math.isnan(x):
        return '"NaN"'
    if math.isinf(x):
        return '"Infinity"' if x > 0 else '"-Infinity"'
    if x == 0.0:
        return "-0.0" if math.copysign(1.0, x) < 0 else "0.0"
    value = np.float32(x) if single else np.float64(x)
    if single and not math.isfinite(float(value)):
        return '"Infinity"' if x > 0 else '"-Infinity"'
    sci = np.format_float_scientific(value, unique=True, trim="-")
    mant, exp_s = sci.split("e")
    exp = int(exp_s)
    sign = "-" if mant.startswith("-") else ""
    digits = mant.lstrip("-").replace(".", "")
    if -3 <= exp < 7:
        if exp >= 0:
            int_part = digits[: exp + 1].ljust(exp + 1, "0")
            frac = digits[exp + 1 :] or "0"
        else:
            int_part = "0"
            frac = "0" * (-exp - 1) + digits
        return f"{sign}{int_part}.{frac}"
    return f"{sign}{digits[0]}.{digits[1:] or '0'}E{exp}"


def _floats(values: Sequence[float]) -> str:
    return "[" + ",".join(java_number(v, True) for v in values) + "]"


def encode_sensor_event(reading: SensorReading, multi: bool = False) -> str:
    """SensorServer sensor message; `multi` adds "type" as on a /sensors/connect socket."""
    text = (
        f'{{"values":{_floats(reading.values)},"timestamp":{reading.timestamp_ns},'
        f'"accuracy":{reading.accuracy if reading.accuracy is not None else 0}'
    )
    if multi:
        text += f',"type":"{TYPE_OF_KIND[reading.kind]}"'
    return text + "}"


def encode_sensagram_event(reading: SensorReading) -> str:
    """SensaGram sensor datagram payload."""
    return (
        f'{{"timestamp":{reading.timestamp_ns},"values":{_floats(reading.values)},'
        f'"type":"{TYPE_OF_KIND[reading.kind]}"}}'
    )


def _location_fields(loc: LocationReading) -> list[str]:
    def f(v: float | None) -> str:
        return java_number(v if v is not None else 0.0, True)

    return [
        f'"longitude":{java_number(loc.longitude_deg, False)}',
        f'"latitude":{java_number(loc.latitude_deg, False)}',
        f'"altitude":{java_number(loc.altitude_m if math.isfinite(loc.altitude_m) else 0.0, False)}',
        f'"bearing":{f(loc.bearing_deg)}',
        f'"accuracy":{f(loc.accuracy_m)}',
        f'"speed":{f(loc.speed_mps)}',
        f'"time":{loc.time_ms if loc.time_ms is not None else 0}',
    ]


def _location_tail(loc: LocationReading, api_level: int) -> list[str]:
    def f(v: float | None) -> str:
        return java_number(v if v is not None else 0.0, True)

    out: list[str] = []
    if api_level >= 26:
        out += [
            f'"speedAccuracyMetersPerSecond":{f(loc.speed_accuracy_mps)}',
            f'"bearingAccuracyDegrees":{f(loc.bearing_accuracy_deg)}',
            f'"elapsedRealtimeNanos":{loc.elapsed_realtime_ns or 0}',
            f'"verticalAccuracyMeters":{f(loc.vertical_accuracy_m)}',
        ]
    if api_level >= 33:
        out.append(f'"elapsedRealtimeAgeMillis":{loc.elapsed_realtime_age_ms or 0}')
    if api_level >= 29:
        unc = loc.elapsed_realtime_uncertainty_ns
        out.append(f'"elapsedRealtimeUncertaintyNanos":{java_number(unc if unc is not None else 0.0, False)}')
    return out


def encode_location(loc: LocationReading, api_level: int = 34) -> str:
    """SensorServer `/gps` message for a phone running Android `api_level` (fields as that Android has)."""
    fields = _location_fields(loc)
    fields.append(f'"lastKnowLocation":{"true" if loc.last_known else "false"}')
    return "{" + ",".join(fields + _location_tail(loc, api_level)) + "}"


def encode_sensagram_location(loc: LocationReading, api_level: int = 34) -> str:
    """SensaGram GPS datagram payload ("type":"android.gps" first)."""
    fields = [f'"type":"{GPS_TYPE}"', *_location_fields(loc), *_location_tail(loc, api_level)]
    return "{" + ",".join(fields) + "}"
