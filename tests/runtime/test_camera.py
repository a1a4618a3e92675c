"""Camera intrinsics: validation, calib files, options and the default for uncalibrated sources."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepvo.runtime.camera.calibration import read_calibration
from deepvo.runtime.camera.intrinsics import (
    CameraIntrinsics,
    IntrinsicsSpec,
    default_intrinsics,
    parse_intrinsics,
)
from deepvo.runtime.errors import InputError

KITTI_LINE = (
    "P0: 707.09 0 601.89 0 0 707.09 183.11 0 0 0 1 0\nP1: 707.09 0 601.89 -379.8 0 707.09 183.11 0 0 0 1 0\n"
)


@pytest.mark.parametrize(
    "values, message",
    [
        ((0.0, 700.0, 600.0, 180.0), "focal length fx"),
        ((700.0, -1.0, 600.0, 180.0), "focal length fy"),
        ((700.0, 700.0, 1300.0, 180.0), "principal point cx"),
        ((700.0, 700.0, 600.0, -5.0), "principal point cy"),
        ((float("nan"), 700.0, 600.0, 180.0), "focal length fx"),
    ],
)
def test_bad_intrinsics_are_refused(values, message):
    with pytest.raises(InputError, match=message):
        CameraIntrinsics(*values, 1241, 376)


def test_kitti_calib_gives_the_models_camera_line(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text(KITTI_LINE)
    camera = read_calibration(path, camera=0).resolve(width=1241, height=376)
    assert (camera.fx, camera.fy, camera.cx, camera.cy) == (707.09, 707.09, 601.89, 183.11)
    with pytest.raises(InputError, match="no P2 line for camera 2"):
        read_calibration(path, camera=2)


def test_plain_3x3_k_file(tmp_path):
    path = tmp_path / "K.txt"
    path.write_text("# my dashcam\n900 0 480\n0 900 270\n0 0 1\n")
    camera = read_calibration(path, camera=0).resolve(width=960, height=540)
    assert camera.K.tolist() == [[900, 0, 480], [0, 900, 270], [0, 0, 1]]


@pytest.mark.parametrize(
    "text, message",
    [
        ("P0: 1 2 three\n", "unparsable"),
        ("hello world\n", "unparsable"),
        ("900 0 480 0 900 270 0 0\n", "unparsable"),
        ("900 5 480 0 900 270 0 0 1\n", "pinhole K"),
    ],
)
def test_unparsable_calib_files_are_refused(tmp_path, text, message):
    path = tmp_path / "calib.txt"
    path.write_text(text)
    with pytest.raises(InputError, match=message):
        read_calibration(path, camera=0)


def test_principal_point_is_checked_against_the_frame_size():
    spec = parse_intrinsics("700,700,600,180")
    assert spec.resolve(width=1241, height=376).cx == 600
    with pytest.raises(InputError, match="outside the image.*500x376"):
        spec.resolve(width=500, height=376)


@pytest.mark.parametrize("text", ["700,700,600", "a,b,c,d", "-700,700,600,180"])
def test_bad_intrinsics_option(text):
    with pytest.raises(InputError, match="--intrinsics"):
        parse_intrinsics(text)


def test_hfov_and_the_default():
    camera = IntrinsicsSpec("--hfov", hfov_deg=90.0).resolve(width=960, height=540)
    assert camera.fx == pytest.approx(480.0) and (camera.cx, camera.cy) == (480.0, 270.0)
    default = default_intrinsics().resolve(width=960, height=540)
    assert default.hfov_deg == pytest.approx(58.0) and (default.cx, default.cy) == (480.0, 270.0)
    with pytest.raises(InputError, match="field of view"):
        IntrinsicsSpec("--hfov", hfov_deg=180.0)


def test_k_follows_the_resize_per_axis():
    camera = CameraIntrinsics(1000.0, 1000.0, 640.0, 360.0, 1280, 720).scaled(width=384, height=128)
    assert (camera.fx, camera.cx) == pytest.approx((300.0, 192.0))
    assert (camera.fy, camera.cy) == pytest.approx((1000.0 * 128 / 720, 64.0))


# The Udacity dashcam's chessboard calibration at 1280x720 (k1, k2, p1, p2, k3).
UDACITY = CameraIntrinsics(1157.5, 1151.9, 675.4, 386.7, 1280, 720, (-0.267, 0.103, 0.0, 0.0, -0.196))


def test_undistort_points_inverts_opencvs_projection():
    rng = np.random.default_rng(0)
    normalised = rng.uniform(-0.55, 0.55, (500, 2)) * [1.0, 0.6]
    pixels, _ = cv2.projectPoints(
        np.column_stack([normalised, np.ones(len(normalised))]),
        np.zeros(3),
        np.zeros(3),
        UDACITY.K,
        np.array(UDACITY.distortion),
    )
    pixels = pixels.reshape(-1, 2)
    assert np.abs(pixels - (normalised * [UDACITY.fx, UDACITY.fy] + [UDACITY.cx, UDACITY.cy])).max() > 20
    np.testing.assert_allclose(UDACITY.undistort_points(pixels), normalised, atol=1e-6)
    # The distortion acts on normalised coordinates: the model-sized camera undoes the same points.
    small = UDACITY.scaled(width=384, height=128)
    assert small.distortion == UDACITY.distortion
    scaled_pixels = pixels * [384 / 1280, 128 / 720]
    np.testing.assert_allclose(small.undistort_points(scaled_pixels), normalised, atol=1e-6)


def test_zero_distortion_is_the_pinhole_fast_path():
    pinhole = CameraIntrinsics(900.0, 880.0, 480.0, 270.0, 960, 540, (0.0, 0.0, 0.0, 0.0, 0.0))
    assert pinhole.distortion == () and pinhole == CameraIntrinsics(900.0, 880.0, 480.0, 270.0, 960, 540)
    points = np.array([[0.0, 0.0], [480.0, 270.0], [960.0, 540.0]])
    expected = (points - [480.0, 270.0]) / [900.0, 880.0]
    np.testing.assert_array_equal(pinhole.undistort_points(points), expected)
    assert "distortion" not in pinhole.to_dict()
    assert CameraIntrinsics.from_dict(UDACITY.to_dict()) == UDACITY


def test_undistortion_maps_straighten_a_distorted_point():
    map_x, map_y = UDACITY.undistortion_maps()
    assert map_x.shape == (720, 1280)
    # The undistorted image's pixel (u, v) samples the source where the lens put that ray.
    u, v = 100, 80
    ray = UDACITY.undistort_points(np.array([[map_x[v, u], map_y[v, u]]], dtype=np.float64))[0]
    np.testing.assert_allclose(ray * [UDACITY.fx, UDACITY.fy] + [UDACITY.cx, UDACITY.cy], [u, v], atol=0.01)


@pytest.mark.parametrize(
    "distortion, message",
    [
        ((-0.267, 0.103, 0.0), "expected 4, 5 or 8 distortion coefficients"),
        ((-0.267, float("nan"), 0.0, 0.0, 0.0), "must be finite"),
        ((-1.2, 0.0, 0.0, 0.0, 0.0), "folds the image.*corner radius 0.673"),
        ((0.0, 0.0, 0.0, 0.0, 0.0, -4.0, 0.0, 0.0), "folds the image"),
    ],
)
def test_bad_distortion_is_refused(distortion, message):
    with pytest.raises(InputError, match=message):
        CameraIntrinsics(1157.5, 1151.9, 675.4, 386.7, 1280, 720, distortion)


def test_a_calibrated_size_scales_to_the_same_aspect_and_refuses_another():
    spec = IntrinsicsSpec(
        "cam.yaml",
        fx_fy_cx_cy=(1157.5, 1151.9, 675.4, 386.7),
        size=(1280, 720),
        distortion=UDACITY.distortion,
    )
    assert spec.resolve(width=1280, height=720) == UDACITY
    half = spec.resolve(width=640, height=360)
    assert (half.fx, half.fy, half.cx, half.cy) == pytest.approx((578.75, 575.95, 337.7, 193.35))
    assert half.distortion == UDACITY.distortion
    with pytest.raises(
        InputError, match="cam.yaml: calibrated for 1280x720 images, but source frames are 960x720"
    ):
        spec.resolve(width=960, height=720)
