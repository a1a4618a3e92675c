"""Frame preprocessing: the one function that both training and inference call."""

from __future__ import annotations

import cv2
import numpy as np

from .errors import InputError


def preprocess_frame(frame: np.ndarray, *, width: int, height: int) -> np.ndarray:
    """Any camera frame -> (3, height, width) float32 RGB in [-1, 1].

    Accepted: (H, W) or (H, W, 1) gray, (H, W, 3) BGR and (H, W, 4) BGRA (OpenCV's channel
    order), as uint8 (0-255), uint16 (0-65535) or float in [0, 1]. Gray becomes three equal
    channels. The resize is area-averaging when shrinking (no aliasing) and bilinear when
    enlarging. The [-1, 1] scaling is the seed's Normalize(mean=0.5, std=0.5).
    """
    image = np.asarray(frame)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise InputError(
            f"expected a frame of shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {image.shape}"
        )
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise InputError(f"frame of shape {image.shape} is too small to resize")
    if image.dtype == np.uint8:
        scale = 1.0 / 255.0
    elif image.dtype == np.uint16:
        scale = 1.0 / 65535.0
    elif image.dtype in (np.float32, np.float64):
        image = image.astype(np.float32, copy=False)
        scale = 1.0
    else:
        raise InputError(f"expected a uint8, uint16 or float frame, got dtype {image.dtype}")

    # Resize before the colour conversion: it is the same per channel and cheaper on fewer bytes.
    h, w = image.shape[:2]
    if (w, h) != (width, height):
        shrinking = width * height < w * h
        image = cv2.resize(
            image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
        )
    if image.ndim == 2:
        rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    elif image.shape[2] == 4:
        rgb = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    else:
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    chw = rgb.transpose(2, 0, 1).astype(np.float32)  # (3, H, W)
    chw *= np.float32(2.0 * scale)
    chw -= np.float32(1.0)
    return chw
