"""Photometric augmentation: alike over a chunk, off for validation, saved in config.json, cache-aware."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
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


def test_mirrored_motion_is_the_motion_seen_in_a_mirror():
    from deepvo.runtime.poses.se3 import pose_to_vec6, vec6_to_pose
    from deepvo.training.augment import mirror_motions

    rng = np.random.default_rng(4)
    motions = np.concatenate([rng.uniform(-0.3, 0.3, (20, 3)), rng.uniform(-2, 2, (20, 3))], axis=1)
    S = np.diag([-1.0, 1.0, 1.0, 1.0])  # x -> -x
    np.testing.assert_allclose(
        mirror_motions(motions), pose_to_vec6(S @ vec6_to_pose(motions) @ S), atol=1e-12
    )


def _plane_flow(motion_6: np.ndarray, *, width: int, height: int, focal: float, depth: float) -> np.ndarray:
    """(2, H, W) exact flow, prev to curr, of a fronto-parallel plane for a camera moving by T_prev_curr."""
    from deepvo.runtime.camera.intrinsics import CameraIntrinsics
    from deepvo.runtime.poses.se3 import invert, vec6_to_pose
    from deepvo.runtime.synth.flow import flow_from_depth

    # The principal point on the centre line, where mirroring is exact.
    camera = CameraIntrinsics(
        fx=focal, fy=focal, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height
    )
    plane = np.full((height, width), depth)
    return flow_from_depth(plane, invert(vec6_to_pose(motion_6)), camera)


def test_mirrored_flow_is_the_flow_of_the_mirrored_motion():
    from deepvo.training.augment import mirror_flow, mirror_motions

    motion = np.array([0.03, -0.01, 0.02, 0.3, -0.05, 1.2])  # turning, pitching, rolling, forward and right
    size = dict(width=96, height=32, focal=60.0, depth=15.0)
    flow = _plane_flow(motion, **size)[None]  # (1, 2, H, W); NaN where a point leaves the image
    mirrored = _plane_flow(mirror_motions(motion[None])[0], **size)[None]
    assert np.nanmax(np.abs(flow - mirrored)) > 1.0  # the mirror is not a no-op on this motion
    np.testing.assert_allclose(mirror_flow(flow), mirrored, atol=1e-4)


def test_mirroring_flips_a_training_chunk_with_its_targets_only_where_asked(synth_data, train_config):
    from deepvo.training.data import ChunkDataset, open_sequences

    class Flows:  # a stand-in cache: a distinct flow field per pair
        def load(self, a, b):
            rng = np.random.default_rng(int(a.stem))
            return rng.normal(0, 3, (2, 64, 192)).astype(np.float32)

    seqs = open_sequences(synth_data, ["00"], camera=0, chunk_frames=5)
    common = dict(sequences=seqs, chunk_frames=5, overlap=1, width=192, height=64)
    for cache, key in ((None, "frames"), (Flows(), "flow")):
        plain = ChunkDataset(**common, cache=cache)[1]
        flipped = ChunkDataset(**common, cache=cache, mirror=1.0)[1]
        np.testing.assert_array_equal(
            flipped["targets"].numpy(), plain["targets"].numpy() * [-1, 1, -1, -1, 1, 1]
        )
        expected = plain[key].numpy()[..., ::-1].copy()
        if key == "flow":
            expected[:, 0] *= -1
        np.testing.assert_array_equal(flipped[key].numpy(), expected)
    assert train_config(mirror=0.5).mirror == 0.5
    with pytest.raises(InputError, match="mirror must be a finite number in \\[0, 1\\]"):
        train_config(mirror=1.5)
    with pytest.raises(InputError, match="stateful training cannot mirror"):
        train_config(mirror=0.5, stateful=True)


def test_mirrored_training_is_saved_and_leaves_validation_plain(
    tmp_path, dis_config, train_config, synth_data
):
    import torch

    from deepvo.training.data import open_sequences
    from deepvo.training.setup import Processes, make_loaders
    from deepvo.training.train import train

    cfg = train_config(mirror=0.5, max_epochs=1, cache_dir=str(tmp_path / "cache"))
    train(dis_config(), cfg, out_dir=tmp_path / "run")
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["train"]["mirror"] == 0.5
    seqs = open_sequences(synth_data, ["00"], camera=0, chunk_frames=5)
    procs = Processes(ddp=False, rank=0, world_size=1, device=torch.device("cpu"), use_amp=False)
    loaders = make_loaders(seqs, seqs, cfg=cfg, model_config=dis_config(), cache=None, procs=procs)
    assert (loaders.train.dataset.mirror, loaders.val.dataset.mirror) == (0.5, 0.0)
