"""Calibration files: OpenCV and ROS YAML parse to their K and distortion, and every bad file is one line."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepvo.runtime.camera.calibration import read_calibration
from deepvo.runtime.errors import InputError

# The Udacity dashcam's chessboard calibration at 1280x720.
K = np.array([[1157.5, 0.0, 675.4], [0.0, 1151.9, 386.7], [0.0, 0.0, 1.0]])
D = np.array([-0.267, 0.103, 0.0002, -0.0001, -0.196])  # k1, k2, p1, p2, k3

ROS_CALIBRATION = """image_width: 1280
image_height: 720
camera_name: dashcam
camera_matrix:
  rows: 3
  cols: 3
  data: [{K}]
distortion_model: {model}
distortion_coefficients:
  rows: 1
  cols: {n}
  data: [{D}]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""

CAMERA_INFO = """header:
  seq: 0
  stamp: {{secs: 0, nsecs: 0}}
  frame_id: "dashcam"
height: 720
width: 1280
distortion_model: "{model}"
D: [{D}]
K: [{K}]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [1157.5, 0.0, 675.4, 0.0, 0.0, 1151.9, 386.7, 0.0, 0.0, 0.0, 1.0, 0.0]
roi: {{x_offset: 0, y_offset: 0, height: 0, width: 0, do_rectify: False}}
---
"""


def numbers(values) -> str:
    return ", ".join(repr(float(v)) for v in np.ravel(values))


def write_opencv(path, *, camera_matrix=K, distortion=D, size=(1280, 720)):
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if size is not None:
        storage.write("image_width", size[0])
        storage.write("image_height", size[1])
    storage.write("camera_matrix", camera_matrix)
    storage.write("distortion_coefficients", distortion.reshape(1, -1))
    storage.release()
    return path


def assert_camera(spec, *, distortion, width=1280, height=720):
    camera = spec.resolve(width=width, height=height)
    np.testing.assert_array_equal(camera.K, K)
    assert camera.distortion == tuple(distortion)
    assert (camera.width, camera.height) == (width, height)


def test_opencv_filestorage_yaml(tmp_path):
    path = write_opencv(tmp_path / "dashcam.yml")
    assert "!!opencv-matrix" in path.read_text()
    spec = read_calibration(path, camera=0)
    assert spec.size == (1280, 720)
    assert_camera(spec, distortion=D)


def test_ros_calibration_yaml(tmp_path):
    path = tmp_path / "ost.yaml"
    path.write_text(ROS_CALIBRATION.format(K=numbers(K), D=numbers(D), model="plumb_bob", n=5))
    assert_camera(read_calibration(path, camera=0), distortion=D)


def test_ros_camera_info_message_with_the_rational_model(tmp_path):
    rational = np.array([-0.267, 0.103, 0.0002, -0.0001, -0.196, 0.01, -0.002, 0.003])
    path = tmp_path / "camera_info.txt"  # found by its K key, whatever its name
    path.write_text(CAMERA_INFO.format(K=numbers(K), D=numbers(rational), model="rational_polynomial"))
    assert_camera(read_calibration(path, camera=0), distortion=rational)


def test_a_scaled_video_gets_a_scaled_k_and_the_same_distortion(tmp_path):
    camera = read_calibration(write_opencv(tmp_path / "cam.yaml"), camera=0).resolve(width=960, height=540)
    np.testing.assert_allclose(camera.K, np.diag([0.75, 0.75, 1.0]) @ K)
    assert camera.distortion == tuple(D)


def test_a_yaml_without_distortion_or_size_is_a_pinhole_for_any_frame(tmp_path):
    path = write_opencv(tmp_path / "cam.yaml", distortion=np.zeros(5), size=None)
    camera = read_calibration(path, camera=0).resolve(width=1400, height=800)
    assert camera.distortion == () and camera.fx == 1157.5


def bad_opencv(tmp_path, **kwargs):
    return write_opencv(tmp_path / "cam.yaml", **kwargs)


def truncated_opencv(tmp_path):
    path = write_opencv(tmp_path / "cam.yaml")
    text = path.read_text()
    path.write_text(text[: text.index("1151.9")])
    return path


def ros(tmp_path, text):
    path = tmp_path / "ost.yaml"
    path.write_text(text)
    return path


def kitti(tmp_path, text):
    path = tmp_path / "calib.txt"
    path.write_text(text)
    return path


P0 = "P0: 707.09 0 601.89 0 0 707.09 183.11 0 0 0 1 0\n"
BAD_FILES = {
    "truncated OpenCV YAML": (
        truncated_opencv,
        r"cam.yaml: unparsable YAML calibration \(line 9: Missing , between the elements\)",
    ),
    "truncated ROS matrix": (
        lambda t: ros(
            t, ROS_CALIBRATION.format(K=numbers(K.ravel()[:5]), D=numbers(D), model="plumb_bob", n=5)
        ),
        "camera_matrix says rows 3 x cols 3 but holds 5 numbers",
    ),
    "truncated KITTI line": (
        lambda t: kitti(t, P0[:30]),
        r"calib.txt:1: unparsable calibration: expected 12 numbers for P0, got 6",
    ),
    "the wrong camera": (lambda t: kitti(t, P0), "no P2 line for camera 2"),
    "non-finite KITTI": (
        lambda t: kitti(t, P0.replace("601.89", "nan")),
        "expected 12 finite numbers for P0",
    ),
    "non-finite YAML": (
        lambda t: bad_opencv(t, camera_matrix=np.where(K == 1151.9, np.nan, K)),
        "camera_matrix holds non-finite values",
    ),
    "non-finite distortion": (
        lambda t: bad_opencv(t, distortion=np.array([-0.267, np.inf, 0.0, 0.0, 0.0])),
        "distortion_coefficients holds non-finite values",
    ),
    "singular K": (lambda t: bad_opencv(t, camera_matrix=np.diag([0.0, 1151.9, 1.0])), "singular"),
    "singular plain K": (
        lambda t: kitti(t, "900 0 480\n0 0 270\n0 0 1\n"),
        "fy=0; expected positive focal lengths",
    ),
    "folding distortion": (
        lambda t: bad_opencv(t, distortion=np.array([-1.2, 0.0, 0.0, 0.0, 0.0])),
        "folds the image",
    ),
    "unknown model": (
        lambda t: ros(t, ROS_CALIBRATION.format(K=numbers(K), D=numbers(D[:4]), model="equidistant", n=4)),
        "unknown distortion_model 'equidistant'; expected one of plumb_bob, rational_polynomial",
    ),
    "coefficients that do not fit the model": (
        lambda t: ros(
            t, ROS_CALIBRATION.format(K=numbers(K), D=numbers(np.zeros(8)), model="plumb_bob", n=8)
        ),
        "expected 4 or 5 plumb_bob coefficients in distortion_coefficients, got 8",
    ),
    "no camera matrix": (
        lambda t: ros(t, "image_width: 1280\nimage_height: 720\nD: [0, 0, 0, 0]\n"),
        "no camera matrix",
    ),
    "a principal point outside the stated image": (
        lambda t: bad_opencv(t, size=(640, 360)),
        r"principal point cx=675.4 is outside the image \(width 640\) \(calibrated for 640x360\)",
    ),
    "not YAML at all": (lambda t: ros(t, "just words\n"), "unparsable YAML calibration"),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_calibration_files_are_one_line_errors(tmp_path, case):
    make, message = BAD_FILES[case]
    with pytest.raises(InputError, match=message) as caught:
        read_calibration(make(tmp_path), camera=2 if case == "the wrong camera" else 0)
    assert "\n" not in str(caught.value)


def test_another_aspect_ratio_than_the_calibrations_is_refused(tmp_path):
    spec = read_calibration(write_opencv(tmp_path / "cam.yaml"), camera=0)
    with pytest.raises(InputError, match="calibrated for 1280x720 images, but source frames are 1280x960"):
        spec.resolve(width=1280, height=960)
