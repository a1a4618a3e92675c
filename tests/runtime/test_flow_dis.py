"""DIS flow on preprocessed frames recovers a known shift."""

from __future__ import annotations

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.model.flow_dis import DisFlow, gray_u8
from deepvo.runtime.model.preprocess import preprocess_frame


def textured(height: int, width: int, seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, (height // 4, width // 4), dtype=np.uint8)
    return cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)


def test_gray_matches_the_input_gray_image():
    gray = textured(64, 96)
    np.testing.assert_array_equal(gray_u8(preprocess_frame(gray, width=96, height=64)), gray)


def test_dis_recovers_a_pure_translation():
    big = textured(96, 224)
    frame1 = preprocess_frame(big[16:80, 16:208], width=192, height=64)
    frame2 = preprocess_frame(big[16:80, 13:205], width=192, height=64)  # content moves 3 px right
    flow = DisFlow(preset="medium")(frame1, frame2)
    assert flow.shape == (2, 64, 192) and flow.dtype == np.float32
    interior = flow[:, 8:-8, 8:-8]
    assert np.median(interior[0]) == pytest.approx(3.0, abs=0.2)
    assert np.median(interior[1]) == pytest.approx(0.0, abs=0.2)


def test_dis_is_deterministic():
    frame1 = preprocess_frame(textured(64, 192, 1), width=192, height=64)
    frame2 = preprocess_frame(textured(64, 192, 2), width=192, height=64)
    np.testing.assert_array_equal(DisFlow()(frame1, frame2), DisFlow()(frame1, frame2))


def test_unknown_preset():
    with pytest.raises(InputError, match="unknown DIS preset 'slow'"):
        DisFlow(preset="slow")
