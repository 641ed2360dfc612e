"""NMEA 0183 over real receiver logs (../shared/data/nmea, gpsd regression logs) and every kind of bad line."""

from __future__ import annotations

import datetime as dt
import math
import os
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.core.phone import GpsConfig
from roverd.protocol.nmea import KNOTS_TO_MPS, NmeaConfig, NmeaReject, NmeaStream, checksum, sentence

NMEA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nmea"
LOGS = sorted(NMEA_DIR.glob("*.log"))
UBLOX = NMEA_DIR / "ublox-neo-m8n.log"
QUECTEL = NMEA_DIR / "quectel-eg25-g.log"
SIRF = NMEA_DIR / "sirf-trig-beidou-nofix-start.log"

# Without the shared logs the suite skips here, except in CI where missing data is a failure.
pytestmark = pytest.mark.skipif(not LOGS and os.environ.get("CI") != "true", reason="../shared/data/nmea absent")


def utc(y: int, mo: int, d: int, h: int, mi: int, s: float) -> float:
    return dt.datetime(y, mo, d, h, mi, tzinfo=dt.UTC).timestamp() + s


def test_every_log_parses_without_rejects() -> None:
    assert {p.name for p in LOGS} == {UBLOX.name, QUECTEL.name, SIRF.name}
    for path in LOGS:
        s = NmeaStream()
        for line in path.read_bytes().splitlines():
            s.feed_line(line, 0.0)  # must not raise on any line
        c = s.counters
        assert c.rejected_total == 0, (path.name, c.rejected)
        assert c.comments == sum(1 for ln in path.read_text().splitlines() if ln.startswith("#"))


def test_ublox_fix_count_and_known_sentences() -> None:
    s = NmeaStream(NmeaConfig(gps=GpsConfig(uere_m=4.0)))
    fixes = s.feed(UBLOX.read_bytes(), 42.0)
    assert len(fixes) == 23  # one per GNGGA epoch, 171926 .. 171948
    first, last = fixes[0], fixes[-1]
    # $GNGGA,171926.00,4404.14063,N,12118.85478,W,1,12,0.91,1147.2,M,-21.3,M,,*44
    assert first.lat_deg == pytest.approx(44 + 4.14063 / 60, abs=1e-9)  # 44.0690105
    assert first.lon_deg == pytest.approx(-(121 + 18.85478 / 60), abs=1e-9)  # -121.3142463
    assert first.alt_m == pytest.approx(1147.2 - 21.3, abs=1e-9)  # MSL + geoid separation = 1125.9 m
    assert first.cov_enu_m2[0] == pytest.approx((0.91 * 4.0) ** 2 / 2)  # HDOP x UERE: 6.6248 m^2
    assert first.t == 42.0 and first.source == "nmea"
    # the RMC of the same epoch came first: date 18 Mar 2015, 0.117 kn
    assert first.utc_s == utc(2015, 3, 18, 17, 19, 26.0)
    assert first.speed_mps == pytest.approx(0.117 * 0.514444, rel=1e-5)
    assert math.isnan(first.bearing_deg)  # course field empty
    # $GNGGA,171948.00,4404.13902,N,12118.85371,W,1,12,1.05,1139.4,M,-21.3,M,,*48
    assert (last.lat_deg, last.lon_deg) == pytest.approx((44 + 4.13902 / 60, -(121 + 18.85371 / 60)), abs=1e-9)
    assert last.alt_m == pytest.approx(1118.1) and last.utc_s == utc(2015, 3, 18, 17, 19, 48.0)
    assert last.cov_enu_m2[0] == pytest.approx((1.05 * 4.0) ** 2 / 2)


def test_quectel_gga_and_gns_make_one_fix_per_epoch() -> None:
    s = NmeaStream()
    fixes = s.feed(QUECTEL.read_bytes(), 1.0)
    assert len(fixes) == 3 and s.counters.merged == 3  # the GNGNS of each epoch adds nothing
    # $GPGGA,051347.00,6001.336799,N,03014.169008,E,1,05,0.9,16.5,M,18.0,M,,*59
    f = fixes[0]
    assert (f.lat_deg, f.lon_deg) == pytest.approx((60 + 1.336799 / 60, 30 + 14.169008 / 60), abs=1e-9)
    assert f.alt_m == pytest.approx(34.5)  # 16.5 MSL + 18.0 separation
    # the log's header gives the surveyed spot 60.022279983N 30.236150133E: within a metre
    assert (f.lat_deg - 60.022279983) * 111_320 == pytest.approx(0.0, abs=1.0)
    assert math.isnan(f.utc_s)  # this receiver sends RMC (the date) after GGA: unknown for the first fix
    assert fixes[1].utc_s == utc(2022, 9, 20, 5, 13, 48.0)
    assert fixes[1].speed_mps == 0.0 and fixes[1].bearing_deg == 0.0  # from the previous epoch's RMC


def test_no_fix_period_gives_no_fix() -> None:
    s = NmeaStream()
    fixes_by_line: list[tuple[str, float, float]] = []
    for raw in SIRF.read_bytes().splitlines():
        fix = s.feed_line(raw, 0.0)
        if fix is not None:
            fixes_by_line.append((raw.decode(), fix.lat_deg, fix.lon_deg))
    # 053229 .. 053231: GGA quality 0, GNS mode NNNN, RMC status V (with empty fields): no fix, never (0, 0)
    assert s.counters.no_fix == 9
    assert [line[:17] for line, _, _ in fixes_by_line] == ["$GPGGA,053232.438", "$GPGGA,053233.438"]
    # $GPGGA,053232.438,3114.8789,N,12135.2442,E,1,06,1.2,153.8,M,8.3,M,,0000*6A
    _, lat, lon = fixes_by_line[0]
    assert (lat, lon) == pytest.approx((31 + 14.8789 / 60, 121 + 35.2442 / 60), abs=1e-9)
    s2 = NmeaStream()
    first = s2.feed(SIRF.read_bytes(), 0.0)[0]
    assert first.alt_m == pytest.approx(162.1)
    assert first.utc_s == pytest.approx(utc(2015, 3, 2, 5, 32, 32.438), abs=1e-6)  # date from the V RMCs


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(1, 400), min_size=1, max_size=80))
def test_chunking_does_not_change_fixes(cuts: list[int]) -> None:
    data = UBLOX.read_bytes()
    whole = NmeaStream().feed(data, 0.0)
    s = NmeaStream()
    got = []
    pos = 0
    for n in cuts * 100:
        if pos >= len(data):
            break
        got += s.feed(data[pos : pos + n], 0.0)
        pos += n
    got += s.feed(data[pos:], 0.0)
    assert got == whole
    assert s.counters.rejected_total == 0


# --- bad lines ----------------------------------------------------------------------------------------

GGA = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
GOOD = sentence(GGA).encode()
BAD: list[tuple[str, bytes, NmeaReject | None]] = [
    ("wrong checksum", GOOD[:-2] + (b"00" if not GOOD.endswith(b"00") else b"01"), NmeaReject.BAD_CHECKSUM),
    ("one field changed", GOOD.replace(b"545.4", b"545.5"), NmeaReject.BAD_CHECKSUM),
    ("no checksum", b"$" + GGA.encode(), NmeaReject.NO_CHECKSUM),
    ("truncated sentence", GOOD[:30], NmeaReject.NO_CHECKSUM),
    ("no dollar", GOOD[1:], NmeaReject.NO_START),
    ("binary garbage", bytes(range(14, 34)) + b"\x80\x01\xfe", NmeaReject.NO_START),
    ("non-ascii", b"$GPGGA,12\xff519*00", NmeaReject.NOT_ASCII),
    ("overlong", b"$GPGGA," + b"1" * 400 + b"*00", NmeaReject.OVERLONG),
    ("bad address", sentence("G$,1,2").encode(), NmeaReject.BAD_ADDRESS),
    ("garbled latitude", sentence(GGA.replace("4807.038", "48x7.038")).encode(), NmeaReject.BAD_FIELD),
    ("garbled time", sentence(GGA.replace("123519", "12a519")).encode(), NmeaReject.BAD_FIELD),
    ("bad hemisphere", sentence(GGA.replace(",N,", ",Q,")).encode(), NmeaReject.BAD_FIELD),
    ("garbled quality", sentence(GGA.replace(",1,08,", ",x,08,")).encode(), NmeaReject.PARSE_ERROR),
    ("garbled altitude", sentence(GGA.replace("545.4", "5x5.4")).encode(), NmeaReject.PARSE_ERROR),
    ("latitude 99 deg", sentence(GGA.replace("4807.038", "9907.038")).encode(), NmeaReject.OUT_OF_RANGE),
    ("too few fields", sentence("GPGGA,123519,4807.038").encode(), NmeaReject.BAD_FIELD),
    ("latitude minutes 99", sentence(GGA.replace("4807.038", "2799.000")).encode(), NmeaReject.OUT_OF_RANGE),
    ("longitude minutes 60", sentence(GGA.replace("01131.000", "01160.000")).encode(), NmeaReject.OUT_OF_RANGE),
    ("longitude 181 deg", sentence(GGA.replace("01131.000", "18100.000")).encode(), NmeaReject.OUT_OF_RANGE),
    ("time 999999", sentence(GGA.replace("123519", "999999")).encode(), NmeaReject.OUT_OF_RANGE),
    ("time 24:00:00", sentence(GGA.replace("123519", "240000")).encode(), NmeaReject.OUT_OF_RANGE),
    ("altitude 1e308", sentence(GGA.replace("545.4", "1e308")).encode(), NmeaReject.OUT_OF_RANGE),
    ("altitude 20 km up", sentence(GGA.replace("545.4", "25000.0")).encode(), NmeaReject.OUT_OF_RANGE),
    ("negative HDOP", sentence(GGA.replace(",0.9,", ",-0.9,")).encode(), NmeaReject.OUT_OF_RANGE),
    ("HDOP 1e300", sentence(GGA.replace(",0.9,", ",1e300,")).encode(), NmeaReject.OUT_OF_RANGE),
    ("RMC negative speed", sentence("GPRMC,123519,A,4807.038,N,01131.000,E,-22.4,084.4,230394,003.1,W").encode(),
     NmeaReject.OUT_OF_RANGE),
    ("RMC course 400", sentence("GPRMC,123519,A,4807.038,N,01131.000,E,22.4,400.0,230394,003.1,W").encode(),
     NmeaReject.OUT_OF_RANGE),
    ("GST sigma 1e300", sentence("GPGST,123519,1.0,1e300,1.0,0.0,1.0,1.0,2.0").encode(), NmeaReject.OUT_OF_RANGE),
    ("AIS, not NMEA position", b"!AIVDM,1,1,,A,13aEOK?P00PD2wVMdLDRhgvL289?,0*26", NmeaReject.NO_START),
    # well-formed sentences that say "no fix" are not errors, but must not make a fix either
    ("GGA quality 0", sentence("GPGGA,123519,,,,,0,00,,,M,,M,,").encode(), None),
    ("GGA zeros with quality 0", sentence(GGA.replace(",1,08,", ",0,00,")).encode(), None),
    (
        "GGA 0,0 flagged valid",
        sentence("GPGGA,123519,0000.000,N,00000.000,E,1,04,9.9,0.0,M,0.0,M,,").encode(),
        None,
    ),
    ("GGA estimated", sentence(GGA.replace(",1,08,", ",6,08,")).encode(), None),
    ("RMC void", sentence("GNRMC,123519,V,4807.038,N,01131.000,E,,,230394,,,N").encode(), None),
    ("GNS no fix", sentence("GNGNS,123519,,,,,NN,00,,,,,,V").encode(), None),
    ("GNS simulator", sentence("GNGNS,123519,4807.038,N,01131.000,E,SS,08,0.9,545.4,46.9,,").encode(), None),
]


@pytest.mark.parametrize(("name", "line", "reason"), BAD, ids=[b[0] for b in BAD])
def test_bad_line_counted_never_a_fix(name: str, line: bytes, reason: NmeaReject | None) -> None:
    s = NmeaStream()
    assert s.feed_line(line, 0.0) is None
    assert s.feed(line + b"\r\n", 0.0) == []
    assert s.feed_datagram(line, 0.0) == []
    if reason is None:
        assert s.counters.rejected_total == 0 and s.counters.no_fix == 3
    else:
        assert s.counters.rejected == {reason: 3}, name
    # and the stream goes on: the next good sentence is a fix
    assert s.feed_line(GOOD, 1.0) is not None


def test_all_bad_lines_in_one_stream() -> None:
    s = NmeaStream()
    data = b"\r\n".join(line for _, line, _ in BAD) + b"\r\n"
    assert s.feed(data, 0.0) == []
    assert s.counters.rejected_total == sum(1 for *_, r in BAD if r is not None)
    assert s.counters.fixes == 0


def test_estimated_accepted_when_configured() -> None:
    s = NmeaStream(NmeaConfig(accept_estimated=True))
    assert s.feed_line(sentence(GGA.replace(",1,08,", ",6,08,")).encode(), 0.0) is not None


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_never_raise_nor_fix(data: bytes) -> None:
    s = NmeaStream()
    assert s.feed(data, 0.0) == []
    assert s.feed_datagram(data, 0.0) == []


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet="$GPNRMCSTA,.*0123456789EW", max_size=120))
def test_nmea_looking_text_never_raises(text: str) -> None:
    s = NmeaStream()
    s.feed((text + "\r\n").encode(), 0.0)
    # a line with a correct checksum over a random body
    body = text.replace("$", "").replace("*", "")
    s.feed_line(f"${body}*{checksum(body)}".encode(), 0.0)


def test_overlong_stream_line_is_dropped_and_stream_recovers() -> None:
    s = NmeaStream(NmeaConfig(max_line_bytes=256))
    assert s.feed(b"$GPGGA," + b"9" * 1000, 0.0) == []
    assert s.feed(b"9" * 1000, 0.0) == []
    fixes = s.feed(b"999*00\r\n" + GOOD + b"\r\n", 0.0)
    assert len(fixes) == 1
    assert s.counters.rejected == {NmeaReject.OVERLONG: 1}


def test_udp_datagram_without_trailing_newline() -> None:
    s = NmeaStream()
    rmc = sentence("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W")
    fixes = s.feed_datagram((rmc + "\r\n").encode() + GOOD, 5.0)
    assert len(fixes) == 1
    f = fixes[0]
    assert f.utc_s == utc(1994, 3, 23, 12, 35, 19.0)
    assert f.speed_mps == pytest.approx(22.4 * KNOTS_TO_MPS) and f.bearing_deg == 84.4
    assert f.alt_m == pytest.approx(545.4 + 46.9)


def test_gst_gives_the_covariance_when_recent() -> None:
    cfg = NmeaConfig(gps=GpsConfig(uere_m=4.0))
    s = NmeaStream(cfg)
    # semi-major 1.2 m at 90 deg (east), minor 0.4 m; sigma lat 0.4, lon 1.2, alt 2.0
    s.feed_line(sentence("GPGST,123518,1.0,1.2,0.4,90.0,0.4,1.2,2.0").encode(), 0.0)
    f = s.feed_line(GOOD, 0.0)
    assert f is not None
    assert f.cov_enu_m2[0] == pytest.approx(1.44) and f.cov_enu_m2[4] == pytest.approx(0.16)
    assert f.cov_enu_m2[8] == pytest.approx(4.0) and f.cov_enu_m2[1] == pytest.approx(0.0, abs=1e-12)
    assert f.accuracy_m == pytest.approx(1.5096 * math.sqrt((1.44 + 0.16) / 2), rel=1e-4)
    # ten seconds later the GST is stale: HDOP 0.9 x UERE 4 m
    late = s.feed_line(sentence(GGA.replace("123519", "123529")).encode(), 0.0)
    assert late is not None and late.cov_enu_m2[0] == pytest.approx((0.9 * 4.0) ** 2 / 2)


def test_gst_without_values_is_not_used() -> None:
    s = NmeaStream()
    s.feed_line(sentence("GPGST,123519,,,,,,,").encode(), 0.0)
    f = s.feed_line(GOOD, 0.0)
    assert f is not None and f.cov_enu_m2[0] == pytest.approx((0.9 * 4.0) ** 2 / 2)


def test_rmc_only_receiver_gets_fixes_without_altitude() -> None:
    s = NmeaStream()
    out = s.feed(
        b"".join(
            sentence(f"GPRMC,12351{k},A,4807.038,N,01131.000,E,010.0,270.0,230394,,,A").encode() + b"\n"
            for k in range(3)
        ),
        0.0,
    )
    assert len(out) == 2 and s.counters.fixes == 2  # from the second epoch on
    assert math.isnan(out[0].alt_m)
    assert out[0].speed_mps == pytest.approx(5.14444, abs=1e-4) and out[0].bearing_deg == 270.0
    assert out[0].cov_enu_m2[0] == pytest.approx(100.0)  # fallback 10 m per axis


def test_date_rolls_over_at_midnight() -> None:
    s = NmeaStream()
    s.feed_line(sentence("GPRMC,235959,A,4807.038,N,01131.000,E,0.0,0.0,311224,,,A").encode(), 0.0)
    f = s.feed_line(sentence(GGA.replace("123519", "000000")).encode(), 0.0)
    assert f is not None and f.utc_s == utc(2025, 1, 1, 0, 0, 0.0)


def test_latency_is_subtracted_from_receipt_time() -> None:
    s = NmeaStream(NmeaConfig(latency_s=0.12))
    f = s.feed_line(GOOD, 100.0)
    assert f is not None and f.t == pytest.approx(99.88)


def test_ignored_sentence_counter_is_bounded() -> None:
    s = NmeaStream()
    for k in range(500):
        s.feed_line(sentence(f"PX{k:04d},1,2").encode(), 0.0)
    assert len(s.counters.ignored) <= 65 and sum(s.counters.ignored.values()) == 500


def test_line_budget_keeps_the_newest_and_counts_the_rest() -> None:
    lines = [sentence(GGA.replace("123519", f"1235{i:02d}")).encode() for i in range(40)]
    s = NmeaStream()
    fixes = s.feed(b"\r\n".join(lines) + b"\r\n", 0.0, max_lines=5)
    assert len(fixes) == 5
    assert s.counters.overrun == 35 and s.counters.lines == 5
    assert s.feed_line(lines[-1], 0.0) is None and s.counters.merged == 1  # the newest epoch was the one parsed
    d = NmeaStream()
    assert len(d.feed_datagram(b"\n".join(lines), 0.0, max_lines=0)) == 0
    assert d.counters.overrun == 40 and d.counters.lines == 0
    # the budget counts lines, not bytes: blank lines cost nothing
    assert len(NmeaStream().feed_datagram(b"\n\n\n" + lines[0], 0.0, max_lines=1)) == 1


gga_field = st.one_of(
    st.from_regex(r"[0-9]{4,6}(\.[0-9]{0,4})?", fullmatch=True),
    st.floats(allow_nan=True, allow_infinity=True).map(str),
    st.sampled_from(["", "N", "S", "E", "W", "M", "1", "4", "6", "0", "-1", "1e308"]),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(gga_field, min_size=14, max_size=14), st.sampled_from(["GPGGA", "GNGNS", "GNRMC", "GPGST"]))
def test_checksummed_sentences_give_a_counted_rejection_or_a_range_checked_fix(fields: list[str], kind: str) -> None:
    s = NmeaStream()
    line = sentence(",".join([kind, *fields])).encode()
    fix = s.feed_line(line, 0.0)
    c = s.counters
    assert c.lines == 1
    if fix is None:
        return
    for f in (fix,):
        assert -90.0 <= f.lat_deg <= 90.0 and -180.0 <= f.lon_deg <= 180.0
        assert math.isnan(f.alt_m) or -1000.0 <= f.alt_m <= 20000.0
        assert math.isfinite(f.accuracy_m) and f.accuracy_m >= 0.0 and all(map(math.isfinite, f.cov_enu_m2))
        assert math.isnan(f.speed_mps) or 0.0 <= f.speed_mps
