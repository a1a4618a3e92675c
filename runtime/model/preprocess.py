"""Frame preprocessing: the one function that both training and inference call."""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError

# What a source frame may be: the layouts and depths below, and a shape some camera could have.
FRAME_DTYPES = ("uint8", "uint16", "float32", "float64")
# Under this many pixels a side, DIS has no patch to match and the road no rows to track.
MIN_FRAME_SIDE_PX = 16
# Wider or taller than this is no camera's frame (a 32:9 panorama is 3.6): a transposed or flattened array.
MAX_FRAME_ASPECT = 8.0
# Float frames are taken in [0, 1]; this much past either end is rounding, clipped, not a wrong scale.
FLOAT_RANGE_SLACK = 1.0 / 512.0


class UnusableFrame(InputError):
    """A frame of a valid kind whose pixels cannot be used (NaN or infinity): skipped, not fatal."""


def check_source_image(image: np.ndarray) -> np.ndarray:
    """A source frame as the pipeline takes it: (H, W) or (H, W, 3|4), uint8, uint16 or float32 in [0, 1].

    (H, W, 1) becomes (H, W), float64 becomes float32; a wrong type, layout, depth, shape or float
    range is an :class:`InputError` naming what came, and non-finite pixels an :class:`UnusableFrame`.
    """
    if not isinstance(image, np.ndarray):
        raise InputError(f"expected a numpy array image, got {type(image).__name__}")
    if image.dtype.name not in FRAME_DTYPES:
        raise InputError(f"expected a frame of dtype {', '.join(FRAME_DTYPES)}, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise InputError(
            f"expected a frame of shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {image.shape}"
        )
    height, width = image.shape[:2]
    if min(height, width) < MIN_FRAME_SIDE_PX:
        raise InputError(
            f"frame of {width}x{height} px is too small; expected at least {MIN_FRAME_SIDE_PX} px a side"
        )
    aspect = max(height, width) / min(height, width)
    if aspect > MAX_FRAME_ASPECT:
        raise InputError(
            f"frame of {width}x{height} px has an aspect ratio of {aspect:.1f}; "
            f"expected at most {MAX_FRAME_ASPECT:g}:1 (a camera frame)"
        )
    if image.dtype.kind == "f":
        image = image.astype(np.float32, copy=False)
        bad = int(np.count_nonzero(~np.isfinite(image)))
        if bad:
            raise UnusableFrame(f"{bad} of {image.size} pixel values are not finite (NaN or infinity)")
        low, high = float(image.min()), float(image.max())
        if low < -FLOAT_RANGE_SLACK or high > 1.0 + FLOAT_RANGE_SLACK:
            raise InputError(f"expected float pixel values in [0, 1], got {low:g} to {high:g}")
        if low < 0.0 or high > 1.0:
            image = np.clip(image, 0.0, 1.0)
    return np.ascontiguousarray(image)  # OpenCV refuses views with negative or gapped strides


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
