"""The image the road is scored on: the source frame in gray, shrunk and undistorted, and its pixels in the source's.

At the model's 384x128 a 16:9 frame is squashed to a quarter of its rows, and the asphalt's grain
with them, so the road is tracked on the source frame itself, at most ``width_px`` wide.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..camera.intrinsics import CameraIntrinsics
from ..model.flow_dis import gray_u8


class TrackingView:
    """Source frames of one camera and size -> tracking images, with the pinhole K ``camera`` at their size."""

    def __init__(self, *, source: CameraIntrinsics, width_px: int) -> None:
        self.source = source  # K (and distortion) at the source frame's size
        shrink = min(1.0, width_px / source.width)
        tracking = source.scaled(
            width=max(1, round(source.width * shrink)), height=max(1, round(source.height * shrink))
        )
        self._undistort_maps = tracking.undistortion_maps() if tracking.distortion else None
        self.camera = CameraIntrinsics(
            tracking.fx, tracking.fy, tracking.cx, tracking.cy, tracking.width, tracking.height
        )

    def image(self, frame_chw: np.ndarray, source_image: np.ndarray | None) -> np.ndarray:
        """The float32 gray tracking image: of the source frame (shrunk, undistorted), else of the model's frame."""
        if source_image is None:
            image = gray_u8(frame_chw)
        else:
            image = source_image
            if image.ndim == 3:
                code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
                image = image[:, :, 0] if image.shape[2] == 1 else cv2.cvtColor(image, code)
        size = (self.camera.width, self.camera.height)
        if image.shape[::-1] != size:
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        # On the uint8 scale whatever the source's depth, so the correlation's floor means the same.
        gain = 255.0 / 65535.0 if image.dtype == np.uint16 else 255.0 if image.dtype.kind == "f" else None
        image = image.astype(np.float32)
        if gain is not None:
            image *= np.float32(gain)
        if self._undistort_maps is not None:
            image = cv2.remap(image, *self._undistort_maps, cv2.INTER_LINEAR, borderValue=-1.0)
        return image

    def to_source(self, points_px: np.ndarray) -> np.ndarray:
        """(N, 2) tracking pixels -> source pixels (distorted again where the lens has distortion)."""
        tracking, source = self.camera, self.source
        x = (points_px - [tracking.cx, tracking.cy]) / [tracking.fx, tracking.fy]
        if source.distortion:
            x3 = np.column_stack([x, np.ones(len(x))])
            px, _ = cv2.projectPoints(x3, np.zeros(3), np.zeros(3), source.K, np.array(source.distortion))
            return px.reshape(-1, 2)
        return x * [source.fx, source.fy] + [source.cx, source.cy]

    def horizon_px(self, normal: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
        """Two source pixels on the horizon of the road plane with unit ``normal``, at the frame's left and right edges."""
        source, ends = self.source, []
        for u in (0.0, float(source.width)):
            x = (u - source.cx) / source.fx
            y = -(normal[0] * x + normal[2]) / normal[1]  # the ray (x, y, 1) square to the normal
            ends.append((u, float(source.cy + y * source.fy)))
        return ends[0], ends[1]
