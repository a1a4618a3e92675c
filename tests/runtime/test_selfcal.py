"""Focal self-calibration: right where the motion reveals the focal, not confident where it does not."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from deepvo.runtime.camera.selfcal import estimate_focal, focal_from_hfov
from deepvo.runtime.sources.readers import parse_source
from deepvo.runtime.stream.selfcal_pass import calibrate_focal

WIDTH, HEIGHT, FOCAL = 1226, 370, 707.0


def _project(points, focal, cx_px=WIDTH / 2):
    return points[:, :2] / points[:, 2:3] * focal + [cx_px, HEIGHT / 2]


def _pairs(motions, *, noise_px=0.2, seed=0, focal=FOCAL, cx_px=WIDTH / 2):
    """Pixel tracks of random points in front of a camera of this focal, before and after each (R, t): X2 = R X1 + t."""
    rng = np.random.default_rng(seed)
    pairs = []
    for R, t in motions:
        X1 = np.column_stack([rng.uniform(-25, 25, 500), rng.uniform(-3, 2, 500), rng.uniform(5, 60, 500)])
        X2 = X1 @ R.T + t
        p1, p2 = _project(X1, focal, cx_px), _project(X2, focal, cx_px)
        inside = np.all((p1 >= 0) & (p1 < [WIDTH, HEIGHT]) & (p2 >= 0) & (p2 < [WIDTH, HEIGHT]), axis=1)
        inside &= X2[:, 2] > 1
        pairs.append(
            (
                p1[inside] + rng.normal(0, noise_px, (inside.sum(), 2)),
                p2[inside] + rng.normal(0, noise_px, (inside.sum(), 2)),
            )
        )
    return pairs


def test_general_rotations_give_the_focal_within_5_percent_and_confident():
    # Turning 8-12 deg about axes that are not the optical axis and translating forward: the focal
    # is observable, and does not move with the principal point (1.014x; 0.992-1.043x with it 1 % of
    # the width to either side). At 4 deg it is 1.013x but moves to 0.983-1.066x.
    estimate = estimate_focal(
        _pairs(_general_motions(np.random.default_rng(1), 20, turn_deg=(8.0, 12.0))),
        width=WIDTH,
        height=HEIGHT,
    )
    assert estimate.confident, estimate.reason
    assert abs(estimate.fx_px / FOCAL - 1) < 0.05
    assert estimate.confidence >= 0.9 and estimate.pairs_used == 20


def test_straight_driving_is_not_confident_and_gives_no_number():
    motions = [(np.eye(3), np.array([0.0, 0.0, 1.0]))] * 20
    estimate = estimate_focal(_pairs(motions), width=WIDTH, height=HEIGHT)
    assert not estimate.confident
    assert estimate.fx_px is None and estimate.pairs_used == 0
    assert "not observable" in estimate.reason


@pytest.mark.parametrize("turn_deg", [1.5, 3.0, 6.0])
def test_a_level_camera_in_a_curve_is_not_confident(turn_deg):
    # A forward-looking camera on a circle (a level car in a steady curve), turning this much per
    # pair under 0.2 px noise. At 3 and 6 degrees the estimate is right with the principal point at
    # the centre, but a car's yaw trades the focal against the principal point's column (6 deg:
    # 0.92-1.08x with it 1 % of the width either side), so it is not confident; at 1.5 degrees the
    # cost is flat.
    motions = []
    for _ in range(20):
        yaw = math.radians(turn_deg)
        R = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
        chord = np.array([math.sin(yaw / 2), 0.0, math.cos(yaw / 2)])  # C2 in frame 1, along the arc's chord
        motions.append((R, -R @ chord))
    estimate = estimate_focal(_pairs(motions), width=WIDTH, height=HEIGHT)
    assert estimate.fx_px is not None and math.isfinite(estimate.fx_px)
    assert not estimate.confident
    if turn_deg >= 3.0:
        assert abs(estimate.fx_px / FOCAL - 1) < 0.02
        assert estimate.reason.startswith("the focal trades against the principal point"), estimate.reason
    else:
        assert estimate.reason.startswith("the cost is flat"), estimate.reason


def _general_motions(rng, count, *, turn_deg=(4.0, 4.0)):
    """``count`` turns about random axes, by ``turn_deg`` (a range), each with a forward step."""
    motions = []
    for _ in range(count):
        axis = rng.normal(size=3)
        R = cv2.Rodrigues(axis / np.linalg.norm(axis) * math.radians(rng.uniform(*turn_deg)))[0]
        motions.append((R, np.array([0.05, 0.0, 1.0]) + rng.normal(0, 0.05, 3)))
    return motions


def test_two_pairs_of_another_camera_do_not_outvote_twenty():
    # Two pairs seen through a 1.5x longer focal with a tenth of the noise: uncapped, their sharp
    # cost curves outweighed the twenty others (the estimate came out 1.50x); each is one vote now.
    rng = np.random.default_rng(1)
    good = _pairs(_general_motions(rng, 20))
    odd = _pairs(_general_motions(rng, 2), noise_px=0.02, seed=5, focal=FOCAL * 1.5)
    estimate = estimate_focal(good + odd, width=WIDTH, height=HEIGHT)
    assert estimate.pairs_used == 22
    assert abs(estimate.fx_px / FOCAL - 1) < 0.05


def test_pairs_turning_on_the_spot_by_less_than_the_minimum_are_not_used():
    # Hardly any translation: the cheirality test cannot tell the 0.3 deg turn from its twin turned
    # half round the baseline, and a 180 deg "turn" used to pass the minimum (9 of these 20 pairs).
    R = cv2.Rodrigues(np.array([0.0, math.radians(0.3), 0.0]))[0]
    estimate = estimate_focal(
        _pairs([(R, np.array([0.0, 0.0, -0.01]))] * 20, seed=3), width=WIDTH, height=HEIGHT
    )
    assert estimate.pairs_used == 0 and not estimate.confident
    assert "not observable" in estimate.reason


def test_clean_tracks_give_the_focal_between_grid_points():
    # Nearly noiseless pairs have cost curves sharper than the grid: capped on a coarse grid they
    # were flat at both neighbours and the answer snapped to a grid point, 5-6 % off.
    for seed in (1, 2):
        pairs = _pairs(
            _general_motions(np.random.default_rng(seed), 20, turn_deg=(4.0, 8.0)), noise_px=0.01, seed=seed
        )
        estimate = estimate_focal(pairs, width=WIDTH, height=HEIGHT)
        assert abs(estimate.fx_px / FOCAL - 1) < 0.03, estimate.fx_px / FOCAL


def test_the_turn_of_a_pair_is_its_smaller_rotation():
    # Turning 1 deg on the spot: all 20 pairs count. With cheirality's choice (recoverPose) some
    # came out turned 180 deg the other way and were dropped as implausible.
    R = cv2.Rodrigues(np.array([0.0, math.radians(1.0), 0.0]))[0]
    estimate = estimate_focal(
        _pairs([(R, np.array([0.0, 0.0, -0.01]))] * 20, seed=3), width=WIDTH, height=HEIGHT
    )
    assert estimate.pairs_used == 20


def test_pairs_turning_past_the_maximum_are_left_out():
    # Rolls of 25-30 deg about the optical axis keep their tracks in view (325-360 of each pair).
    rng = np.random.default_rng(4)
    rolls = [
        (
            cv2.Rodrigues(np.array([0.0, 0.0, math.radians(rng.uniform(25.0, 30.0))]))[0],
            np.array([0.0, 0.0, 1.0]),
        )
        for _ in range(5)
    ]
    estimate = estimate_focal(_pairs(_general_motions(rng, 12) + rolls), width=WIDTH, height=HEIGHT)
    assert estimate.pairs_used == 12


def test_a_principal_point_off_the_centre_keeps_a_pinned_focal_and_unpins_a_cars():
    # The tracks of a lens whose principal point is 0.9 % of the width right of the centre (KITTI's
    # offset), read as if it were centred: turns about random axes still give the focal, confident;
    # a level car's turns give no confident answer.
    cx_px = WIDTH / 2 + 0.009 * WIDTH
    general = _pairs(_general_motions(np.random.default_rng(1), 20, turn_deg=(8.0, 12.0)), cx_px=cx_px)
    estimate = estimate_focal(general, width=WIDTH, height=HEIGHT)
    assert estimate.confident and abs(estimate.fx_px / FOCAL - 1) < 0.05, estimate.reason
    yaw = math.radians(6.0)
    R = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
    curve = [(R, -R @ np.array([math.sin(yaw / 2), 0.0, math.cos(yaw / 2)]))] * 20
    estimate = estimate_focal(_pairs(curve, cx_px=cx_px), width=WIDTH, height=HEIGHT)
    assert not estimate.confident


def test_every_pair_opencv_cannot_fit_says_so(monkeypatch):
    def failing(*args, **kwargs):
        raise cv2.error("setModelParameters: !model.empty()")

    monkeypatch.setattr(cv2, "findFundamentalMat", failing)
    pairs = _pairs(_general_motions(np.random.default_rng(1), 5))
    estimate = estimate_focal(pairs, width=WIDTH, height=HEIGHT)
    assert estimate.fx_px is None and not estimate.confident
    assert estimate.reason == "OpenCV could not fit any of the 5 pairs with tracks"


def test_a_pair_opencv_cannot_fit_is_left_out(monkeypatch):
    # OpenCV's USAC raises on some degenerate point sets (seen on a winding dashcam drive) instead
    # of returning no model; that pair is dropped and the others still give the focal.
    rng = np.random.default_rng(1)
    pairs = _pairs(_general_motions(rng, 20))
    fit = cv2.findFundamentalMat
    calls = []

    def failing_first(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise cv2.error("setModelParameters: !model.empty()")
        return fit(*args, **kwargs)

    monkeypatch.setattr(cv2, "findFundamentalMat", failing_first)
    estimate = estimate_focal(pairs, width=WIDTH, height=HEIGHT)
    assert len(calls) == 20
    assert estimate.pairs_used == 19
    assert abs(estimate.fx_px / FOCAL - 1) < 0.05
    assert estimate.reason.endswith("; OpenCV could not fit 1 of the 20 pairs with tracks")


def test_pairs_with_too_few_tracks_say_so():
    # A black or tiny video leaves the tracker a handful of corners: the reason is that, not straight driving.
    pairs = _pairs([(np.eye(3), np.array([0.0, 0.0, 1.0]))] * 5)
    estimate = estimate_focal([(p1[:10], p2[:10]) for p1, p2 in pairs], width=WIDTH, height=HEIGHT)
    assert estimate.fx_px is None and not estimate.confident
    assert estimate.reason == "no pair of 5 has 40 tracks (frames too small, flat or dark)"


def test_no_pairs_give_no_answer():
    estimate = estimate_focal([], width=WIDTH, height=HEIGHT)
    assert not estimate.confident and estimate.fx_px is None and estimate.confidence == 0.0
    assert estimate.reason == "no frame pairs"
    assert focal_from_hfov(90.0, 1000) == pytest.approx(500.0)


def test_the_straight_dash_video_falls_back_to_the_default(shared_data):
    video = shared_data / "video" / "solidWhiteRight.mp4"
    calibration = calibrate_focal(parse_source(str(video)))
    assert calibration.defaulted
    assert calibration.intrinsics.hfov_deg == 58.0
    assert "self-calibration not confident" in calibration.intrinsics.origin


def test_a_rejected_estimate_is_reported_with_its_reason(tmp_path):
    # A texture sliding sideways past the camera looks like a turn with an endless focal: the pass
    # rejects it (the minimum sits at the range's edge) and the camera's origin still says what it found.
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (400, 1200)).astype(np.uint8), (0, 0), 2)
    for i in range(40):
        cv2.imwrite(str(tmp_path / f"{i:06d}.png"), texture[40:280, 10 + 12 * i : 330 + 12 * i])
    calibration = calibrate_focal(parse_source(str(tmp_path)))
    assert calibration.defaulted and calibration.intrinsics.hfov_deg == 58.0
    origin = calibration.intrinsics.origin
    assert "self-calibration not confident: 30.0 deg, confidence " in origin, origin
    assert origin.endswith("the cost is lowest at the edge of the searched 30-120 deg"), origin
