"""The simulated world: a flat ENU plane with obstacles, a geographic datum and vectorised geometry queries.

The world frame is a local tangent plane at the datum: x east, y north (metres), yaw counter-clockwise from east.
Obstacles are rectangles (centre, size, yaw), circles and polygons; for queries rectangles and polygons become
line segments and circles stay circles, so every query is a handful of numpy array operations.
"""

from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyproj

WORLDS_DIR = Path(__file__).parent / "worlds"
DEFAULT_WORLD = WORLDS_DIR / "parking_lot.toml"


@dataclass(frozen=True, slots=True)
class Datum:
    """Geographic anchor of the world origin; declination = magnetic north east of true north (+east)."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0  # ellipsoidal (WGS84), as phone GPS reports it
    declination_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose in the world frame (m, m, rad)."""

    x_m: float
    y_m: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class Rect:
    """A rectangle obstacle (a parked car): centre, length along its yaw axis, width across it."""

    x_m: float
    y_m: float
    length_m: float
    width_m: float
    yaw_rad: float = 0.0
    name: str = ""

    def corners(self) -> np.ndarray:
        """Corner points (4, 2) in metres, counter-clockwise."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        hl, hw = self.length_m / 2.0, self.width_m / 2.0
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        rot = np.array([[c, -s], [s, c]])
        corners: np.ndarray = local @ rot.T + np.array([self.x_m, self.y_m])
        return corners


@dataclass(frozen=True, slots=True)
class Circle:
    """A circular obstacle (a light pole)."""

    x_m: float
    y_m: float
    radius_m: float
    name: str = ""


@dataclass(frozen=True, slots=True)
class Polygon:
    """A simple polygon obstacle (a kerbed island), vertices in order."""

    points_m: tuple[tuple[float, float], ...]
    name: str = ""


def _cross(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    out: np.ndarray = ax * by - ay * bx
    return out


class World:
    """Obstacles and datum, with ray casting, cone (sonar beam) queries and clearance for collisions."""

    def __init__(
        self,
        *,
        name: str,
        datum: Datum,
        bounds_m: tuple[float, float, float, float],
        start: Pose2D,
        rects: tuple[Rect, ...] = (),
        circles: tuple[Circle, ...] = (),
        polygons: tuple[Polygon, ...] = (),
    ) -> None:
        self.name = name
        self.datum = datum
        self.bounds_m = bounds_m  # min_x, min_y, max_x, max_y: the lot; not a wall
        self.start = start
        self.rects = rects
        self.circles = circles
        self.polygons = polygons
        rings = [r.corners() for r in rects] + [np.asarray(p.points_m, dtype=float) for p in polygons]
        for ring in rings:
            if ring.ndim != 2 or ring.shape[0] < 3 or ring.shape[1] != 2:
                raise ValueError("a polygon needs at least 3 (x, y) points")
        self._rings = rings
        if rings:
            a = np.concatenate(rings)
            b = np.concatenate([np.roll(r, -1, axis=0) for r in rings])
        else:
            a = b = np.zeros((0, 2))
        # Segments as start points and direction vectors, split in x/y arrays for cheap broadcasting.
        self._ax, self._ay = a[:, 0].copy(), a[:, 1].copy()
        self._dx, self._dy = (b - a)[:, 0].copy(), (b - a)[:, 1].copy()
        self._len2 = self._dx**2 + self._dy**2
        self._cx = np.array([c.x_m for c in circles], dtype=float)
        self._cy = np.array([c.y_m for c in circles], dtype=float)
        self._cr = np.array([c.radius_m for c in circles], dtype=float)
        # Half the length of each segment (and circle radii): for broad-phase culling around a point.
        self._seg_mx, self._seg_my = self._ax + self._dx / 2, self._ay + self._dy / 2
        self._seg_half = np.sqrt(self._len2) / 2
        # An azimuthal-equidistant plane at the datum, as an explicit PROJ pipeline: building it needs no
        # CRS database lookups (0.1 ms instead of ~15 ms holding the GIL).
        self._geo = pyproj.Transformer.from_pipeline(
            "+proj=pipeline"
            f" +step +inv +proj=aeqd +lat_0={datum.lat_deg!r} +lon_0={datum.lon_deg!r} +ellps=WGS84"
            " +step +proj=unitconvert +xy_in=rad +xy_out=deg"
        )

    def with_datum(self, datum: Datum) -> World:
        """The same obstacles anchored at another datum (e.g. the one in the daemon's config)."""
        return World(
            name=self.name,
            datum=datum,
            bounds_m=self.bounds_m,
            start=self.start,
            rects=self.rects,
            circles=self.circles,
            polygons=self.polygons,
        )

    @property
    def segment_count(self) -> int:
        """Number of wall segments (rectangle and polygon edges)."""
        return int(self._ax.size)

    # --- geodesy -----------------------------------------------------------------------------------------

    def to_geodetic(self, x_m: float, y_m: float) -> tuple[float, float]:
        """World (east, north) metres to (lat_deg, lon_deg) through an azimuthal-equidistant tangent plane."""
        lon, lat = self._geo.transform(x_m, y_m)
        return float(lat), float(lon)

    def from_geodetic(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(lat_deg, lon_deg) to world (east, north) metres."""
        x, y = self._geo.transform(lon_deg, lat_deg, direction=pyproj.enums.TransformDirection.INVERSE)
        return float(x), float(y)

    # --- queries -----------------------------------------------------------------------------------------

    def cast_rays(self, x_m: float, y_m: float, angles_rad: np.ndarray, max_range_m: float) -> np.ndarray:
        """Distance (m) along each world-frame ray angle to the first obstacle; inf beyond max_range_m."""
        ang = np.asarray(angles_rad, dtype=float).reshape(-1, 1)
        ux, uy = np.cos(ang), np.sin(ang)
        best = np.full(ang.shape[0], np.inf)
        seg = self._near_segments(x_m, y_m, max_range_m)
        if seg.size:
            px, py = self._ax[seg] - x_m, self._ay[seg] - y_m
            dx, dy = self._dx[seg], self._dy[seg]
            den = _cross(ux, uy, dx, dy)  # (K, M)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = _cross(px, py, dx, dy) / den
                s = _cross(px, py, ux, uy) / den
            hit = (np.abs(den) > 1e-12) & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
            best = np.minimum(best, np.where(hit, t, np.inf).min(axis=1))
        if self._cr.size:
            ox, oy = self._cx - x_m, self._cy - y_m
            b = ux * ox + uy * oy
            disc = b * b - (ox * ox + oy * oy - self._cr**2)
            with np.errstate(invalid="ignore"):
                t = b - np.sqrt(disc)
            hit = (disc >= 0.0) & (b + np.sqrt(np.maximum(disc, 0.0)) >= 0.0)
            best = np.minimum(best, np.where(hit, np.maximum(t, 0.0), np.inf).min(axis=1))
        ranges: np.ndarray = np.where(best <= max_range_m, best, np.inf)
        return ranges

    def nearest_in_cone(
        self, x_m: float, y_m: float, bearing_rad: float, half_angle_rad: float, max_range_m: float
    ) -> float:
        """Distance (m) to the nearest obstacle point inside a cone (a sonar beam); inf if none within range.

        Exact, not sampled: the nearest point of a segment inside a sector is its closest point to the apex
        (when that lies inside), an endpoint inside the sector, or where an edge of the cone crosses it.
        """
        c_b, s_b = math.cos(bearing_rad), math.sin(bearing_rad)
        cos_half = math.cos(half_angle_rad)
        best = math.inf
        seg = self._near_segments(x_m, y_m, max_range_m)
        if seg.size:
            px, py = self._ax[seg] - x_m, self._ay[seg] - y_m
            dx, dy = self._dx[seg], self._dy[seg]
            len2 = self._len2[seg]
            # Candidate points on each segment, as parameters s in [0, 1]: ends, closest point, cone edges.
            s_foot = np.clip(-(px * dx + py * dy) / len2, 0.0, 1.0)
            cands = [np.zeros_like(px), np.ones_like(px), s_foot]
            for edge in (bearing_rad - half_angle_rad, bearing_rad + half_angle_rad):
                ux, uy = math.cos(edge), math.sin(edge)
                den = ux * dy - uy * dx
                with np.errstate(divide="ignore", invalid="ignore"):
                    s_edge = (px * uy - py * ux) / den
                cands.append(np.where(np.abs(den) > 1e-12, s_edge, np.nan))
            s_all = np.stack(cands)  # (5, M)
            qx, qy = px + s_all * dx, py + s_all * dy
            dist = np.hypot(qx, qy)
            with np.errstate(invalid="ignore", divide="ignore"):
                inside = (s_all >= -1e-9) & (s_all <= 1 + 1e-9) & ((qx * c_b + qy * s_b) >= cos_half * dist - 1e-9)
            dist = np.where(inside, dist, np.inf)
            best = min(best, float(dist.min()))
        if self._cr.size:
            ox, oy = self._cx - x_m, self._cy - y_m
            dc = np.hypot(ox, oy)
            in_cone = (ox * c_b + oy * s_b) >= cos_half * dc
            cand = np.where(in_cone, np.maximum(dc - self._cr, 0.0), np.inf)
            best = min(best, float(cand.min()))
            # A pole off the axis can still be clipped by an edge of the cone.
            edges = np.array([bearing_rad - half_angle_rad, bearing_rad + half_angle_rad])
            ux, uy = np.cos(edges).reshape(-1, 1), np.sin(edges).reshape(-1, 1)
            b = ux * ox + uy * oy
            disc = b * b - (ox * ox + oy * oy - self._cr**2)
            t = b - np.sqrt(np.maximum(disc, 0.0))
            best = min(best, float(np.where((disc >= 0.0) & (t >= 0.0), t, np.inf).min()))
        return best if best <= max_range_m else math.inf

    def clearance_m(self, x_m: float, y_m: float) -> float:
        """Distance (m) from a point to the nearest obstacle surface (0 inside an obstacle)."""
        best = math.inf
        if self._ax.size:
            px, py = x_m - self._ax, y_m - self._ay
            s = np.clip((px * self._dx + py * self._dy) / self._len2, 0.0, 1.0)
            best = float(np.hypot(px - s * self._dx, py - s * self._dy).min())
        if self._cr.size:
            best = min(best, float((np.hypot(x_m - self._cx, y_m - self._cy) - self._cr).min()))
        if self.inside_obstacle(x_m, y_m):
            return 0.0
        return max(best, 0.0)

    def inside_obstacle(self, x_m: float, y_m: float) -> bool:
        """True if the point lies inside any obstacle."""
        if self._cr.size and bool(np.any(np.hypot(x_m - self._cx, y_m - self._cy) < self._cr)):
            return True
        for ring in self._rings:  # even-odd rule; called rarely (start pose checks)
            xs, ys = ring[:, 0], ring[:, 1]
            xs2, ys2 = np.roll(xs, -1), np.roll(ys, -1)
            crosses = (ys > y_m) != (ys2 > y_m)
            with np.errstate(divide="ignore", invalid="ignore"):
                xi = xs + (y_m - ys) * (xs2 - xs) / (ys2 - ys)
            if int(np.count_nonzero(crosses & (x_m < xi))) % 2 == 1:
                return True
        return False

    def inside_bounds(self, x_m: float, y_m: float) -> bool:
        """True if the point lies inside the lot's bounds."""
        x0, y0, x1, y1 = self.bounds_m
        return x0 <= x_m <= x1 and y0 <= y_m <= y1

    def _near_segments(self, x_m: float, y_m: float, radius_m: float) -> np.ndarray:
        # Broad phase: a segment can only be within radius if its midpoint is within radius + half length.
        d2 = (self._seg_mx - x_m) ** 2 + (self._seg_my - y_m) ** 2
        return np.flatnonzero(d2 <= (radius_m + self._seg_half) ** 2)


# --- loading -----------------------------------------------------------------------------------------------


def _num(d: dict[str, Any], key: str, default: float | None = None) -> float:
    if key not in d:
        if default is None:
            raise ValueError(f"world file: missing key {key!r}")
        return default
    value = d[key]
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ValueError(f"world file: {key!r} must be a number, got {value!r}")
    return float(value)


def world_from_dict(d: dict[str, Any]) -> World:
    """Build a World from the parsed world-file mapping (see worlds/parking_lot.toml for the keys)."""
    datum_d = d.get("datum", {})
    datum = Datum(
        lat_deg=_num(datum_d, "lat_deg"),
        lon_deg=_num(datum_d, "lon_deg"),
        alt_m=_num(datum_d, "alt_m", 0.0),
        declination_rad=math.radians(_num(datum_d, "declination_deg", 0.0)),
    )
    b = d.get("bounds", {})
    bounds = (_num(b, "min_x_m"), _num(b, "min_y_m"), _num(b, "max_x_m"), _num(b, "max_y_m"))
    s = d.get("start", {})
    start = Pose2D(_num(s, "x_m", 0.0), _num(s, "y_m", 0.0), math.radians(_num(s, "yaw_deg", 0.0)))
    rects = tuple(
        Rect(
            _num(r, "x_m"),
            _num(r, "y_m"),
            _num(r, "length_m"),
            _num(r, "width_m"),
            math.radians(_num(r, "yaw_deg", 0.0)),
            str(r.get("name", "")),
        )
        for r in d.get("rect", [])
    )
    circles = tuple(
        Circle(_num(c, "x_m"), _num(c, "y_m"), _num(c, "radius_m"), str(c.get("name", "")))
        for c in d.get("circle", [])
    )
    polygons = tuple(
        Polygon(tuple((float(p[0]), float(p[1])) for p in poly["points_m"]), str(poly.get("name", "")))
        for poly in d.get("polygon", [])
    )
    world = World(
        name=str(d.get("name", "world")),
        datum=datum,
        bounds_m=bounds,
        start=start,
        rects=rects,
        circles=circles,
        polygons=polygons,
    )
    if world.inside_obstacle(start.x_m, start.y_m):
        raise ValueError("world file: the start pose lies inside an obstacle")
    return world


def load_world(path: str | Path = DEFAULT_WORLD) -> World:
    """Load a world from a TOML file (default: the parking lot); cached, worlds are not modified after loading."""
    p = Path(path).resolve()
    return _load_cached(str(p), p.stat().st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _load_cached(path: str, _mtime_ns: int) -> World:
    # Parsing and building the segment arrays is worth doing once per process, not per SimRover.
    with open(path, "rb") as f:
        return world_from_dict(tomllib.load(f))
