"""The README's quick start and Python examples, run as written in an empty folder with the shipped model."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from importlib.resources import files
from pathlib import Path

import cv2
import pytest

from deepvo import track_frames

README = (Path(__file__).resolve().parents[2] / "README.md").read_text()
SHIPPED = Path(str(files("deepvo.models") / "pretrained" / "deepvo-dis-384x128"))


def section(title: str) -> str:
    """The README's ``## title`` section, up to the next ``## `` heading."""
    return README.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]


def shell_commands(title: str) -> list[str]:
    """The ``.venv/bin/...`` lines of the section's shell blocks, in order."""
    blocks = re.findall(r"```\n(.*?)```", section(title), re.S)
    return [line for block in blocks for line in block.splitlines() if line.startswith(".venv/bin/")]


def run(line: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    argv = shlex.split(line)
    # The README's .venv/bin is this interpreter's bin folder.
    argv[0] = str(Path(sys.executable).with_name(argv[0].removeprefix(".venv/bin/")))
    result = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"{line}\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
    return result


def eval_ate(output: str) -> float:
    return float(re.search(r"ATE\s+([0-9.]+) m", output)[1])


@pytest.mark.slow
def test_the_quick_start_and_python_examples_run_as_written(tmp_path):
    env = {**os.environ, "DEEPVO_MODEL": str(SHIPPED)}
    commands = shell_commands("Your own video")
    assert [shlex.split(c)[0].rsplit("/", 1)[1] for c in commands] == [
        "vo-synth",
        "vo-run",
        "vo-eval",
        "vo-run",
    ]
    synth, plain, score, calibrated = commands

    run(synth, tmp_path, env)
    gt = tmp_path / "build/synth/poses/00.txt"
    assert len(gt.read_text().splitlines()) == 200 and (tmp_path / "build/synth/videos/00.mp4").is_file()

    summary = run(plain, tmp_path, env).stderr
    for suffix in (".csv", ".geojson", ".kitti.txt", ".tum.txt"):
        assert (tmp_path / "runs" / f"00{suffix}").is_file(), suffix
    assert "rows by scale: ground" in summary and "no --camera-height given" in summary
    # The CSV's columns are the ones the README names.
    columns = re.search(r"\*\*The CSV\.\*\* Columns `([^`]+)`", README)[1]
    assert (tmp_path / "runs/00.csv").read_text().splitlines()[0] == columns
    scored = run(score, tmp_path, env).stdout
    # "vo-run VIDEO with no --out writes into the current directory, named after the source".
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    video_folder = sorted((tmp_path / "build/synth/videos").iterdir())
    run(f".venv/bin/vo-run {tmp_path / 'build/synth/videos/00.mp4'} --max-frames 10", elsewhere, env)
    assert sorted(p.name for p in elsewhere.iterdir()) == [
        "00.csv",
        "00.geojson",
        "00.kitti.txt",
        "00.tum.txt",
    ]
    assert sorted((tmp_path / "build/synth/videos").iterdir()) == video_folder
    assert "t_rel" in scored and "ATE" in scored

    summary = run(calibrated, tmp_path, env).stderr
    assert "camera height 1.65 m (--camera-height)" in summary and "calib.txt" in summary
    calibrated_score = run(
        f".venv/bin/vo-eval --gt {gt} --pred runs/calibrated/00.kitti.txt", tmp_path, env
    ).stdout
    # The README's point: told the camera, the road measures the drive better than with a guessed one.
    assert eval_ate(calibrated_score) < eval_ate(scored)

    examples = re.findall(r"```python\n(.*?)```", section("From Python"), re.S)
    assert len(examples) == 2
    outputs = []
    for code in examples:
        result = subprocess.run(
            [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
        )
        assert result.returncode == 0, result.stderr
        outputs.append(result.stdout.splitlines())
    poses, stopped = outputs
    assert len(poses) == 200 and poses[0] == "  0  0.00 s  x   0.00 z   0.00 m  49.049526 8.396598"
    # The same stream in this process: the example stops at its first pose past 20 m.
    paths = sorted((tmp_path / "build/synth/sequences/00/image_2").glob("*.png"))
    with track_frames((cv2.imread(str(p)) for p in paths), model=SHIPPED, fps=10) as stream:
        first_past_20 = next(pose for pose in stream if pose.distance_m > 20)
    assert 0 < first_past_20.frame < len(paths) - 1
    assert len(stopped) == 1 and re.fullmatch(
        rf"past 20 m at frame {first_past_20.frame}, \d+ fps", stopped[0]
    )
