"""Camera intrinsics and lens distortion, always paired with the image size they belong to.

Where a K comes from (vo-run): ``--calib FILE`` (any format :mod:`.calibration` reads: a KITTI
``calib.txt``, a plain 3x3 K, an OpenCV or ROS YAML with distortion), ``--intrinsics FX,FY,CX,CY``
or ``--hfov DEG``, all in source pixels;
a KITTI sequence folder reads its own ``calib.txt``. With none of these, the source gets a
dashcam's typical horizontal field of view, centred (:func:`default_intrinsics`).

K follows the frame through preprocessing: ``preprocess_frame`` resizes the whole frame to the
model's size without cropping, so K is scaled per axis (:meth:`CameraIntrinsics.scaled`). A 16:9
video in a 3.3:1 model is squashed vertically and its pixels are no longer square (fy < fx):
two-view geometry uses that anisotropic K exactly, so the hybrid motion is unaffected, while the
DeepVO head sees another pixel aspect than it was trained on (the reason the hybrid mode is the
default for such videos). Cropping instead would throw away the bottom of the frame, the near
road that carries the ground-plane scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError

# OpenCV's order: k1, k2, p1, p2[, k3[, k4, k5, k6]] (radial k, tangential p; k4..k6 the rational model's denominator).
DISTORTION_LENGTHS = (4, 5, 8)
# cv2.undistortPoints runs a fixed 5 iterations by default, which leaves ~0.1 px near the corners of a
# dashcam lens (k1 ~ -0.27); iterating to convergence costs about 0.5 ms per 1000 points.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-6)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics, the image size in pixels they belong to and the lens distortion, if any.

    ``distortion`` holds OpenCV's coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]); all-zero ones are
    stored as ``()``, so ``not camera.distortion`` means a pinhole camera.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not (self.width >= 1 and self.height >= 1):
            raise InputError(f"camera image size must be positive, got {self.width}x{self.height}")
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"focal length {name} must be a positive number of pixels, got {value}")
        if not (math.isfinite(self.cx) and 0 <= self.cx <= self.width):
            raise InputError(f"principal point cx={self.cx} is outside the image (width {self.width})")
        if not (math.isfinite(self.cy) and 0 <= self.cy <= self.height):
            raise InputError(f"principal point cy={self.cy} is outside the image (height {self.height})")
        distortion = tuple(float(k) for k in self.distortion)
        if distortion and len(distortion) not in DISTORTION_LENGTHS:
            raise InputError(
                f"expected 4, 5 or 8 distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]), got {len(distortion)}"
            )
        if not all(math.isfinite(k) for k in distortion):
            raise InputError(f"distortion coefficients must be finite, got {list(distortion)}")
        object.__setattr__(self, "distortion", distortion if any(distortion) else ())
        if self.distortion:
            _check_unfolded(self.distortion, corner_radius=self._corner_radius())

    def scaled(self, *, width: int, height: int) -> CameraIntrinsics:
        """The same camera at another image size (focal lengths and centre scale per axis).

        The distortion acts on normalised coordinates, which a resize leaves unchanged, so it is kept.
        """
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height, self.distortion
        )

    def undistort_points(self, points_px: np.ndarray) -> np.ndarray:
        """(N, 2) pixels of this camera's image -> (N, 2) undistorted normalised coordinates (z = 1)."""
        if not self.distortion:
            return (points_px - np.array([self.cx, self.cy])) / np.array([self.fx, self.fy])
        points = np.ascontiguousarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
        return _undistort(points, self.K, np.array(self.distortion)).reshape(-1, 2)

    def undistortion_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """``cv2.remap`` maps (float32, H x W) that turn this camera's image into a pinhole one with the same K."""
        return cv2.initUndistortRectifyMap(
            self.K, np.array(self.distortion), None, self.K, (self.width, self.height), cv2.CV_32FC1
        )

    def _corner_radius(self) -> float:
        """The largest distance of an image corner from the principal point, in normalised coordinates."""
        dx = max(self.cx, self.width - self.cx) / self.fx
        dy = max(self.cy, self.height - self.cy) / self.fy
        return math.hypot(dx, dy)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view in degrees."""
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))

    def to_dict(self) -> dict[str, float | int | list[float]]:
        data = {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
        }
        if self.distortion:  # a pinhole camera's dict stays as it always was
            data["distortion"] = list(self.distortion)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> CameraIntrinsics:
        try:
            return cls(
                float(data["fx"]),
                float(data["fy"]),
                float(data["cx"]),
                float(data["cy"]),
                int(data["width"]),
                int(data["height"]),
                tuple(float(k) for k in data.get("distortion", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                f"intrinsics must hold numbers fx, fy, cx, cy, width, height; got {data!r} ({exc})"
            ) from None


def _undistort(points: np.ndarray, K: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4 takes the criteria under this name
        return cv2.undistortPointsIter(points, K, distortion, None, None, UNDISTORT_CRITERIA)
    return cv2.undistortPoints(points, K, distortion, R=None, P=None, criteria=UNDISTORT_CRITERIA)


def _check_unfolded(distortion: tuple[float, ...], *, corner_radius: float) -> None:
    """Refuse coefficients whose radial map r -> r_d is not increasing out to the image's corner radius.

    Past its peak the map folds: two radii land on one pixel, and undistortion has no answer there.
    Tangential terms are small next to the radial ones and are left out.
    """
    k = (*distortion, 0.0, 0.0, 0.0, 0.0)[:8]
    r2 = np.linspace(0.0, corner_radius, 512) ** 2
    numerator = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
    denominator = 1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
    r_d = np.sqrt(r2) * numerator / denominator
    bad = np.flatnonzero((np.diff(r_d) <= 0) | (denominator[1:] <= 0))
    if bad.size:
        raise InputError(
            f"distortion {list(distortion)} folds the image: its radial map stops increasing at "
            f"r = {np.sqrt(r2[bad[0]]):.3f}, inside the corner radius {corner_radius:.3f} (normalised); "
            "expected a map that increases over the whole image"
        )


KITTI_INTRINSICS = CameraIntrinsics(fx=718.856, fy=718.856, cx=607.19, cy=185.22, width=1241, height=376)


# How far a source's aspect ratio may stray from its calibration's before a scaled K would be wrong:
# 1241x376 halved rounds to 620x188 (0.08 %), while 1920x1088 (a padded H.264 1080p) is 0.7 % off.
ASPECT_TOLERANCE = 0.005


@dataclass(frozen=True)
class IntrinsicsSpec:
    """What the user said about the source camera, turned into a K once the frame size is known.

    Exactly one of ``fx_fy_cx_cy`` (source pixels) and ``hfov_deg`` is set; ``origin`` says
    where it came from, for messages. ``distortion`` (OpenCV's order) travels to the resolved camera.
    ``size`` is the (width, height) a calibration file states its K for, or None when it says nothing.
    """

    origin: str
    fx_fy_cx_cy: tuple[float, float, float, float] | None = None
    hfov_deg: float | None = None
    distortion: tuple[float, ...] = ()
    size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if (self.fx_fy_cx_cy is None) == (self.hfov_deg is None):
            raise ValueError("IntrinsicsSpec needs exactly one of fx_fy_cx_cy and hfov_deg")
        if self.hfov_deg is not None and (self.distortion or self.size is not None):
            raise ValueError("IntrinsicsSpec: a field of view carries no distortion or calibrated size")
        if self.hfov_deg is not None and not (math.isfinite(self.hfov_deg) and 0 < self.hfov_deg < 180):
            raise InputError(
                f"{self.origin}: field of view must be between 0 and 180 degrees, got {self.hfov_deg}"
            )

    def resolve(self, *, width: int, height: int) -> CameraIntrinsics:
        """The camera of a source frame of ``width`` x ``height`` pixels; a bad K is an :class:`InputError`.

        A K calibrated at another size of the same aspect ratio is scaled to the frame (a video
        downscaled from the calibrated resolution); another aspect ratio means a crop, and is refused.
        """
        if self.hfov_deg is not None:
            f = width / (2.0 * math.tan(math.radians(self.hfov_deg) / 2.0))
            return CameraIntrinsics(f, f, width / 2.0, height / 2.0, width, height)
        calibrated = self.size or (width, height)
        if abs((width / height) / (calibrated[0] / calibrated[1]) - 1.0) > ASPECT_TOLERANCE:
            raise InputError(
                f"{self.origin}: calibrated for {calibrated[0]}x{calibrated[1]} images, but source frames are "
                f"{width}x{height}; expected the calibrated size or a scaled copy of it (same aspect ratio)"
            )
        try:
            camera = CameraIntrinsics(*self.fx_fy_cx_cy, *calibrated, self.distortion)
        except InputError as exc:
            size = (
                f"calibrated for {calibrated[0]}x{calibrated[1]}"
                if self.size
                else f"source frames are {width}x{height}"
            )
            raise InputError(f"{self.origin}: {exc} ({size})") from None
        return camera if calibrated == (width, height) else camera.scaled(width=width, height=height)


def parse_intrinsics(text: str) -> IntrinsicsSpec:
    """``--intrinsics FX,FY,CX,CY`` (source pixels) -> a spec; checked against the frame size later."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 4:
        raise InputError(f"--intrinsics expects four numbers FX,FY,CX,CY in source pixels, got {text!r}")
    fx, fy, _, _ = values
    for name, value in (("FX", fx), ("FY", fy)):
        if not (math.isfinite(value) and value > 0):
            raise InputError(
                f"--intrinsics: focal length {name} must be a positive number of pixels, got {value}"
            )
    return IntrinsicsSpec("--intrinsics", fx_fy_cx_cy=values)


# A windscreen dashcam or phone records 50-65 degrees across; the middle of that is the guess for a
# camera nobody described. The distance the road gives scales with the focal length, so a camera
# at either end of the range reads 10-12 % long or short (the warning says so).
DEFAULT_HFOV_DEG = 58.0


def default_intrinsics() -> IntrinsicsSpec:
    """The fallback for an uncalibrated source: a typical dashcam's horizontal field of view, centred."""
    return IntrinsicsSpec(
        f"default ({DEFAULT_HFOV_DEG:.0f} deg horizontal field of view, a typical dashcam's)",
        hfov_deg=DEFAULT_HFOV_DEG,
    )
