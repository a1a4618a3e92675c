"""The adversarial user: every case that once gave a traceback, a corrupt file or a lost input.

Each case asserts the exit code, a one-line ``vo-xxx: error: ...`` message (no traceback) and that
no file outside the outputs the command names changed. Process-level cases (pipes, concurrent
runs, a full disk, a network stream) run the real console entry points in subprocesses.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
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
from typer.testing import CliRunner

from deepvo.runtime.cli.eval import app as eval_app
from deepvo.runtime.cli.run import app as run_app
from deepvo.runtime.cli.synth import app as synth_app
from deepvo.runtime.core.contract import HEAD_GRAPH_FILE, MANIFEST_FILE, sha256_file
from deepvo.runtime.core.geometry import relative_to_absolute
from deepvo.runtime.core.poses_io import read_kitti_poses, read_tum_trajectory, write_kitti_poses
from deepvo.runtime.stream import writers as writers_module
from deepvo.runtime.stream.live import LiveSource

pytest.importorskip("onnx")
HAVE_FOLIUM = importlib.util.find_spec("folium") is not None

RUN_MAIN = "from deepvo.runtime.cli.run import main; main()"
ORIGIN = ("--origin", "49.0,8.4")


# ---------------------------------------------------------------- helpers


def snapshot(root: Path) -> dict[str, tuple[int, str]]:
    """Every file under ``root``: (size, sha256), keyed by relative path (links by their target text)."""
    files = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            files[rel] = (0, "link:" + os.readlink(path))
        elif path.is_file():
            files[rel] = (path.stat().st_size, hashlib.sha256(path.read_bytes()).hexdigest())
        elif path.is_dir():
            files[rel + "/"] = (0, "dir")
    return files


def assert_only_changed(before: dict, root: Path, allowed: set[str] = frozenset()) -> None:
    """Nothing under ``root`` changed, appeared or vanished except the relative paths in ``allowed``."""
    after = snapshot(root)
    changed = {k for k in before.keys() | after.keys() if before.get(k) != after.get(k)}
    assert changed <= set(allowed), f"unexpected changes: {sorted(changed - set(allowed))}"


def assert_one_line_error(result, prog: str, *fragments: str) -> str:
    """CliRunner result or (returncode, stderr): exit 1 and exactly one ``prog: error:`` line."""
    code, stderr = (result.exit_code, result.stderr) if hasattr(result, "exit_code") else result
    assert code == 1, stderr
    assert "Traceback" not in stderr, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"{prog}: error: "), stderr
    for fragment in fragments:
        assert fragment in lines[0], stderr
    return lines[0]


def vo_run(*args):
    return CliRunner().invoke(run_app, [str(a) for a in args])


def vo_eval(*args):
    return CliRunner().invoke(eval_app, [str(a) for a in args])


def vo_run_process(*args, **options) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", RUN_MAIN, *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **options,
    )


def write_frames(folder: Path, frames: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"{k:06d}.png"), frame)
    return folder


def write_kitti_sequence(root: Path, frames: list[np.ndarray], *, times: str | None) -> Path:
    """A KITTI sequence folder: image_0/, calib.txt and, unless ``times`` is None, times.txt."""
    write_frames(root / "image_0", [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames])
    # A K whose principal point lies in the frames (vo-run's hybrid motion checks it against them).
    height, width = frames[0].shape[:2]
    projection = f"200 0 {width / 2} 0 0 200 {height / 2} 0 0 0 1 0"
    (root / "calib.txt").write_text("".join(f"P{k}: {projection}\n" for k in range(4)))
    if times is not None:
        (root / "times.txt").write_text(times)
    return root


@pytest.fixture()
def work(tmp_path, tiny_model, make_frames, video_writer):
    """A scratch folder holding a copy of the tiny model, a video and an image folder."""
    model = tmp_path / "model"
    shutil.copytree(tiny_model, model)
    frames = make_frames(6)
    video_writer(tmp_path / "in.avi", frames, fourcc="MJPG")
    write_frames(tmp_path / "frames", frames)
    return tmp_path


# ---------------------------------------------------------------- vo-run: outputs


def test_an_output_naming_the_source_video_is_refused(work):
    before = snapshot(work)
    result = vo_run(work / "in.avi", "--model", work / "model", "--out", work / "o", "--tum", work / "in.avi")
    assert_one_line_error(result, "vo-run", "--tum", "would overwrite the input")
    assert_only_changed(before, work)


def test_an_output_linked_to_the_source_is_refused(work):
    (work / "alias.txt").symlink_to(work / "in.avi")
    os.link(work / "in.avi", work / "hard.txt")
    before = snapshot(work)
    for option, path in (("--kitti", "alias.txt"), ("--csv", "hard.txt")):
        result = vo_run(work / "in.avi", "--model", work / "model", "--out", work / "o", option, work / path)
        assert_one_line_error(result, "vo-run", option, "would overwrite the input")
    assert_only_changed(before, work)


def test_one_file_for_several_outputs_is_refused(work):
    before = snapshot(work)
    a = work / "a"
    result = vo_run(work / "in.avi", "--model", work / "model", "--csv", a, "--kitti", a, "--tum", a)
    assert_one_line_error(result, "vo-run", "is the same file as")
    assert_only_changed(before, work)


@pytest.mark.parametrize("option", ["--geojson", "--csv", "--kitti", "--tum"])
def test_a_directory_where_a_file_is_expected_is_refused_up_front(work, option):
    (work / "taken").mkdir()
    before = snapshot(work)
    result = vo_run(
        work / "in.avi", "--model", work / "model", "--out", work / "o", *ORIGIN, option, work / "taken"
    )
    assert_one_line_error(result, "vo-run", option, "expected a file name, got an existing directory")
    assert_only_changed(before, work)  # no partial files beside it


@pytest.mark.parametrize("where", ["frames", "model"])
def test_outputs_inside_the_source_or_model_folder_are_refused(work, where):
    before = snapshot(work)
    result = vo_run(work / "frames", "--model", work / "model", "--out", work / where / "run")
    assert_one_line_error(result, "vo-run", "is inside the input folder")
    assert_only_changed(before, work)


def test_dev_null_takes_several_outputs(work):
    result = vo_run(
        work / "frames",
        "--model",
        work / "model",
        "--out",
        work / "o",
        "--csv",
        os.devnull,
        "--tum",
        os.devnull,
    )
    assert result.exit_code == 0, result.output
    assert len(read_kitti_poses(work / "o.kitti.txt")) == 6


def test_pipes_dev_stdout_and_dev_null_past_the_fsync_interval(tmp_path, tiny_model, make_frames):
    # 150 rows cross writers' fsync interval (100), where fsync on a pipe used to raise EINVAL.
    folder = write_frames(tmp_path / "frames", make_frames(150, height=24, width=40))
    before = snapshot(tmp_path)
    shell = (
        f"{sys.executable} -c '{RUN_MAIN}' {folder} --model {tiny_model} --out {tmp_path / 'p'} "
        f"--tum /dev/stdout --csv /dev/null {' '.join(ORIGIN)} | cat"
    )
    done = subprocess.run(
        ["bash", "-o", "pipefail", "-c", shell], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    rows = [line.split() for line in done.stdout.splitlines()]
    assert len(rows) == 150 and all(len(r) == 8 for r in rows)
    assert len(read_kitti_poses(tmp_path / "p.kitti.txt")) == 150
    json.loads((tmp_path / "p.geojson").read_text())
    # With an origin the map (PREFIX.html) is a default output too, where folium is installed.
    assert_only_changed(
        before, tmp_path, {"p.kitti.txt", "p.geojson"} | ({"p.html"} if HAVE_FOLIUM else set())
    )


def test_a_second_run_on_the_same_prefix_is_refused_while_the_first_runs(
    wait_for_rows, tmp_path, tiny_model, long_folder
):
    prefix = tmp_path / "shared"
    first = vo_run_process(long_folder, "--model", tiny_model, "--out", prefix, *ORIGIN)
    try:
        wait_for_rows(Path(f"{prefix}.csv"), 20, first)
        second = vo_run_process(long_folder, "--model", tiny_model, "--out", prefix, *ORIGIN)
        _, stderr = second.communicate(timeout=60)
        assert_one_line_error((second.returncode, stderr), "vo-run", "being written by another run")
        assert first.poll() is None  # the first run goes on, undisturbed
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
    assert first.returncode == 130
    csv_rows = Path(f"{prefix}.csv").read_text().splitlines()[1:]
    kitti = read_kitti_poses(Path(f"{prefix}.kitti.txt"))
    stamps, _ = read_tum_trajectory(Path(f"{prefix}.tum.txt"))
    assert len(csv_rows) == len(kitti) == len(stamps) >= 20
    assert [int(r.split(",")[0]) for r in csv_rows] == list(range(len(kitti)))  # no interleaved lines
    assert not list(tmp_path.glob(".*tmp"))


def mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    return done.returncode == 0


def test_a_full_disk_is_one_line_with_every_file_cut_to_its_last_row(tmp_path, tiny_model, long_folder):
    disk = tmp_path / "disk"
    if not mount_tmpfs(disk, "200k"):
        pytest.skip("cannot mount a tmpfs here (needs root); the injected-error test covers the logic")
    try:
        prefix = disk / "run"
        # --motion deepvo: no intrinsics warning for the uncalibrated folder, and the disk fills fast.
        process = vo_run_process(
            long_folder, "--model", tiny_model, "--out", prefix, "--motion", "deepvo", *ORIGIN
        )
        _, stderr = process.communicate(timeout=300)
        line = assert_one_line_error((process.returncode, stderr.split("\n", 1)[1]), "vo-run")
        assert "No space left on device" in line and "all complete" in line
        kitti = read_kitti_poses(Path(f"{prefix}.kitti.txt"))  # parses: no partial last line
        stamps, _ = read_tum_trajectory(Path(f"{prefix}.tum.txt"))
        csv_rows = Path(f"{prefix}.csv").read_text().splitlines()[1:]
        assert len(kitti) == len(stamps) == len(csv_rows) > 0
        assert Path(f"{prefix}.csv").read_text().endswith("\n")
        doc = json.loads(Path(f"{prefix}.geojson").read_text())
        assert doc["features"][0]["properties"]["complete"] is False
        assert sorted(p.name for p in disk.iterdir()) == [
            "run.csv",
            "run.geojson",
            "run.kitti.txt",
            "run.tum.txt",
        ]
    finally:
        subprocess.run(["umount", str(disk)], check=False)


@pytest.mark.parametrize("errno_name", ["ENOSPC", "EIO"])
def test_a_failing_write_truncates_every_file_to_the_same_last_row(work, monkeypatch, errno_name):
    # The KITTI file fails at its 4th row, after the CSV already took that frame's row.
    import errno

    real_write = os.write
    kitti_rows = []

    def failing_write(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(".kitti.txt"):
            kitti_rows.append(data)
            if len(kitti_rows) == 4:
                real_write(fd, bytes(data)[:10])  # a partial line reaches the disk first
                raise OSError(getattr(errno, errno_name), os.strerror(getattr(errno, errno_name)))
        return real_write(fd, data)

    monkeypatch.setattr(writers_module, "write_all", lambda fd, data: failing_write(fd, bytes(data)))
    before = snapshot(work)
    result = vo_run(work / "frames", "--model", work / "model", "--out", work / "o", *ORIGIN)
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert os.strerror(getattr(errno, errno_name)) in result.stderr.splitlines()[-1]
    assert "the outputs hold the first 3 rows, all complete" in result.stderr
    assert len(read_kitti_poses(work / "o.kitti.txt")) == 3
    assert len((work / "o.csv").read_text().splitlines()) == 1 + 3
    assert len(read_tum_trajectory(work / "o.tum.txt")[0]) == 3
    doc = json.loads((work / "o.geojson").read_text())
    assert doc["features"][0]["properties"]["complete"] is False
    assert_only_changed(before, work, {"o.csv", "o.kitti.txt", "o.tum.txt", "o.geojson"})


# ---------------------------------------------------------------- vo-run: options and sources


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--threads", "0"], "--threads must be between 1 and"),
        (["--threads", "2000"], "--threads must be between 1 and"),
        (["--fps", "nan"], "--fps must be a positive finite number"),
        (["--fps", "inf"], "--fps must be a positive finite number"),
        (["--fps", "-1"], "--fps must be a positive finite number"),
        (["--max-frames", "0"], "--max-frames must be a positive finite number"),
        (["--heading", "nan"], "--heading must be a finite number"),
        (["--origin", "91,0"], "latitude must be within"),
        (["--origin", "0,nan"], "longitude must be within"),
        (["--provider", "tpu"], "unknown provider"),
        (["--realtime"], "--realtime applies to live sources"),
    ],
)
def test_every_numeric_option_is_validated_in_one_line(work, args, fragment):
    before = snapshot(work)
    assert_one_line_error(vo_run(work / "frames", "--model", work / "model", *args), "vo-run", fragment)
    assert_only_changed(before, work)


@pytest.mark.parametrize(
    ("source", "fragment"),
    [
        ("99999999999999999999", "camera index 99999999999999999999 is out of range"),
        ("2147483647", "camera 2147483647 cannot be opened"),
        ("ftp://127.0.0.1/x.mp4", "unsupported stream URL"),
        ("http://127.0.0.1:9/nothing", "stream http://127.0.0.1:9/nothing cannot be opened"),
    ],
)
def test_bad_cameras_and_urls_are_one_line(work, source, fragment):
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
def test_corrupt_kitti_times_are_refused(work, make_frames, times, fragment):
    seq = write_kitti_sequence(work / "seq", make_frames(6), times=times)
    before = snapshot(work)
    assert_one_line_error(vo_run(seq, "--model", work / "model", "--out", work / "o"), "vo-run", fragment)
    assert_only_changed(before, work)


def test_a_kitti_folder_without_times_runs_at_10_hz(work, make_frames):
    seq = write_kitti_sequence(work / "seq", make_frames(6), times=None)
    result = vo_run(seq, "--model", work / "model", "--out", work / "o")
    assert result.exit_code == 0, result.output
    assert "KITTI sequence" in result.stderr
    stamps, _ = read_tum_trajectory(work / "o.tum.txt")
    np.testing.assert_allclose(stamps, np.arange(6) * 0.1)


def test_undecodable_frames_keep_their_rows_so_kitti_scores(work, make_frames):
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
    # The frames pan a flat texture, a camera turning on the spot: most pairs are rotations.
    assert motions.count("rotation") >= 3 and set(motions) <= {
        "skipped",
        "start",
        "rotation",
        "essential",
        "head",
    }
    stamps, _ = read_tum_trajectory(work / "o.tum.txt")
    assert np.all(np.isfinite(stamps)) and np.all(np.diff(stamps) >= 0)
    gt = work / "gt.txt"
    write_kitti_poses(gt, relative_to_absolute(np.tile([0, 0, 0, 0, 0, 1.0], (7, 1))))
    assert vo_eval("--gt", gt, "--pred", work / "o.kitti.txt").exit_code == 0


def test_the_geojson_says_incomplete_after_an_interrupt(wait_for_rows, tmp_path, tiny_model, long_folder):
    prefix = tmp_path / "cut"
    process = vo_run_process(long_folder, "--model", tiny_model, "--out", prefix, *ORIGIN)
    wait_for_rows(Path(f"{prefix}.csv"), 30, process)
    process.send_signal(signal.SIGTERM)
    process.communicate(timeout=60)
    assert process.returncode == 130
    props = json.loads(Path(f"{prefix}.geojson").read_text())["features"][0]["properties"]
    assert props["complete"] is False and props["frames"] == len(
        read_kitti_poses(Path(f"{prefix}.kitti.txt"))
    )


# ---------------------------------------------------------------- vo-run: malformed models


def edit_manifest(model: Path, edit) -> None:
    data = json.loads((model / MANIFEST_FILE).read_text())
    edit(data)
    (model / MANIFEST_FILE).write_text(json.dumps(data))


MANIFEST_EDITS = {
    "camera abc": (lambda d: d.update(camera="abc"), "camera must be an integer from 0 to 3, got str"),
    "camera 7": (lambda d: d.update(camera=7), "camera must be an integer from 0 to 3, got 7"),
    "period four": (
        lambda d: d.update(state_reset_period="four"),
        "state_reset_period must be an integer >= 0, got str",
    ),
    "period -1": (
        lambda d: d.update(state_reset_period=-1),
        "state_reset_period must be an integer >= 0, got -1",
    ),
    "opset null": (lambda d: d.update(opset=None), "opset must be an integer from 17 to 20, got NoneType"),
    "graphs list": (lambda d: d.update(graphs=[]), "graphs must be an object"),
    "hidden float": (lambda d: d["model"].update(hidden_size=4.0), "hidden_size must be int, got float"),
    "dropout text": (lambda d: d["model"].update(dropout="half"), "dropout must be float, got str"),
    "backend number": (lambda d: d["model"]["flow"].update(backend=3), "backend must be str, got int"),
    "model list": (lambda d: d.update(model=[1]), "model must be an object"),
    "absolute key": (
        lambda d: d["graphs"]["head"]["sha256"].update({"/etc/hostname": "0" * 64}),
        "must be a relative path inside the model folder",
    ),
    "dotdot key": (
        lambda d: d["graphs"]["head"]["sha256"].update({"../manifest.json": "0" * 64}),
        "must be a relative path inside the model folder",
    ),
    "bad digest": (
        lambda d: d["graphs"]["head"]["sha256"].update({HEAD_GRAPH_FILE: "abc"}),
        "must be 64 lowercase hex digits",
    ),
    "unknown role": (
        lambda d: d["graphs"].update(depth=d["graphs"]["head"]),
        "graph 'depth' is not one of flow, encoder, update, head",
    ),
    "preprocessing": (
        lambda d: d["preprocessing"].update(color="BGR"),
        "is not the one this runtime implements",
    ),
    "period differs from the graph": (
        lambda d: d.update(state_reset_period=5),
        "graph metadata deepvo_state_reset_period is '0', the manifest says '5'",
    ),
    "config differs from the graph": (
        lambda d: d["model"]["flow"].update(dis_preset="medium"),
        "the graph was exported for dis",
    ),
}


@pytest.mark.parametrize("case", list(MANIFEST_EDITS))
def test_malformed_manifests_are_one_contract_line(work, case):
    edit, fragment = MANIFEST_EDITS[case]
    edit_manifest(work / "model", edit)
    before = snapshot(work)
    result = vo_run(work / "frames", "--model", work / "model", "--out", work / "o")
    assert_one_line_error(result, "vo-run", fragment)
    assert_only_changed(before, work)


def test_external_weights_cannot_escape_the_hash(work):
    """Deleting the .data entry from sha256 used to skip hashing the weights."""
    import onnx
    from onnx import numpy_helper

    model = work / "model"
    graph = onnx.load(str(model / HEAD_GRAPH_FILE))
    for tensor in graph.graph.initializer:  # raw_data tensors, which onnx can move to an external file
        tensor.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(tensor), tensor.name))
    onnx.save_model(
        graph,
        str(model / HEAD_GRAPH_FILE),
        save_as_external_data=True,
        location="head.onnx.data",
        size_threshold=0,
    )
    assert (model / "head.onnx.data").stat().st_size > 0

    def rehash(data):
        data["graphs"]["head"]["sha256"] = {HEAD_GRAPH_FILE: sha256_file(model / HEAD_GRAPH_FILE)}

    edit_manifest(model, rehash)
    before = snapshot(work)
    result = vo_run(work / "frames", "--model", model, "--out", work / "o")
    assert_one_line_error(result, "vo-run", "reads external data from head.onnx.data, which has no sha256")
    assert_only_changed(before, work)
    # Listed and hashed, the same model runs; tampered weights then fail their hash.
    edit_manifest(
        model,
        lambda d: d["graphs"]["head"]["sha256"].update(
            {"head.onnx.data": sha256_file(model / "head.onnx.data")}
        ),
    )
    assert vo_run(work / "frames", "--model", model, "--out", work / "o").exit_code == 0
    data = bytearray((model / "head.onnx.data").read_bytes())
    data[0] ^= 0xFF
    (model / "head.onnx.data").write_bytes(bytes(data))
    assert_one_line_error(
        vo_run(work / "frames", "--model", model, "--out", work / "o"), "vo-run", "does not match its sha256"
    )


def test_a_graph_file_that_is_not_onnx_is_one_line(work):
    (work / "model" / HEAD_GRAPH_FILE).write_bytes(b"\xff" * 64)
    edit_manifest(
        work / "model",
        lambda d: d["graphs"]["head"]["sha256"].update(
            {HEAD_GRAPH_FILE: sha256_file(work / "model" / HEAD_GRAPH_FILE)}
        ),
    )
    assert_one_line_error(
        vo_run(work / "frames", "--model", work / "model"), "vo-run", "not an ONNX model file"
    )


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
def test_a_dropped_stream_ends_the_run_cleanly_with_complete_files(wait_for_rows, tmp_path, tiny_model):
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


# ---------------------------------------------------------------- vo-eval


@pytest.fixture()
def pair(tmp_path):
    gt, pred = tmp_path / "gt.txt", tmp_path / "pred.txt"
    write_kitti_poses(gt, relative_to_absolute(np.tile([0.01, 0, 0, 0, 0, 1.0], (60, 1))))
    write_kitti_poses(pred, relative_to_absolute(np.tile([0.012, 0, 0, 0, 0, 1.1], (60, 1))))
    return gt, pred


@pytest.mark.parametrize("value", ["nan", "inf", "-1"])
def test_eval_tolerance_must_be_finite(tmp_path, pair, value):
    before = snapshot(tmp_path)
    result = vo_eval("--gt", pair[0], "--pred", pair[1], "--format", "tum", "--t-tol", value)
    assert_one_line_error(result, "vo-eval", "--t-tol to be a finite number")
    assert_only_changed(before, tmp_path)


def test_eval_json_is_valid_with_extreme_values(tmp_path):
    gt, pred = tmp_path / "gt.txt", tmp_path / "pred.txt"
    write_kitti_poses(gt, relative_to_absolute(np.tile([0.0, 0, 0, 0, 0, 1.0], (20, 1))))
    write_kitti_poses(pred, relative_to_absolute(np.tile([0.0, 0, 0, 0, 0, 1e300], (20, 1))))
    result = vo_eval("--gt", gt, "--pred", pred, "--json", tmp_path / "m.json")
    assert result.exit_code == 0, result.output
    text = (tmp_path / "m.json").read_text()
    report = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert report["ate_rmse_m"] is None and "not finite" in report["reasons"]["ate_rmse_m"]


@pytest.mark.parametrize("align", ["sim3", "scale"])
def test_scale_alignment_against_a_static_ground_truth_is_degenerate(tmp_path, align):
    gt, pred = tmp_path / "gt.txt", tmp_path / "pred.txt"
    write_kitti_poses(gt, np.tile(np.eye(4), (30, 1, 1)))
    write_kitti_poses(pred, relative_to_absolute(np.tile([0.0, 0, 0, 0, 0, 1.0], (29, 1))))
    result = vo_eval("--gt", gt, "--pred", pred, "--align", align, "--json", tmp_path / "m.json")
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "m.json").read_text())
    assert report["scale"] is None and report["ate_rmse_m"] is None  # never "perfect"
    assert "the ground truth does not move" in report["reasons"]["ate_rmse_m"]


@pytest.mark.parametrize(("suffix", "magic"), [("png", b"\x89PNG"), ("pdf", b"%PDF"), ("svg", b"<?xml")])
def test_eval_plot_honours_the_extension(tmp_path, pair, suffix, magic):
    pytest.importorskip("matplotlib")
    plot = tmp_path / f"plot.{suffix}"
    result = vo_eval("--gt", pair[0], "--pred", pair[1], "--plot", plot)
    assert result.exit_code == 0, result.output
    assert plot.read_bytes().startswith(magic)


def test_eval_plot_refuses_an_unknown_extension(tmp_path, pair):
    before = snapshot(tmp_path)
    assert_one_line_error(
        vo_eval("--gt", pair[0], "--pred", pair[1], "--plot", tmp_path / "plot.jpg"),
        "vo-eval",
        "expected a file ending in",
    )
    assert_only_changed(before, tmp_path)


def test_eval_outputs_never_overwrite_the_inputs(tmp_path, pair):
    before = snapshot(tmp_path)
    result = vo_eval("--gt", pair[0], "--pred", pair[1], "--json", pair[0])
    assert_one_line_error(result, "vo-eval", "would overwrite the input")
    assert_only_changed(before, tmp_path)


POSE_FILES = {
    "missing": (None, "no such pose file"),
    "text": ("one two three\n", "expected 12 numbers per KITTI row, got 3"),
    "nan": (" ".join(["nan"] * 12) + "\n", "non-finite value"),
    "letters": (" ".join(["x"] * 12) + "\n", "non-numeric value"),
    "not a rotation": (" ".join(["2"] * 12) + "\n", "rotation is not orthonormal"),
    "empty": ("", "empty pose file"),
    "binary": (b"\xff\xfe\x00", "cannot read pose file"),
}


@pytest.mark.parametrize("case", list(POSE_FILES))
def test_malformed_pose_files_are_one_line(tmp_path, pair, case):
    content, fragment = POSE_FILES[case]
    bad = tmp_path / "bad.txt"
    if isinstance(content, bytes):
        bad.write_bytes(content)
    elif content is not None:
        bad.write_text(content)
    before = snapshot(tmp_path)
    assert_one_line_error(vo_eval("--gt", pair[0], "--pred", bad), "vo-eval", fragment)
    assert_only_changed(before, tmp_path)


# ---------------------------------------------------------------- vo-synth


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--frames", "1"], "--frames must be at least 2"),
        (["--width", "0"], "out of range"),
        (["--height", "100000"], "out of range"),
        (["--seed", "-1"], "--seed must be 0 or more"),
        (["--sequences", ","], "bad --sequences"),
    ],
)
def test_synth_options_are_validated_in_one_line(tmp_path, args, fragment):
    result = CliRunner().invoke(synth_app, [str(tmp_path / "data"), "--quiet", *args])
    assert_one_line_error(result, "vo-synth", fragment)
    assert not (tmp_path / "data").exists()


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
    from deepvo.runtime.stream.sources import VideoSource

    source = VideoSource(path=work / "in.avi")
    source.capture = BrokenClockCapture(source.capture, [0.0, 100.0, 100.0, 50.0, float("nan"), 500.0])
    source.capture.reads = 1  # the first frame was read when the source opened
    stamps = [frame.time_s for frame in source]
    source.close()
    assert stamps == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])  # 10 fps: one period on each time
    assert source.repaired_times == 3
