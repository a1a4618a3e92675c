"""The shared preprocessing function: every layout and depth maps to the same RGB [-1, 1] tensor."""

from __future__ import annotations

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.model.preprocess import preprocess_frame


def test_bgr_becomes_rgb_in_minus_one_to_one():
    frame = np.zeros((4, 6, 3), np.uint8)
    frame[..., 0] = 255  # blue in OpenCV's BGR order
    out = preprocess_frame(frame, width=6, height=4)
    assert out.shape == (3, 4, 6) and out.dtype == np.float32
    np.testing.assert_allclose(out[0], -1.0)  # R
    np.testing.assert_allclose(out[1], -1.0)  # G
    np.testing.assert_allclose(out[2], 1.0)  # B


def test_gray_bgra_and_16_bit_agree_with_bgr():
    rng = np.random.default_rng(0)
    gray8 = rng.integers(0, 256, (37, 53), dtype=np.uint8)
    bgr = np.repeat(gray8[..., None], 3, axis=2)
    bgra = np.concatenate([bgr, np.full_like(gray8[..., None], 7)], axis=2)
    gray16 = gray8.astype(np.uint16) * 257  # 255 -> 65535
    variants = (gray8, gray8[..., None], bgra, gray16, gray8.astype(np.float32) / 255.0)
    # At the native size every layout and depth gives the same values.
    reference = preprocess_frame(bgr, width=53, height=37)
    for frame in variants:
        np.testing.assert_allclose(preprocess_frame(frame, width=53, height=37), reference, atol=2e-6)
    # Resizing happens in the frame's own dtype, so depths differ by at most one 8-bit level (2/255).
    reference = preprocess_frame(bgr, width=24, height=16)
    for frame in variants:
        np.testing.assert_allclose(
            preprocess_frame(frame, width=24, height=16), reference, atol=2 / 255 + 1e-6
        )
    np.testing.assert_array_equal(reference[0], reference[1])


def test_resize_to_model_resolution_from_odd_sizes():
    frame = np.full((375, 1242, 3), 128, np.uint8)
    out = preprocess_frame(frame, width=640, height=192)
    assert out.shape == (3, 192, 640)
    np.testing.assert_allclose(out, 128 / 255 * 2 - 1, atol=1e-6)
    small = preprocess_frame(np.full((10, 11), 255, np.uint8), width=64, height=32)
    assert small.shape == (3, 32, 64)
    np.testing.assert_allclose(small, 1.0)


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        (np.zeros((4, 4, 2), np.uint8), "expected a frame of shape"),
        (np.zeros((4,), np.uint8), "expected a frame of shape"),
        (np.zeros((4, 4), np.int32), "dtype int32"),
        (np.zeros((1, 4), np.uint8), "too small"),
    ],
)
def test_bad_frames(frame, message):
    with pytest.raises(InputError, match=message):
        preprocess_frame(frame, width=8, height=8)
