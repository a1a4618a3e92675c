"""WGS84 conversions against an independent exact reference, the heading rotation and --origin parsing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.poses.geodesy import (
    WGS84_A,
    WGS84_E2,
    CameraGeoreference,
    GeoOrigin,
    LocalTangentPlane,
    camera_to_enu,
    ecef_to_geodetic,
    geodetic_to_ecef,
    parse_origin,
)

KITTI_05_ORIGIN = (49.049526, 8.396598)
EARTH_RADIUS_M = 6378137.0


def reference_geodetic(ecef_xyz: np.ndarray) -> np.ndarray:
    """Independent exact inverse: fixed-point iteration on latitude until it stops changing."""
    out = []
    for x, y, z in np.asarray(ecef_xyz):
        p = math.hypot(x, y)
        lat = math.atan2(z, p * (1.0 - WGS84_E2))
        for _ in range(100):
            n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * math.sin(lat) ** 2)
            height = p / math.cos(lat) - n
            new_lat = math.atan2(z, p * (1.0 - WGS84_E2 * n / (n + height)))
            if new_lat == lat:
                break
            lat = new_lat
        n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * math.sin(lat) ** 2)
        out.append((math.degrees(lat), math.degrees(math.atan2(y, x)), p / math.cos(lat) - n))
    return np.array(out)


def ground_error_m(lat_a, lon_a, lat_b, lon_b, lat0) -> np.ndarray:
    """Metres between nearby geodetic points (the local scale is ample for errors of millimetres)."""
    north = np.radians(np.asarray(lat_a) - lat_b) * WGS84_A
    east = np.radians(np.asarray(lon_a) - lon_b) * WGS84_A * math.cos(math.radians(lat0))
    return np.hypot(north, east)


def spherical_seed(enu: np.ndarray, lat0: float, lon0: float) -> tuple[np.ndarray, np.ndarray]:
    """The seed's map projection: metres over a sphere's radius, a flat-earth shortcut."""
    lat = lat0 + np.degrees(enu[:, 1] / EARTH_RADIUS_M)
    lon = lon0 + np.degrees(enu[:, 0] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon


def points_10km(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    enu = rng.uniform(-10_000.0, 10_000.0, size=(500, 3))
    enu[:, 2] = rng.uniform(-200.0, 200.0, size=500)
    return enu


@pytest.mark.parametrize(
    "origin", [KITTI_05_ORIGIN, (0.0, 0.0), (-33.9, 151.2), (78.2, 15.6), (10.0, 179.95)]
)
def test_tangent_plane_matches_exact_reference_within_1cm_over_10km(origin):
    plane = LocalTangentPlane(lat_deg=origin[0], lon_deg=origin[1])
    enu = points_10km()
    lat, lon, height = plane.to_geodetic(enu)
    ecef = plane.origin_ecef + enu @ plane.R_enu_ecef
    ref = reference_geodetic(ecef)
    # Longitudes near the antimeridian wrap; compare them modulo 360.
    dlon = (lon - ref[:, 1] + 180.0) % 360.0 - 180.0
    error = ground_error_m(lat, ref[:, 1] + dlon, ref[:, 0], ref[:, 1], origin[0])
    assert error.max() < 0.01
    assert error.max() < 1e-6  # in fact exact to floating point
    assert np.abs(height - ref[:, 2]).max() < 1e-6


def test_round_trip_through_the_forward_conversion_is_exact():
    plane = LocalTangentPlane(lat_deg=KITTI_05_ORIGIN[0], lon_deg=KITTI_05_ORIGIN[1])
    enu = points_10km(seed=1)
    back = plane.from_geodetic(*plane.to_geodetic(enu))
    assert np.abs(back - enu).max() < 1e-6


def test_equator_east_offset_has_a_closed_form():
    # From (0, 0) going E metres east along the tangent plane ends at ECEF (a, E, 0).
    plane = LocalTangentPlane(lat_deg=0.0, lon_deg=0.0)
    lat, lon, height = plane.to_geodetic(np.array([[10_000.0, 0.0, 0.0]]))
    assert lat[0] == pytest.approx(0.0, abs=1e-12)
    assert lon[0] == pytest.approx(math.degrees(math.atan2(10_000.0, WGS84_A)), abs=1e-12)
    assert height[0] == pytest.approx(math.hypot(WGS84_A, 10_000.0) - WGS84_A, abs=1e-6)


def test_ecef_round_trip_and_poles():
    lat = np.array([0.0, 45.0, -89.999, 89.999, 30.0])
    lon = np.array([0.0, -120.0, 10.0, 170.0, 179.999])
    height = np.array([0.0, 100.0, -50.0, 3000.0, 0.5])
    lat2, lon2, height2 = ecef_to_geodetic(geodetic_to_ecef(lat, lon, height))
    np.testing.assert_allclose(lat2, lat, atol=1e-10)
    np.testing.assert_allclose(lon2, lon, atol=1e-10)
    np.testing.assert_allclose(height2, height, atol=1e-6)


def test_the_seeds_spherical_shortcut_misses_by_more_than_1cm():
    # Guards the accuracy test itself: a flat/spherical approximation must fail it.
    plane = LocalTangentPlane(lat_deg=KITTI_05_ORIGIN[0], lon_deg=KITTI_05_ORIGIN[1])
    enu = points_10km()
    enu[:, 2] = 0.0
    lat, lon, _ = plane.to_geodetic(enu)
    lat_s, lon_s = spherical_seed(enu, *KITTI_05_ORIGIN)
    assert ground_error_m(lat_s, lon_s, lat, lon, KITTI_05_ORIGIN[0]).max() > 0.01


@pytest.mark.parametrize(
    ("heading", "forward_enu", "right_enu"),
    [
        (0.0, (0, 1, 0), (1, 0, 0)),
        (90.0, (1, 0, 0), (0, -1, 0)),
        (180.0, (0, -1, 0), (-1, 0, 0)),
        (270.0, (-1, 0, 0), (0, 1, 0)),
    ],
)
def test_camera_axes_follow_the_compass_heading(heading, forward_enu, right_enu):
    np.testing.assert_allclose(
        camera_to_enu(np.array([0.0, 0.0, 1.0]), heading_deg=heading), forward_enu, atol=1e-12
    )
    np.testing.assert_allclose(
        camera_to_enu(np.array([1.0, 0.0, 0.0]), heading_deg=heading), right_enu, atol=1e-12
    )
    # Camera y points down.
    np.testing.assert_allclose(
        camera_to_enu(np.array([0.0, 2.0, 0.0]), heading_deg=heading), (0, 0, -2), atol=1e-12
    )


def test_georeference_places_forward_motion_along_the_heading():
    georef = CameraGeoreference(
        origin=GeoOrigin(lat_deg=KITTI_05_ORIGIN[0], lon_deg=KITTI_05_ORIGIN[1], heading_deg=350.0)
    )
    assert georef.lat_lon(np.zeros(3)) == pytest.approx(KITTI_05_ORIGIN, abs=1e-12)
    lat, lon = georef.lat_lon(np.array([0.0, 0.0, 1000.0]))
    # Back on the ellipsoid (height 0) the point sits 1 km from the origin, bearing 350 degrees.
    east, north, _ = georef.plane.from_geodetic(lat, lon, 0.0)
    assert math.degrees(math.atan2(east, north)) % 360.0 == pytest.approx(350.0, abs=1e-6)
    assert math.hypot(east, north) == pytest.approx(1000.0, abs=1e-3)
    assert lat > KITTI_05_ORIGIN[0] and lon < KITTI_05_ORIGIN[1]  # north-north-west


def test_origin_must_be_finite():
    with pytest.raises(InputError, match="finite"):
        GeoOrigin(lat_deg=1.0, lon_deg=2.0, heading_deg=float("nan"))


def test_parse_origin():
    assert parse_origin("49.049526, 8.396598") == KITTI_05_ORIGIN
    assert parse_origin("-33.9,151.2") == (-33.9, 151.2)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("49.0", "LAT,LON"),
        ("a,b", "LAT,LON"),
        ("1,2,3", "LAT,LON"),
        ("91,0", "latitude"),
        ("0,181", "longitude"),
        ("nan,0", "latitude"),
    ],
)
def test_parse_origin_rejects_bad_input(text, message):
    with pytest.raises(InputError, match=message):
        parse_origin(text)
