"""vo-export end to end: run folders export and pass parity; broken graphs and bad input exit 1 in one line."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from onnx import numpy_helper  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from deepvo.export import cli, parity  # noqa: E402
from deepvo.runtime.model.contract import MANIFEST_FILE  # noqa: E402
from deepvo.runtime.model.folder import load_manifest, sha256_file  # noqa: E402
from deepvo.runtime.model.session import VisualOdometer  # noqa: E402


def vo_export(*args) -> tuple[int, str]:
    result = CliRunner().invoke(cli.app, [str(a) for a in args])
    # Known errors exit through SystemExit; anything else is a bug the output should show.
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    return result.exit_code, result.output


def assert_one_line_error(code: int, output: str, message: str) -> None:
    assert code == 1, output
    assert "Traceback" not in output
    last = output.strip().splitlines()[-1]
    assert last.startswith("vo-export: error: ") and message in last, output


def run_folder(checkpoint: Path, tmp_path: Path) -> Path:
    """A vo-train-style run folder holding the checkpoint as best.pt."""
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(checkpoint, run / "best.pt")
    return run


def scale_largest_head_weight(model_dir: Path) -> None:
    """Scale the head's largest initializer by 1.01 in place and re-hash it in the manifest."""
    path = model_dir / "head.onnx"
    graph = onnx.load(str(path))
    tensor = max(graph.graph.initializer, key=lambda t: int(np.prod(t.dims)))
    tensor.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(tensor) * np.float32(1.01), tensor.name))
    onnx.save_model(
        graph, str(path), save_as_external_data=True, all_tensors_to_one_file=True, location="head.onnx.data"
    )
    manifest = json.loads((model_dir / MANIFEST_FILE).read_text())
    entry = manifest["graphs"]["head"]
    entry["sha256"] = {name: sha256_file(model_dir / name) for name in entry["sha256"]}
    (model_dir / MANIFEST_FILE).write_text(json.dumps(manifest))


@pytest.mark.slow
def test_raft_run_exports_and_passes_parity_on_a_kitti_folder(raft_checkpoint, kitti_clip, tmp_path):
    run = run_folder(raft_checkpoint, tmp_path)
    code, output = vo_export(
        run, "--out", run / "onnx", "--check-parity", "--data", kitti_clip, "--sequence", "00"
    )
    assert code == 0, output
    assert all(f"exported {role} graph in" in output for role in ("encoder", "update", "head"))
    assert "parity: passed" in output and output.strip().endswith(f"wrote {run / 'onnx'}")
    manifest = load_manifest(run / "onnx")
    assert manifest.parity["passed"] is True and len(manifest.parity["figures"]) == 7
    assert manifest.parity["frames"] == f"{kitti_clip} sequence 00 camera 0"
    assert manifest.export["source"]["checkpoint"] == str((run / "best.pt").resolve())
    assert sorted(p.name for p in run.iterdir()) == ["best.pt", "onnx"]
    odometer = VisualOdometer(model_dir=run / "onnx", provider="cpu")
    assert odometer.encoder_session is not None and odometer.update_session is not None


@pytest.mark.slow
def test_dis_checkpoint_exports_and_passes_parity_on_synthetic_frames(dis_checkpoint, tmp_path):
    code, output = vo_export(dis_checkpoint, "--out", tmp_path / "onnx", "--check-parity")
    assert code == 0, output
    manifest = load_manifest(tmp_path / "onnx")
    assert list(manifest.graphs) == ["head"]
    assert manifest.parity["passed"] is True and manifest.parity["frames"].startswith("synthetic drive")


def test_export_without_parity_replaces_an_earlier_export(dis_checkpoint, dis_export, tmp_path):
    out = tmp_path / "onnx"
    shutil.copytree(dis_export, out)
    code, output = vo_export(dis_checkpoint, "--out", out)
    assert code == 0, output
    assert load_manifest(out).parity is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onnx"]  # the old one moved aside, then removed


@pytest.mark.slow
def test_perturbed_graph_fails_the_parity_check(dis_checkpoint, dis_export, tmp_path):
    out = tmp_path / "onnx"
    shutil.copytree(dis_export, out)
    scale_largest_head_weight(out)
    code, output = vo_export(dis_checkpoint, "--out", out, "--check-only")
    assert_one_line_error(code, output, "parity failed: ")
    assert "head h max |diff| [cpu]" in output.strip().splitlines()[-1]
    assert "FAIL" in output and "parity: FAILED" in output


@pytest.mark.slow
def test_graph_from_another_checkpoint_fails_the_parity_check(
    dis_export, tmp_path, checkpoint_factory, tiny_dis_config
):
    other = checkpoint_factory(tmp_path / "other.pt", tiny_dis_config, seed=7)
    code, output = vo_export(other, "--out", dis_export, "--check-only")
    assert_one_line_error(code, output, f"does not match {other}")


@pytest.mark.slow
def test_a_failed_parity_check_writes_nothing(dis_checkpoint, dis_export, tmp_path, monkeypatch):
    out = tmp_path / "onnx"
    shutil.copytree(dis_export, out)
    before = (out / MANIFEST_FILE).read_text()
    never = parity.Tolerance(atol=-1.0, rtol=0.0)
    monkeypatch.setitem(parity.TOLERANCES, "cpu", parity.Tolerances(never, never, never, never))
    code, output = vo_export(dis_checkpoint, "--out", out, "--check-parity")
    assert_one_line_error(code, output, f"nothing was written to {out}")
    assert (out / MANIFEST_FILE).read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onnx"]


def test_missing_checkpoint(tmp_path):
    code, output = vo_export(tmp_path / "nothing.pt", "--out", tmp_path / "onnx")
    assert_one_line_error(code, output, "no such checkpoint file or run folder")


def test_run_folder_without_best_checkpoint(tmp_path):
    code, output = vo_export(tmp_path, "--out", tmp_path / "onnx")
    assert_one_line_error(code, output, "has no best.pt")


def test_corrupt_checkpoint(tmp_path):
    (tmp_path / "best.pt").write_bytes(b"PK\x03\x04 truncated")
    code, output = vo_export(tmp_path / "best.pt", "--out", tmp_path / "onnx")
    assert_one_line_error(code, output, "unreadable or corrupt")


def test_checkpoint_without_its_config(tmp_path):
    torch.save({"format": "deepvo-checkpoint", "format_version": 1, "model_state": {}}, tmp_path / "best.pt")
    code, output = vo_export(tmp_path / "best.pt", "--out", tmp_path / "onnx")
    assert_one_line_error(code, output, "lacks model_config, train_config")


def test_unwritable_out(dis_checkpoint, tmp_path):
    (tmp_path / "file").write_text("")
    code, output = vo_export(dis_checkpoint, "--out", tmp_path / "file" / "onnx")
    assert_one_line_error(code, output, "cannot write an export at")


def test_out_that_is_not_an_export(dis_checkpoint, tmp_path):
    (tmp_path / "notes.txt").write_text("keep")
    code, output = vo_export(dis_checkpoint, "--out", tmp_path)
    assert_one_line_error(code, output, "is not a deepvo export (it holds notes.txt")
    assert (tmp_path / "notes.txt").read_text() == "keep"


def test_onnx_not_installed(dis_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)
    code, output = vo_export(dis_checkpoint, "--out", tmp_path / "onnx")
    assert_one_line_error(
        code, output, "vo-export needs onnx, which is not installed: pip install 'deepvo[export]'"
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--data", "somewhere"], "--data and --sequence go together"),
        (["--steps", "5"], "--steps must be at least 20, got 5"),
        (["--opset", "16"], "opset must be between 17 and 20, got 16"),
        (["--check-parity", "--data", "{tmp}", "--sequence", "09"], "missing sequence folder"),
    ],
)
def test_bad_options(dis_checkpoint, tmp_path, args, message):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    code, output = vo_export(dis_checkpoint, "--out", tmp_path / "onnx", *args)
    assert_one_line_error(code, output, message)
    assert not (tmp_path / "onnx").exists()


def test_the_cli_and_its_defaults_load_without_torch():
    # The option defaults live in export/limits.py, which the exporter uses too: --help needs no torch.
    code = "import sys, deepvo.export.cli; assert 'torch' not in sys.modules, sorted(sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
