"""GPS lat/lon/alt <-> the EKF's map frame (robot_localization's navsat_transform, as pure maths).

The map frame is fixed by a datum: either the first good fix together with the robot's pose in the map frame
and its IMU heading at that moment, or a configured (lat, lon, yaw) (navsat_transform's wait_for_datum +
datum). Positions go through core/geodesy.py to UTM (navsat_transform's default) or to a local tangent plane
(ENU) at the datum. The IMU heading is taken as ENU yaw (0 = east, CCW positive) and corrected by the magnetic
declination and a yaw offset, as navsat_transform does: heading = imu_yaw + declination + yaw_offset.

An altitude may be unknown (NaN: a phone sends 0.0 when Android has none, and the codec makes that NaN). A
datum fix without one leaves the datum's altitude unknown until the first fix that has one sets it
(`set_datum_altitude`); until then, and for every fix without an altitude, the map z is NaN (not measured).
A local tangent plane is then placed at the ellipsoid (h_0 = 0): its east and north scale by (R + h) / R, a
relative 1e-4 at 600 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from roverd.core.ekf import FloatArray
from roverd.core.geodesy import LocalTangentPlane, Projection, Utm
from roverd.core.measurement import Mounting, rpy_to_matrix


@dataclass(frozen=True)
class NavSatParams:
    """navsat_transform parameters (rad, m); antenna is the base_link -> GPS antenna transform."""

    magnetic_declination_rad: float = 0.0  # added to the IMU yaw (navsat's magnetic_declination_radians)
    yaw_offset_rad: float = 0.0
    zero_altitude: bool = False
    antenna: Mounting = Mounting()
    use_local_cartesian: bool = False  # False: UTM grid; True: local tangent plane at the datum
    datum: tuple[float, float, float] | None = None  # (lat_deg, lon_deg, yaw_rad), yaw as an IMU would give


def utm_zone(lat_deg: float, lon_deg: float) -> int:
    """UTM zone number of a point, with the Norway and Svalbard exceptions."""
    zone = int(math.floor((lon_deg + 180.0) / 6.0)) % 60 + 1
    if 56.0 <= lat_deg < 64.0 and 3.0 <= lon_deg < 12.0:
        return 32
    if 72.0 <= lat_deg < 84.0:
        for lo, hi, z in ((0.0, 9.0, 31), (9.0, 21.0, 33), (21.0, 33.0, 35), (33.0, 42.0, 37)):
            if lo <= lon_deg < hi:
                return z
    return zone


def _rz(theta_rad: float) -> FloatArray:
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class NavSat:
    """Holds the datum and converts fixes to map-frame base_link positions and map positions back to lat/lon."""

    def __init__(self, params: NavSatParams) -> None:
        self._p = params
        self._proj: Projection | None = None
        self._origin_enu = np.zeros(3)  # robot origin in projected coordinates at the datum (m)
        self._origin_map = np.zeros(3)  # robot position in the map frame at the datum (m)
        self._theta = 0.0  # rotation of the map frame from the projected (ENU) frame about z (rad)
        self._h_sub = 0.0  # altitude (m) the projection is given for a fix without one: the datum's, or 0
        if params.datum is not None:
            lat, lon, yaw = params.datum
            self.set_datum(lat, lon, yaw)

    @property
    def ready(self) -> bool:
        """True once a datum is set."""
        return self._proj is not None

    @property
    def map_rotation_rad(self) -> float:
        """Yaw of the map frame's x axis relative to east (rad)."""
        return -self._theta

    def _projection(self, lat_deg: float, lon_deg: float, alt_m: float) -> Projection:
        if self._p.use_local_cartesian:
            return LocalTangentPlane(lat_deg, lon_deg, alt_m)
        return Utm(utm_zone(lat_deg, lon_deg), north=lat_deg >= 0.0)

    def _forward(self, proj: Projection, lat_deg: float, lon_deg: float, alt_m: float) -> FloatArray:
        known = math.isfinite(alt_m)
        e, n, u = proj.to_local(lat_deg, lon_deg, alt_m if known else self._h_sub)
        return np.array([e, n, u if known else math.nan], dtype=np.float64)

    @property
    def altitude_known(self) -> bool:
        """True once the datum has an altitude (a measured one, or a configured datum's)."""
        return self._proj is not None and math.isfinite(float(self._origin_enu[2]))

    def set_datum(self, lat_deg: float, lon_deg: float, yaw_rad: float, alt_m: float = 0.0) -> None:
        """Configured datum: the map origin at (lat, lon), facing yaw_rad + declination + yaw offset (as rl)."""
        # navsat_transform's datum service: robot at the map origin with identity orientation, the datum's
        # yaw treated as an IMU reading (declination and yaw offset added), no antenna correction.
        self._h_sub = alt_m
        proj = self._projection(lat_deg, lon_deg, alt_m)
        heading = yaw_rad + self._p.magnetic_declination_rad + self._p.yaw_offset_rad
        self._set(proj, self._forward(proj, lat_deg, lon_deg, alt_m), np.zeros(3), 0.0, heading)

    def set_datum_from_fix(
        self,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        robot_position_map_m: ArrayLike,
        robot_yaw_map_rad: float,
        imu_yaw_rad: float,
    ) -> None:
        """Datum from the first good fix, the robot's map pose at that time and its IMU (ENU) yaw; a NaN
        altitude leaves the datum's altitude unknown (see `set_datum_altitude`)."""
        self._h_sub = alt_m if math.isfinite(alt_m) else 0.0
        proj = self._projection(lat_deg, lon_deg, self._h_sub)
        heading = imu_yaw_rad + self._p.magnetic_declination_rad + self._p.yaw_offset_rad
        gps = self._forward(proj, lat_deg, lon_deg, alt_m)
        # the fix is at the antenna: the robot origin is the antenna minus its offset turned by the heading
        origin = gps - _rz(heading) @ self._p.antenna.translation()
        self._set(proj, origin, np.asarray(robot_position_map_m, dtype=np.float64).reshape(3),
                  robot_yaw_map_rad, heading)

    def set_datum_altitude(self, lat_deg: float, lon_deg: float, alt_m: float, robot_z_map_m: float,
                           robot_rpy_map_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """The datum's altitude from the first fix that has one: that fix's base_link lands at robot_z_map_m."""
        proj = self._require()
        if not math.isfinite(alt_m):
            raise ValueError("set_datum_altitude needs a measured altitude")
        antenna_up = float((rpy_to_matrix(*robot_rpy_map_rad) @ self._p.antenna.translation())[2])
        up = float(self._forward(proj, lat_deg, lon_deg, alt_m)[2])
        # z_map = (up - origin_enu_z) + origin_map_z - antenna_up, rotation about z leaving z alone
        self._origin_enu = np.array([self._origin_enu[0], self._origin_enu[1], up - antenna_up])
        self._origin_map = np.array([self._origin_map[0], self._origin_map[1], robot_z_map_m])
        self._h_sub = alt_m  # fixes without an altitude are placed at this one (a plane's scale: see above)

    def _set(self, proj: Projection, origin_enu: FloatArray, origin_map: FloatArray, map_yaw: float,
             heading: float) -> None:
        self._proj = proj
        self._origin_enu = origin_enu
        self._origin_map = origin_map
        # T_map_enu = T_map_base * T_enu_base^-1 with yaw only (roll and pitch do not tilt the map)
        self._theta = map_yaw - heading

    def shift_map(self, delta_m: ArrayLike) -> None:
        """Move the datum so every fix lands delta_m (m, map frame) further: a refined datum, same rotation."""
        self._require()
        self._origin_map = self._origin_map + np.asarray(delta_m, dtype=np.float64).reshape(3)

    def _require(self) -> Projection:
        if self._proj is None:
            raise RuntimeError("NavSat has no datum yet")
        return self._proj

    def enu_to_map(self, enu_m: ArrayLike) -> FloatArray:
        """A projected (UTM or local ENU) point (m) in the map frame (m)."""
        self._require()
        p = np.asarray(enu_m, dtype=np.float64).reshape(3)
        d = p - self._origin_enu
        out = self._origin_map.copy()
        out[:2] += _rz(self._theta)[:2, :2] @ d[:2]  # by the 2x2 block: an unknown (NaN) height stays in z
        out[2] += d[2]
        return out

    def map_to_enu(self, map_m: ArrayLike) -> FloatArray:
        """A map-frame point (m) in projected (UTM or local ENU) coordinates (m)."""
        self._require()
        p = np.asarray(map_m, dtype=np.float64).reshape(3)
        d = p - self._origin_map
        out = self._origin_enu.copy()
        out[:2] += _rz(self._theta)[:2, :2].T @ d[:2]
        out[2] += d[2]
        return out

    def geodetic_to_map(
        self,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        robot_rpy_map_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> FloatArray:
        """The base_link position (m, map frame) for a fix, removing the antenna offset at the robot's attitude."""
        proj = self._require()
        antenna_map = self.enu_to_map(self._forward(proj, lat_deg, lon_deg, alt_m))
        base = antenna_map - rpy_to_matrix(*robot_rpy_map_rad) @ self._p.antenna.translation()
        if self._p.zero_altitude:
            base[2] = 0.0
        return base

    def map_to_geodetic(self, map_m: ArrayLike) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) of a map-frame point (e.g. the estimate, for map.lat / map.lon)."""
        proj = self._require()
        # map_to_enu written out on floats: this runs for every published global estimate (30 Hz), where
        # numpy's small-array overhead cost three times the projection itself
        x, y, z = (float(v) for v in map_m) if isinstance(map_m, tuple) else np.asarray(map_m).reshape(3).tolist()
        c, s = math.cos(self._theta), math.sin(self._theta)
        om, oe = self._origin_map.tolist(), self._origin_enu.tolist()
        dx, dy = x - om[0], y - om[1]
        e = c * dx + s * dy + oe[0]
        n = -s * dx + c * dy + oe[1]
        u = z - om[2] + oe[2]
        known = math.isfinite(u)
        # without an altitude the point is taken at the projection's own height: its lat/lon are still right
        lat, lon, alt = proj.to_geodetic(e, n, u if known else 0.0)
        return float(lat), float(lon), float(alt) if known else math.nan

    def covariance_to_map(self, enu_covariance: ArrayLike) -> FloatArray:
        """A fix's ENU position covariance (3x3, m^2, NavSatFix order) rotated into the map frame."""
        rot = _rz(self._theta)
        cov = np.asarray(enu_covariance, dtype=np.float64).reshape(3, 3)
        out: FloatArray = rot @ cov @ rot.T
        return out
