"""vo-run end to end: real inputs, torch-free, outputs, kill -9 and Ctrl-C safety, and every bad input.

Most runs go through the real entry point (``main()``) in a subprocess where ``torch`` cannot be
imported, as on a runtime-only install. The import hook refuses torch and records the attempt;
``sys.modules['torch'] = None`` cannot be used for a whole run, because scipy's array-API helper
(behind ``Rotation``) reads ``sys.modules['torch'].Tensor`` whenever that key exists. The plain
``None`` check still covers importing every vo-run module.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from deepvo.runtime.cli.progress import ProgressLine, run_status
from deepvo.runtime.cli.run import app
from deepvo.runtime.model.contract import HEAD_GRAPH_FILE, MANIFEST_FILE
from deepvo.runtime.outputs.lines import CSV_COLUMNS
from deepvo.runtime.outputs.writers import OUTPUT_SUFFIXES
from deepvo.runtime.poses.formats import read_kitti_poses, read_tum_trajectory
from deepvo.runtime.poses.geodesy import WGS84_A, WGS84_E2
from deepvo.runtime.poses.records import MOTIONS
from deepvo.runtime.poses.se3 import relative_to_absolute
from deepvo.runtime.stream.pipeline import RunStats

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)

DASH = Path("video") / "solidWhiteRight.mp4"
KITTI_SEQ = Path("kitti_clip") / "sequences" / "06"
ORIGIN = ["--origin", "49.049526,8.396598", "--heading", "350"]


def in_folder(folder: Path) -> str:
    """Code for torch_free.run: vo-run's main with ``folder`` as the current directory."""
    return f"import os\nos.chdir({str(folder)!r})\nfrom deepvo.runtime.cli.run import main\nmain()\n"


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


def check_outputs(prefix: Path, n_frames: int, *, geo: bool, complete: bool = True) -> None:
    """All files hold ``n_frames`` poses, parse with the project's readers, and agree with each other."""
    rows = read_csv(Path(f"{prefix}.csv"))
    assert len(rows) == n_frames
    assert list(rows[0]) == list(CSV_COLUMNS) + (["lat", "lon"] if geo else [])
    kitti = read_kitti_poses(Path(f"{prefix}.kitti.txt"))
    stamps, tum = read_tum_trajectory(Path(f"{prefix}.tum.txt"))
    assert len(kitti) == len(tum) == n_frames
    np.testing.assert_array_equal(kitti[0], np.eye(4))
    np.testing.assert_allclose(tum, kitti, atol=1e-8)
    np.testing.assert_allclose([[float(r[c]) for c in "xyz"] for r in rows], kitti[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose([float(r["time_s"]) for r in rows], stamps, atol=1e-6)
    doc = json.loads(Path(f"{prefix}.geojson").read_text())
    (feature,) = doc["features"]
    coords = feature["geometry"]["coordinates"]
    assert feature["geometry"]["type"] == "LineString" and len(coords) == n_frames
    assert feature["properties"]["frames"] == n_frames and feature["properties"]["complete"] is complete
    assert feature["properties"]["georeferenced"] is geo
    if geo:
        np.testing.assert_allclose(coords, [[float(r["lon"]), float(r["lat"])] for r in rows], atol=1e-8)
        return
    # No origin: drawn from 0,0 facing north (x east, z north), true to size; degrees at the equator.
    assert coords[0] == [0.0, 0.0] and feature["properties"]["origin"] is None
    east_north_m = np.radians(coords) * [WGS84_A, WGS84_A * (1 - WGS84_E2)]  # (N, 2)
    np.testing.assert_allclose(east_north_m, kitti[:, [0, 2], 3], atol=1e-3)


def test_help_documents_units_and_the_default_model(help_text):
    text = help_text(app)
    for phrase in (
        "DEGREES",
        "DEEPVO_MODEL",
        "models/default",
        "--origin",
        "--heading",
        "--max-frames",
        "--fps",
    ):
        assert phrase in text


def test_every_runtime_module_imports_with_torch_blocked():
    code = (
        "import importlib, pkgutil, sys\n"
        "sys.modules['torch'] = None\n"
        "import deepvo.runtime as r\n"
        "names = [m.name for m in pkgutil.walk_packages(r.__path__, 'deepvo.runtime.')]\n"
        "assert any(n.endswith('.cli.run') for n in names), names\n"
        "for name in names:\n"
        "    importlib.import_module(name)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_torch_import_attempts_are_caught(torch_free):
    # Guards the hook itself: a run that imports torch must fail, and one that tries and recovers too.
    result = torch_free.run(code="import torch.nn\n", timeout=60)
    assert result.returncode != 0 and "torch is not installed here" in result.stderr
    recovered = torch_free.run(code="try:\n    import torch\nexcept ImportError:\n    pass\n", timeout=60)
    assert recovered.returncode == 3 and "TORCH IMPORTED: ['torch']" in recovered.stderr


def test_installed_console_script():
    # The console script sits beside the interpreter of the environment deepvo is installed in.
    script = Path(sys.executable).with_name("vo-run")
    assert script.is_file(), f"expected the vo-run console script at {script}"
    result = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "SOURCE" in result.stdout


def test_dash_video_torch_free_all_four_outputs(torch_free, shared_data, tiny_model, tmp_path):
    result = torch_free.run(
        shared_data / DASH,
        "--model",
        tiny_model,
        "--out",
        tmp_path / "dash",
        "--max-frames",
        15,
        "--scale",
        "head",
        *ORIGIN,
    )
    assert result.returncode == 0, result.stderr
    check_outputs(tmp_path / "dash", 15, geo=True)
    stamps, _ = read_tum_trajectory(tmp_path / "dash.tum.txt")
    np.testing.assert_allclose(stamps, np.arange(15) * 0.04, atol=1e-6)  # the video's own 25 fps clock
    doc = json.loads((tmp_path / "dash.geojson").read_text())
    props = doc["features"][0]["properties"]
    assert props["source"] == str(shared_data / DASH) and props["model"] == str(tiny_model)
    # With --scale head the tiny model's 1 m per frame is every moving row's step (its 192x64 flow
    # of the squashed frame is too coarse for the road to be trusted); a pair with too little
    # parallax for a direction turns on the spot.
    rows = list(csv.DictReader((tmp_path / "dash.csv").open()))
    labels = [row["motion"] for row in rows]
    moving = sum(label in ("essential", "head") for label in labels)
    assert moving >= 10 and set(labels[1:]) <= {"essential", "head", "rotation"}
    assert {row["scale"] for row in rows[1:] if row["motion"] != "rotation"} == {"head"}
    assert props["heading"] == 350.0 and props["distance_m"] == pytest.approx(float(moving), rel=1e-4)
    lon, lat = doc["features"][0]["geometry"]["coordinates"][0]
    assert (lat, lon) == pytest.approx((49.049526, 8.396598))
    for stage in ("decode", "flow", "head"):
        assert f"{stage} " in result.stderr
    assert "15 frames" in result.stderr and "fps" in result.stderr


def test_bare_dash_video_on_a_clean_clone_runs_the_shipped_model_into_four_files(
    torch_free, shared_data, tmp_path
):
    # The README's first command: no --model, no $DEEPVO_MODEL, no models/default, no --origin.
    video = shared_data / DASH
    no_default = (
        "from deepvo.runtime.model import locate as paths\n"
        f"paths.checkout_model_dir = lambda: paths.Path({str(tmp_path / 'no-default')!r})\n"
    )
    result = torch_free.run(video, code=no_default + in_folder(tmp_path), timeout=300)
    assert result.returncode == 0, result.stderr
    assert "(the shipped pretrained model;" in result.stderr
    # The shipped model has both heads; which one ran, and why, is on the first line.
    assert re.search(r"head (int8|fp32) \(auto: ", result.stderr.splitlines()[0]), result.stderr
    n_frames = int(cv2.VideoCapture(str(shared_data / DASH)).get(cv2.CAP_PROP_FRAME_COUNT))
    check_outputs(tmp_path / video.stem, n_frames, geo=False)
    # Without --out the files go into the current folder, named after the source, never into the data.
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f"{video.stem}{suffix}" for suffix in OUTPUT_SUFFIXES.values()]
    )


def test_synthetic_mp4_default_prefix_and_model_from_env(
    video_writer, torch_free, tiny_model, tmp_path, make_frames
):
    (tmp_path / "videos").mkdir()
    video = video_writer(tmp_path / "videos" / "drive.mp4", make_frames(12, height=48, width=80))
    result = torch_free.run(video, env={"DEEPVO_MODEL": str(tiny_model)}, code=in_folder(tmp_path))
    assert result.returncode == 0, result.stderr
    check_outputs(tmp_path / "drive", 12, geo=False)
    assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == ["drive.mp4"]
    assert "GeoJSON starts at 0,0 (Null Island)" in " ".join(result.stderr.split())


def test_principal_point_outside_the_frames_is_one_error_line(torch_free, bad_input_targets, tiny_model):
    # The frame size is known only once the first frame is decoded: the error ends the run at once.
    result = torch_free.run(
        bad_input_targets["video"], "--model", tiny_model, "--intrinsics", "700,700,400,12"
    )
    assert result.returncode == 1, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("vo-run: error: --intrinsics: principal point cx=400.0 is outside the image")
    assert "Traceback" not in result.stderr


def test_motion_modes_label_every_row_and_deepvo_is_the_head(tiny_model, tmp_path, make_frames):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, frame in enumerate(make_frames(8, height=96, width=160, shift_px=3)):
        cv2.imwrite(str(folder / f"{k:06d}.png"), frame)
    deepvo = CliRunner().invoke(
        app, [str(folder), "--model", str(tiny_model), "--motion", "deepvo", "--out", str(tmp_path / "d")]
    )
    assert deepvo.exit_code == 0, deepvo.output
    rows = read_csv(tmp_path / "d.csv")
    assert [r["motion"] for r in rows] == ["start"] + ["head"] * 7
    # The tiny head moves 1 m forward and yaws 0.01 rad per frame: deepvo composes exactly that.
    tiny_head_motion = [0.01, 0.0, 0.0, 0.0, 0.0, 1.0]  # conftest's CONSTANT_MOTION
    expected = relative_to_absolute(np.tile(tiny_head_motion, (7, 1)))
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "d.kitti.txt"), expected, atol=1e-5)
    assert "rows by motion: start 1, head 7" in deepvo.output
    hybrid = CliRunner().invoke(app, [str(folder), "--model", str(tiny_model), "--out", str(tmp_path / "h")])
    assert hybrid.exit_code == 0, hybrid.output
    assert "warning: no camera intrinsics given" in hybrid.output
    assert "geometry" in hybrid.output and "rows by motion: start 1" in hybrid.output
    labels = [r["motion"] for r in read_csv(tmp_path / "h.csv")]
    assert labels[0] == "start" and set(labels[1:]) <= {"essential", "rotation", "static", "head"}


def test_kitti_sequence_uses_times_txt(shared_data, tiny_model, tmp_path):
    seq = shared_data / KITTI_SEQ
    result = CliRunner().invoke(
        app, [str(seq), "--model", str(tiny_model), "--out", str(tmp_path / "k"), "--max-frames", "6"]
    )
    assert result.exit_code == 0, result.output
    check_outputs(tmp_path / "k", 6, geo=False)
    stamps, _ = read_tum_trajectory(tmp_path / "k.tum.txt")
    np.testing.assert_allclose(stamps, np.loadtxt(seq / "times.txt")[:6], atol=1e-6)


def test_gray_16bit_odd_size_folder_and_single_path_overrides(tiny_model, tmp_path, make_frames, monkeypatch):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, frame in enumerate(make_frames(5, height=37, width=53)):
        cv2.imwrite(
            str(folder / f"{k:04d}.png"), cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257
        )
    other = tmp_path / "elsewhere" / "poses.txt"
    args = [str(folder), "--model", str(tiny_model), "--kitti", str(other), "--fps", "5", *ORIGIN]
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    # Default prefix for a folder: ./FOLDERNAME.
    assert read_kitti_poses(other).shape == (5, 4, 4)
    assert not (tmp_path / "frames.kitti.txt").exists()
    assert len(read_csv(tmp_path / "frames.csv")) == 5
    stamps, _ = read_tum_trajectory(tmp_path / "frames.tum.txt")
    np.testing.assert_allclose(stamps, np.arange(5) / 5.0)
    assert json.loads((tmp_path / "frames.geojson").read_text())["features"][0]["properties"]["frames"] == 5


def test_skipped_frames_are_reported(tiny_model, tmp_path, make_frames, monkeypatch):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, frame in enumerate(make_frames(5)):
        cv2.imwrite(str(folder / f"{k:04d}.png"), frame)
    (folder / "0002.png").write_bytes(b"broken")
    # --motion deepvo: every usable pair's row is then the head's (hybrid labels are tested apart).
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, [str(folder), "--model", str(tiny_model), "--motion", "deepvo"])
    assert result.exit_code == 0, result.output
    assert "skipped 0002.png: cannot decode" in result.output
    assert "1 frames skipped" in result.output
    rows = read_csv(tmp_path / "frames.csv")
    assert [int(r["frame"]) for r in rows] == [0, 1, 2, 3, 4]
    assert [r["motion"] for r in rows] == ["start", "head", "skipped", "head", "head"]
    assert len(read_kitti_poses(tmp_path / "frames.kitti.txt")) == 5


def test_kill_9_leaves_every_file_parseable(wait_for_rows, torch_free, tiny_model, tmp_path, long_folder):
    # A killed run leaves its parts (PREFIX.csv.part ...), never a finished name.
    prefix = tmp_path / "killed"
    process = torch_free.start(long_folder, "--model", tiny_model, "--out", prefix, *ORIGIN)
    wait_for_rows(Path(f"{prefix}.csv"), 30, process)
    process.send_signal(signal.SIGKILL)
    process.communicate(timeout=30)
    assert process.returncode == -signal.SIGKILL  # killed mid-run, not finished
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("killed.") and p.suffix != ".part"]
    rows = read_csv(Path(f"{prefix}.csv.part"))
    assert all(None not in row and all(v is not None for v in row.values()) for row in rows)
    assert all(
        np.isfinite([float(v) for k, v in row.items() if k not in ("motion", "scale")]).all() for row in rows
    )
    assert {row["motion"] for row in rows} <= set(MOTIONS)
    kitti = read_kitti_poses(Path(f"{prefix}.kitti.txt.part"))
    _, tum = read_tum_trajectory(Path(f"{prefix}.tum.txt.part"))
    doc = json.loads(Path(f"{prefix}.geojson.part").read_text())
    assert doc["features"][0]["geometry"]["type"] == "LineString"
    assert doc["features"][0]["properties"]["complete"] is False
    # The kill lands between files' writes at most: counts differ by the one frame in flight.
    counts = [len(rows), len(kitti), len(tum)]
    assert min(counts) >= 30 and max(counts) - min(counts) <= 1
    assert doc["features"][0]["properties"]["frames"] <= max(counts) < 2000


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_closes_everything_cleanly(
    wait_for_rows, torch_free, tiny_model, tmp_path, long_folder, sig
):
    prefix = tmp_path / "stopped"
    process = torch_free.start(long_folder, "--model", tiny_model, "--out", prefix, *ORIGIN)
    wait_for_rows(Path(f"{prefix}.csv"), 20, process)
    process.send_signal(sig)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    n = len(read_csv(Path(f"{prefix}.csv")))
    assert 20 <= n < 2000
    check_outputs(prefix, n, geo=True, complete=False)  # the GeoJSON says the run was cut short


def make_broken_model(source: Path, tmp_path: Path, how: str) -> Path:
    model = tmp_path / f"model_{how}"
    shutil.copytree(source, model)
    if how == "incomplete":
        (model / HEAD_GRAPH_FILE).unlink()
    elif how == "tampered":
        with open(model / HEAD_GRAPH_FILE, "ab") as f:
            f.write(b"\0")
    elif how == "version":
        manifest = json.loads((model / MANIFEST_FILE).read_text())
        manifest["format_version"] = 99
        (model / MANIFEST_FILE).write_text(json.dumps(manifest))
    return model


BAD_INPUTS = {
    "missing source": (lambda t, m: ["nowhere.mp4", "--model", m], "source nowhere.mp4 does not exist"),
    "not a video": (lambda t, m: [t["text"], "--model", m], "not a video"),
    "zero frames": (lambda t, m: [t["empty"], "--model", m], "no frames"),
    "camera index": (lambda t, m: ["97", "--model", m], "camera 97 cannot be opened"),
    "camera device": (lambda t, m: ["/dev/video97", "--model", m], "camera /dev/video97 cannot be opened"),
    "missing model": (lambda t, m: [t["video"], "--model", t["nomodel"]], "does not exist"),
    "incomplete model": (lambda t, m: [t["video"], "--model", t["incomplete"]], "head.onnx is missing"),
    "tampered model": (lambda t, m: [t["video"], "--model", t["tampered"]], "does not match its sha256"),
    "other manifest version": (
        lambda t, m: [t["video"], "--model", t["version"]],
        "expected manifest version 1",
    ),
    "unknown provider": (
        lambda t, m: [t["video"], "--model", m, "--provider", "tpu"],
        "unknown provider 'tpu'",
    ),
    "bad origin": (lambda t, m: [t["video"], "--model", m, "--origin", "north"], "--origin expects LAT,LON"),
    "origin off the globe": (lambda t, m: [t["video"], "--model", m, "--origin", "95,8"], "latitude"),
    "calib without the camera's line": (
        lambda t, m: [t["video"], "--model", m, "--calib", t["calib_p1"]],
        "no P0 line for camera 0",
    ),
    "unparsable calib": (
        lambda t, m: [t["video"], "--model", m, "--calib", t["text"]],
        "unparsable calibration",
    ),
    "zero focal length": (
        lambda t, m: [t["video"], "--model", m, "--intrinsics", "0,700,20,12"],
        "focal length FX must be a positive",
    ),
    "two camera options": (
        lambda t, m: [t["video"], "--model", m, "--hfov", "80", "--intrinsics", "700,700,20,12"],
        "at most one of --calib, --intrinsics and --hfov",
    ),
    "unknown motion mode": (lambda t, m: [t["video"], "--model", m, "--motion", "magic"], "--motion must be"),
    "unknown precision": (
        lambda t, m: [t["video"], "--model", m, "--precision", "fp16"],
        "--precision must be one of auto, fp32, int8",
    ),
    "precision the model lacks": (
        lambda t, m: [t["video"], "--model", m, "--precision", "int8"],
        "this model has its head in fp32 only, not int8",
    ),
}


@pytest.fixture(scope="module")
def bad_input_targets(video_writer, tmp_path_factory, tiny_model, make_frames) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("bad")
    text = tmp / "notes.mp4"
    text.write_text("this is not a video")
    empty = tmp / "empty.avi"
    cv2.VideoWriter(str(empty), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24)).release()
    calib_p1 = tmp / "calib.txt"
    calib_p1.write_text("P1: 700 0 20 -380 0 700 12 0 0 0 1 0\n")
    targets = {
        "calib_p1": calib_p1,
        "text": text,
        "empty": empty,
        "video": video_writer(tmp / "ok.mp4", make_frames(3, height=24, width=40)),
        "nomodel": tmp / "no_such_model",
    }
    for how in ("incomplete", "tampered", "version"):
        targets[how] = make_broken_model(tiny_model, tmp, how)
    return targets


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_one_line_and_exit_1(torch_free, case, bad_input_targets, tiny_model):
    build_args, message = BAD_INPUTS[case]
    result = torch_free.run(
        *build_args(bad_input_targets, tiny_model), env={"DEEPVO_MODEL": "/no/such/model/folder"}
    )
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1, result.stderr
    assert len(lines) == 1 and lines[0].startswith("vo-run: error: "), result.stderr
    assert message in lines[0]
    assert "Traceback" not in result.stderr + result.stdout


def test_progress_bar_and_live_status_line():
    stats = RunStats(frames=50, distance_m=12.5, elapsed_s=2.0)
    bar = run_status(stats, 49, total=200)
    assert bar.startswith("[" + "#" * 8 + "." * 22 + "] 50/200") and "25.0 fps" in bar and "12.5 m" in bar
    status = run_status(stats, 49, total=None)
    assert status.startswith("frame 49") and "25.0 fps" in status


def test_progress_line_redraws_in_place(tmp_path):
    with open(tmp_path / "tty.txt", "w") as stream:
        line = ProgressLine(stream=stream, enabled=True, interval_s=0.0)
        line.update(run_status(RunStats(frames=1, elapsed_s=1.0), 0, total=None))
        line.update(run_status(RunStats(frames=2, elapsed_s=1.0), 1, total=None))
        line.clear()
    text = (tmp_path / "tty.txt").read_bytes().decode()
    assert "\n" not in text and text.count("\r") == 4 and "frame 1" in text


def test_without_a_model_default_the_shipped_model_runs(tmp_path, make_frames, monkeypatch, video_writer):
    from deepvo.runtime.model import locate as paths

    shipped = paths.shipped_model_dirs()
    assert shipped and (shipped[0] / MANIFEST_FILE).is_file(), "no shipped model in models/pretrained"
    monkeypatch.delenv(paths.MODEL_ENV, raising=False)
    monkeypatch.setattr(paths, "checkout_model_dir", lambda: tmp_path / "no-default")
    video = video_writer(tmp_path / "drive.mp4", make_frames(8, height=128, width=384))
    prefix = tmp_path / "out"
    result = CliRunner().invoke(app, [str(video), "--out", str(prefix), "--origin", "49.0,8.4"])
    assert result.exit_code == 0, result.output
    assert f"model {shipped[0]} (the shipped pretrained model;" in " ".join(result.output.split())
    check_outputs(prefix, 8, geo=True)


def test_a_kept_progress_line_ends_once_on_a_terminal_and_prints_once_elsewhere(tmp_path):
    # vo-train's phases keep their last line: redrawn in place then ended on a terminal, one plain
    # line in a log (not one per redraw).
    for enabled, expected in ((True, "\rstep 1\rstep 2\rstep 3\rstep 3\n"), (False, "step 3\n")):
        with open(tmp_path / "err.txt", "w") as stream:
            line = ProgressLine(stream=stream, enabled=enabled, interval_s=0.0)
            for k in (1, 2, 3):
                line.update(lambda k=k: f"step {k}")
            line.close(keep=True)
        assert (tmp_path / "err.txt").read_bytes().decode() == expected
