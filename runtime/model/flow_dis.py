"""OpenCV DIS optical flow on preprocessed frames: the weight-free edge front-end."""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError
from .config import DIS_PRESETS

# The presets a model config may name (model.config.DIS_PRESETS) -> OpenCV's constants of the same name.
_PRESETS = {name: getattr(cv2, f"DISOPTICAL_FLOW_PRESET_{name.upper()}") for name in DIS_PRESETS}
# ITU-R BT.601 luma, the weights OpenCV's own RGB->gray conversion uses.
_LUMA_RGB = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def gray_u8(frame_chw: np.ndarray) -> np.ndarray:
    """(3, H, W) RGB in [-1, 1] (the output of ``preprocess_frame``) -> (H, W) uint8 gray."""
    gray = np.tensordot(_LUMA_RGB, frame_chw, axes=1)  # (H, W) in [-1, 1]
    return np.clip((gray + 1.0) * 127.5 + 0.5, 0, 255).astype(np.uint8)


class DisFlow:
    """Dense inverse search flow from frame 1 to frame 2, in pixels at the frame's resolution."""

    def __init__(self, *, preset: str = "medium") -> None:
        if preset not in _PRESETS:
            raise InputError(f"unknown DIS preset {preset!r}; expected one of {', '.join(_PRESETS)}")
        self.preset = preset
        self._dis = cv2.DISOpticalFlow_create(_PRESETS[preset])

    def gray(self, frame_chw: np.ndarray) -> np.ndarray:
        """The gray image DIS sees; compute it once per frame and reuse it for both pairs."""
        return gray_u8(frame_chw)

    def flow_gray(self, gray1: np.ndarray, gray2: np.ndarray) -> np.ndarray:
        """(H, W) uint8 gray pair -> (2, H, W) float32 flow [dx, dy] mapping frame 1 to frame 2."""
        flow_hw2 = self._dis.calc(gray1, gray2, None)  # (H, W, 2)
        return np.ascontiguousarray(flow_hw2.transpose(2, 0, 1))  # (2, H, W)

    def __call__(self, frame1_chw: np.ndarray, frame2_chw: np.ndarray) -> np.ndarray:
        """(3, H, W) preprocessed pair -> (2, H, W) float32 flow."""
        return self.flow_gray(self.gray(frame1_chw), self.gray(frame2_chw))
