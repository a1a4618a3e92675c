"""The road scale (motion.road): tau from an exact two-view road, lane lines that give nothing, the learnt attitude.

The pairs are ray-cast: a textured road plane under a pinhole camera pitched down, seen from two
poses a known distance apart, so the truth does not come from the code's own homography.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepvo.runtime.camera.intrinsics import CameraIntrinsics
from deepvo.runtime.motion import road as road_module
from deepvo.runtime.motion.road import RoadAttitude, RoadConfig, RoadFootprint, measure_road, radial_gradient
from deepvo.runtime.poses.se3 import euler_to_matrix

WIDTH, HEIGHT = 480, 270  # RoadConfig's tracking width, 16:9
HFOV_DEG = 58.0
PITCH_DOWN_DEG = 5.0
CAMERA_HEIGHT_M = 1.3
TEXTURE_M_PER_PX = 0.02
SUPERSAMPLE = 2  # rendered at twice the size and shrunk with INTER_AREA, as a camera integrates


def pinhole(width: int = WIDTH, height: int = HEIGHT) -> CameraIntrinsics:
    f = 0.5 * width / np.tan(np.radians(HFOV_DEG) / 2)
    return CameraIntrinsics(f, f, width / 2, height / 2, width, height)


def road_frame(pitch_down_deg: float = PITCH_DOWN_DEG) -> tuple[np.ndarray, np.ndarray]:
    """(normal, forward): the road's unit normal (down) and the car's forward axis, in the camera frame."""
    p = np.radians(pitch_down_deg)
    return np.array([0.0, np.cos(p), np.sin(p)]), np.array([0.0, -np.sin(p), np.cos(p)])


def asphalt(seed: int = 0, *, across_m: float = 16.0, along_m: float = 80.0) -> np.ndarray:
    """Grain at three scales (4 cm, 16 cm, 64 cm), so far rows still hold structure the camera resolves."""
    rng = np.random.default_rng(seed)
    shape = (int(along_m / TEXTURE_M_PER_PX), int(across_m / TEXTURE_M_PER_PX))
    texture = np.zeros(shape, np.float32)
    for sigma_px, gain in ((2, 1.0), (8, 1.5), (32, 2.0)):
        layer = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma_px)
        texture += gain * layer / layer.std()
    return np.clip(128 + 18 * texture, 0, 255).astype(np.float32)


def render(
    texture: np.ndarray,
    *,
    camera: CameraIntrinsics,
    centre_m: np.ndarray,
    R_curr_prev: np.ndarray,
    normal: np.ndarray,
    forward: np.ndarray,
    height_m: float = CAMERA_HEIGHT_M,
) -> np.ndarray:
    """The road texture seen by a camera at ``centre_m`` (previous camera's frame), ``X_curr = R (X_prev - centre)``."""
    s = SUPERSAMPLE
    v, u = np.mgrid[0 : camera.height * s, 0 : camera.width * s].astype(np.float64)
    rays = np.stack(
        [((u + 0.5) / s - 0.5 - camera.cx) / camera.fx, ((v + 0.5) / s - 0.5 - camera.cy) / camera.fy],
        -1,
    )
    rays = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], -1) @ R_curr_prev  # prev-frame directions
    down = rays @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        points = centre_m + rays * ((height_m - centre_m @ normal) / down)[..., None]
    lateral = points @ np.cross(normal, forward)
    ahead = points @ forward
    map_x = (lateral / TEXTURE_M_PER_PX + texture.shape[1] / 2).astype(np.float32)
    map_y = (ahead / TEXTURE_M_PER_PX).astype(np.float32)
    sky = ~(down > 1e-6)
    map_x[sky], map_y[sky] = -1e4, -1e4
    image = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderValue=200.0)
    return cv2.resize(image, (camera.width, camera.height), interpolation=cv2.INTER_AREA)


def road_pair(tau: float, *, yaw_deg: float = 0.3, texture: np.ndarray | None = None, seed: int = 0):
    """Previous and current frames of a drive ``tau`` camera heights forward, turning by ``yaw_deg``.

    Returns (prev, curr, camera, normal, R, t) with ``X_curr = R X_prev + tau h t`` and ``t`` a unit vector.
    """
    camera = pinhole()
    normal, forward = road_frame()
    texture = asphalt(seed) if texture is None else texture
    R = euler_to_matrix(np.array([np.radians(yaw_deg), 0.0, 0.0])).T  # X_curr = R X_prev
    centre = tau * CAMERA_HEIGHT_M * forward
    prev = render(
        texture, camera=camera, centre_m=np.zeros(3), R_curr_prev=np.eye(3), normal=normal, forward=forward
    )
    curr = render(texture, camera=camera, centre_m=centre, R_curr_prev=R, normal=normal, forward=forward)
    return prev, curr, camera, normal, R, -R @ forward


def measure(prev, curr, camera, normal, R, t, *, prior_tau=None, config: RoadConfig | None = None):
    _, forward = road_frame()
    foe = camera.K @ forward
    foe = foe[:2] / foe[2]
    footprint = RoadFootprint(camera=camera, normal=normal, config=config or RoadConfig())
    reading = measure_road(
        radial_gradient(prev, foe),
        radial_gradient(curr, foe),
        footprint=footprint,
        normal=normal,
        R=R,
        t=t,
        prior_tau=prior_tau,
    )
    return reading, footprint


def cell_index(footprint: RoadFootprint, centres_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    config = footprint.config
    return (centres_px[:, 1] // config.cell_h_px).astype(int), (centres_px[:, 0] // config.cell_w_px).astype(
        int
    )


# 27 m/s at 25 fps under a 1.3 m camera is 0.83 heights a frame; 12 m/s at 25 fps, 0.37.
@pytest.mark.parametrize("tau", [0.37, 0.83])
@pytest.mark.parametrize("prior", [None, 1.12, 0.9])
def test_tau_of_an_exact_road_pair_within_one_percent(tau, prior):
    prev, curr, camera, normal, R, t = road_pair(tau)
    reading, footprint = measure(
        prev, curr, camera, normal, R, t, prior_tau=None if prior is None else prior * tau
    )
    assert reading is not None
    assert reading.tau == pytest.approx(tau, rel=0.01)
    # The voting cells are the footprint's, and on a road that is all plane nearly all of them agree.
    rows, cols = cell_index(footprint, reading.cell_centres_px)
    assert (footprint.cell_fill[rows, cols] > 0.5).all()
    assert reading.inlier.mean() >= 0.9, reading.cell_taus
    assert reading.inlier.sum() >= 20
    # A level road under the assumed normal leans nowhere.
    assert np.abs(reading.lean).max() < np.radians(0.5)


@pytest.mark.parametrize("prior_factor", [1.5, 2.0])
def test_a_prior_that_excludes_the_truth_gives_no_reading(prior_factor):
    # The search spans prior_span either side of the prior: when the truth lies outside it, the
    # cells that vote are texture noise, and the reading must not be theirs.
    tau = 0.5
    prev, curr, camera, normal, R, t = road_pair(tau)
    reading, _ = measure(
        prev, curr, camera, normal, R, t, prior_tau=prior_factor * tau * RoadConfig().prior_span
    )
    assert reading is None or reading.tau == pytest.approx(tau, rel=0.05), reading.tau


def test_the_same_frame_twice_gives_no_reading():
    # No motion at all: the road gives no tau, not a small one.
    prev, _, camera, normal, R, t = road_pair(0.5)
    reading, _ = measure(prev, prev.copy(), camera, normal, np.eye(3), t)
    assert reading is None or reading.tau < 0.05


def test_an_off_plane_patch_votes_elsewhere_and_drops_out():
    # A "car" ahead in the next lane, its own strong texture, moving with us: between the frames it
    # moves as a plane patch at 0.2 of the road's tau would.
    tau, car_tau = 0.83, 0.17
    prev, road_curr, camera, normal, R, t = road_pair(tau)
    K, K_inv = camera.K, np.linalg.inv(camera.K)
    rng = np.random.default_rng(7)
    # Left of centre, on the rows that vote over the whole search without a prior (lower cells leave
    # the frame before tau reaches max_tau).
    x0, x1, y0, y1 = 120, 216, 132, 168
    car = cv2.GaussianBlur(rng.uniform(0, 255, (y1 - y0, x1 - x0)).astype(np.float32), (0, 0), 1.5)
    car = 128 + 3.0 * (car - car.mean())
    prev = prev.copy()
    prev[y0:y1, x0:x1] = car
    car_mask = np.zeros(prev.shape, np.float32)
    car_mask[y0:y1, x0:x1] = 1.0
    H_car = K @ (R + car_tau * np.outer(t, normal)) @ K_inv
    size = (camera.width, camera.height)
    car_curr = cv2.warpPerspective(prev, H_car, size, flags=cv2.INTER_LINEAR)
    car_curr_mask = cv2.warpPerspective(car_mask, H_car, size, flags=cv2.INTER_NEAREST)
    curr = np.where(car_curr_mask > 0.5, car_curr, road_curr).astype(np.float32)

    reading, footprint = measure(prev, curr, camera, normal, R, t)
    assert reading is not None
    assert reading.tau == pytest.approx(tau, rel=0.01)
    config = footprint.config

    def wholly_on_car(centres):
        return (
            (centres[:, 0] - config.cell_w_px / 2 >= x0)
            & (centres[:, 0] + config.cell_w_px / 2 <= x1)
            & (centres[:, 1] - config.cell_h_px / 2 >= y0)
            & (centres[:, 1] + config.cell_h_px / 2 <= y1)
        )

    assert not reading.inlier[wholly_on_car(reading.cell_centres_px)].any()
    # The whole-range search (the first stage without a prior, before the refinement around its
    # answer): the car's cells vote for the car's own tau, and are its outliers.
    _, forward = road_frame()
    foe = camera.K @ forward
    foe = foe[:2] / foe[2]
    coarse = road_module._search(
        road_module._Band(radial_gradient(prev, foe), footprint),
        radial_gradient(curr, foe),
        np.linspace(0.0, config.max_tau, config.coarse_steps),
        footprint=footprint,
        normal=normal,
        R=R,
        t=t,
    )
    whole = wholly_on_car(coarse.cell_centres_px)
    assert whole.sum() >= 4, coarse.cell_centres_px
    assert not coarse.inlier[whole].any(), coarse.cell_taus[whole]
    np.testing.assert_allclose(coarse.cell_taus[whole], car_tau, rtol=0.15)


def lane_lines(camera, normal, forward, *, offsets_m=(-5.4, -1.8, 1.8, 5.4), width_m=0.15) -> np.ndarray:
    """Flat grey road with longitudinal white lines: structure only along the lines through the focus of expansion."""
    across_m, along_m = 16.0, 80.0
    texture = np.full((int(along_m / TEXTURE_M_PER_PX), int(across_m / TEXTURE_M_PER_PX)), 90.0, np.float32)
    for offset in offsets_m:
        c0 = int((offset - width_m / 2 + across_m / 2) / TEXTURE_M_PER_PX)
        texture[:, c0 : c0 + int(width_m / TEXTURE_M_PER_PX)] = 230.0
    return texture


def test_lane_lines_alone_give_no_reading_not_tau_zero():
    # Lines parallel to the travel look the same at every tau: a forward move slides them along
    # themselves. The radial gradient sees nothing to score there, so the road gives no reading,
    # and in particular does not say "the car stands" (which plain intensity favoured on real video).
    camera = pinhole()
    normal, forward = road_frame()
    texture = lane_lines(camera, normal, forward)
    for tau in (0.4, 0.83):
        prev, curr, camera, normal, R, t = road_pair(tau, yaw_deg=0.0, texture=texture)
        rng = np.random.default_rng(int(tau * 100))
        prev = prev + rng.normal(0, 0.5, prev.shape).astype(np.float32)  # sensor noise, not the same twice
        curr = curr + rng.normal(0, 0.5, curr.shape).astype(np.float32)
        reading, _ = measure(prev, curr, camera, normal, R, t)
        assert reading is None, (tau, reading and reading.tau)


def test_plain_intensity_on_lane_lines_is_flat_the_radial_gradient_is_empty():
    # Why the gradient is radial: on lane lines the intensity correlation is as high for the
    # smallest tau as for the true one (no evidence, so a bias wins), while the radial gradient has
    # next to no energy on the footprint.
    camera = pinhole()
    normal, forward = road_frame()
    prev, curr, camera, normal, R, t = road_pair(
        0.83, yaw_deg=0.0, texture=lane_lines(camera, normal, forward)
    )
    footprint = RoadFootprint(camera=camera, normal=normal, config=RoadConfig())
    mask = footprint.mask
    K, K_inv = camera.K, np.linalg.inv(camera.K)

    size = (camera.width, camera.height)
    valid = mask.copy()
    for tau in (0.1, 0.83):  # score only where both candidates see the current frame
        H = K @ (R + tau * np.outer(t, normal)) @ K_inv
        ones = np.ones(prev.shape, np.float32)
        valid &= cv2.warpPerspective(ones, H, size, flags=cv2.WARP_INVERSE_MAP | cv2.INTER_NEAREST) > 0.5

    def ncc(a, b):
        a, b = a[valid] - a[valid].mean(), b[valid] - b[valid].mean()
        return float(a @ b / np.sqrt((a @ a) * (b @ b)))

    scores = {}
    for tau in (0.1, 0.83):
        H = K @ (R + tau * np.outer(t, normal)) @ K_inv
        back = cv2.warpPerspective(curr, H, size, flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
        scores[tau] = ncc(prev, back)
    assert scores[0.1] > 0.9 and scores[0.1] >= scores[0.83] - 0.01, scores
    foe = camera.K @ forward
    radial = radial_gradient(prev, foe[:2] / foe[2])
    gu = cv2.Sobel(cv2.GaussianBlur(prev, (3, 3), 0), cv2.CV_32F, 1, 0, ksize=3)
    assert np.abs(radial[mask]).mean() < 0.05 * np.abs(gu[mask]).mean()


# ---------------------------------------------------------------------------------------------- RoadAttitude


def test_pitch_from_the_travel_directions_of_a_pitched_camera():
    attitude = RoadAttitude()
    assert attitude.pitch_deg == pytest.approx(0.0, abs=1e-9)  # straight ahead before any pair
    rng = np.random.default_rng(0)
    _, forward = road_frame(5.0)
    for _ in range(40):
        noisy = forward + rng.normal(0, 0.01, 3)  # E's direction is a little off each pair
        assert attitude.add_direction(noisy / np.linalg.norm(noisy))
    assert attitude.pitch_deg == pytest.approx(5.0, abs=0.1)
    assert attitude.roll_deg == pytest.approx(0.0, abs=0.1)
    normal = attitude.normal
    assert np.linalg.norm(normal) == pytest.approx(1.0)
    assert abs(normal @ attitude.travel_direction) < 1e-9  # the car drives along its road


def test_a_lean_reading_moves_the_roll_after_a_few_and_is_clipped():
    attitude = RoadAttitude(max_lean_deg=4.0)
    for _ in range(10):
        attitude.add_direction(road_frame(5.0)[1])
    lean = np.radians(1.2)
    for k in range(4):
        attitude.add_lean(np.array([lean, 0.0]))
        assert attitude.roll_deg == pytest.approx(0.0, abs=1e-9), k  # a few readings before one moves it
    attitude.add_lean(np.array([lean, 0.0]))
    assert attitude.roll_deg == pytest.approx(1.2, abs=0.05)
    assert attitude.pitch_deg == pytest.approx(5.0, abs=0.05)
    # Residuals against the moved normal: zero keeps it where it is.
    for _ in range(20):
        attitude.add_lean(np.zeros(2))
    assert attitude.roll_deg == pytest.approx(1.2, abs=0.05)
    # A lean "ahead" moves the pitch.
    tilted = RoadAttitude()
    for _ in range(10):
        tilted.add_direction(road_frame(5.0)[1])
    for _ in range(5):
        tilted.add_lean(np.array([0.0, np.radians(1.0)]))
    assert abs(tilted.pitch_deg - 5.0) == pytest.approx(1.0, abs=0.05)
    # The clip: a reading asking for 30 deg of roll is held to max_lean.
    clipped = RoadAttitude(max_lean_deg=4.0)
    for _ in range(10):
        clipped.add_lean(np.array([np.radians(30.0), -np.radians(30.0)]))
    assert abs(clipped.roll_deg) == pytest.approx(4.0, abs=0.02)
    assert abs(clipped.pitch_deg) <= 4.0 + 0.02
    for _ in range(60):  # the window holds only the latest; the clip holds on the sum with the current lean
        clipped.add_lean(np.array([np.radians(30.0), 0.0]))
    assert abs(clipped.roll_deg) <= 4.0 + 0.02


def test_directions_that_are_no_forward_cameras_are_refused():
    attitude = RoadAttitude(forward_deg=30.0)
    for deg in (31.0, 60.0, 90.0, 180.0):
        sideways = np.array([np.sin(np.radians(deg)), 0.0, np.cos(np.radians(deg))])
        assert not attitude.add_direction(sideways), deg
    assert attitude.travel_direction @ [0.0, 0.0, 1.0] == pytest.approx(1.0)  # nothing was taken
    assert not attitude.agrees(np.array([0.0, 0.0, 1.0]))  # no run direction yet to agree with
    ahead = np.array([np.sin(np.radians(29.0)), 0.0, np.cos(np.radians(29.0))])
    assert attitude.add_direction(ahead)


def test_agrees_within_agree_deg_of_the_run():
    attitude = RoadAttitude(agree_deg=10.0)
    forward = road_frame(5.0)[1]
    for _ in range(9):
        attitude.add_direction(forward)

    def turned(deg):
        return euler_to_matrix(np.array([np.radians(deg), 0.0, 0.0])) @ forward

    assert attitude.agrees(forward)
    assert attitude.agrees(turned(8.0)) and attitude.agrees(turned(-8.0))
    assert not attitude.agrees(turned(12.0)) and not attitude.agrees(turned(-12.0))
    assert not attitude.agrees(-forward)


def biased(R: np.ndarray, t: np.ndarray, pitch_deg: float, tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """``R`` pitched by ``pitch_deg`` about the camera's x axis, unit ``t`` tilted ``tilt`` into the road."""
    normal, _ = road_frame()
    t = t + tilt * normal
    return cv2.Rodrigues(np.array([np.radians(pitch_deg), 0.0, 0.0]))[0] @ R, t / np.linalg.norm(t)


def test_a_pitch_rate_error_reads_the_far_road_wrong():
    # Why the essential matrix's pitch matters to the scale: a pitch error moves every road pixel by
    # f times it, a small share of the near road's motion and most of the far road's. The essential
    # matrix of the whole flow grid pitched 0.02-0.04 deg a frame too much on synthetic drives; at
    # 4x that the readings go astray enough for the consensus to show it.
    tau = 0.83
    prev, curr, camera, normal, R, t = road_pair(tau)
    exact, _ = measure(prev, curr, camera, normal, R, t)
    assert exact is not None and exact.tau == pytest.approx(tau, rel=0.01)
    biased_reading, _ = measure(prev, curr, camera, normal, *biased(R, t, -0.15, 0.004))
    assert biased_reading is None or abs(biased_reading.tau / tau - 1.0) > 0.02, biased_reading.tau / tau
