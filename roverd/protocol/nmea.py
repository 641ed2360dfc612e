"""NMEA 0183 (GGA, RMC, GNS, GST) byte stream -> `GpsFix`es, via pynmeagps. Pure: bytes and `now` in.

One fix per receiver epoch (UTC time of day): the first of GGA/GNS with a valid position makes it (they carry
altitude and HDOP); RMC supplies date, speed and course, and makes fixes itself only for receivers that send
no GGA/GNS. GST, when it came within `gst_max_age_s`, gives the covariance; else HDOP x UERE; else a fallback.
Altitude: GGA/GNS give height above mean sea level plus the geoid separation, so h_ellipsoid = alt + sep.

Never raises on input: lines without '$', without or with a wrong checksum, non-ASCII, overlong or unparsable
are counted by reason and dropped. No-fix sentences (GGA quality 0, RMC status V, GNS mode N) give no fix.
Values are range-checked here, at the boundary: a time of day past 23:59:60, minutes of arc >= 60, a latitude
beyond 90 or longitude beyond 180 degrees, an altitude outside [-1000, 20000] m, a negative or absurd HDOP, GST
sigma, speed or course reject the sentence (counted as out_of_range), so nothing downstream sees them.
`feed` and `feed_datagram` take a line budget: beyond it the oldest complete lines of the call are skipped
unparsed and counted as `overrun`, which bounds the work per call whatever the sender does.
"""

from __future__ import annotations

import datetime as dt
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from enum import StrEnum

from pynmeagps import VALNONE, NMEAReader

from roverd.core.phone import (
    GpsConfig,
    accuracy_from_cov,
    cov_from_gst,
    cov_from_hdop,
    valid_position,
)
from roverd.messages import GpsFix, Mat3

KNOTS_TO_MPS = 1852.0 / 3600.0
_DAY_S = 86400.0
_USED = frozenset({"GGA", "RMC", "GNS", "GST"})
# GGA quality: 1 GPS, 2 DGPS, 3 PPS, 4 RTK fixed, 5 RTK float; 6 is dead reckoning, 7 manual, 8 simulator.
_GGA_FIX = frozenset({1, 2, 3, 4, 5})
# GNS/RMC mode letters: Autonomous, Differential, Precise, RTK, Float RTK; E estimated; N, M, S are not fixes.
_MODE_FIX = frozenset("ADPRF")
# pynmeagps turns a malformed time or coordinate into an empty field, which would read as "no fix"; these
# patterns tell a garbled sentence from a receiver without a fix. Index of (time, lat, NS, lon, EW) fields.
_TIME = re.compile(r"\d{6}(\.\d*)?")
_LAT = re.compile(r"\d{4}(\.\d*)?")
_LON = re.compile(r"\d{5}(\.\d*)?")
_POS_FIELDS = {"GGA": (1, 2, 3, 4, 5), "GNS": (1, 2, 3, 4, 5), "RMC": (1, 3, 4, 5, 6), "GST": (1, 0, 0, 0, 0)}
# Physical bounds of what a receiver on a ground vehicle can report; beyond them the sentence is corrupt.
ALT_RANGE_M = (-1000.0, 20000.0)  # ellipsoidal height: Dead Sea shore to well above any road
MAX_HDOP = 100.0  # NMEA prints at most 99.99
MAX_SIGMA_M = 1e5  # GST sigmas: beyond 100 km the "fix" says nothing, and squaring it must stay finite
MAX_SPEED_KN = 1000.0  # RMC speed over ground


class NmeaReject(StrEnum):
    """Why a line was dropped (label values for the rejected-lines counter)."""

    NO_START = "no_start"
    NO_CHECKSUM = "no_checksum"
    BAD_CHECKSUM = "bad_checksum"
    NOT_ASCII = "not_ascii"
    OVERLONG = "overlong"
    BAD_ADDRESS = "bad_address"
    BAD_FIELD = "bad_field"  # checksum right, but a time or coordinate field is malformed
    OUT_OF_RANGE = "out_of_range"
    PARSE_ERROR = "parse_error"


@dataclass(frozen=True, slots=True)
class NmeaConfig:
    """NMEA stream parameters."""

    gps: GpsConfig = field(default_factory=GpsConfig)
    source: str = "nmea"
    max_line_bytes: int = 256  # NMEA allows 82; proprietary sentences run longer
    gst_max_age_s: float = 2.0  # GST usually trails its epoch's GGA, so the previous epoch's is used
    accept_estimated: bool = False  # GGA quality 6 / mode E: dead reckoning, not a measurement
    latency_s: float = 0.0  # receiver output delay subtracted from the receipt time


@dataclass(slots=True)
class NmeaCounters:
    """What the stream has seen so far."""

    lines: int = 0
    fixes: int = 0
    overrun: int = 0  # complete lines skipped unparsed because a call's line budget was spent
    no_fix: int = 0  # valid sentences that said "no fix"
    merged: int = 0  # further position sentences of an epoch that already gave a fix
    comments: int = 0  # '#' lines (gpsd log comments)
    ignored: Counter[str] = field(default_factory=Counter)  # valid but unused sentence types
    rejected: Counter[NmeaReject] = field(default_factory=Counter)

    @property
    def rejected_total(self) -> int:
        """Lines dropped as invalid."""
        return sum(self.rejected.values())


def checksum(body: str | bytes) -> str:
    """NMEA checksum of the text between '$' and '*': XOR of its bytes, two upper-case hex digits."""
    data = body.encode("ascii") if isinstance(body, str) else body
    c = 0
    for b in data:
        c ^= b
    return f"{c:02X}"


def sentence(body: str) -> str:
    """A complete sentence '$body*hh' for `body` (without '$')."""
    return f"${body}*{checksum(body)}"


class _OutOfRange(Exception):
    """A well-formed value outside what a receiver can report: the sentence is rejected."""


def _bounded(v: float | None, lo: float, hi: float) -> float | None:
    """v itself (None stays None); raises _OutOfRange outside [lo, hi]."""
    if v is not None and not lo <= v <= hi:
        raise _OutOfRange
    return v


def _f(v: object) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _time_ok(text: str) -> bool:
    # hhmmss[.ss]: 60 s is a leap second
    return int(text[0:2]) < 24 and int(text[2:4]) < 60 and float(text[4:]) < 61.0


def _angle_ok(text: str, deg_digits: int, max_deg: int) -> bool:
    deg, minutes = int(text[:deg_digits]), float(text[deg_digits:])
    return minutes < 60.0 and deg + minutes / 60.0 <= max_deg


def _check_fields(kind: str, fields: list[str]) -> NmeaReject | None:
    """None when the time and position fields are well-formed and in range, else why not."""
    it, ilat, ins, ilon, iew = _POS_FIELDS[kind]
    if len(fields) <= max(it, ilat, ins, ilon, iew):
        return NmeaReject.BAD_FIELD
    if fields[it]:
        if not _TIME.fullmatch(fields[it]):
            return NmeaReject.BAD_FIELD
        if not _time_ok(fields[it]):
            return NmeaReject.OUT_OF_RANGE
    if ilat == 0:
        return None
    lat, ns, lon, ew = fields[ilat], fields[ins], fields[ilon], fields[iew]
    if lat and not (_LAT.fullmatch(lat) and ns in ("N", "S")):
        return NmeaReject.BAD_FIELD
    if lon and not (_LON.fullmatch(lon) and ew in ("E", "W")):
        return NmeaReject.BAD_FIELD
    # pynmeagps would turn 2799.000 into 28.65 degrees: minutes of arc must be below 60.
    if (lat and not _angle_ok(lat, 2, 90)) or (lon and not _angle_ok(lon, 3, 180)):
        return NmeaReject.OUT_OF_RANGE
    return None


def _tod(v: object) -> float | None:
    if not isinstance(v, dt.time):
        return None
    return v.hour * 3600.0 + v.minute * 60.0 + v.second + v.microsecond * 1e-6


def _tod_diff(a: float, b: float) -> float:
    """a - b in seconds of day, wrapped to (-43200, 43200]."""
    d = (a - b) % _DAY_S
    return d - _DAY_S if d > _DAY_S / 2 else d


@dataclass(slots=True)
class _Gst:
    tod: float
    cov: Mat3


@dataclass(slots=True)
class _Rmc:
    tod: float
    speed_mps: float
    course_deg: float


class NmeaStream:
    """Streaming NMEA parser: feed TCP chunks or UDP datagrams, get fixes stamped with `now`."""

    def __init__(self, config: NmeaConfig | None = None) -> None:
        """Empty buffer and counters."""
        self.config = config or NmeaConfig()
        self.counters = NmeaCounters()
        self._buf = bytearray()
        self._discarding = False  # inside an overlong line: drop bytes up to the next newline
        self._gst: _Gst | None = None
        self._rmc: _Rmc | None = None
        self._date: dt.date | None = None
        self._date_tod = 0.0
        self._last_tod: float | None = None  # epoch that already produced a fix
        self._alt_source_seen = False  # a GGA/GNS position arrived: RMC no longer makes fixes
        self._rmc_epochs_alone = 0

    def feed(self, data: bytes, now: float, max_lines: int | None = None) -> list[GpsFix]:
        """Bytes from a stream (any chunking) -> fixes completed by them, stamped `now` - latency; at most
        `max_lines` complete lines are parsed (the newest), the older ones are counted as overrun."""
        lines = data.split(b"\n")
        rest = lines.pop()
        if lines:
            if self._discarding:
                # the tail of an overlong line
                self._discarding = False
                self._buf.clear()
                lines[0] = b""
            elif self._buf:
                self._buf += lines[0]
                lines[0] = bytes(self._buf)
                self._buf.clear()
        if rest and not self._discarding:
            self._buf += rest
            if len(self._buf) > self.config.max_line_bytes:
                self.counters.lines += 1
                self.counters.rejected[NmeaReject.OVERLONG] += 1
                self._buf.clear()
                self._discarding = True
        return self._parse_lines(lines, now, max_lines)

    def feed_datagram(self, data: bytes, now: float, max_lines: int | None = None) -> list[GpsFix]:
        """One UDP datagram (one or more sentences; the last need not end with a newline); at most
        `max_lines` of its lines are parsed (the newest), the older ones are counted as overrun."""
        return self._parse_lines(data.split(b"\n"), now, max_lines)

    def _parse_lines(self, lines: list[bytes], now: float, max_lines: int | None) -> list[GpsFix]:
        if max_lines is not None:
            lines = [ln for ln in lines if ln.strip()]
            skip = len(lines) - max(0, max_lines)
            if skip > 0:
                # The newest lines are the ones worth the work: a backlog of old epochs is stale anyway.
                self.counters.overrun += skip
                lines = lines[skip:]
        out: list[GpsFix] = []
        for line in lines:
            fix = self.feed_line(line, now)
            if fix is not None:
                out.append(fix)
        return out

    def feed_line(self, raw: bytes, now: float) -> GpsFix | None:
        """One line without its newline -> a fix if it completed one; never raises."""
        line = raw.strip()
        if not line:
            return None
        c = self.counters
        c.lines += 1
        if line.startswith(b"#"):
            c.comments += 1
            return None
        if len(line) > self.config.max_line_bytes:
            c.rejected[NmeaReject.OVERLONG] += 1
            return None
        if not line.startswith(b"$"):
            c.rejected[NmeaReject.NO_START] += 1
            return None
        star = line.rfind(b"*")
        if star < 0 or len(line) - star != 3:
            c.rejected[NmeaReject.NO_CHECKSUM] += 1
            return None
        body = line[1:star]
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            c.rejected[NmeaReject.NOT_ASCII] += 1
            return None
        if text[star + 1 :].upper() != checksum(body):
            c.rejected[NmeaReject.BAD_CHECKSUM] += 1
            return None
        address = text[1 : text.find(",", 1)] if "," in text else text[1:star]
        if len(address) < 3 or not address.isalnum():
            c.rejected[NmeaReject.BAD_ADDRESS] += 1
            return None
        kind = address if address.startswith("P") else address[-3:]
        if kind not in _USED or len(address) != 5:
            # bounded: a stream of checksummed nonsense must not grow the counter without limit
            c.ignored[kind if kind in c.ignored or len(c.ignored) < 64 else "other"] += 1
            return None
        bad = _check_fields(kind, text[1:star].split(","))
        if bad is not None:
            c.rejected[bad] += 1
            return None
        try:
            # The checksum is already verified above; pynmeagps only has to split and convert fields.
            msg = NMEAReader.parse(line, validate=VALNONE)
        except Exception:  # pynmeagps raises assorted exception types on malformed fields
            c.rejected[NmeaReject.PARSE_ERROR] += 1
            return None
        if msg is None:
            c.rejected[NmeaReject.PARSE_ERROR] += 1
            return None
        try:
            return self._handle(kind, msg, now)
        except _OutOfRange:
            c.rejected[NmeaReject.OUT_OF_RANGE] += 1
            return None
        except (TypeError, ValueError, AttributeError, OverflowError):
            c.rejected[NmeaReject.PARSE_ERROR] += 1
            return None

    # --- sentences -------------------------------------------------------------------------------------

    def _handle(self, kind: str, msg: object, now: float) -> GpsFix | None:
        tod = _tod(getattr(msg, "time", None))
        if kind == "GST":
            self._on_gst(msg, tod)
            return None
        if kind == "RMC":
            return self._on_rmc(msg, tod, now)
        lat, lon = _f(getattr(msg, "lat", None)), _f(getattr(msg, "lon", None))
        if kind == "GGA":
            quality = getattr(msg, "quality", 0)
            ok = quality in _GGA_FIX or (self.config.accept_estimated and quality == 6)
        else:  # GNS: one mode letter per constellation
            mode = str(getattr(msg, "posMode", ""))
            ok = any(m in _MODE_FIX or (self.config.accept_estimated and m == "E") for m in mode)
        if not ok or lat is None or lon is None or tod is None:
            self.counters.no_fix += 1
            return None
        if not valid_position(lat, lon):
            self._bad_position(lat, lon)
            return None
        self._alt_source_seen = True
        self._rmc_epochs_alone = 0
        alt = _f(getattr(msg, "alt", None))
        sep = _f(getattr(msg, "sep", None)) or 0.0
        h = alt + sep if alt is not None else math.nan
        if alt is not None:
            _bounded(h, *ALT_RANGE_M)
        hdop = _bounded(_f(getattr(msg, "HDOP", None)), 0.0, MAX_HDOP)
        return self._emit(lat, lon, h, hdop, tod, now)

    def _bad_position(self, lat: float, lon: float) -> None:
        # (0, 0) with a "valid" flag is what some receivers print before their first fix.
        if lat == 0.0 and lon == 0.0:
            self.counters.no_fix += 1
        else:
            self.counters.rejected[NmeaReject.OUT_OF_RANGE] += 1

    def _on_gst(self, msg: object, tod: float | None) -> None:
        s_lat, s_lon = _f(getattr(msg, "stdLat", None)), _f(getattr(msg, "stdLong", None))
        if tod is None or s_lat is None or s_lon is None or s_lat <= 0.0 or s_lon <= 0.0:
            self.counters.no_fix += 1
            return
        sigmas = [_f(getattr(msg, k, None)) for k in ("stdAlt", "stdMajor", "stdMinor")]
        for v in (s_lat, s_lon, *sigmas):
            _bounded(v, -MAX_SIGMA_M, MAX_SIGMA_M)
        cov = cov_from_gst(
            s_lat,
            s_lon,
            sigmas[0],
            sigmas[1],
            sigmas[2],
            _bounded(_f(getattr(msg, "orient", None)), -360.0, 360.0),
            self.config.gps,
        )
        self._gst = _Gst(tod, cov)

    def _on_rmc(self, msg: object, tod: float | None, now: float) -> GpsFix | None:
        date = getattr(msg, "date", None)
        if isinstance(date, dt.date) and tod is not None:
            self._date, self._date_tod = date, tod
        status = getattr(msg, "status", "")
        mode = str(getattr(msg, "posMode", "") or "")
        lat, lon = _f(getattr(msg, "lat", None)), _f(getattr(msg, "lon", None))
        mode_ok = mode == "" or mode in _MODE_FIX or (self.config.accept_estimated and mode == "E")
        if status != "A" or not mode_ok or lat is None or lon is None or tod is None:
            self.counters.no_fix += 1
            return None
        if not valid_position(lat, lon):
            self._bad_position(lat, lon)
            return None
        spd = _bounded(_f(getattr(msg, "spd", None)), 0.0, MAX_SPEED_KN)
        cog = _bounded(_f(getattr(msg, "cog", None)), 0.0, 360.0)
        self._rmc = _Rmc(tod, spd * KNOTS_TO_MPS if spd is not None else math.nan, cog if cog is not None else math.nan)
        if self._alt_source_seen:
            return None
        # Only a receiver that sends RMC and no GGA/GNS gets RMC fixes (without altitude); waiting for a
        # second epoch keeps an RMC that merely precedes its GGA from making a fix without altitude.
        self._rmc_epochs_alone += 1
        if self._rmc_epochs_alone < 2:
            return None
        return self._emit(lat, lon, math.nan, None, tod, now)

    def _emit(self, lat: float, lon: float, h: float, hdop: float | None, tod: float, now: float) -> GpsFix | None:
        c = self.counters
        if self._last_tod is not None and abs(_tod_diff(tod, self._last_tod)) < 1e-3:
            c.merged += 1
            return None
        self._last_tod = tod
        cfg = self.config
        if self._gst is not None and abs(_tod_diff(tod, self._gst.tod)) <= cfg.gst_max_age_s:
            cov = self._gst.cov
        elif hdop is not None and hdop > 0.0:
            cov = cov_from_hdop(hdop, cfg.gps)
        else:
            s = cfg.gps.fallback_sigma_m
            cov = (s * s, 0.0, 0.0, 0.0, s * s, 0.0, 0.0, 0.0, (cfg.gps.vertical_sigma_factor * s) ** 2)
        acc = accuracy_from_cov(cov)
        if not math.isfinite(acc):
            raise _OutOfRange
        if acc > cfg.gps.max_accuracy_m:
            c.no_fix += 1
            return None
        speed = course = math.nan
        rmc = self._rmc
        if rmc is not None and 0.0 <= _tod_diff(tod, rmc.tod) <= 1.5:
            speed, course = rmc.speed_mps, rmc.course_deg
        c.fixes += 1
        return GpsFix(
            t=now - cfg.latency_s,
            lat_deg=lat,
            lon_deg=lon,
            alt_m=h,
            accuracy_m=acc,
            cov_enu_m2=cov,
            source=cfg.source,
            utc_s=self._utc(tod),
            speed_mps=speed,
            bearing_deg=course,
        )

    def _utc(self, tod: float) -> float:
        if self._date is None:
            return math.nan
        day = dt.datetime(self._date.year, self._date.month, self._date.day, tzinfo=dt.UTC).timestamp()
        # The date came with an RMC of a nearby epoch; across midnight the fix is on the neighbouring day.
        d = tod - self._date_tod
        if d < -_DAY_S / 2:
            day += _DAY_S
        elif d > _DAY_S / 2:
            day -= _DAY_S
        return day + tod
