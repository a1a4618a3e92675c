"""vo-batch: a folder of videos on a local Dask cluster gives each video exactly vo-run's files.

The engine-free parts (naming, sidecars, markers) run without Dask; the cluster tests need the
batch extra and skip without it.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from deepvo.runtime.batch.jobs import RunOptions, completed, find_videos, plan_jobs
from deepvo.runtime.cli.run import app as vo_run_app
from deepvo.runtime.model.locate import shipped_model_dirs
from deepvo.runtime.stream.options import TrackOptions
from deepvo.runtime.synth import generate_dataset

VO_BATCH = "from deepvo.runtime.cli.batch import main\nmain()\n"
OUTPUTS = (".csv", ".geojson", ".kitti.txt", ".tum.txt")
# docs/batch.md's Dask config for a cluster's scheduler and workers.
DASK_CONFIG_YAML = """\
distributed:
  scheduler:
    allowed-failures: 1
    worker-saturation: 1.0
  nanny:
    pre-spawn-environ:
      MALLOC_TRIM_THRESHOLD_: null
"""
# A 3x3 K for the sidecar test, in the synthetic videos' pixels (384x128).
SIDECAR_K = "300 0 192\n0 300 64\n0 0 1\n"


def needs_dask():
    return pytest.importorskip(
        "distributed", reason="vo-batch needs the batch extra: pip install 'deepvo[batch]'"
    )


@pytest.fixture(scope="module")
def model() -> Path:
    return shipped_model_dirs()[0]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """Three short synthetic drives (vo-synth), 384x128, 30 frames."""
    data = tmp_path_factory.mktemp("synth")
    generate_dataset(data, sequences=["00", "01", "02"], frames=30, seed=0, width=384, height=128, video=True)
    return data / "videos"


@pytest.fixture
def fleet(tmp_path, rendered) -> Path:
    """car1/clip.mp4 (with a K sidecar), car2/clip.mp4 (the same name), car2/other.mp4 and a corrupt broken.mp4."""
    root = tmp_path / "fleet"
    for name, drive in (("car1/clip.mp4", "00"), ("car2/clip.mp4", "01"), ("car2/other.mp4", "02")):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(rendered / f"{drive}.mp4", root / name)
    (root / "car1" / "clip.calib.txt").write_text(SIDECAR_K)
    (root / "broken.mp4").write_bytes((rendered / "00.mp4").read_bytes()[:2000])
    return root


def vo_batch(*args, timeout: float = 300) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-c", VO_BATCH, *map(str, args), "--threads", "1"]
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout)


def vo_run(source: Path, prefix: Path, model: Path, *extra: str) -> str:
    """vo-run on one video with the batch's onnxruntime threads (their count changes the sums' last bits)."""
    args = [str(source), "--out", str(prefix), "--model", str(model), "--threads", "1", *extra]
    result = CliRunner().invoke(vo_run_app, args)
    assert result.exit_code == 0, result.output
    return result.output


def summary_rows(out: Path) -> dict[str, dict[str, str]]:
    with open(out / "summary.csv", newline="") as handle:
        return {row["source"]: row for row in csv.DictReader(handle)}


def figures_from_csv(path: Path) -> dict[str, float]:
    """Frames, duration, distance and speeds, computed here from a vo-run CSV."""
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    t = np.array([float(r["time_s"]) for r in rows])
    xyz = np.array([[float(r[k]) for k in "xyz"] for r in rows])
    steps = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    dt = np.diff(t)
    return {
        "frames": len(rows),
        "duration_s": t[-1] - t[0],
        "distance_m": steps.sum(),
        "mean_speed_mps": steps.sum() / (t[-1] - t[0]),
        "max_speed_mps": (steps[dt > 0] / dt[dt > 0]).max(),
    }


def test_outputs_are_named_apart_for_equal_names_and_stems(tmp_path):
    for name in ("a/clip.mp4", "b/clip.mp4", "b/clip.avi", "b/deep/x.mp4", "notes.txt"):
        (tmp_path / "in" / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "in" / name).write_bytes(b"x")
    jobs = plan_jobs(find_videos([str(tmp_path / "in")]), tmp_path / "out")
    prefixes = sorted(str(job.prefix.relative_to(tmp_path / "out")) for job in jobs)
    assert prefixes == ["a/clip", "b/clip.avi", "b/clip.mp4", "b/deep/x"]  # notes.txt is no video


def test_two_calibration_sidecars_are_refused_for_that_video(tmp_path):
    (tmp_path / "clip.mp4").write_bytes(b"x")
    (tmp_path / "clip.calib.txt").write_text(SIDECAR_K)
    (tmp_path / "clip.calib.yaml").write_text("K: [300, 0, 192, 0, 300, 64, 0, 0, 1]\n")
    (job,) = plan_jobs(find_videos([str(tmp_path / "clip.mp4")]), tmp_path / "out")
    assert job.calib is None and "clip.calib.yaml and clip.calib.txt" in job.problem


def test_missing_source_is_one_line_before_any_work(tmp_path):
    result = vo_batch(tmp_path / "nope", "--out", tmp_path / "out")
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [
        f"vo-batch: error: {tmp_path / 'nope'} does not exist; expected a video file, a folder of videos or a glob"
    ]
    assert not (tmp_path / "out").exists()


def assert_vo_run_files(out: Path, fleet: Path, refs: Path, model: Path) -> None:
    """The fleet's batch in ``out``: each good video's files are vo-run's on it alone, its row their figures."""
    rows = summary_rows(out)
    broken = rows.pop(str(fleet / "broken.mp4"))
    assert broken["status"] == "failed" and "not a video OpenCV can decode" in broken["reason"]
    assert not list(out.glob("broken*"))
    for name in ("car1/clip", "car2/clip", "car2/other"):
        source = fleet / f"{name}.mp4"
        # vo-run on that video alone, with the sidecar as --calib where there is one.
        sidecar = ["--calib", str(fleet / "car1" / "clip.calib.txt")] if name == "car1/clip" else []
        reference = refs / name
        printed = vo_run(source, reference, model, *sidecar)
        for suffix in OUTPUTS:
            assert (out / f"{name}{suffix}").read_bytes() == Path(f"{reference}{suffix}").read_bytes(), suffix
        row = rows[str(source)]
        assert row["status"] == "done" and row["reason"] == "" and row["outputs"] == str(out / name)
        expected = figures_from_csv(Path(f"{reference}.csv"))
        assert int(row["frames"]) == expected["frames"] == 30
        for key in ("duration_s", "distance_m", "mean_speed_mps", "max_speed_mps"):
            assert float(row[key]) == pytest.approx(expected[key], abs=2e-3), key
        distance = re.search(r"distance ([0-9.]+) m", printed).group(1)
        assert f"{float(row['distance_m']):.2f}" == distance  # what vo-run prints
        with open(f"{reference}.csv", newline="") as handle:
            scales = [r.get("scale") for r in csv.DictReader(handle)]
        if scales[0] is None:  # a CSV without the scale column
            assert row["road_scale_share"] == ""
        else:
            assert float(row["road_scale_share"]) == pytest.approx(
                scales.count("ground") / len(scales), abs=1e-4
            )


def test_two_workers_write_vo_run_files_and_record_the_corrupt_one(tmp_path, fleet, model):
    needs_dask()
    out = tmp_path / "out"
    result = vo_batch(fleet, "--out", out, "--workers", "2", "--model", model)
    assert result.returncode == 0, result.stderr
    assert "3 done, 0 skipped, 1 failed of 4 videos" in result.stderr
    assert_vo_run_files(out, fleet, tmp_path / "ref", model)
    # The sidecar was used: the calibrated run differs from one with the default camera.
    default = tmp_path / "ref" / "default"
    vo_run(fleet / "car1" / "clip.mp4", default, model)
    assert Path(f"{default}.kitti.txt").read_bytes() != (out / "car1" / "clip.kitti.txt").read_bytes()

    # A rerun skips the done videos without touching their files, and tries the failed one again.
    mtimes = {p: p.stat().st_mtime_ns for p in out.glob("car*/*.csv")}
    started = time.monotonic()
    again = vo_batch(fleet, "--out", out, "--workers", "2", "--model", model)
    assert again.returncode == 0, again.stderr
    assert "0 done, 3 skipped, 1 failed of 4 videos" in again.stderr
    assert time.monotonic() - started < 30
    assert {p: p.stat().st_mtime_ns for p in out.glob("car*/*.csv")} == mtimes
    assert {r["status"] for s, r in summary_rows(out).items() if s != str(fleet / "broken.mp4")} == {
        "skipped"
    }


@pytest.mark.slow
def test_the_dash_video_its_cut_and_a_corrupt_copy_on_two_workers(tmp_path, shared_file, video_writer, model):
    # The acceptance case on real footage: both good trajectories as vo-run writes them, the
    # corrupt copy failed with its reason and the batch exit 0, then a rerun that skips in seconds.
    needs_dask()
    import cv2

    dash = shared_file("video/solidWhiteRight.mp4")
    fleet = tmp_path / "fleet"
    fleet.mkdir()
    shutil.copy(dash, fleet / "dash.mp4")
    capture = cv2.VideoCapture(str(dash))
    frames = [capture.read()[1] for _ in range(60)]
    capture.release()
    video_writer(fleet / "cut60.mp4", frames, fps=25.0)
    (fleet / "corrupt.mp4").write_bytes(dash.read_bytes()[:4096])
    out = tmp_path / "out"
    result = vo_batch(fleet, "--out", out, "--workers", "2", "--model", model)
    assert result.returncode == 0, result.stderr
    assert "2 done, 0 skipped, 1 failed of 3 videos" in result.stderr
    rows = summary_rows(out)
    assert rows[str(fleet / "corrupt.mp4")]["status"] == "failed"
    assert rows[str(fleet / "corrupt.mp4")]["reason"]
    for name in ("dash", "cut60"):
        reference = tmp_path / "ref" / name
        vo_run(fleet / f"{name}.mp4", reference, model)
        for suffix in OUTPUTS:
            assert (out / f"{name}{suffix}").read_bytes() == Path(f"{reference}{suffix}").read_bytes(), suffix
    assert int(rows[str(fleet / "dash.mp4")]["frames"]) == 221
    assert int(rows[str(fleet / "cut60.mp4")]["frames"]) == 60
    started = time.monotonic()
    again = vo_batch(fleet, "--out", out, "--workers", "2", "--model", model)
    assert again.returncode == 0 and "0 done, 2 skipped, 1 failed of 3 videos" in again.stderr, again.stderr
    assert time.monotonic() - started < 15


def test_a_changed_source_or_a_lost_output_is_not_done(tmp_path, fleet, model):
    needs_dask()
    out = tmp_path / "out"
    source = fleet / "car2" / "other.mp4"
    assert vo_batch(source, "--out", out, "--workers", "1", "--model", model).returncode == 0
    (job,) = plan_jobs([source], out)
    fingerprint = RunOptions(model_dir=model).fingerprint()
    assert completed(job, fingerprint).status == "skipped"
    assert (
        completed(job, RunOptions(model_dir=model, track=TrackOptions(motion="deepvo")).fingerprint()) is None
    )
    os.utime(source, ns=(source.stat().st_atime_ns, source.stat().st_mtime_ns + 10**9))
    assert completed(job, fingerprint) is None
    assert vo_batch(source, "--out", out, "--workers", "1", "--model", model).returncode == 0
    assert completed(job, fingerprint) is not None
    Path(f"{job.prefix}.tum.txt").write_text("")
    assert completed(job, fingerprint) is None


def test_a_worker_running_two_videos_at_once_lends_each_its_own_sessions(model):
    """A `dask worker --nthreads 2` runs two videos at once: OpenCV's DIS keeps buffers, so they never share one."""
    needs_dask()
    import cv2

    from deepvo.runtime.batch.dask_engine import OdometerPlugin

    plugin = OdometerPlugin(model_dir=model, provider="auto", threads=1)
    threads = cv2.getNumThreads()
    try:
        plugin.setup(worker=None)  # what a worker does as it joins
    finally:
        cv2.setNumThreads(threads)  # setup sets this process's OpenCV threads; the other tests keep theirs
    (loaded,) = plugin.idle
    with plugin.odometer() as first, plugin.odometer() as second:
        assert first is loaded and second is not first and not plugin.idle
    assert {id(o) for o in plugin.idle} == {id(first), id(second)}  # both kept for the next videos
    with plugin.odometer() as again:
        assert again in (first, second)


def _stop(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def _scheduler_address(scheduler_file: Path, scheduler: subprocess.Popen, log: Path) -> str:
    """The address `dask scheduler --scheduler-file` wrote, once it has written it whole."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        assert scheduler.poll() is None, log.read_text()
        try:
            return json.loads(scheduler_file.read_text())["address"]
        except (OSError, ValueError, KeyError):
            time.sleep(0.1)
    pytest.fail(f"dask scheduler wrote no address in 120 s: {log.read_text()}")


def test_address_runs_the_batch_on_a_cluster_started_with_dask_own_commands(tmp_path, fleet, model):
    """docs/batch.md's cluster: `dask scheduler` and `dask worker` from the batch extra, then vo-batch --address."""
    distributed = needs_dask()
    import dask

    from deepvo.runtime.batch.dask_engine import PLUGIN_NAME

    dask_cli = Path(sys.executable).with_name("dask")  # installed with distributed, beside this interpreter
    scheduler_file = tmp_path / "scheduler.json"
    # docs/batch.md's config file, read by both commands (Dask reads the YAML files of $DASK_CONFIG).
    (tmp_path / "dask").mkdir()
    (tmp_path / "dask" / "deepvo.yaml").write_text(DASK_CONFIG_YAML)
    env = os.environ | {"DASK_CONFIG": str(tmp_path / "dask")}
    started: list[subprocess.Popen] = []

    def start(*args: str, log: str) -> None:
        with open(tmp_path / log, "wb") as handle:
            argv = [str(dask_cli), *args]
            started.append(subprocess.Popen(argv, env=env, stdout=handle, stderr=subprocess.STDOUT))

    try:
        start(
            *("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard"),
            *("--scheduler-file", str(scheduler_file)),
            log="scheduler.log",
        )
        address = _scheduler_address(scheduler_file, started[0], tmp_path / "scheduler.log")
        start("worker", address, "--nworkers", "2", "--nthreads", "1", log="worker.log")
        with distributed.Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)

        out = tmp_path / "out"
        result = vo_batch(fleet, "--out", out, "--address", address, "--model", model)
        assert result.returncode == 0, result.stderr
        assert f"4 videos on the Dask cluster at {address}" in result.stderr
        assert "3 done, 0 skipped, 1 failed of 4 videos" in result.stderr
        with distributed.Client(address, timeout=60) as client:
            # Each of the cluster's workers loaded the model once (the plugin vo-batch registered) and kept it.
            loaded = client.run(lambda dask_worker: len(dask_worker.plugins[PLUGIN_NAME].idle))
            trim = client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
            retries = client.run_on_scheduler(
                lambda: dask.config.get("distributed.scheduler.allowed-failures")
            )
        assert list(loaded.values()) == [1, 1]
        assert list(trim.values()) == [None, None] and retries == 1  # the config file was read
        assert_vo_run_files(out, fleet, tmp_path / "ref", model)
    finally:
        for process in reversed(started):
            _stop(process)


@pytest.fixture(scope="module")
def long_video(tmp_path_factory, make_frames, video_writer) -> Path:
    """300 frames: a batch is still on it when a test kills something."""
    frames = make_frames(300, height=128, width=384, shift_px=1)
    return video_writer(tmp_path_factory.mktemp("long") / "long.mp4", frames, fps=25.0)


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    found, todo = [], [pid]
    while todo:
        kids = children.get(todo.pop(), [])
        found += kids
        todo += kids
    return found


def _writer_of(path: Path, root_pid: int) -> tuple[int, Path] | None:
    """The process under ``root_pid`` writing ``path`` (the worker running that video), and the file it has open.

    The open file is ``path`` itself or a temporary beside it that starts with its name.
    """
    for pid in _descendants(root_pid):
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                if target.startswith(str(path)):
                    return pid, Path(target)
        except OSError:
            continue
    return None


def _wait_for_writer(path: Path, process: subprocess.Popen, *, rows: int, not_pid: int | None = None) -> int:
    """The pid of the worker writing ``path`` once it has written more than ``rows`` rows."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        assert process.poll() is None, process.communicate()
        found = _writer_of(path, process.pid)
        if found is not None and found[0] != not_pid:
            try:
                if found[1].read_text().count("\n") > rows:
                    return found[0]
            except OSError:
                pass  # renamed or replaced between the look and the read
        time.sleep(0.05)
    process.kill()
    pytest.fail(f"no worker wrote {rows} rows of {path}")


def _start_batch(*args) -> subprocess.Popen:
    argv = [sys.executable, "-c", VO_BATCH, *map(str, args), "--threads", "1"]
    return subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )


@pytest.mark.slow
def test_kill_9_mid_video_leaves_nothing_a_rerun_takes_as_done(tmp_path, long_video, model):
    needs_dask()
    out = tmp_path / "out"
    batch = _start_batch(long_video, "--out", out, "--workers", "1", "--model", model)
    _wait_for_writer(out / "long.csv", batch, rows=20)
    os.killpg(batch.pid, signal.SIGKILL)  # the driver and its cluster, as a kill -9 of the job would
    batch.communicate()
    assert not (out / "long.done.json").exists()
    rerun = vo_batch(long_video, "--out", out, "--workers", "1", "--model", model)
    assert rerun.returncode == 0, rerun.stderr
    assert "1 done, 0 skipped, 0 failed" in rerun.stderr
    vo_run(long_video, tmp_path / "ref", model)
    for suffix in OUTPUTS:
        assert (out / f"long{suffix}").read_bytes() == (tmp_path / f"ref{suffix}").read_bytes(), suffix


@pytest.mark.slow
def test_a_killed_worker_takes_only_its_video_retried_once_then_failed(tmp_path, long_video, rendered, model):
    needs_dask()
    videos = tmp_path / "videos"
    videos.mkdir()
    shutil.copy(long_video, videos / "long.mp4")
    shutil.copy(rendered / "00.mp4", videos / "short.mp4")
    out = tmp_path / "out"
    args = (videos, "--out", out, "--workers", "2", "--model", model)

    # Killed once: another worker runs it again, whole.
    batch = _start_batch(*args)
    os.kill(_wait_for_writer(out / "long.csv", batch, rows=20), signal.SIGKILL)
    _, stderr = batch.communicate(timeout=300)
    assert batch.returncode == 0, stderr
    assert "2 done, 0 skipped, 0 failed" in stderr
    vo_run(videos / "long.mp4", tmp_path / "ref", model)
    for suffix in OUTPUTS:
        assert (out / f"long{suffix}").read_bytes() == (tmp_path / f"ref{suffix}").read_bytes(), suffix

    # Killed on its retry too: a failed row, and the other video is done.
    batch = _start_batch(*args, "--force")
    first = _wait_for_writer(out / "long.csv", batch, rows=20)
    os.kill(first, signal.SIGKILL)
    os.kill(_wait_for_writer(out / "long.csv", batch, rows=20, not_pid=first), signal.SIGKILL)
    _, stderr = batch.communicate(timeout=300)
    assert batch.returncode == 0, stderr
    assert "1 done, 0 skipped, 1 failed" in stderr
    rows = summary_rows(out)
    assert (
        rows[str(videos / "long.mp4")]["reason"]
        == "the worker running it died 2 times (killed, or out of memory)"
    )
    assert rows[str(videos / "short.mp4")]["status"] == "done"
    assert not (out / "long.done.json").exists()
