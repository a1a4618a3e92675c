"""Hostile sources: cameras, URLs, KITTI clocks, undecodable images, live streams and broken video clocks.

Each case states the source and the one-line ``vo-run: error: ...`` or the rows expected.
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from deepvo.runtime.poses.formats import read_kitti_poses, read_tum_trajectory, write_kitti_poses
from deepvo.runtime.poses.se3 import relative_to_absolute
from deepvo.runtime.sources.live import LiveSource

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)

RUN_MAIN = "from deepvo.runtime.cli.run import main; main()"
ORIGIN = ("--origin", "49.0,8.4")


@pytest.fixture()
def write_kitti_sequence(write_frames):
    """``write_kitti_sequence(root, frames, times=...)``: image_0/, calib.txt and, unless None, times.txt."""

    def write(root: Path, frames: list[np.ndarray], *, times: str | None) -> Path:
        write_frames(root / "image_0", [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames])
        # A K whose principal point lies in the frames (vo-run's hybrid motion checks it against them).
        height, width = frames[0].shape[:2]
        projection = f"200 0 {width / 2} 0 0 200 {height / 2} 0 0 0 1 0"
        (root / "calib.txt").write_text("".join(f"P{k}: {projection}\n" for k in range(4)))
        if times is not None:
            (root / "times.txt").write_text(times)
        return root

    return write


@pytest.mark.parametrize(
    ("source", "fragment"),
    [
        ("99999999999999999999", "camera index 99999999999999999999 is out of range"),
        ("2147483647", "camera 2147483647 cannot be opened"),
        ("ftp://127.0.0.1/x.mp4", "unsupported stream URL"),
        ("http://127.0.0.1:9/nothing", "stream http://127.0.0.1:9/nothing cannot be opened"),
    ],
)
def test_bad_cameras_and_urls_are_one_line(
    work, source, fragment, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    before = snapshot(work)
    assert_one_line_error(vo_run(source, "--model", work / "model"), "vo-run", fragment)
    assert_only_changed(before, work)


@pytest.mark.parametrize(
    ("times", "fragment"),
    [
        ("0.0\n0.1\nnan\n0.3\n0.4\n0.5\n", "times.txt:3: timestamp nan is not finite"),
        ("0.0\n0.1\n0.2\n0.15\n0.4\n0.5\n", "times.txt:4: timestamp 0.15 s goes back from 0.2 s"),
    ],
)
def test_corrupt_kitti_times_are_refused(
    work,
    make_frames,
    times,
    fragment,
    snapshot,
    assert_only_changed,
    assert_one_line_error,
    vo_run,
    write_kitti_sequence,
):
    seq = write_kitti_sequence(work / "seq", make_frames(6), times=times)
    before = snapshot(work)
    assert_one_line_error(vo_run(seq, "--model", work / "model", "--out", work / "o"), "vo-run", fragment)
    assert_only_changed(before, work)


def test_a_kitti_folder_without_times_runs_at_10_hz(work, make_frames, vo_run, write_kitti_sequence):
    seq = write_kitti_sequence(work / "seq", make_frames(6), times=None)
    result = vo_run(seq, "--model", work / "model", "--out", work / "o")
    assert result.exit_code == 0, result.output
    assert "KITTI sequence" in result.stderr
    stamps, _ = read_tum_trajectory(work / "o.tum.txt")
    np.testing.assert_allclose(stamps, np.arange(6) * 0.1)


def test_undecodable_frames_keep_their_rows_so_kitti_scores(
    work, make_frames, vo_run, vo_eval, write_kitti_sequence
):
    seq = write_kitti_sequence(
        work / "seq", make_frames(8), times="".join(f"{0.1 * k:.1f}\n" for k in range(8))
    )
    for k in (0, 4):
        (seq / "image_0" / f"{k:06d}.png").write_bytes(b"not a png")
    result = vo_run(seq, "--model", work / "model", "--out", work / "o")
    assert result.exit_code == 0, result.output
    assert "rows by motion: skipped 2, start 1, " in result.stderr
    poses = read_kitti_poses(work / "o.kitti.txt")
    assert len(poses) == 8  # one per image: aligned with an 8-pose ground truth
    np.testing.assert_array_equal(poses[0], np.eye(4))  # skipped before the start: identity
    np.testing.assert_array_equal(poses[4], poses[3])  # skipped: pose held
    motions = [r.split(",")[12] for r in (work / "o.csv").read_text().splitlines()[1:]]
    assert [m if m in ("skipped", "start") else "moved" for m in motions] == [
        "skipped",
        "start",
        "moved",
        "moved",
        "skipped",
        "moved",
        "moved",
        "moved",
    ]
    # The frames pan a flat texture: exactly a camera moving sideways past a wall, or nearly one
    # turning on the spot. Either way the geometry, not the head, gives every moved row.
    assert set(motions) <= {"skipped", "start", "rotation", "essential"}
    stamps, _ = read_tum_trajectory(work / "o.tum.txt")
    assert np.all(np.isfinite(stamps)) and np.all(np.diff(stamps) >= 0)
    gt = work / "gt.txt"
    write_kitti_poses(gt, relative_to_absolute(np.tile([0, 0, 0, 0, 0, 1.0], (7, 1))))
    assert vo_eval("--gt", gt, "--pred", work / "o.kitti.txt").exit_code == 0


# ---------------------------------------------------------------- live sources


class FakeCapture:
    """A capture delivering ``count`` frames every ``period_s``, then failing (the stream ended)."""

    def __init__(self, count: int, period_s: float) -> None:
        self.count, self.period_s, self.read_count = count, period_s, 0

    def read(self):
        if self.read_count >= self.count:
            return False, None
        time.sleep(self.period_s)
        self.read_count += 1
        return True, np.full((4, 4), self.read_count, np.uint8)

    def release(self) -> None:
        pass


def test_realtime_drops_frames_when_behind_and_counts_them():
    source = LiveSource(
        capture=FakeCapture(120, 0.001), description="fake", fps=None, realtime=True, max_failures=1
    )
    seen = []
    for frame in source:
        seen.append(frame.index)
        time.sleep(0.01)  # a model ten times slower than the camera
    source.close()
    assert source.dropped > 0 and len(seen) + source.dropped == 120
    assert seen == sorted(set(seen)) and seen[-1] == 119  # source numbering, newest frame last


def test_without_realtime_every_live_frame_is_processed():
    source = LiveSource(
        capture=FakeCapture(30, 0.0), description="fake", fps=None, realtime=False, max_failures=1
    )
    assert [f.index for f in source] == list(range(30)) and source.dropped == 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_stream(frames: int, port: int) -> subprocess.Popen:
    """ffmpeg serving a 10 fps test pattern over HTTP (MPEG-TS, every frame a key frame) to one client."""
    return subprocess.Popen(
        [
            "ffmpeg", "-hide_banner", "-loglevel", "error", "-re",
            "-f", "lavfi", "-i", "testsrc=size=160x96:rate=10", "-frames:v", str(frames),
            "-c:v", "mpeg2video", "-g", "1", "-q:v", "3",
            "-f", "mpegts", "-listen", "1", f"http://127.0.0.1:{port}/live.ts",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )  # fmt: skip


def wait_listening(port: int, server: subprocess.Popen) -> None:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        assert server.poll() is None, server.communicate()
        time.sleep(0.05)
    pytest.fail("ffmpeg did not start listening")


needs_ffmpeg = pytest.mark.skipif(
    shutil.which("ffmpeg") is None, reason="needs the ffmpeg binary (apt install ffmpeg)"
)


def probe_then_connect(port: int, server: subprocess.Popen) -> None:
    # ffmpeg -listen 1 serves exactly one client: a probe connection would use it up, so wait on the port
    # through /proc instead of connecting.
    deadline = time.monotonic() + 10
    hex_port = f":{port:04X} "
    while time.monotonic() < deadline:
        if any(
            hex_port in line and " 0A " in line for line in Path("/proc/net/tcp").read_text().splitlines()
        ):
            return
        assert server.poll() is None, server.communicate()
        time.sleep(0.05)
    pytest.fail("ffmpeg did not start listening")


@needs_ffmpeg
def test_an_http_stream_runs_to_its_end(tmp_path, tiny_model):
    port = free_port()
    server = serve_stream(25, port)
    try:
        probe_then_connect(port, server)
        result = subprocess.run(
            [sys.executable, "-c", RUN_MAIN, f"http://127.0.0.1:{port}/live.ts", "--model", str(tiny_model),
             "--out", str(tmp_path / "live"), *ORIGIN],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    finally:
        server.kill()
        server.communicate()
    assert result.returncode == 0, result.stderr
    assert "stream http://127.0.0.1" in result.stderr and "Traceback" not in result.stderr
    kitti = read_kitti_poses(tmp_path / "live.kitti.txt")
    stamps, _ = read_tum_trajectory(tmp_path / "live.tum.txt")
    assert len(kitti) == len(stamps) == 25
    np.testing.assert_allclose(stamps, np.arange(25) * 0.1, atol=1e-3)  # the stream's own clock
    assert json.loads((tmp_path / "live.geojson").read_text())["features"][0]["properties"]["frames"] == 25


@needs_ffmpeg
def test_a_dropped_stream_ends_the_run_cleanly_with_complete_files(
    wait_for_rows, tmp_path, tiny_model, vo_run_process
):
    port = free_port()
    server = serve_stream(100000, port)
    probe_then_connect(port, server)
    prefix = tmp_path / "dropped"
    process = vo_run_process(
        f"http://127.0.0.1:{port}/live.ts", "--model", tiny_model, "--out", prefix, *ORIGIN
    )
    try:
        wait_for_rows(Path(f"{prefix}.csv"), 10, process)
        server.send_signal(signal.SIGKILL)  # the connection drops mid-stream
        server.communicate()
        _, stderr = process.communicate(timeout=60)
    finally:
        server.kill()
        process.kill()
    assert process.returncode == 0, stderr
    assert "ended or dropped the connection" in stderr and "Traceback" not in stderr
    rows = Path(f"{prefix}.csv").read_text().splitlines()[1:]
    kitti = read_kitti_poses(Path(f"{prefix}.kitti.txt"))
    assert len(rows) == len(kitti) == len(read_tum_trajectory(Path(f"{prefix}.tum.txt"))[0]) >= 10
    props = json.loads(Path(f"{prefix}.geojson").read_text())["features"][0]["properties"]
    assert props["frames"] == len(kitti) and props["complete"] is True


class BrokenClockCapture:
    """A decoder whose clock repeats, jumps back and goes NaN: what broken containers report."""

    def __init__(self, capture, clock_ms) -> None:
        self.capture, self.clock_ms, self.reads = capture, list(clock_ms), 0

    def read(self):
        self.reads += 1
        return self.capture.read()

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.clock_ms[self.reads - 1]
        return self.capture.get(prop)

    def release(self) -> None:
        self.capture.release()


def test_a_broken_video_clock_is_repaired_counted_and_reported(work):
    from deepvo.runtime.sources.video import VideoSource

    source = VideoSource(path=work / "in.avi")
    source.capture = BrokenClockCapture(source.capture, [0.0, 100.0, 100.0, 50.0, float("nan"), 500.0])
    source.capture.reads = 1  # the first frame was read when the source opened
    stamps = [frame.time_s for frame in source]
    source.close()
    assert stamps == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])  # 10 fps: one period on each time
    assert source.repaired_times == 3


# ---------------------------------------------------------------- video timing and lost frames


class ClockCapture:
    """A real capture whose clock (ms per read), frame rate and frame count are replaced: what damaged containers report.

    ``stop_after`` reads end the stream early (a truncated file); the reads numbered in ``fail`` (from 1)
    fail as a corrupt frame's does. ``clock_ms`` holds one stamp per read, failed ones included.
    """

    def __init__(self, capture, clock_ms, *, fps=None, count=None, stop_after=None, fail=()) -> None:
        self.capture, self.clock_ms, self.reads = capture, clock_ms, 0
        self.fps, self.count, self.stop_after, self.fail = fps, count, stop_after, set(fail)

    def read(self):
        if self.stop_after is not None and self.reads >= self.stop_after:
            return False, None
        self.reads += 1
        ok, image = self.capture.read()
        return (False, None) if self.reads in self.fail else (ok, image)

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.clock_ms[self.reads - 1]
        if prop == cv2.CAP_PROP_FPS and self.fps is not None:
            return self.fps
        if prop == cv2.CAP_PROP_FRAME_COUNT and self.count is not None:
            return self.count
        return self.capture.get(prop)

    def __getattr__(self, name):  # isOpened, release
        return getattr(self.capture, name)


@pytest.fixture()
def damaged_container(monkeypatch):
    """``damaged_container(clock_ms, **ClockCapture options)``: every video opened from now on reports them.

    The source reads the replaced rate and count when it opens, as it would from a real container.
    """
    from deepvo.runtime.sources import video as sources

    real_capture = cv2.VideoCapture

    def install(clock_ms, **options) -> None:
        monkeypatch.setattr(
            sources.cv2, "VideoCapture", lambda name: ClockCapture(real_capture(name), clock_ms, **options)
        )

    return install


@pytest.fixture()
def video_rows(damaged_container):
    """``video_rows(path, clock_ms, source_fps=None, **options)`` -> (source, [(index, time_s, skipped)])."""
    from deepvo.runtime.sources.video import VideoSource

    def rows(path, clock_ms, *, source_fps=None, **options):
        damaged_container(clock_ms, **options)
        source = VideoSource(path=path, fps=source_fps)
        rows = [(f.index, round(f.time_s, 6), f.image is None) for f in source]
        source.close()
        return source, rows

    return rows


def test_frames_the_decoder_loses_are_skipped_rows_by_the_container_clock(
    work, video_writer, make_frames, video_rows
):
    # Input: a 10-frame 10 fps video whose decoder returns frames 0, 1, 2, 6, 7, 8, 9 (clock 0..900 ms,
    # frames 3-5 dropped without a failed read). Expected: 10 rows, 3-5 skipped, each frame its own
    # index and time, so frame == time_s * fps after the damage.
    video_writer(work / "ten.avi", make_frames(10), fourcc="MJPG")
    _, rows = video_rows(work / "ten.avi", [0, 100, 200, 600, 700, 800, 900], stop_after=7)
    assert [r[0] for r in rows] == list(range(10))
    assert [r[2] for r in rows] == [False] * 3 + [True] * 3 + [False] * 4
    assert [r[1] for r in rows] == pytest.approx([0.1 * k for k in range(10)])
    assert all(index == round(time_s * 10) for index, time_s, _ in rows)


def test_a_variable_frame_rate_video_keeps_the_container_times(work, video_rows):
    # Input: the 6-frame video announcing 10 fps whose clock says 0, 100, 150, 250, 300, 400 ms (every
    # step under 1.5 nominal periods). Expected: those times, no skipped row (not index / 10).
    _, rows = video_rows(work / "in.avi", [0, 100, 150, 250, 300, 400], fps=10.0)
    assert rows == [(k, t, False) for k, t in enumerate([0.0, 0.1, 0.15, 0.25, 0.3, 0.4])]


@pytest.mark.parametrize("first_ms", [float("nan"), float("inf")])
def test_a_broken_first_stamp_starts_at_zero(work, video_rows, first_ms):
    # Input: the 10 fps video whose first stamp is `first_ms`, then 100 ... 500 ms. Expected: 0.0 s, then the clock.
    _, rows = video_rows(work / "in.avi", [first_ms, 100, 200, 300, 400, 500], fps=10.0)
    assert [r[1] for r in rows] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])


def test_a_clock_jump_past_the_announced_length_is_no_loss(work, video_rows):
    # Input: the 6-frame 10 fps video whose last stamp jumps to 5 s (45 periods on, past its 6 frames).
    # Expected: 6 rows, none skipped, the last at the container's 5 s.
    _, rows = video_rows(work / "in.avi", [0, 100, 200, 300, 400, 5000], fps=10.0)
    assert rows == [(k, t, False) for k, t in enumerate([0.0, 0.1, 0.2, 0.3, 0.4, 5.0])]


def test_bad_frames_at_the_start_keep_their_own_times(work, video_writer, make_frames, monkeypatch):
    # Input: a 10 fps video whose reads of frames 0-2 fail. Expected: rows 0-2 skipped at 0.0, 0.1,
    # 0.2 s (they once all took frame 3's time), then frames 3-9 at their clock.
    from deepvo.runtime.sources import video as sources

    real_capture = cv2.VideoCapture

    class FailingStart:
        def __init__(self, path):
            self.capture, self.reads = real_capture(path), 0

        def read(self):
            self.reads += 1
            ok, image = self.capture.read()
            return (False, None) if self.reads <= 3 else (ok, image)

        def __getattr__(self, name):
            return getattr(self.capture, name)

    video_writer(work / "ten.avi", make_frames(10), fourcc="MJPG")
    monkeypatch.setattr(sources.cv2, "VideoCapture", FailingStart)
    source = sources.VideoSource(path=work / "ten.avi")
    rows = [(f.index, f.time_s, f.image is None) for f in source]
    source.close()
    assert [r[0] for r in rows] == list(range(10))
    assert [r[2] for r in rows] == [True] * 3 + [False] * 7
    assert [r[1] for r in rows] == pytest.approx([0.1 * k for k in range(10)])


def test_bad_frames_at_the_start_are_never_before_zero(work, video_writer, make_frames, video_rows):
    # Input: a 10 fps video whose reads of frames 0-2 fail and whose first good frame says 100 ms (three
    # periods would reach -0.2 s). Expected: rows 0-2 skipped, spread from 0 s up to frame 3's 0.1 s.
    video_writer(work / "ten.avi", make_frames(10), fourcc="MJPG")
    clock_ms = [0, 0, 0, 100, 200, 300, 400, 500, 600, 700]
    _, rows = video_rows(work / "ten.avi", clock_ms, fps=10.0, fail={1, 2, 3})
    assert [r[0] for r in rows] == list(range(10))
    assert [r[2] for r in rows] == [True] * 3 + [False] * 7
    assert [r[1] for r in rows] == pytest.approx(
        [0.0, 0.1 / 3, 0.2 / 3, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7], abs=1e-6
    )


def test_a_truncated_video_counts_every_missing_frame(work, video_writer, make_frames, video_rows):
    # Input: a video announcing 150 frames that ends after 4. Expected: 4 rows and missing_at_end 146
    # (counting failed reads gave 100: the reads stop after that many failures).
    video_writer(work / "ten.avi", make_frames(10), fourcc="MJPG")
    source, rows = video_rows(work / "ten.avi", [0, 100, 200, 300], count=150, stop_after=4)
    assert len(rows) == 4 and source.missing_at_end == 146


def test_a_truncated_video_says_so_and_its_geojson_is_incomplete(
    work, video_writer, make_frames, damaged_container, vo_run
):
    # Input: vo-run on a video announcing 150 frames that ends after 4. Expected: exit 0, 4 rows, the
    # warning "the video ended 146 frames before its announced 150", and the GeoJSON's complete: false.
    video_writer(work / "ten.avi", make_frames(10), fourcc="MJPG")
    damaged_container([0, 100, 200, 300], count=150, stop_after=4)
    result = vo_run(
        work / "ten.avi", "--model", work / "model", "--out", work / "o", "--motion", "deepvo", *ORIGIN
    )
    assert result.exit_code == 0, result.output
    assert "warning: the video ended 146 frames before its announced 150" in result.stderr
    assert len(read_kitti_poses(work / "o.kitti.txt")) == 4
    props = json.loads((work / "o.geojson").read_text())["features"][0]["properties"]
    assert props["complete"] is False


def test_vo_batch_marks_a_truncated_video_incomplete_and_warns_as_vo_run_does(
    work, video_writer, make_frames, damaged_container
):
    # Input: the same truncated video through vo-batch's per-video function (no engine needed).
    # Expected: vo-run's warning among the video's warnings, and the GeoJSON's complete: false.
    from deepvo.runtime.batch.jobs import RunOptions, plan_jobs, run_video
    from deepvo.runtime.model.session import VisualOdometer
    from deepvo.runtime.stream.options import TrackOptions

    video_writer(work / "ten.avi", make_frames(10), fourcc="MJPG")
    damaged_container([0, 100, 200, 300], count=150, stop_after=4)
    (job,) = plan_jobs([work / "ten.avi"], work / "out")
    options = RunOptions(model_dir=work / "model", track=TrackOptions(motion="deepvo"))
    result = run_video(
        job, options, VisualOdometer(model_dir=work / "model"), fingerprint=options.fingerprint()
    )
    assert result.status == "done", result
    assert "the video ended 146 frames before its announced 150" in result.warnings
    props = json.loads(Path(f"{job.prefix}.geojson").read_text())["features"][0]["properties"]
    assert props["complete"] is False


@pytest.mark.parametrize("fps", [1e-320, 1e308, 0.0, -25.0, float("nan")])
def test_an_absurd_container_rate_with_a_good_clock_uses_the_clock(work, fps, video_rows):
    # Input: the 6-frame video claiming `fps`, its clock 0, 100 ... 500 ms. Expected: the clock's times.
    _, rows = video_rows(work / "in.avi", [0, 100, 200, 300, 400, 500], fps=fps)
    assert [r[1] for r in rows] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])


@pytest.mark.parametrize("fps", [1e-320, 1e308, 0.0, -25.0, float("nan")])
def test_an_absurd_rate_without_a_clock_is_refused_in_one_line(work, fps, video_rows):
    # Input: the video claiming `fps` whose clock stays at 0. Expected: InputError naming the rate and --fps.
    from deepvo import InputError

    with pytest.raises(InputError, match=r"has no usable timestamp .* frame rate .* is unusable; pass --fps"):
        video_rows(work / "in.avi", [0.0] * 6, fps=fps)


def test_an_absurd_rate_without_a_clock_runs_with_fps(work, video_rows):
    # Input: the same video with --fps 5. Expected: times index / 5.
    _, rows = video_rows(work / "in.avi", [0.0] * 6, fps=1e-320, source_fps=5.0)
    assert [r[1] for r in rows] == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])


@pytest.mark.parametrize(
    ("value", "fragment"),
    [
        ("1e300", "--fps must be a frame rate from 1/3600 to 100000 frames per second, got 1e+300"),
        ("1e-320", "--fps must be a frame rate from 1/3600 to 100000"),
        ("1e6", "got 1e+06"),
    ],
)
def test_absurd_fps_is_refused_in_one_line(
    work, value, fragment, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    # Input: vo-run --fps VALUE. Expected: one line, nothing written.
    before = snapshot(work)
    result = vo_run(work / "frames", "--model", work / "model", "--out", work / "o", "--fps", value)
    assert_one_line_error(result, "vo-run", fragment)
    assert_only_changed(before, work)


def test_max_frames_beyond_the_platform_int_is_no_limit(work, vo_run):
    # Input: vo-run --max-frames 10**30. Expected: exit 0, all 6 rows (islice once raised ValueError).
    result = vo_run(
        work / "frames",
        "--model",
        work / "model",
        "--out",
        work / "o",
        "--max-frames",
        10**30,
        "--motion",
        "deepvo",
    )
    assert result.exit_code == 0, result.output
    assert len(read_kitti_poses(work / "o.kitti.txt")) == 6


NOT_A_CAMERA = "is a character device but not a video4linux camera (/dev/videoN); expected a video file"


def test_a_fifo_source_is_called_a_fifo(work, snapshot, assert_only_changed, assert_one_line_error, vo_run):
    # Input: a named pipe as SOURCE. Expected: one line "is a FIFO (named pipe)", not "does not exist".
    import os

    os.mkfifo(work / "pipe.mp4")
    before = snapshot(work)
    result = vo_run(work / "pipe.mp4", "--model", work / "model", "--out", work / "o")
    assert_one_line_error(result, "vo-run", "pipe.mp4 is a FIFO (named pipe); expected a video file")
    assert_only_changed(before, work)


def test_a_symlink_loop_source_is_called_a_loop(
    work, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    # Input: a.mp4 -> b.mp4 -> a.mp4 as SOURCE. Expected: one line "is a symlink loop", not "does not exist".
    (work / "a.mp4").symlink_to("b.mp4")
    (work / "b.mp4").symlink_to("a.mp4")
    before = snapshot(work)
    result = vo_run(work / "a.mp4", "--model", work / "model", "--out", work / "o")
    assert_one_line_error(result, "vo-run", "a.mp4 is a symlink loop; expected a video file")
    assert_only_changed(before, work)


@pytest.mark.parametrize(
    ("stdin", "fragment"),
    [
        (subprocess.DEVNULL, NOT_A_CAMERA),  # /dev/stdin -> /dev/null, a character device
        (subprocess.PIPE, "is a FIFO (named pipe); expected a video file"),  # /dev/stdin -> a pipe
    ],
)
def test_dev_stdin_is_no_camera(work, stdin, fragment, assert_one_line_error, vo_run_process):
    # Input: vo-run /dev/stdin (its stdin /dev/null or a pipe). Expected: one line saying what it is and
    # what is accepted; it was opened as a camera with arrival times.
    process = vo_run_process("/dev/stdin", "--model", work / "model", "--out", work / "o", stdin=stdin)
    _, stderr = process.communicate(timeout=60)
    assert_one_line_error((process.returncode, stderr), "vo-run", "source /dev/stdin ", fragment)
    assert not list(work.glob("o.*"))


def test_dev_null_is_no_camera_but_a_video4linux_device_is(tmp_path):
    # Input: /dev/null, then a character device with video4linux's major number 81. Expected: the first
    # is refused (NOT_A_CAMERA), the second is a camera.
    import os
    import stat

    from deepvo.runtime.errors import InputError
    from deepvo.runtime.sources.readers import parse_source

    with pytest.raises(InputError, match=r"/dev/null is a character device but not a video4linux camera"):
        parse_source("/dev/null")
    device = tmp_path / "video7"
    try:
        os.mknod(device, 0o600 | stat.S_IFCHR, os.makedev(81, 7))
    except PermissionError:
        pytest.skip("creating a device node needs CAP_MKNOD")
    spec = parse_source(str(device))
    assert spec.kind == "camera" and spec.default_prefix() == Path("camera7")
