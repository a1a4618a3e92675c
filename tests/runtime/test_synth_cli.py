"""vo-synth end to end: a valid KITTI layout with a readable video, and one-line errors for bad input."""

from __future__ import annotations

import subprocess
import sys

import cv2
import pytest
from typer.testing import CliRunner

from deepvo.runtime.cli.synth import app, parse_sequences
from deepvo.runtime.sources.kitti import open_sequence


def test_writes_layout_and_readable_video(tmp_path):
    out = tmp_path / "s"
    args = [str(out), "--sequences", "00", "--frames", "60", "--video", "--width", "192", "--height", "64"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert str(out / "sequences" / "00") in result.stdout
    assert "frame 60/60" in result.stderr  # progress goes to stderr
    for camera in (0, 2):
        seq = open_sequence(out, "00", camera=camera)
        assert len(seq) == 60 and seq.poses_world_cam.shape == (60, 4, 4)
    capture = cv2.VideoCapture(str(out / "videos" / "00.mp4"))
    assert capture.isOpened()
    assert capture.get(cv2.CAP_PROP_FPS) == pytest.approx(10.0)
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    assert len(frames) == 60 and frames[0].shape == (64, 192, 3)
    # The video shows camera 2: its first frame is close to image_2's first PNG (mp4v is lossy).
    png = cv2.imread(str(out / "sequences" / "00" / "image_2" / "000000.png"))
    assert cv2.absdiff(frames[0], png).mean() < 12.0
    assert not (out / "sequences" / "00" / "flow_0").exists()


def test_flow_option_writes_flow_files(tmp_path):
    args = [
        str(tmp_path),
        "--sequences",
        "07",
        "--frames",
        "3",
        "--flow",
        "--quiet",
        "--width",
        "64",
        "--height",
        "32",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert result.stderr == ""
    assert sorted(p.name for p in (tmp_path / "sequences" / "07" / "flow_0").iterdir()) == [
        "000000.npy",
        "000001.npy",
    ]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--frames", "1"], "--frames must be at least 2"),
        (["--sequences", "00,../x"], "bad sequence name '../x'"),
        (["--sequences", "00,"], "bad --sequences"),
        (["--width", "10"], "out of range"),
        (["--seed", "-3"], "--seed must be 0 or more"),
    ],
)
def test_bad_input_is_one_line_error(tmp_path, args, message):
    result = CliRunner().invoke(app, [str(tmp_path / "out"), *args])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vo-synth: error: ") and message in lines[0]


def test_unwritable_out_is_one_line_error_from_the_entry_point(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    command = [sys.executable, "-m", "deepvo.runtime.cli.synth", str(blocker / "out"), "--frames", "2"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert (
        done.stderr.strip().startswith("vo-synth: error: ") and "cannot create output folder" in done.stderr
    )
    assert len(done.stderr.strip().splitlines()) == 1


def test_rerun_with_fewer_frames_leaves_a_consistent_layout(tmp_path):
    common = ["--sequences", "00", "--quiet", "--width", "64", "--height", "32"]
    assert CliRunner().invoke(app, [str(tmp_path), "--frames", "5", "--flow", *common]).exit_code == 0
    assert CliRunner().invoke(app, [str(tmp_path), "--frames", "3", *common]).exit_code == 0
    for camera in (0, 2):
        assert len(open_sequence(tmp_path, "00", camera=camera)) == 3
    assert not any((tmp_path / "sequences" / "00" / "flow_0").iterdir())


def test_parse_sequences():
    assert parse_sequences("00, 01,10") == ["00", "01", "10"]


def test_help_shows_every_default(help_text):
    text = help_text(app)
    for default in (
        "[default: 00; with --poses the file's name]",
        "[default: 300; with --poses all from --start]",
        "[default: 1241; --dashcam 960]",
        "[default: 376; --dashcam 540]",
        "[default: 0]",
        "[default: 25.0]",
        "[default: 0.0,0.0,0.0]",
        "[default: h264]",
    ):
        assert default in text, default
