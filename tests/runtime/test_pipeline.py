"""The streaming loop with closed-form tiny models: poses, resets, skips, non-finite outputs, flat memory."""

from __future__ import annotations

import csv
import gc
import tracemalloc

import numpy as np
import pytest

from deepvo.runtime.core.errors import InputError
from deepvo.runtime.core.geodesy import CameraGeoreference, GeoOrigin
from deepvo.runtime.core.geometry import absolute_to_relative, relative_to_absolute
from deepvo.runtime.core.poses_io import read_kitti_poses, read_tum_trajectory
from deepvo.runtime.stream.pipeline import STAGES, run_stream
from deepvo.runtime.stream.session import VisualOdometer
from deepvo.runtime.stream.sources import Frame
from deepvo.runtime.stream.writers import OutputPaths, TrajectoryWriters

pytest.importorskip("onnx")

CONSTANT = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 1.0])


def as_stream(images, *, fps: float = 10.0, missing=()) -> list[Frame]:
    return [
        Frame(k, k / fps, None, f"frame {k} is broken") if k in missing else Frame(k, k / fps, image)
        for k, image in enumerate(images)
    ]


def run(tmp_path, model_dir, frames, *, georef=None, **options):
    odometer = VisualOdometer(model_dir=model_dir, provider="cpu")
    paths = OutputPaths.from_prefix(tmp_path / "run")
    properties = {"source": "test"} if georef is not None else None
    warnings: list[str] = []
    with TrajectoryWriters(paths=paths, geo_properties=properties) as writers:
        stats = run_stream(
            frames=frames, odometer=odometer, writers=writers, georef=georef, warn=warnings.append, **options
        )
    return stats, paths, warnings


def test_constant_motion_composes_exactly(tmp_path, tiny_model, make_frames):
    stats, paths, warnings = run(tmp_path, tiny_model, as_stream(make_frames(8)))
    poses = read_kitti_poses(paths.kitti)
    np.testing.assert_allclose(poses, relative_to_absolute(np.tile(CONSTANT, (7, 1))), atol=1e-8)
    np.testing.assert_array_equal(poses[0], np.eye(4))  # frame 0 is the identity
    assert stats.frames == 8 and stats.steps == 7 and stats.skipped == stats.held == 0
    assert stats.distance_m == pytest.approx(7.0)
    stamps, _ = read_tum_trajectory(paths.tum)
    np.testing.assert_allclose(stamps, np.arange(8) / 10.0)
    assert set(stats.stage_s) == set(STAGES) and all(t >= 0 for t in stats.stage_s.values())
    assert warnings == []


def test_state_resets_follow_the_manifest_period(tmp_path, make_model, make_frames):
    # ty of each step is the number of steps since the last reset: 0, 1, 2, 0, 1, 2, ...
    model = make_model(motion=(0, 0, 0, 0, 0, 1), state_gain=1.0, state_reset_period=3)
    _, paths, _ = run(tmp_path, model, as_stream(make_frames(9)))
    motions = absolute_to_relative(read_kitti_poses(paths.kitti))
    np.testing.assert_allclose(motions[:, 4], [0, 1, 2, 0, 1, 2, 0, 1], atol=1e-9)


def test_non_finite_output_holds_the_pose_and_resets_state(tmp_path, make_model, make_frames):
    # The step with 2 steps since the reset is NaN: steps 1, 2 move, step 3 is held, then again.
    model = make_model(motion=(0, 0, 0, 0, 0, 1), state_gain=1.0, nan_at=2)
    stats, paths, warnings = run(tmp_path, model, as_stream(make_frames(8)))
    poses = read_kitti_poses(paths.kitti)  # the reader rejects non-finite rows
    assert len(poses) == 8 and stats.held == 2
    np.testing.assert_allclose(poses[:, 2, 3], [0, 1, 2, 2, 3, 4, 4, 5], atol=1e-9)
    # After each held step the state starts over: ty counts 0, 1 again.
    np.testing.assert_allclose(absolute_to_relative(poses)[:, 4], [0, 1, 0, 0, 1, 0, 0], atol=1e-9)
    assert len(warnings) == 2 and "frame 3" in warnings[0] and "pose held" in warnings[0]
    assert "nan" not in paths.csv.read_text().lower()


def test_a_skipped_frame_pairs_the_next_with_the_last_good_one(tmp_path, make_model, make_frames):
    # tx = mean flow: a pair across a missing frame sees about twice the flow of a normal pair.
    model = make_model(motion=(0, 0, 0, 0, 0, 0), flow_gain=1.0)
    stats, paths, warnings = run(tmp_path, model, as_stream(make_frames(7, shift_px=3), missing={3}))
    # The skipped frame keeps its row (the held pose), so the files still have one row per source frame.
    assert stats.frames == 7 and stats.decoded == 6 and stats.skipped == 1
    with open(paths.csv) as f:
        rows = list(csv.DictReader(f))
    assert [int(row["frame"]) for row in rows] == [0, 1, 2, 3, 4, 5, 6]
    assert [row["motion"] for row in rows] == ["start", "head", "head", "skipped", "head", "head", "head"]
    assert stats.motions == {"start": 1, "head": 5, "skipped": 1}
    poses = read_kitti_poses(paths.kitti)
    np.testing.assert_array_equal(poses[3], poses[2])
    tx = absolute_to_relative(np.delete(poses, 3, axis=0))[:, 3]
    normal = np.delete(tx, 2)
    assert np.all(np.abs(normal) > 0.5)  # DIS sees the pan
    assert tx[2] / normal.mean() == pytest.approx(2.0, rel=0.2)
    stamps, _ = read_tum_trajectory(paths.tum)
    np.testing.assert_allclose(stamps, np.arange(7) / 10.0)
    assert warnings == ["skipped frame 3 is broken"]


def test_frames_the_preprocessor_rejects_are_skipped(tmp_path, tiny_model, make_frames):
    frames = as_stream(make_frames(4))
    frames[2] = Frame(2, 0.2, np.zeros((5, 5, 2), np.uint8))
    stats, _, warnings = run(tmp_path, tiny_model, frames)
    assert stats.frames == 4 and stats.decoded == 3 and stats.skipped == 1 and "frame 2" in warnings[0]


def test_max_frames_and_mixed_frame_formats(tmp_path, tiny_model, make_frames):
    bgr = make_frames(6, height=37, width=53)  # odd size
    frames = [
        bgr[0],
        bgr[1][:, :, 0],
        (bgr[2].astype(np.uint16) * 257),
        np.dstack([bgr[3], bgr[3][:, :, :1]]),
    ]
    stats, paths, _ = run(tmp_path, tiny_model, as_stream(frames + bgr[4:]), max_frames=5)
    assert stats.frames == 5 and len(read_kitti_poses(paths.kitti)) == 5


def test_no_usable_frame_is_an_input_error(tmp_path, tiny_model):
    frames = [Frame(k, 0.0, None, f"frame {k} is broken") for k in range(3)]
    with pytest.raises(InputError, match="no usable frame.*3 skipped.*frame 0 is broken"):
        run(tmp_path, tiny_model, frames)


def test_ctrl_c_ends_the_stream_cleanly(tmp_path, tiny_model, make_frames):
    images = make_frames(10)

    def interrupted():
        yield from as_stream(images[:4])
        raise KeyboardInterrupt

    stats, paths, _ = run(tmp_path, tiny_model, interrupted())
    assert stats.interrupted and stats.frames == 4
    assert len(read_kitti_poses(paths.kitti)) == 4


def test_a_requested_stop_ends_between_frames(tmp_path, tiny_model, make_frames):
    polls = []

    def stop_after_three() -> bool:
        polls.append(1)
        return len(polls) > 3

    stats, paths, _ = run(tmp_path, tiny_model, as_stream(make_frames(10)), stop_requested=stop_after_three)
    assert stats.interrupted and stats.frames == 3
    assert len(read_kitti_poses(paths.kitti)) == len(read_tum_trajectory(paths.tum)[0]) == 3


def test_positions_are_georeferenced(tmp_path, tiny_model, make_frames):
    origin = GeoOrigin(lat_deg=49.049526, lon_deg=8.396598, heading_deg=90.0)
    _, paths, _ = run(
        tmp_path, tiny_model, as_stream(make_frames(3)), georef=CameraGeoreference(origin=origin)
    )
    with open(paths.csv) as f:
        rows = list(csv.DictReader(f))
    assert (float(rows[0]["lat"]), float(rows[0]["lon"])) == pytest.approx((origin.lat_deg, origin.lon_deg))
    # Heading east: 1 m forward per frame moves east (longitude up), latitude nearly unchanged.
    lons = [float(r["lon"]) for r in rows]
    assert lons[1] > lons[0] and lons[2] > lons[1]
    assert float(rows[2]["lat"]) == pytest.approx(origin.lat_deg, abs=1e-6)


def test_memory_stays_flat_over_the_stream(tmp_path, tiny_model, make_frames):
    images = make_frames(4)
    odometer = VisualOdometer(model_dir=tiny_model, provider="cpu")

    def stream(n):
        for k in range(n):
            yield Frame(k, 0.1 * k, images[k % 4])

    def traced_growth(n: int) -> int:
        paths = OutputPaths.from_prefix(tmp_path / f"run{n}")
        with TrajectoryWriters(paths=paths, geo_properties={}, max_vertices=32) as writers:
            georef = CameraGeoreference(origin=GeoOrigin(lat_deg=49.0, lon_deg=8.0))
            tracemalloc.start()
            run_stream(frames=stream(n), odometer=odometer, writers=writers, georef=georef)
            gc.collect()  # count what is kept, not garbage a collection happened to leave behind
            current, _ = tracemalloc.get_traced_memory()
            tracemalloc.stop()
        return current

    traced_growth(50)  # warm caches
    short, long = traced_growth(100), traced_growth(1100)
    # 1000 more frames: keeping each frame's pose alone would hold >= 200 kB; the noise is ~10 kB.
    assert long - short < 40_000
