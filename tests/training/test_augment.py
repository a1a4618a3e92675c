"""Photometric augmentation: alike over a chunk, off for validation, saved in config.json, cache-aware."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepvo.runtime.core.errors import InputError
from deepvo.training.augment import PhotometricAugmentation, augment_frames
from deepvo.training.config import TrainConfig


def _frames(n: int = 3) -> np.ndarray:
    rng = np.random.default_rng(0)
    one = rng.uniform(-0.8, 0.8, (3, 16, 24)).astype(np.float32)
    return np.stack([one] * n)  # (T, 3, H, W): identical frames


def test_all_zero_changes_nothing():
    frames = _frames()
    assert not PhotometricAugmentation().enabled
    assert augment_frames(frames, PhotometricAugmentation(), np.random.default_rng(1)) is frames


def test_brightness_contrast_and_gamma_apply_alike_to_every_frame_of_a_chunk():
    frames = _frames()
    augmentation = PhotometricAugmentation(brightness=0.2, contrast=0.4, gamma=0.4)
    out = augment_frames(frames, augmentation, np.random.default_rng(3))
    assert out.shape == frames.shape and out.dtype == np.float32
    assert np.abs(out - frames).max() > 0.01  # it changed the frames ...
    np.testing.assert_array_equal(out[0], out[1])  # ... identically: a pair stays a pair
    np.testing.assert_array_equal(out[0], out[2])
    assert out.min() >= -1.0 and out.max() <= 1.0
    # A monotonic intensity map: the order of pixel values survives (ties aside).
    a, b = frames[0].ravel(), out[0].ravel()
    order = np.argsort(a)
    assert np.all(np.diff(b[order]) >= -1e-6)


def test_noise_is_drawn_per_frame_and_draws_differ_per_chunk():
    frames = _frames()
    augmentation = PhotometricAugmentation(noise_std=0.05)
    out = augment_frames(frames, augmentation, np.random.default_rng(5))
    assert np.abs(out[0] - out[1]).max() > 0.0
    again = augment_frames(frames, augmentation, np.random.default_rng(5))
    np.testing.assert_array_equal(out, again)  # a seed fixes it
    other = augment_frames(frames, PhotometricAugmentation(brightness=0.3), np.random.default_rng(6))
    assert not np.allclose(other, out)


@pytest.mark.parametrize("bad", [{"brightness": -0.1}, {"gamma": 2.0}, {"noise_std": "x"}])
def test_out_of_range_settings_are_input_errors(bad):
    with pytest.raises(InputError, match="augment"):
        PhotometricAugmentation(**bad)


def test_train_config_keeps_augment_through_its_dict(train_config):
    config = train_config(augment={"brightness": 0.1, "noise_std": 0.01})
    assert config.augment == PhotometricAugmentation(brightness=0.1, noise_std=0.01)
    data = json.loads(json.dumps(config.to_dict()))
    assert data["augment"] == {"brightness": 0.1, "contrast": 0.0, "gamma": 0.0, "noise_std": 0.01}
    assert TrainConfig.from_dict(data) == config
    # A checkpoint written before augmentation existed reads as "off".
    del data["augment"]
    assert not TrainConfig.from_dict(data).augment.enabled


def test_augmented_training_bypasses_the_cache_and_validation_stays_plain(
    tmp_path, dis_config, train_config, synth_data
):
    from deepvo.training.data import ChunkDataset, open_sequences
    from deepvo.training.train import train

    augment = {"brightness": 0.2, "contrast": 0.3, "gamma": 0.3, "noise_std": 0.02}
    cfg = train_config(augment=augment, max_epochs=1, cache_dir=str(tmp_path / "cache"))
    result = train(dis_config(), cfg, out_dir=tmp_path / "run")
    assert np.isfinite(float(result.history[0]["train_loss"]))
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["train"]["augment"] == augment
    # The cache holds the validation pairs (01: 12) and none of the augmented training split (00).
    entries = list((tmp_path / "cache").rglob("*.flow"))
    assert len(entries) == 12

    seqs = open_sequences(synth_data, ["00"], camera=0, chunk_frames=5)
    plain = ChunkDataset(sequences=seqs, chunk_frames=5, overlap=1, width=192, height=64)
    augmented = ChunkDataset(
        sequences=seqs, chunk_frames=5, overlap=1, width=192, height=64, augment=cfg.augment
    )
    assert not np.allclose(plain[0]["frames"].numpy(), augmented[0]["frames"].numpy())
    with pytest.raises(InputError, match="flow cache"):
        ChunkDataset(
            sequences=seqs,
            chunk_frames=5,
            overlap=1,
            width=192,
            height=64,
            cache=object(),
            augment=cfg.augment,
        )
