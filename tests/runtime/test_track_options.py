"""TrackOptions: one object for a run's model, camera and motion options, checked once and before the model.

vo-run, vo-batch and the API build the same object; vo-run's files land in the current folder by default.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import pytest
import typer.main
from typer.testing import CliRunner

from deepvo import InputError, track, track_frames
from deepvo.runtime.cli import batch as batch_cli
from deepvo.runtime.cli import run as run_cli
from deepvo.runtime.sources.readers import parse_source
from deepvo.runtime.stream import track as track_module
from deepvo.runtime.stream.options import TrackOptions
from deepvo.runtime.stream.track import source_intrinsics

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)

KITTI_SEQ = Path("kitti_clip") / "sequences" / "06"


@pytest.fixture
def frames_folder(tmp_path, make_frames) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, frame in enumerate(make_frames(4)):
        cv2.imwrite(str(folder / f"{k:06d}.png"), frame)
    return folder


@pytest.fixture
def model_lookups(monkeypatch) -> list:
    """Every model lookup of vo-run and the API, recorded (a lookup is the first touch of the model folder)."""
    calls = []
    for module in (track_module, run_cli, batch_cli):
        real = module.find_model

        def recording(model, real=real):
            calls.append(model)
            return real(model)

        monkeypatch.setattr(module, "find_model", recording)
    return calls


@pytest.mark.parametrize(
    ("keywords", "flags", "message"),
    [
        ({"threads": 0}, ["--threads", "0"], "threads must be between 1 and"),
        ({"fps": -1.0}, ["--fps", "-1"], "fps must be a frame rate"),
        ({"motion": "magic"}, ["--motion", "magic"], "motion must be one of deepvo, hybrid, got 'magic'"),
        ({"camera_height_m": 0.0}, ["--camera-height", "0"], "must be a positive finite number, got 0"),
        ({"hfov_deg": 200.0}, ["--hfov", "200"], "field of view must be between 0 and 180 degrees"),
        (
            {"intrinsics": "700,700,20,12", "hfov_deg": 80.0},
            ["--intrinsics", "700,700,20,12", "--hfov", "80"],
            "give at most one of --calib, --intrinsics and --hfov",
        ),
    ],
)
def test_a_bad_option_fails_before_the_model_folder_is_touched(
    tmp_path, frames_folder, model_lookups, keywords, flags, message
):
    # Input: a bad option with a model folder that does not exist. Expected: the option's error, and
    # no lookup of the model (its absence would be the error otherwise).
    missing = tmp_path / "no-model"
    with pytest.raises(InputError, match=message):
        track_frames([], model=missing, **keywords)
    with pytest.raises(InputError, match=message):
        track(frames_folder, model=missing, **keywords)
    result = CliRunner().invoke(run_cli.app, [str(frames_folder), "--model", str(missing), *flags])
    assert result.exit_code == 1 and message in result.stderr, result.stderr
    assert model_lookups == []
    assert not missing.exists()


def test_the_api_names_keywords_and_the_cli_names_flags():
    with pytest.raises(InputError, match="^max_frames must be a positive whole number"):
        TrackOptions(max_frames=0)
    with pytest.raises(InputError, match="^--max-frames must be a positive whole number"):
        TrackOptions.from_flags({"max_frames": 0})
    with pytest.raises(TypeError, match="track\\(\\) got an unexpected keyword argument 'hfov'"):
        track("drive.mp4", hfov=80)


def test_vo_run_checks_its_options_once(monkeypatch, tiny_model, frames_folder, tmp_path):
    checks = []
    real = TrackOptions.__post_init__

    def counted(self, flags):
        checks.append(flags)
        real(self, flags)

    monkeypatch.setattr(TrackOptions, "__post_init__", counted)
    args = [str(frames_folder), "--model", str(tiny_model), "--out", str(tmp_path / "r"), "--fps", "5"]
    result = CliRunner().invoke(run_cli.app, [*args, "--intrinsics", "300,300,96,32"])
    assert result.exit_code == 0, result.output
    assert checks == [True]  # made from the flags once; track() takes it as it is


def test_the_cli_and_the_api_make_the_same_options(monkeypatch, tiny_model, frames_folder):
    # vo-run's flags and the API's keywords for the same run give equal TrackOptions, and the
    # parsed --intrinsics is the camera the run uses.
    seen = []

    def stop(source, options, **_):
        seen.append(options)
        raise InputError("stopped before the run")

    monkeypatch.setattr(run_cli, "track", stop)
    flags = {
        "--origin": "49.05,8.40",
        "--heading": "350",
        "--provider": "cpu",
        "--threads": "2",
        "--precision": "fp32",
        "--max-frames": "5",
        "--fps": "10",
        "--motion": "hybrid",
        "--scale": "head",
        "--camera-height": "1.5",
        "--intrinsics": "700,700,96,32",
    }
    argv = [str(frames_folder), "--model", str(tiny_model), *(x for kv in flags.items() for x in kv)]
    result = CliRunner().invoke(run_cli.app, argv)
    assert result.exit_code == 1 and "stopped before the run" in result.stderr
    keywords = dict(
        model=tiny_model,
        origin=(49.05, 8.40),
        heading=350,
        provider="cpu",
        threads=2,
        precision="fp32",
        max_frames=5,
        fps=10,
        motion="hybrid",
        scale="head",
        camera_height_m=1.5,
        intrinsics="700,700,96,32",
    )
    (from_cli,) = seen
    assert from_cli == TrackOptions.from_keywords(None, keywords, caller="track")
    assert source_intrinsics(None, from_cli) is from_cli.camera
    assert from_cli.camera.fx_fy_cx_cy == (700.0, 700.0, 96.0, 32.0)


def test_every_option_field_is_a_vo_run_flag_and_a_track_keyword():
    params = {p.name: p for p in typer.main.get_command(run_cli.app).params}
    fields = [f for f in dataclasses.fields(TrackOptions) if f.init]
    for field in fields:
        if "flag" in field.metadata:
            option = params[field.metadata["flag"].replace("-", "_")]
            assert option.help == field.metadata["help"]
    signature = track.__signature__.parameters
    assert {f.name for f in fields} <= set(signature) and signature["motion"].default == "hybrid"


def test_vo_batch_takes_exactly_vo_runs_camera_and_motion_options():
    run_params = {p.name: p for p in typer.main.get_command(run_cli.app).params}
    batch_params = {p.name: p for p in typer.main.get_command(batch_cli.app).params}
    track_flags = {flag.name for flag in run_cli.TRACK_FLAGS}
    # --threads is the batch's own (per worker); the workers run the default head; videos are not live.
    shared = track_flags - {"threads", "precision", "realtime"}
    assert {"motion", "scale", "camera_height", "calib", "intrinsics", "hfov", "origin", "fps"} <= shared
    assert {name for name in batch_params if name in track_flags} == shared | {"threads"}
    for name in shared:
        ran, batched = run_params[name], batch_params[name]
        assert (batched.opts, batched.help, batched.default) == (ran.opts, ran.help, ran.default), name
    assert batch_params["threads"].help != run_params["threads"].help


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--hfov", "200"], "--hfov: field of view must be between 0 and 180 degrees"),
        (["--motion", "magic"], "--motion must be one of deepvo, hybrid"),
        (["--max-frames", "0"], "--max-frames must be a positive whole number"),
    ],
)
def test_vo_batch_refuses_a_bad_option_as_vo_run_does(tmp_path, frames_folder, flags, message):
    ran = CliRunner().invoke(run_cli.app, [str(frames_folder), *flags])
    batched = CliRunner().invoke(
        batch_cli.app, [str(tmp_path / "videos"), "--out", str(tmp_path / "o"), *flags]
    )
    assert ran.exit_code == batched.exit_code == 1
    assert ran.stderr.replace("vo-run:", "vo-batch:") == batched.stderr and message in batched.stderr
    assert not (tmp_path / "o").exists()


def test_without_out_the_files_go_to_the_current_folder_named_after_the_source(
    shared_data, tiny_model, tmp_path, monkeypatch
):
    # Input: vo-run on a KITTI sequence folder, no --out, run in an empty folder. Expected: ./06.csv
    # and its siblings there, nothing new in the dataset tree.
    sequence = shared_data / KITTI_SEQ
    before = sorted(p.name for p in sequence.parent.iterdir())
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(run_cli.app, [str(sequence), "--model", str(tiny_model), "--max-frames", "3"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "06.csv",
        "06.geojson",
        "06.kitti.txt",
        "06.tum.txt",
    ]
    assert sorted(p.name for p in sequence.parent.iterdir()) == before
    assert parse_source("3").default_prefix() == Path("camera3")
