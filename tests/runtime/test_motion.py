"""The motion strategies: the per-pair choice between the head's motion, geometry and standstill, and their state."""

from __future__ import annotations

import numpy as np
import pytest

from deepvo.runtime.camera.intrinsics import KITTI_INTRINSICS, CameraIntrinsics, IntrinsicsSpec
from deepvo.runtime.errors import InputError
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.model.session import VisualOdometer
from deepvo.runtime.motion import hybrid as hybrid_module
from deepvo.runtime.motion.epipolar import TwoViewMotion
from deepvo.runtime.motion.head import HeadMotion
from deepvo.runtime.motion.hybrid import HybridMotion
from deepvo.runtime.motion.modes import MOTION_MODES, motion_strategy
from deepvo.runtime.motion.road import RoadMeasurement
from deepvo.runtime.motion.tracking import TrackingView
from deepvo.runtime.poses.se3 import euler_to_matrix, matrix_to_euler

HEAD = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.9])
K = KITTI_INTRINSICS
SPEC = IntrinsicsSpec("test", fx_fy_cx_cy=(K.fx, K.fy, K.cx, K.cy))


def estimator(**options) -> HybridMotion:
    motion = HybridMotion(odometer=None, intrinsics=SPEC, width=192, height=64, **options)
    motion.set_source_size(width=K.width, height=K.height)
    return motion


def frame(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (3, 64, 192)).astype(np.float32)


def head() -> np.ndarray:
    return HEAD


def test_deepvo_mode_is_the_head_exactly():
    motion = HeadMotion(odometer=None)
    motion.start(frame())
    out, label, scale = motion.pair_motion(frame(1), np.zeros((1, 2, 64, 192), np.float32), head)
    assert (label, scale) == ("head", "head") and out is HEAD


def test_standstill_is_zero_motion_and_noise_falls_back_to_the_head():
    motion = estimator()
    motion.start(frame())
    out, label, scale = motion.pair_motion(frame(1), np.zeros((1, 2, 64, 192), np.float32), head)
    assert (label, scale) == ("static", "none") and not out.any()
    noise = np.random.default_rng(2).normal(0, 5, (1, 2, 64, 192)).astype(np.float32)
    out, label, scale = motion.pair_motion(frame(2), noise, head)  # no camera motion explains random flow
    assert (label, scale) == ("head", "head")
    np.testing.assert_array_equal(out, HEAD)


def test_too_little_parallax_keeps_the_rotation_and_does_not_move():
    # A car that only turns (or stands and turns): the flow is that of a rotation, for every depth.
    motion = estimator()
    camera = K.scaled(width=192, height=64)
    R_prev_curr = euler_to_matrix(np.array([0.02, -0.004, 0.001]))
    v, u = np.mgrid[0:64, 0:192].astype(np.float64)
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1)
    turned = rays @ R_prev_curr  # X_curr = R_prev_curr^T X_prev, row vectors
    flow = np.stack(
        [
            camera.fx * turned[..., 0] / turned[..., 2] + camera.cx - u,
            camera.fy * turned[..., 1] / turned[..., 2] + camera.cy - v,
        ]
    )[None].astype(np.float32)
    motion.start(frame())
    out, label, scale = motion.pair_motion(frame(1), flow, head)
    assert (label, scale) == ("rotation", "none")
    np.testing.assert_allclose(out[:3], matrix_to_euler(R_prev_curr), atol=1e-4)
    assert not out[3:].any()


def test_options_are_checked():
    with pytest.raises(InputError, match="motion mode"):
        motion_strategy("magic", odometer=None, intrinsics=SPEC)
    with pytest.raises(InputError, match="scale source"):
        estimator(scale="gps")
    with pytest.raises(InputError, match="camera height"):
        estimator(camera_height_m=0.0)


# ------------------------------------------------------------ each strategy owns its stream's state


@pytest.fixture(scope="module")
def stateful_model(make_model):
    # The head's output shows its LSTM state and the flow, so a shared state or frame would show too.
    return make_model(state_reset_period=3, state_gain=0.25, flow_gain=0.5)


def strategy(mode: str, odometer):
    return motion_strategy(mode, odometer=odometer, intrinsics=IntrinsicsSpec("test", hfov_deg=60.0))


def pairs(motion, images) -> list[tuple[np.ndarray, str, str]]:
    """(motion_6, motion label, scale label) of each pair the strategy is stepped through."""
    out = []
    for image in images:
        chw = preprocess_frame(image, width=motion.odometer.width, height=motion.odometer.height)
        step = motion.step(chw, image)
        if step is not None:
            out.append((step.motion_6, step.motion, step.scale))
    return out


def assert_same_pairs(got, expected) -> None:
    assert [label for _, *label in got] == [label for _, *label in expected]
    np.testing.assert_array_equal(np.stack([m for m, *_ in got]), np.stack([m for m, *_ in expected]))


@pytest.mark.parametrize("mode", MOTION_MODES)
def test_two_strategies_on_one_odometer_keep_their_own_frames_and_head_state(
    stateful_model, make_frames, mode
):
    odometer = VisualOdometer(model_dir=stateful_model, provider="cpu", threads=1)
    streams = (make_frames(9, shift_px=3, seed=1), make_frames(9, shift_px=1, seed=2))
    alone = [pairs(strategy(mode, odometer), images) for images in streams]
    assert not np.array_equal(alone[0][-1][0], alone[1][-1][0])  # the two streams move differently
    both = [strategy(mode, odometer), strategy(mode, odometer)]
    interleaved = ([], [])
    for frames in zip(*streams):
        for motion, image, out in zip(both, frames, interleaved):
            out.extend(pairs(motion, [image]))
    for got, expected in zip(interleaved, alone):
        assert_same_pairs(got, expected)


@pytest.mark.parametrize("mode", MOTION_MODES)
def test_reset_forgets_the_previous_frame_the_head_state_and_what_the_mode_learnt(
    stateful_model, make_frames, mode
):
    odometer = VisualOdometer(model_dir=stateful_model, provider="cpu", threads=1)
    first, second = make_frames(8, shift_px=2, seed=4), make_frames(8, shift_px=3, seed=5)
    fresh = strategy(mode, odometer)
    expected = pairs(fresh, second)
    used = strategy(mode, odometer)
    pairs(used, first)
    used.reset()
    # Without a previous frame the second stream's first frame makes no pair: as many pairs as fresh.
    assert_same_pairs(pairs(used, second), expected)
    if mode == "hybrid":
        assert used.attitude.readings == fresh.attitude.readings
        assert used.filter.value == fresh.filter.value


def test_deepvo_mode_checks_the_scale_options_too():
    with pytest.raises(InputError, match="scale source"):
        motion_strategy("deepvo", odometer=None, intrinsics=SPEC, scale="gps")
    assert isinstance(motion_strategy("deepvo", odometer=None, intrinsics=SPEC), HeadMotion)


def test_hybrid_reset_forgets_the_scale_and_the_road(monkeypatch, tiny_model, make_frames):
    # The geometry is scripted (a forward pair, a road reading while `road` has one), so the hybrid
    # learns a scale and an attitude in the first stream; a second one after reset() has neither.
    forward = np.array([0.0, -np.sin(np.radians(5.0)), np.cos(np.radians(5.0))])
    road = {"tau": 0.8}

    def two_view(flow, camera, config, *, texture=None):
        return TwoViewMotion(
            "essential", np.eye(3), forward.copy(), np.zeros((0, 2)), np.zeros((0, 2)), 99, 99, 5.0
        )

    def measure(*args, **kwargs):
        tau = road["tau"]
        return (
            None
            if tau is None
            else RoadMeasurement(tau, np.zeros((8, 2)), np.full(8, tau), np.ones(8, bool), np.zeros(2))
        )

    monkeypatch.setattr(hybrid_module, "estimate_two_view", two_view)
    monkeypatch.setattr(hybrid_module, "measure_road", measure)
    motion = strategy("hybrid", VisualOdometer(model_dir=tiny_model, provider="cpu"))
    images = make_frames(8)
    assert [scale for *_, scale in pairs(motion, images)] == ["ground"] * 7
    assert motion.attitude.readings == 7 and motion.filter.value is not None and motion.last_pair is not None
    motion.reset()
    assert motion.attitude.readings == 0 and motion.filter.value is None and motion.last_pair is None
    road["tau"] = None
    # No road now, and no scale of the stream before to carry: the head's norm from the first pair.
    assert [scale for *_, scale in pairs(motion, images[:4])] == ["head"] * 3


# ------------------------------------------------------------------------ the road's tracking image


def test_tracking_pixels_map_back_to_the_distorted_source_and_the_horizon_is_square_to_the_normal():
    import cv2

    source = CameraIntrinsics(700.0, 700.0, 470.0, 275.0, 960, 540, distortion=(-0.25, 0.08, 0.001, -0.001))
    view = TrackingView(source=source, width_px=480)
    assert (view.camera.width, view.camera.height) == (480, 270) and not view.camera.distortion
    # Source pixels, undistorted into the half-size pinhole tracking image, come back where they were.
    source_px = np.array([[100.0, 400.0], [470.0, 500.0], [880.0, 300.0]])
    rays = cv2.undistortPoints(source_px[:, None], source.K, np.array(source.distortion)).reshape(-1, 2)
    tracking_px = rays * [view.camera.fx, view.camera.fy] + [view.camera.cx, view.camera.cy]
    np.testing.assert_allclose(view.to_source(tracking_px), source_px, atol=0.05)
    image = view.image(np.zeros((3, 64, 192), np.float32), np.full((540, 960, 3), 200, np.uint8))
    assert image.shape == (270, 480) and image.dtype == np.float32 and image[135, 240] == 200.0
    normal = np.array([0.0, np.cos(0.1), np.sin(0.1)])  # a road pitched 0.1 rad to the camera
    for u, v in view.horizon_px(normal):
        ray = np.array([(u - source.cx) / source.fx, (v - source.cy) / source.fy, 1.0])
        assert abs(ray @ normal) < 1e-12


def test_the_essential_matrix_gets_the_previous_model_frames_texture(monkeypatch, tiny_model, make_frames):
    from deepvo.runtime.model.flow_dis import gray_u8
    from deepvo.runtime.motion.epipolar import estimate_two_view, texture_score

    seen = []

    def two_view(flow, camera, config, *, texture=None):
        seen.append(texture)
        return estimate_two_view(flow, camera, config, texture=texture)

    monkeypatch.setattr(hybrid_module, "estimate_two_view", two_view)
    motion = strategy("hybrid", VisualOdometer(model_dir=tiny_model, provider="cpu"))
    images = make_frames(4)
    pairs(motion, images)
    frames = [
        preprocess_frame(image, width=motion.odometer.width, height=motion.odometer.height)
        for image in images
    ]
    assert len(seen) == 3
    for texture, previous in zip(seen, frames):
        np.testing.assert_array_equal(texture, texture_score(gray_u8(previous)))


def test_head_scale_makes_no_tracking_image(monkeypatch, tiny_model, make_frames):
    # The tracking image and its gradient serve only the road scale: --scale head skips them.
    made = []
    image = TrackingView.image
    monkeypatch.setattr(TrackingView, "image", lambda self, *args: made.append(1) or image(self, *args))
    odometer = VisualOdometer(model_dir=tiny_model, provider="cpu")
    images = make_frames(4)
    for scale, expected in (("head", 0), ("ground", 4)):
        made.clear()
        motion = motion_strategy(
            "hybrid", odometer=odometer, intrinsics=IntrinsicsSpec("test", hfov_deg=60.0), scale=scale
        )
        labels = [label for _, _, label in pairs(motion, images)]
        assert len(labels) == 3 and (scale == "ground" or set(labels) <= {"head", "none"}), labels
        assert len(made) == expected, scale
