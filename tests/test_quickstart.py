"""The README's main command, `make demo`, end to end at a reduced size."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")
REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
def test_make_demo_runs_every_stage_and_reuses_them(tmp_path):
    venv = Path(sys.executable).parents[1]
    demo, model = tmp_path / "demo", tmp_path / "model"
    command = [
        "make",
        "--no-print-directory",
        "-C",
        str(REPO),
        "demo",
        f"VENV={venv}",
        f"DEMO={demo}",
        f"MODEL={model}",
        "FRAMES=40",
        "TRAIN_FLAGS=--max-epochs 2",
        # This interpreter's environment is already installed; never rebuild it from a test.
        "-o",
        f"{venv}/.deepvo-installed",
    ]
    first = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]

    assert (model / "manifest.json").is_file() and (model / "head.onnx").is_file()
    out = demo / "out"
    for suffix in (".csv", ".geojson", ".kitti.txt", ".tum.txt", ".html", ".run.png", ".png", ".eval.json"):
        assert (out / f"04{suffix}").is_file(), suffix
    assert len((out / "04.kitti.txt").read_text().splitlines()) == 40
    report = json.loads((out / "04.eval.json").read_text())
    assert report["frames"] == 40 and report["ate_rmse_m"] is not None
    assert "parity: passed" in first.stdout
    stages = [
        line.split()[0].rsplit("/", 1)[1]
        for line in first.stdout.splitlines()
        if line.startswith(f"{venv}/bin/")
    ]
    assert stages == ["vo-synth", "vo-train", "vo-export", "vo-run", "vo-eval"]
    table = first.stdout.split("against baselines")[1]
    for method in ("model", "constant velocity", "zero motion"):
        assert method in table

    # A second run rebuilds nothing: only the scoring step runs again.
    stamp = (model / "manifest.json").stat().st_mtime_ns
    second = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr[-3000:]
    commands = [line for line in second.stdout.splitlines() if line.startswith(f"{venv}/bin/")]
    assert [line.split()[0] for line in commands] == [f"{venv}/bin/vo-eval"]
    assert (model / "manifest.json").stat().st_mtime_ns == stamp
