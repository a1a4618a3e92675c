"""Camera positions -> latitude/longitude on the WGS84 ellipsoid, exactly (no spherical shortcut).

The chain, for a trajectory whose frame-0 camera sits at a known ``origin`` looking along a known
compass ``heading``:

1. camera frame (x right, y down, z forward) -> local east/north/up: the forward axis points along
   the heading (degrees clockwise from north), right is 90 degrees clockwise of it, and up is -y;
2. east/north/up at the origin -> Earth-centred Earth-fixed (ECEF): an exact rotation and offset;
3. ECEF -> geodetic latitude, longitude and ellipsoidal height: Heikkinen's closed form, exact up
   to floating point (micrometres), so the result stays far inside 1 cm over tens of kilometres.

The origin's height is taken as 0 m on the ellipsoid; heights that come out are relative to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

# WGS84 defining constants and the derived ones the conversions use.
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  # second eccentricity squared


def geodetic_to_ecef(lat_deg, lon_deg, height_m=0.0) -> np.ndarray:
    """Latitude and longitude (degrees) and ellipsoidal height (m) -> (..., 3) ECEF metres."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    height = np.asarray(height_m, dtype=np.float64)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)  # prime vertical radius of curvature
    return np.stack(
        [
            (n + height) * np.cos(lat) * np.cos(lon),
            (n + height) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - WGS84_E2) + height) * np.sin(lat),
        ],
        axis=-1,
    )


def ecef_to_geodetic(ecef_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 3) ECEF metres -> (latitude deg, longitude deg, ellipsoidal height m), Heikkinen's closed form."""
    xyz = np.asarray(ecef_xyz, dtype=np.float64)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    a2, b2 = WGS84_A**2, WGS84_B**2
    p = np.hypot(x, y)
    f = 54.0 * b2 * z**2
    g = p**2 + (1.0 - WGS84_E2) * z**2 - WGS84_E2 * (a2 - b2)
    c = WGS84_E2**2 * f * p**2 / g**3
    s = np.cbrt(1.0 + c + np.sqrt(c**2 + 2.0 * c))
    k = s + 1.0 + 1.0 / s
    big_p = f / (3.0 * k**2 * g**2)
    q = np.sqrt(1.0 + 2.0 * WGS84_E2**2 * big_p)
    r0 = -(big_p * WGS84_E2 * p) / (1.0 + q) + np.sqrt(
        0.5 * a2 * (1.0 + 1.0 / q) - big_p * (1.0 - WGS84_E2) * z**2 / (q * (1.0 + q)) - 0.5 * big_p * p**2
    )
    u = np.hypot(p - WGS84_E2 * r0, z)
    v = np.sqrt((p - WGS84_E2 * r0) ** 2 + (1.0 - WGS84_E2) * z**2)
    z0 = b2 * z / (WGS84_A * v)
    height = u * (1.0 - b2 / (WGS84_A * v))
    lat = np.arctan2(z + WGS84_EP2 * z0, p)
    lon = np.arctan2(y, x)
    return np.degrees(lat), np.degrees(lon), height


def enu_rotation(lat_deg: float, lon_deg: float) -> np.ndarray:
    """(3, 3) matrix whose rows are the east, north and up unit vectors at a point, in ECEF."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sin_lat, cos_lat, sin_lon, cos_lon = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array(
        [
            [-sin_lon, cos_lon, 0.0],
            [-sin_lat * cos_lon, -sin_lat * sin_lon, cos_lat],
            [cos_lat * cos_lon, cos_lat * sin_lon, sin_lat],
        ]
    )


class LocalTangentPlane:
    """East/north/up metres at a WGS84 origin <-> latitude, longitude and height."""

    def __init__(self, *, lat_deg: float, lon_deg: float, height_m: float = 0.0) -> None:
        self.lat_deg, self.lon_deg, self.height_m = float(lat_deg), float(lon_deg), float(height_m)
        self.origin_ecef = geodetic_to_ecef(lat_deg, lon_deg, height_m)
        self.R_enu_ecef = enu_rotation(lat_deg, lon_deg)

    def to_geodetic(self, enu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(..., 3) east/north/up metres -> (latitude deg, longitude deg, height m)."""
        ecef = self.origin_ecef + np.asarray(enu, dtype=np.float64) @ self.R_enu_ecef
        return ecef_to_geodetic(ecef)

    def from_geodetic(self, lat_deg, lon_deg, height_m=0.0) -> np.ndarray:
        """Latitude, longitude (deg) and height (m) -> (..., 3) east/north/up metres."""
        return (geodetic_to_ecef(lat_deg, lon_deg, height_m) - self.origin_ecef) @ self.R_enu_ecef.T


def camera_to_enu(positions_xyz: np.ndarray, *, heading_deg: float) -> np.ndarray:
    """(..., 3) positions in the frame-0 camera frame -> (..., 3) east/north/up metres.

    ``heading_deg`` is the compass heading of the frame-0 camera's forward (z) axis, clockwise
    from north. The camera's right (x) axis is then 90 degrees clockwise of it, and up is -y: the
    camera is assumed level at frame 0, as a vehicle-mounted camera roughly is.
    """
    xyz = np.asarray(positions_xyz, dtype=np.float64)
    heading = math.radians(heading_deg)
    sin_h, cos_h = math.sin(heading), math.cos(heading)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    east = z * sin_h + x * cos_h
    north = z * cos_h - x * sin_h
    return np.stack([east, north, -y], axis=-1)


@dataclass(frozen=True)
class GeoOrigin:
    """Where the frame-0 camera is on the map and which way it looks."""

    lat_deg: float
    lon_deg: float
    heading_deg: float = 0.0

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.lat_deg, self.lon_deg, self.heading_deg)):
            raise InputError(f"origin and heading must be finite numbers, got {self}")
        if not (-90.0 <= self.lat_deg <= 90.0 and -180.0 <= self.lon_deg <= 180.0):
            raise InputError(
                f"origin must lie on the globe (latitude within [-90, 90], longitude within [-180, 180] "
                f"degrees), got {self.lat_deg}, {self.lon_deg}"
            )


# Where a track with no known origin is drawn: 0 deg N, 0 deg E ("Null Island", open sea in the Gulf of
# Guinea), the point map tools already read as "no location". The shape and size stay true there.
NULL_ISLAND_LAT_LON = (0.0, 0.0)


class CameraGeoreference:
    """Places camera positions (frame-0 camera frame, metres) on the WGS84 ellipsoid."""

    def __init__(self, *, origin: GeoOrigin) -> None:
        self.origin = origin
        self.plane = LocalTangentPlane(lat_deg=origin.lat_deg, lon_deg=origin.lon_deg)

    def lat_lon(self, position_xyz: np.ndarray) -> tuple[float, float]:
        """One (3,) camera position -> (latitude, longitude) in degrees; the height goes into the conversion."""
        lat, lon, _ = self.plane.to_geodetic(camera_to_enu(position_xyz, heading_deg=self.origin.heading_deg))
        return float(lat), float(lon)


def parse_origin(text: str) -> tuple[float, float]:
    """``"LAT,LON"`` in decimal degrees -> (lat, lon), checked to lie on the globe."""
    parts = [p.strip() for p in text.split(",")]
    try:
        if len(parts) != 2:
            raise ValueError
        lat, lon = float(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(
            f"--origin expects LAT,LON in decimal degrees (e.g. 49.049526,8.396598), got {text!r}"
        ) from None
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        raise InputError(f"--origin latitude must be within [-90, 90] degrees, got {parts[0]}")
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        raise InputError(f"--origin longitude must be within [-180, 180] degrees, got {parts[1]}")
    return lat, lon
