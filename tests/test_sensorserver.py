"""SensorServer / SensaGram JSON: fixtures of every shape, exact encoding, and every kind of bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from roverd.core.phone import GpsConfig, ImuConfig, ImuConverter
from roverd.protocol.sensorserver import (
    MAX_MESSAGE_BYTES,
    SENSOR_LIMITS,
    SENSOR_TYPES,
    LocationReading,
    Rejected,
    RejectReason,
    SensorReading,
    SensorServerDecoder,
    connect_path,
    decode,
    decode_sensagram,
    encode_location,
    encode_sensagram_event,
    encode_sensagram_location,
    encode_sensor_event,
    fix_from_location,
    java_number,
)

FIXTURES = Path(__file__).parent / "fixtures" / "phone"


def load(name: str) -> list[dict[str, object]]:
    doc = json.loads((FIXTURES / name).read_text())
    msgs: list[dict[str, object]] = doc["messages"]
    return msgs


# --- fixtures -------------------------------------------------------------------------------------------


def test_multi_sensor_socket_fixture() -> None:
    dec = SensorServerDecoder()
    readings = [dec.feed(str(m["text"])) for m in load("sensorserver_multi_flat_east.json")]
    assert dec.rejected_total == 0
    assert dict(dec.accepted) == {"accelerometer": 50, "gyroscope": 50, "rotation_vector": 50, "magnetic_field": 25}
    rv = next(r for r in readings if isinstance(r, SensorReading) and r.kind == "rotation_vector")
    assert len(rv.values) == 5 and rv.heading_accuracy_rad == pytest.approx(0.2617994)
    assert rv.accuracy == 3
    acc = next(r for r in readings if isinstance(r, SensorReading) and r.kind == "accelerometer")
    assert acc.timestamp_ns > 261_337_000_000_000 and acc.device_t_s == pytest.approx(261337.0, abs=1.0)
    assert acc.xyz[2] == pytest.approx(9.806, abs=0.2)


def test_v2_single_sensor_socket_needs_the_socket_type() -> None:
    msgs = load("sensorserver_v2_accelerometer.json")
    first = decode(str(msgs[0]["text"]), "android.sensor.accelerometer")
    assert isinstance(first, SensorReading)
    assert first.kind == "accelerometer" and first.accuracy == 2
    assert first.xyz == pytest.approx((0.31892395, -0.97802734, 10.049896), abs=0.1)
    # Without the socket's type the message says nothing about what it is: rejected, not guessed.
    r = decode(str(msgs[0]["text"]))
    assert isinstance(r, Rejected) and r.reason is RejectReason.MISSING_FIELD
    dec = SensorServerDecoder("android.sensor.accelerometer")
    assert all(dec.feed(str(m["text"])) is not None for m in msgs) and dec.accepted["accelerometer"] == 20


def test_gps_fixture_current_and_last_known() -> None:
    msgs = load("sensorserver_gps.json")
    locs = [decode(str(m["text"]), "android.gps") for m in msgs]
    assert all(isinstance(r, LocationReading) for r in locs)
    first = locs[0]
    assert isinstance(first, LocationReading)
    assert (first.latitude_deg, first.longitude_deg) == (48.1372619, 11.5754849)
    assert first.accuracy_m == pytest.approx(3.79, rel=1e-6) and first.vertical_accuracy_m == pytest.approx(5.2)
    assert first.time_ms == 1765715000000 and first.elapsed_realtime_ns == 12_873_994_117_000
    assert first.device_t_s == pytest.approx(12873.994117)
    assert first.elapsed_realtime_uncertainty_ns == 215283.0 and not first.last_known
    last = locs[-1]
    assert isinstance(last, LocationReading) and last.last_known
    # Auto-detected without a socket type too: it has a latitude and no values.
    assert isinstance(decode(str(msgs[0]["text"])), LocationReading)


def test_v5_location_fixture() -> None:
    for m in load("sensorserver_v5_location.json"):
        r = decode(str(m["text"]), "android.gps")
        assert isinstance(r, LocationReading)
        assert r.provider == "gps" and r.elapsed_realtime_ns is None and r.device_t_s is None
        assert r.latitude_deg == pytest.approx(51.5007292, abs=1e-5) and r.altitude_m == 112.0


def test_sensagram_fixture() -> None:
    kinds: list[str] = []
    rejected: list[Rejected] = []
    for m in load("sensagram_udp.json"):
        r = decode_sensagram(str(m["text"]).encode())
        if isinstance(r, Rejected):
            rejected.append(r)
        elif isinstance(r, SensorReading):
            assert r.accuracy is None  # SensaGram sends none
            kinds.append(r.kind)
        else:
            kinds.append("gps")
            assert r.latitude_deg == 37.4219983 and r.altitude_m == -19.6 and r.accuracy_m == 4.6
    assert kinds.count("gyroscope") == 10 and kinds.count("accelerometer") == 10 and kinds.count("gps") == 1
    assert [r.reason for r in rejected] == [RejectReason.UNKNOWN_SENSOR]  # the light sensor
    r = decode_sensagram(b'{"timestamp":1,"values":[1,2,3]}')
    assert isinstance(r, Rejected) and r.reason is RejectReason.MISSING_FIELD


# --- encoding -------------------------------------------------------------------------------------------


def test_encode_matches_the_readme_snapshot() -> None:
    r = SensorReading("accelerometer", (0.31892395, -0.97802734, 10.049896), 3925657519043709, 2)
    assert encode_sensor_event(r) == (
        '{"values":[0.31892395,-0.97802734,10.049896],"timestamp":3925657519043709,"accuracy":2}'
    )
    assert encode_sensor_event(r, multi=True).endswith(',"accuracy":2,"type":"android.sensor.accelerometer"}')
    assert encode_sensagram_event(r) == (
        '{"timestamp":3925657519043709,"values":[0.31892395,-0.97802734,10.049896],'
        '"type":"android.sensor.accelerometer"}'
    )


def test_encoder_reproduces_fixture_text() -> None:
    for m in load("sensorserver_multi_flat_east.json"):
        r = decode(str(m["text"]))
        assert isinstance(r, SensorReading)
        assert encode_sensor_event(r, multi=True) == m["text"]


@pytest.mark.parametrize(
    ("value", "single", "text"),
    [
        (1e-4, True, "1.0E-4"),
        (100.0, True, "100.0"),
        (1e7, True, "1.0E7"),
        (9999999.0, True, "9999999.0"),
        (0.001, True, "0.001"),
        (9.80665, True, "9.80665"),
        (0.1, True, "0.1"),  # float 0.1 prints as 0.1, not 0.10000000149011612
        (-0.0, True, "-0.0"),
        (123456.7, True, "123456.7"),
        (44.0690105, False, "44.0690105"),
        (-121.3142463333, False, "-121.3142463333"),
        (float("nan"), True, '"NaN"'),
        (float("inf"), False, '"Infinity"'),
    ],
)
def test_java_number_format(value: float, single: bool, text: str) -> None:
    assert java_number(value, single) == text


def test_location_encoding_by_android_version() -> None:
    loc = LocationReading(48.1372619, 11.5754849, 563.4, 3.79, 45.3, 0.97, 1765715000000, 12_873_994_117_000, 5.2)
    v34 = encode_location(loc, 34)
    assert v34.startswith('{"longitude":11.5754849,"latitude":48.1372619,"altitude":563.4,"bearing":45.3,')
    assert '"lastKnowLocation":false' in v34 and '"elapsedRealtimeAgeMillis":0' in v34
    assert list(json.loads(v34)) == [
        "longitude", "latitude", "altitude", "bearing", "accuracy", "speed", "time", "lastKnowLocation",
        "speedAccuracyMetersPerSecond", "bearingAccuracyDegrees", "elapsedRealtimeNanos",
        "verticalAccuracyMeters", "elapsedRealtimeAgeMillis", "elapsedRealtimeUncertaintyNanos",
    ]  # fmt: skip
    v25 = json.loads(encode_location(loc, 25))
    assert "elapsedRealtimeNanos" not in v25 and "verticalAccuracyMeters" not in v25
    sg = encode_sensagram_location(loc)
    assert sg.startswith('{"type":"android.gps","longitude":') and "lastKnowLocation" not in sg
    back = decode_sensagram(sg.encode())
    assert isinstance(back, LocationReading) and back.elapsed_realtime_ns == 12_873_994_117_000


f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
# within every sensor's physical limit (the rotation vector's components are at most 1)
f32_unit = st.floats(-1.0, 1.0, width=32)


@settings(max_examples=200, deadline=None)
@given(
    kind=st.sampled_from(sorted(SENSOR_TYPES.values())),
    values=st.lists(f32_unit, min_size=3, max_size=5),
    ts=st.integers(0, 2**62),
    accuracy=st.integers(-1, 3),
    multi=st.booleans(),
)
def test_sensor_round_trip(kind: str, values: list[float], ts: int, accuracy: int, multi: bool) -> None:
    r = SensorReading(kind, tuple(values), ts, accuracy)  # type: ignore[arg-type]
    sensor_type = None if multi else next(k for k, v in SENSOR_TYPES.items() if v == kind)
    back = decode(encode_sensor_event(r, multi=multi), sensor_type)
    assert isinstance(back, SensorReading)
    assert (back.kind, back.timestamp_ns, back.accuracy) == (kind, ts, accuracy)
    # float32 in, float32-exact digits out: the same float32 after the trip
    assert np.array_equal(np.asarray(back.values, np.float32), np.asarray(values, np.float32))
    sg = decode_sensagram(encode_sensagram_event(r).encode())
    assert isinstance(sg, SensorReading) and np.array_equal(
        np.asarray(sg.values, np.float32), np.asarray(values, np.float32)
    )


@settings(max_examples=100, deadline=None)
@given(
    lat=st.floats(-90, 90),
    lon=st.floats(-180, 180),
    alt=st.floats(-500, 9000),
    acc=st.floats(0.0, 1e6, width=32),
    t_ms=st.integers(0, 2**50),
    ern=st.integers(1, 2**62),
)
def test_location_round_trip(lat: float, lon: float, alt: float, acc: float, t_ms: int, ern: int) -> None:
    loc = LocationReading(lat, lon, alt, acc, 10.0, 1.5, t_ms, ern, 2.0, 0.5, 5.0, 0, 1.0)
    back = decode(encode_location(loc))
    assert isinstance(back, LocationReading)
    assert (back.latitude_deg, back.longitude_deg, back.altitude_m) == (lat, lon, alt)  # doubles exact
    assert np.float32(back.accuracy_m) == np.float32(acc)
    assert (back.time_ms, back.elapsed_realtime_ns) == (t_ms, ern)


# --- bad input ------------------------------------------------------------------------------------------

GOOD = '{"values":[0.1,0.2,9.8],"timestamp":1000,"accuracy":3,"type":"android.sensor.accelerometer"}'
BAD: list[tuple[str, bytes | str, RejectReason]] = [
    ("truncated", GOOD[:40], RejectReason.BAD_JSON),
    ("truncated to nothing", "", RejectReason.BAD_JSON),
    ("not json", "hello", RejectReason.BAD_JSON),
    ("NaN literal", GOOD.replace("0.2", "NaN"), RejectReason.NON_FINITE),
    ("Infinity literal", GOOD.replace("0.2", "-Infinity"), RejectReason.NON_FINITE),
    ("NaN as Jackson writes it", GOOD.replace("0.2", '"NaN"'), RejectReason.NON_FINITE),
    ("overflowing float", GOOD.replace("0.2", "1e999"), RejectReason.NON_FINITE),
    ("value is a string", GOOD.replace("0.2", '"0.2"'), RejectReason.WRONG_TYPE),
    ("value is null", GOOD.replace("0.2", "null"), RejectReason.WRONG_TYPE),
    ("value is a boolean", GOOD.replace("0.2", "true"), RejectReason.WRONG_TYPE),
    ("values is an object", GOOD.replace("[0.1,0.2,9.8]", '{"x":1}'), RejectReason.WRONG_TYPE),
    ("timestamp is a string", GOOD.replace("1000", '"1000"'), RejectReason.WRONG_TYPE),
    ("timestamp is fractional", GOOD.replace("1000", "1000.5"), RejectReason.WRONG_TYPE),
    ("type is a number", GOOD.replace('"android.sensor.accelerometer"', "3"), RejectReason.WRONG_TYPE),
    ("too few values", GOOD.replace("[0.1,0.2,9.8]", "[0.1,0.2]"), RejectReason.BAD_LENGTH),
    ("negative timestamp", GOOD.replace("1000", "-5"), RejectReason.OUT_OF_RANGE),
    ("accuracy 7", GOOD.replace('"accuracy":3', '"accuracy":7'), RejectReason.OUT_OF_RANGE),
    ("missing timestamp", GOOD.replace('"timestamp":1000,', ""), RejectReason.MISSING_FIELD),
    ("unknown sensor", GOOD.replace("accelerometer", "light"), RejectReason.UNKNOWN_SENSOR),
    ("uncalibrated gyro", GOOD.replace("accelerometer", "gyroscope_uncalibrated"), RejectReason.UNKNOWN_SENSOR),
    ("top-level array", "[1,2,3]", RejectReason.NOT_OBJECT),
    ("not utf-8", b'{"values":[1,2,3],"timestamp":1,"type":"\xff"}', RejectReason.NOT_UTF8),
    ("over 64 KB", GOOD[:-1] + ',"pad":"' + "x" * MAX_MESSAGE_BYTES + '"}', RejectReason.TOO_LARGE),
    ("gps without longitude", '{"type":"android.gps","latitude":48.1}', RejectReason.MISSING_FIELD),
    ("gps latitude 91", '{"type":"android.gps","latitude":91.0,"longitude":1.0}', RejectReason.OUT_OF_RANGE),
    ("gps latitude NaN", '{"type":"android.gps","latitude":"NaN","longitude":1.0}', RejectReason.NON_FINITE),
    ("gps negative accuracy", '{"latitude":1.0,"longitude":1.0,"accuracy":-1}', RejectReason.OUT_OF_RANGE),
    ("gps altitude 1e308", '{"type":"android.gps","latitude":1.0,"longitude":1.0,"altitude":1e308}',
     RejectReason.OUT_OF_RANGE),
    ("gps altitude -5 km", '{"latitude":1.0,"longitude":1.0,"altitude":-5000.0}', RejectReason.OUT_OF_RANGE),
    ("gps accuracy 1e300", '{"latitude":1.0,"longitude":1.0,"accuracy":1e300}', RejectReason.OUT_OF_RANGE),
    ("gps negative speed", '{"latitude":1.0,"longitude":1.0,"speed":-3}', RejectReason.OUT_OF_RANGE),
    ("gps bearing 720", '{"latitude":1.0,"longitude":1.0,"bearing":720}', RejectReason.OUT_OF_RANGE),
    ("gps elapsedRealtimeNanos 1e30", '{"latitude":1.0,"longitude":1.0,"elapsedRealtimeNanos":' + str(10**30) + "}",
     RejectReason.OUT_OF_RANGE),
    ("timestamp 1e30", GOOD.replace("1000", str(10**30)), RejectReason.OUT_OF_RANGE),
    ("timestamp 1e30 as a float", GOOD.replace("1000", "1e30"), RejectReason.OUT_OF_RANGE),
    ("acceleration 1e30", GOOD.replace("0.2", "1e30"), RejectReason.OUT_OF_RANGE),
    ("rotation vector 2", GOOD.replace("accelerometer", "rotation_vector").replace("9.8", "2.0"),
     RejectReason.OUT_OF_RANGE),
    ("thousands of values", GOOD.replace("[0.1,0.2,9.8]", "[" + ",".join(["1"] * 5000) + "]"),
     RejectReason.BAD_LENGTH),
    ("deeply nested", "[" * 100000 + "]" * 100000, RejectReason.TOO_LARGE),
    ("nested under limit", '{"a":' + "[" * 30000 + "]" * 30000 + "}", RejectReason.BAD_JSON),
]


@pytest.mark.parametrize(("name", "data", "reason"), BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_rejected_with_its_reason(name: str, data: bytes | str, reason: RejectReason) -> None:
    r = decode(data)
    assert isinstance(r, Rejected), name
    assert r.reason is reason, r.detail


def test_bad_input_is_counted_and_never_makes_an_imu_sample() -> None:
    dec = SensorServerDecoder()
    conv = ImuConverter(ImuConfig())
    samples = []
    for _, data, _ in BAD:
        r = dec.feed(data)
        if isinstance(r, SensorReading):  # never true; the pipeline a link runs
            samples += conv.on_accelerometer(0.0, r.device_t_s, r.xyz)
    samples += conv.flush()
    assert samples == []
    assert dec.rejected_total == len(BAD) and sum(dec.accepted.values()) == 0
    assert dec.rejected[RejectReason.NON_FINITE] == 5
    assert dec.last_rejected is not None
    assert dec.feed(GOOD) is not None and dec.accepted["accelerometer"] == 1


def test_extra_keys_are_tolerated() -> None:
    r = decode(GOOD[:-1] + ',"sensorName":"BMI160","extra":{"nested":[1,2]}}')
    assert isinstance(r, SensorReading) and r.xyz == (0.1, 0.2, 9.8)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=300), st.text(max_size=300)))
def test_decode_never_raises(data: bytes | str) -> None:
    r = decode(data, "android.sensor.gyroscope")
    assert isinstance(r, Rejected | SensorReading | LocationReading)
    r2 = decode_sensagram(data.encode() if isinstance(data, str) else data)
    assert isinstance(r2, Rejected | SensorReading | LocationReading)


json_values = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=10),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["values", "timestamp", "accuracy", "type", "latitude", "longitude", "altitude", "speed",
                         "bearing", "elapsedRealtimeNanos", "verticalAccuracyMeters", "time"]),
        json_values | st.sampled_from(["android.gps", "android.sensor.gyroscope", "android.sensor.rotation_vector"])
        | st.lists(st.floats(), min_size=3, max_size=6),
    )
)
def test_decode_never_raises_on_structured_garbage(obj: dict[str, object]) -> None:
    text = json.dumps(obj)
    for r in (decode(text), decode(text, "android.gps"), decode_sensagram(text.encode())):
        assert isinstance(r, Rejected | SensorReading | LocationReading)
        if isinstance(r, SensorReading):
            assert all(np.isfinite(r.values)) and 0 <= r.timestamp_ns < 2**63
            assert all(abs(v) <= SENSOR_LIMITS[r.kind] for v in r.values[:3])
        elif isinstance(r, LocationReading):
            assert abs(r.latitude_deg) <= 90 and abs(r.longitude_deg) <= 180
            assert np.isnan(r.altitude_m) or -1000.0 <= r.altitude_m <= 20000.0
            assert r.accuracy_m is None or 0.0 <= r.accuracy_m <= 1e6
            assert r.speed_mps is None or 0.0 <= r.speed_mps <= 500.0
            assert r.elapsed_realtime_ns is None or 0 <= r.elapsed_realtime_ns < 2**63


def test_fix_from_location_skips_last_known() -> None:
    msgs = load("sensorserver_gps.json")
    locs = [decode(str(m["text"]), "android.gps") for m in msgs]
    fixes = [fix_from_location(r, 1.0, GpsConfig()) for r in locs if isinstance(r, LocationReading)]
    assert [f is not None for f in fixes] == [True] * 5 + [False]
    f0 = fixes[0]
    assert f0 is not None and f0.accuracy_m == pytest.approx(3.79, rel=1e-6) and f0.source == "phone"
    assert f0.bearing_deg == pytest.approx(45.3, rel=1e-6)


def test_connect_paths() -> None:
    assert connect_path(["gyroscope"]) == "/sensor/connect?type=android.sensor.gyroscope"
    assert connect_path(["accelerometer", "rotation_vector", "accelerometer"]) == (
        '/sensors/connect?types=["android.sensor.accelerometer","android.sensor.rotation_vector"]'
    )
    with pytest.raises(ValueError, match="no sensor"):
        connect_path([])


# Location.toJson() as SensorServer v6.4.0 writes it (field order and Jackson's number format), Android 14.
def _app_location(alt: str, bearing: str, speed: str, v_acc: str, b_acc: str, s_acc: str) -> str:
    return ('{"longitude":-82.5572104,"latitude":27.3858331,"altitude":' + alt + ',"bearing":' + bearing +
            ',"accuracy":3.9,"speed":' + speed + ',"time":1765900000000,"lastKnowLocation":false,'
            '"speedAccuracyMetersPerSecond":' + s_acc + ',"bearingAccuracyDegrees":' + b_acc +
            ',"elapsedRealtimeNanos":273611250000000,"verticalAccuracyMeters":' + v_acc +
            ',"elapsedRealtimeAgeMillis":0,"elapsedRealtimeUncertaintyNanos":0.0}')


def test_zeros_android_writes_for_values_it_has_not_are_unknown() -> None:
    r = decode(_app_location("0.0", "0.0", "0.0", "0.0", "0.0", "0.0"), "android.gps")
    assert isinstance(r, LocationReading)
    assert math.isnan(r.altitude_m) and r.bearing_deg is None and r.speed_mps is None
    assert r.vertical_accuracy_m is None and r.bearing_accuracy_deg is None
    fix = fix_from_location(r, 1.0, GpsConfig())
    assert fix is not None and math.isnan(fix.alt_m) and math.isnan(fix.bearing_deg) and math.isnan(fix.speed_mps)


def test_measured_zeros_with_their_accuracies_are_kept() -> None:
    r = decode(_app_location("0.0", "0.0", "1.25", "3.0", "7.5", "0.2"), "android.gps")
    assert isinstance(r, LocationReading)
    assert r.altitude_m == 0.0 and r.bearing_deg == 0.0 and r.speed_mps == 1.25  # at sea level, due north
    r = decode(_app_location("12.5", "271.5", "0.0", "3.0", "7.5", "0.2"), "android.gps")
    assert isinstance(r, LocationReading)
    assert r.altitude_m == 12.5 and r.speed_mps == 0.0 and r.bearing_deg is None  # standing still: no course


def test_before_android_8_an_exact_zero_is_unknown() -> None:
    text = ('{"longitude":-82.5572104,"latitude":27.3858331,"altitude":0.0,"bearing":0.0,"accuracy":3.9,'
            '"speed":0.0,"time":1765900000000,"lastKnowLocation":false}')
    r = decode(text, "android.gps")
    assert isinstance(r, LocationReading)
    assert math.isnan(r.altitude_m) and r.bearing_deg is None and r.speed_mps is None
    r = decode(text.replace('"altitude":0.0', '"altitude":8.25'), "android.gps")
    assert isinstance(r, LocationReading) and r.altitude_m == 8.25


# --- the apps' own messages (tests/helpers/app_messages.py builds them from the apps' source) ---------------

APPS = FIXTURES / "apps"


def _app_fixture(name: str) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((APPS / name).read_text())
    return doc


def _check_decoded(r: SensorReading | LocationReading | Rejected, expect: dict[str, Any]) -> None:
    if "kind" in expect:
        assert isinstance(r, SensorReading), r
        assert (r.kind, r.timestamp_ns, r.accuracy) == (expect["kind"], expect["timestamp_ns"], expect["accuracy"])
        assert [float(np.float32(v)) for v in r.values] == expect["values"]  # exactly the app's floats
        return
    assert isinstance(r, LocationReading), r
    for key, want in expect.items():
        got = getattr(r, key)
        if key == "altitude_m" and want is None:
            assert math.isnan(got)
        else:
            assert got == (pytest.approx(want, rel=1e-7) if isinstance(want, float) else want), key


@pytest.mark.parametrize("name", ["sensorserver_v6.4.0_multi.json", "sensorserver_v6.4.0_single.json",
                                  "sensorserver_v6.4.0_gps.json"])
def test_sensorserver_messages_from_its_source_decode_to_what_the_phone_measured(name: str) -> None:
    doc = _app_fixture(name)
    stream = doc.get("sensor_type", "android.gps" if doc["path"] == "/gps" else None)
    for m in doc["messages"]:
        _check_decoded(decode(m["text"], stream), m["expect"])


def test_sensagram_datagrams_from_its_source_decode_to_what_the_phone_measured() -> None:
    doc = _app_fixture("sensagram_v1.5.0_udp.json")
    kinds = set()
    for m in doc["messages"]:
        r = decode_sensagram(m["text"].encode())
        _check_decoded(r, m["expect"])
        kinds.add(r.kind if isinstance(r, SensorReading) else "gps")
    assert kinds == {"accelerometer", "gyroscope", "rotation_vector", "magnetic_field", "gps"}


def test_our_encoders_write_what_the_apps_write() -> None:
    # the simulated phone speaks with these encoders: byte for byte the apps' text, from their source
    for m in _app_fixture("sensorserver_v6.4.0_multi.json")["messages"]:
        r = decode(m["text"])
        assert isinstance(r, SensorReading) and encode_sensor_event(r, multi=True) == m["text"]
    single = _app_fixture("sensorserver_v6.4.0_single.json")
    for m in single["messages"]:
        r = decode(m["text"], single["sensor_type"])
        assert isinstance(r, SensorReading)
        if '"type"' not in m["text"]:  # (the app's shared map can leave a "type" in; we never add one)
            assert encode_sensor_event(r) == m["text"]
    for m in _app_fixture("sensorserver_v6.4.0_gps.json")["messages"]:
        r = decode(m["text"], "android.gps")
        assert isinstance(r, LocationReading) and encode_location(r, m["api"]) == m["text"]
    for m in _app_fixture("sensagram_v1.5.0_udp.json")["messages"]:
        r = decode_sensagram(m["text"].encode())
        if isinstance(r, SensorReading):
            assert encode_sensagram_event(r) == m["text"]
        else:
            assert isinstance(r, LocationReading) and encode_sensagram_location(r, m["api"]) == m["text"]


def test_the_apps_unknown_zeros_become_unknown_fix_fields() -> None:
    fixes = [fix_from_location(r, 1.0, GpsConfig()) for m in _app_fixture("sensorserver_v6.4.0_gps.json")["messages"]
             if isinstance(r := decode(m["text"], "android.gps"), LocationReading)]
    moving, standing, north, old, last_known = fixes
    assert last_known is None  # an old fix replayed on request is no new measurement
    assert moving is not None and moving.alt_m == pytest.approx(5.3, abs=1e-6)
    assert moving.bearing_deg == pytest.approx(271.5) and moving.speed_mps == pytest.approx(0.62, rel=1e-6)
    assert standing is not None
    assert math.isnan(standing.alt_m) and math.isnan(standing.bearing_deg) and math.isnan(standing.speed_mps)
    assert north is not None and north.bearing_deg == 0.0  # measured due north, with its accuracy
    assert old is not None and old.bearing_deg == pytest.approx(45.3, rel=1e-6)


def _yaws(kinds: set[str], converter: ImuConverter) -> list[float]:
    out = []
    for m in _app_fixture("sensorserver_v6.4.0_multi.json")["messages"]:
        r = decode(m["text"])
        assert isinstance(r, SensorReading)
        d = r.device_t_s
        if r.kind not in kinds:
            continue
        if r.kind == "rotation_vector":
            got = converter.on_rotation_vector(d, d, r.values, r.heading_accuracy_rad, r.accuracy)
        elif r.kind == "game_rotation_vector":
            got = converter.on_game_rotation_vector(d, d, r.values, r.accuracy)
        else:
            got = converter.on_game_magnetometer(d, d, r.xyz)
        out += [float(Rotation.from_quat(s.orientation_xyzw).as_euler("ZYX")[0]) for s in got
                if s.orientation_xyzw is not None]
    return out


def test_the_apps_game_rotation_vector_turned_north_by_its_magnetometer_gives_the_rotation_vectors_heading() -> None:
    cfg = ImuConfig(expected_parts=frozenset({"orientation"}))
    rv = _yaws({"rotation_vector"}, ImuConverter(cfg))
    game = _yaws({"game_rotation_vector", "magnetic_field"}, ImuConverter(cfg))
    # the first game reading comes before any magnetometer reading between two game readings: no heading yet;
    # then each 12 ms before its rotation vector while turning at 0.1 rad/s: 0.07 deg apart
    assert (len(rv), len(game)) == (5, 4)
    diffs = [math.degrees(math.remainder(a - b, math.tau)) for a, b in zip(rv[1:], game, strict=True)]
    assert max(abs(d - 0.069) for d in diffs) < 0.005, diffs


def _parsed(parse: Any, text: str) -> object:
    """What a JSON parse gives: the value, or the exception's type and message."""
    try:
        return ("value", parse(text))
    except Exception as exc:  # noqa: BLE001 - the exception itself is what is compared
        return ("error", type(exc), str(exc))


_json_texts = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4),
    max_leaves=12,
).map(lambda v: json.dumps(v, separators=(",", ":")))


@settings(max_examples=400, deadline=None)
@given(body=_json_texts | st.text(max_size=40), before=st.sampled_from(["", " ", "\n", "x", "{"]),
       after=st.sampled_from(["", " ", "}", "\t}", "]", "{}", " x"]))
def test_the_json_fast_path_parses_as_the_decoder_does(body: str, before: str, after: str) -> None:
    from roverd.protocol import sensorserver

    text = before + body + after
    assert _parsed(sensorserver._json_value, text) == _parsed(sensorserver._JSON.decode, text)
