"""WGS84 latitude/longitude <-> UTM and <-> a local tangent plane (ENU), in plain Python (no pyproj).

UTM is the transverse Mercator projection by Krueger's series to sixth order in the third flattening n, as
Karney gives it ("Transverse Mercator with an accuracy of a few nanometers", J. Geodesy 85, 2011, eqs. 7-11,
15-21, 35-36): within a UTM zone it agrees with the exact projection to a few nanometres, as does PROJ's
(Poder/Engsager) algorithm behind pyproj's EPSG:326xx/327xx. The local tangent plane is PROJ's `cart` +
`topocentric` pipeline: geodetic -> Earth-centred Earth-fixed -> east/north/up at an origin.
"""

from __future__ import annotations

import math
from typing import Protocol

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
_E = math.sqrt(_E2)
_N = WGS84_F / (2.0 - WGS84_F)  # third flattening

UTM_K0 = 0.9996
UTM_FALSE_EASTING_M = 500_000.0
UTM_FALSE_NORTHING_SOUTH_M = 10_000_000.0


def _krueger() -> tuple[float, tuple[float, ...], tuple[float, ...]]:
    """Rectifying radius A (m) and the series coefficients alpha_1..6 (forward), beta_1..6 (inverse)."""
    n = _N
    n2, n3, n4, n5, n6 = n**2, n**3, n**4, n**5, n**6
    radius = WGS84_A_M / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0 + n6 / 256.0)
    alpha = (
        n / 2 - 2 * n2 / 3 + 5 * n3 / 16 + 41 * n4 / 180 - 127 * n5 / 288 + 7891 * n6 / 37800,
        13 * n2 / 48 - 3 * n3 / 5 + 557 * n4 / 1440 + 281 * n5 / 630 - 1983433 * n6 / 1935360,
        61 * n3 / 240 - 103 * n4 / 140 + 15061 * n5 / 26880 + 167603 * n6 / 181440,
        49561 * n4 / 161280 - 179 * n5 / 168 + 6601661 * n6 / 7257600,
        34729 * n5 / 80640 - 3418889 * n6 / 1995840,
        212378941 * n6 / 319334400,
    )
    beta = (
        n / 2 - 2 * n2 / 3 + 37 * n3 / 96 - n4 / 360 - 81 * n5 / 512 + 96199 * n6 / 604800,
        n2 / 48 + n3 / 15 - 437 * n4 / 1440 + 46 * n5 / 105 - 1118711 * n6 / 3870720,
        17 * n3 / 480 - 37 * n4 / 840 - 209 * n5 / 4480 + 5569 * n6 / 90720,
        4397 * n4 / 161280 - 11 * n5 / 504 - 830251 * n6 / 7257600,
        4583 * n5 / 161280 - 108847 * n6 / 3991680,
        20648693 * n6 / 638668800,
    )
    return radius, alpha, beta


_A_RECT, _ALPHA, _BETA = _krueger()


def _conformal_tau(tau: float) -> float:
    """tau' = tan(conformal latitude) of tau = tan(geodetic latitude) (Karney eq. 7-9)."""
    sigma = math.sinh(_E * math.atanh(_E * tau / math.hypot(1.0, tau)))
    return tau * math.hypot(1.0, sigma) - sigma * math.hypot(1.0, tau)


def _geodetic_tau(tau_prime: float) -> float:
    """Inverse of _conformal_tau by Newton's method (Karney eq. 19-21); converges in 2-3 steps."""
    tau = tau_prime
    for _ in range(8):
        tp = _conformal_tau(tau)
        # d tau' / d tau = (1 - e^2) sqrt(1 + tau'^2) sqrt(1 + tau^2) / (1 + (1 - e^2) tau^2)
        step = (tau_prime - tp) / math.hypot(1.0, tp) * (1.0 + (1.0 - _E2) * tau * tau) / (
            (1.0 - _E2) * math.hypot(1.0, tau))
        tau += step
        if abs(step) <= 1e-15 * max(1.0, abs(tau)):
            break
    return tau


def tm_forward(lat_deg: float, dlon_deg: float) -> tuple[float, float]:
    """Transverse Mercator (scale 1 on the central meridian): (x, y) m of a point dlon_deg from it."""
    phi, lam = math.radians(lat_deg), math.radians(dlon_deg)
    tp = _conformal_tau(math.tan(phi)) if abs(lat_deg) < 90.0 else math.copysign(math.inf, lat_deg)
    cos_lam = math.cos(lam)
    xi_p = math.atan2(tp, cos_lam)
    eta_p = math.asinh(math.sin(lam) / math.hypot(tp, cos_lam))
    xi, eta = xi_p, eta_p
    for j, a in enumerate(_ALPHA, start=1):
        # xi = xi' + sum alpha_j sin(2j xi') cosh(2j eta');  eta = eta' + sum alpha_j cos(2j xi') sinh(2j eta')
        xi += a * math.sin(2 * j * xi_p) * math.cosh(2 * j * eta_p)
        eta += a * math.cos(2 * j * xi_p) * math.sinh(2 * j * eta_p)
    return _A_RECT * eta, _A_RECT * xi


def tm_inverse(x_m: float, y_m: float) -> tuple[float, float]:
    """Inverse of tm_forward: (lat_deg, dlon_deg) of a point (x, y) m."""
    xi, eta = y_m / _A_RECT, x_m / _A_RECT
    xi_p, eta_p = xi, eta
    for j, b in enumerate(_BETA, start=1):
        # xi' = xi - sum beta_j sin(2j xi) cosh(2j eta);  eta' = eta - sum beta_j cos(2j xi) sinh(2j eta)
        xi_p -= b * math.sin(2 * j * xi) * math.cosh(2 * j * eta)
        eta_p -= b * math.cos(2 * j * xi) * math.sinh(2 * j * eta)
    sinh_eta, cos_xi = math.sinh(eta_p), math.cos(xi_p)
    tau_p = math.sin(xi_p) / math.hypot(sinh_eta, cos_xi)
    lam = math.atan2(sinh_eta, cos_xi)
    return math.degrees(math.atan(_geodetic_tau(tau_p))), math.degrees(lam)


class Projection(Protocol):
    """Geodetic (deg, deg, m) <-> projected east/north/up (m)."""

    def to_local(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """(east, north, up) m of a geodetic point."""
        ...

    def to_geodetic(self, e_m: float, n_m: float, u_m: float) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) of a projected point."""
        ...


class Utm:
    """One UTM zone (WGS84, EPSG:326zz north / 327zz south); the altitude passes through unchanged."""

    def __init__(self, zone: int, north: bool) -> None:
        """Zone 1..60 and hemisphere (north: no false northing)."""
        if not 1 <= zone <= 60:
            raise ValueError(f"UTM zone must be 1..60, got {zone}")
        self.zone, self.north = zone, north
        self.central_meridian_deg = 6.0 * zone - 183.0
        self._false_northing_m = 0.0 if north else UTM_FALSE_NORTHING_SOUTH_M

    def to_local(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """(easting, northing, alt) m."""
        x, y = tm_forward(lat_deg, math.remainder(lon_deg - self.central_meridian_deg, 360.0))
        return UTM_FALSE_EASTING_M + UTM_K0 * x, self._false_northing_m + UTM_K0 * y, alt_m

    def to_geodetic(self, e_m: float, n_m: float, u_m: float) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) of an easting/northing (m)."""
        lat, dlon = tm_inverse((e_m - UTM_FALSE_EASTING_M) / UTM_K0, (n_m - self._false_northing_m) / UTM_K0)
        return lat, math.remainder(dlon + self.central_meridian_deg, 360.0), u_m


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """Earth-centred Earth-fixed (x, y, z) m of a WGS84 point."""
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(phi), math.cos(phi)
    n = WGS84_A_M / math.sqrt(1.0 - _E2 * s * s)  # prime vertical radius of curvature
    return (n + alt_m) * c * math.cos(lam), (n + alt_m) * c * math.sin(lam), (n * (1.0 - _E2) + alt_m) * s


def ecef_to_geodetic(x_m: float, y_m: float, z_m: float) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) of an ECEF point, by fixed-point iteration on the latitude (rate e^2/~150)."""
    p = math.hypot(x_m, y_m)
    phi = math.atan2(z_m, p * (1.0 - _E2))
    for _ in range(12):
        s = math.sin(phi)
        n = WGS84_A_M / math.sqrt(1.0 - _E2 * s * s)
        new = math.atan2(z_m + _E2 * n * s, p)
        if abs(new - phi) < 1e-15:
            phi = new
            break
        phi = new
    s, c = math.sin(phi), math.cos(phi)
    # the height along the normal, well conditioned at every latitude (no division by cos phi)
    alt = p * c + z_m * s - WGS84_A_M * math.sqrt(1.0 - _E2 * s * s)
    return math.degrees(phi), math.degrees(math.atan2(y_m, x_m)), alt


class LocalTangentPlane:
    """East/north/up (m) on the plane tangent to the WGS84 ellipsoid at an origin (PROJ's topocentric)."""

    def __init__(self, lat0_deg: float, lon0_deg: float, h0_m: float) -> None:
        """Origin of the plane (deg, deg, m above the ellipsoid)."""
        self._origin = geodetic_to_ecef(lat0_deg, lon0_deg, h0_m)
        phi, lam = math.radians(lat0_deg), math.radians(lon0_deg)
        self._sp, self._cp = math.sin(phi), math.cos(phi)
        self._sl, self._cl = math.sin(lam), math.cos(lam)

    def to_local(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """(east, north, up) m of a geodetic point."""
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
        dx, dy, dz = x - self._origin[0], y - self._origin[1], z - self._origin[2]
        sp, cp, sl, cl = self._sp, self._cp, self._sl, self._cl
        return (-sl * dx + cl * dy,
                -sp * cl * dx - sp * sl * dy + cp * dz,
                cp * cl * dx + cp * sl * dy + sp * dz)

    def to_geodetic(self, e_m: float, n_m: float, u_m: float) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) of a point on the plane's axes (m)."""
        sp, cp, sl, cl = self._sp, self._cp, self._sl, self._cl
        # the transpose of to_local's rotation, then back to the geocentre
        x = -sl * e_m - sp * cl * n_m + cp * cl * u_m + self._origin[0]
        y = cl * e_m - sp * sl * n_m + cp * sl * u_m + self._origin[1]
        z = cp * n_m + sp * u_m + self._origin[2]
        return ecef_to_geodetic(x, y, z)
