"""The streaming loop with closed-form tiny models: poses, resets, skips, non-finite outputs, flat memory."""

from __future__ import annotations

import csv
import gc
import tracemalloc

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.model.session import VisualOdometer
from deepvo.runtime.motion.head import HeadMotion
from deepvo.runtime.outputs.writers import OutputPaths, TrajectoryWriters
from deepvo.runtime.poses.formats import read_kitti_poses, read_tum_trajectory
from deepvo.runtime.poses.geodesy import CameraGeoreference, GeoOrigin
from deepvo.runtime.poses.se3 import absolute_to_relative, relative_to_absolute
from deepvo.runtime.sources.frames import Frame
from deepvo.runtime.stream.pipeline import STAGES, RunStats, stream_poses

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)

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
    stats = RunStats()
    with TrajectoryWriters(paths=paths, geo_properties=properties) as writers:
        for record in stream_poses(
            frames=frames,
            estimator=HeadMotion(odometer=odometer),
            stats=stats,
            georef=georef,
            warn=warnings.append,
            **options,
        ):
            writers.write(record)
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
    # Every stage is timed, the model's stages took time, and the parts do not add up to more than the run.
    assert set(stats.stage_s) == set(STAGES)
    assert stats.stage_s["flow"] > 0 and stats.stage_s["head"] > 0
    assert sum(stats.stage_s.values()) <= stats.elapsed_s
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


def test_the_stream_keeps_no_frame_or_state_of_its_own(make_model, make_frames):
    # Two streams through one odometer, a row of each in turn: each strategy holds its stream's
    # previous frame and head state, so each trajectory is what it is alone.
    model = make_model(state_reset_period=3, state_gain=0.25, flow_gain=0.5)
    odometer = VisualOdometer(model_dir=model, provider="cpu")
    sources = (make_frames(8, shift_px=3, seed=1), make_frames(8, shift_px=1, seed=2))

    def poses(images):
        return stream_poses(
            frames=as_stream(images), estimator=HeadMotion(odometer=odometer), stats=RunStats()
        )

    alone = [np.stack([r.T_world_cam for r in poses(images)]) for images in sources]
    assert not np.array_equal(alone[0], alone[1])
    interleaved = list(zip(*(poses(images) for images in sources)))
    for k, expected in enumerate(alone):
        np.testing.assert_array_equal(np.stack([rows[k].T_world_cam for rows in interleaved]), expected)


def test_ctrl_c_propagates_and_marks_the_stream_interrupted(tiny_model, make_frames):
    images = make_frames(10)

    def interrupted():
        yield from as_stream(images[:4])
        raise KeyboardInterrupt

    stats, poses = RunStats(), []
    odometer = VisualOdometer(model_dir=tiny_model, provider="cpu")
    with pytest.raises(KeyboardInterrupt):
        for record in stream_poses(
            frames=interrupted(), estimator=HeadMotion(odometer=odometer), stats=stats
        ):
            poses.append(record)
    assert stats.interrupted and stats.frames == len(poses) == 4


def test_closing_the_stream_early_marks_it_interrupted(tiny_model, make_frames):
    stats = RunStats()
    odometer = VisualOdometer(model_dir=tiny_model, provider="cpu")
    poses = stream_poses(
        frames=as_stream(make_frames(10)), estimator=HeadMotion(odometer=odometer), stats=stats
    )
    first = [next(poses) for _ in range(3)]
    poses.close()
    assert stats.interrupted and stats.frames == 3 and [p.frame for p in first] == [0, 1, 2]


def test_stats_are_current_when_each_pose_arrives(tiny_model, make_frames):
    stats = RunStats()
    odometer = VisualOdometer(model_dir=tiny_model, provider="cpu")
    for k, record in enumerate(
        stream_poses(frames=as_stream(make_frames(5)), estimator=HeadMotion(odometer=odometer), stats=stats)
    ):
        assert stats.frames == k + 1 and stats.distance_m == pytest.approx(
            record.distance_m
        ) == pytest.approx(k)
    assert not stats.interrupted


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


@pytest.mark.slow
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
            for record in stream_poses(
                frames=stream(n), estimator=HeadMotion(odometer=odometer), stats=RunStats(), georef=georef
            ):
                writers.write(record)
            gc.collect()  # count what is kept, not garbage a collection happened to leave behind
            current, _ = tracemalloc.get_traced_memory()
            tracemalloc.stop()
        return current

    traced_growth(50)  # warm caches
    short, long = traced_growth(100), traced_growth(1100)
    # 1000 more frames: keeping each frame's pose alone would hold >= 200 kB; the noise is ~10 kB.
    assert long - short < 40_000


RSS_SCRIPT = """
import ctypes, os, sys
from pathlib import Path

from deepvo.runtime.poses.geodesy import CameraGeoreference, GeoOrigin
from deepvo.runtime.stream.pipeline import RunStats, stream_poses
from deepvo.runtime.model.session import VisualOdometer
from deepvo.runtime.motion.head import HeadMotion
from deepvo.runtime.sources.frames import Frame
from deepvo.runtime.outputs.writers import OutputPaths, TrajectoryWriters
import numpy as np

model, out, leak_bytes = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
rng = np.random.default_rng(0)
images = [rng.integers(0, 256, (96, 160, 3), dtype=np.uint8) for _ in range(4)]
odometer = VisualOdometer(model_dir=model, provider="cpu")


def rss_bytes() -> int:
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def leak() -> None:
    # The positive control: native memory Python's allocator never sees (touched, so it is resident).
    if leak_bytes:
        ctypes.memset(libc.malloc(leak_bytes), 1, leak_bytes)


def run(n: int, name: str) -> int:
    frames = (Frame(k, 0.1 * k, images[k % 4]) for k in range(n))
    with TrajectoryWriters(paths=OutputPaths.from_prefix(out / name), geo_properties={}, max_vertices=32) as w:
        georef = CameraGeoreference(origin=GeoOrigin(lat_deg=49.0, lon_deg=8.0))
        for pose in stream_poses(frames=frames, estimator=HeadMotion(odometer=odometer), stats=RunStats(), georef=georef):
            w.write(pose)
            leak()
    return rss_bytes()


run(200, "warm")
first = run(1000, "first")
second = run(2000, "second")
print(second - first)
"""


@pytest.mark.slow
def test_resident_memory_stays_flat_over_the_stream(torch_free, tiny_model, tmp_path):
    """RSS, not tracemalloc: onnxruntime's and OpenCV's own allocations count too."""

    def growth(leak_bytes: int) -> int:
        result = torch_free.run(tiny_model, tmp_path, leak_bytes, code=RSS_SCRIPT, timeout=300)
        assert result.returncode == 0, result.stderr
        return int(result.stdout.split()[-1])

    # Twice the frames after the same warm-up: a per-frame leak of even 2 kB would add 2 MB.
    assert growth(0) < 2_000_000
    # The control proves the measure sees native memory: 20 kB of malloc per frame is >= 20 MB more.
    assert growth(20_000) > 15_000_000
