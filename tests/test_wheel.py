"""The built wheel works on its own: package data, console scripts and the model search order.

The wheel is built from a copy of the sources and installed with --no-deps into a fresh virtual
environment that sees this environment's site-packages (numpy, torch, ...) through a .pth file but not
the editable checkout, and every command runs from a folder outside the checkout.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")
pytest.importorskip("onnx", reason="needs the export extra: pip install 'deepvo[export]'")
# The wheel is built with this environment's setuptools (no build isolation, no download).
pytest.importorskip(
    "setuptools",
    minversion="77",
    reason="builds the wheel without build isolation: needs setuptools>=77 here (pip install 'setuptools>=77')",
)

REPO = Path(__file__).resolve().parents[1]
SHIPPED = "deepvo-dis-384x128"  # models/pretrained/
SOURCES = ("pyproject.toml", "README.md", "deepvo", "runtime", "training", "export", "models")
JUNK = shutil.ignore_patterns(
    "__pycache__", "*.pyc", "*.egg-info", "default"
)  # models/default is a local export


def run(
    *argv, cwd: Path, env: dict[str, str] | None = None, timeout: float = 300
) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [str(a) for a in argv], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    assert done.returncode == 0, f"{argv}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    return done


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(the wheel, the venv's bin folder, its site-packages) for a wheel of the current sources."""
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    src.mkdir()
    for name in SOURCES:
        source = REPO / name
        if source.is_dir():
            shutil.copytree(source, src / name, ignore=JUNK)
        else:
            shutil.copy2(source, src / name)
    run(
        sys.executable,
        "-m",
        "pip",
        "wheel",
        "-q",
        "--no-deps",
        "--no-build-isolation",
        "-w",
        root / "dist",
        src,
        cwd=root,
    )
    (wheel,) = (root / "dist").glob("deepvo-*.whl")

    venv = root / "venv"
    run(sys.executable, "-m", "venv", venv, cwd=root)
    bin_dir = venv / "bin"
    site = Path(
        run(
            bin_dir / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=root
        ).stdout.strip()
    )
    # This environment's third-party packages, appended to sys.path; its .pth files (the editable
    # deepvo among them) are not processed, so deepvo comes from the wheel alone.
    (site / "test-env.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    run(bin_dir / "python", "-m", "pip", "install", "-q", "--no-deps", "--no-index", wheel, cwd=root)
    return wheel, bin_dir, site


@pytest.mark.slow
def test_the_wheel_ships_presets_and_models_and_runs_outside_the_checkout(wheel_env, tmp_path):
    wheel, bin_dir, site = wheel_env
    names = zipfile.ZipFile(wheel).namelist()
    assert "deepvo/models/presets/quickstart.json" in names
    assert f"deepvo/models/pretrained/{SHIPPED}/manifest.json" in names
    assert f"deepvo/models/pretrained/{SHIPPED}/head.onnx.data" in names
    assert not [n for n in names if n.startswith("deepvo/models/default/")]

    outside = tmp_path / "elsewhere"
    outside.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("DEEPVO_MODEL", "PYTHONPATH")}
    located = run(
        bin_dir / "python",
        "-c",
        "import deepvo.models, deepvo.runtime; print(deepvo.models.__file__)",
        cwd=outside,
    )
    assert Path(located.stdout.strip()).is_relative_to(site)

    assert "Estimate the camera trajectory" in run(bin_dir / "vo-run", "--help", cwd=outside, env=env).stdout
    data, out = outside / "data", outside / "run"
    run(bin_dir / "vo-synth", data, "--sequences", "00,01,02,03", "--frames", "9", "--width", "192", "--height", "64",
        "--quiet", cwd=outside, env=env)  # fmt: skip
    run(bin_dir / "vo-train", "--preset", "quickstart", "--max-epochs", "1", "--data", data, "--out", out,
        "--device", "cpu", cwd=outside, env=env)  # fmt: skip
    config = json.loads((out / "config.json").read_text())
    assert config["model"]["hidden_size"] == 128 and config["train"]["val_seqs"] == [
        "03"
    ]  # the packaged preset
    assert (out / "best.pt").is_file()

    exported = outside / "exported"
    run(bin_dir / "vo-export", out, "--out", exported, cwd=outside, env=env)
    done = run(bin_dir / "vo-run", data / "sequences" / "03", "--model", exported, "--out", outside / "mine",
               cwd=outside, env=env)  # fmt: skip
    assert f"model {exported} (--model;" in done.stderr
    # With no --model, no $DEEPVO_MODEL and no checkout, the wheel's own shipped model runs.
    done = run(bin_dir / "vo-run", data / "sequences" / "03", "--out", outside / "traj", cwd=outside, env=env)
    shipped = site / "deepvo" / "models" / "pretrained" / SHIPPED
    assert f"model {shipped} (the shipped pretrained model;" in done.stderr
    assert len((outside / "traj.kitti.txt").read_text().splitlines()) == 9
