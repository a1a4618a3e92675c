"""vo-export end to end: exports pass parity; broken graphs, bad input and an --out not ours exit 1 in one line."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")
onnx = pytest.importorskip("onnx", reason="needs the export extra: pip install 'deepvo[export]'")

from onnx import numpy_helper  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from deepvo.export import cli, parity  # noqa: E402
from deepvo.runtime.model.contract import MANIFEST_FILE  # noqa: E402
from deepvo.runtime.model.folder import load_manifest, sha256_file  # noqa: E402
from deepvo.runtime.model.session import VisualOdometer  # noqa: E402


def invoke(*args):
    """vo-export's CliRunner result, with stdout and stderr apart."""
    return CliRunner().invoke(cli.app, [str(a) for a in args])


def vo_export(*args) -> tuple[int, str]:
    result = invoke(*args)
    # Known errors exit through SystemExit; anything else is a bug the output should show.
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    return result.exit_code, result.output


def assert_one_line_error(code: int, output: str, message: str) -> None:
    assert code == 1, output
    assert "Traceback" not in output
    last = output.strip().splitlines()[-1]
    assert last.startswith("vo-export: error: ") and message in last, output


def assert_refused(result, *fragments: str) -> None:
    """Exit 1, nothing on stdout and one ``vo-export: error:`` line on stderr, holding ``fragments``."""
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output and result.stdout == "", result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vo-export: error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], result.stderr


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


def test_an_export_replaces_only_an_earlier_export(dis_checkpoint, dis_export, tmp_path):
    out = tmp_path / "onnx"
    shutil.copytree(dis_export, out)
    result = invoke(dis_checkpoint, "--out", out)
    assert result.exit_code == 0, result.output
    listed = {MANIFEST_FILE} | {
        name
        for entry in json.loads((out / MANIFEST_FILE).read_text())["graphs"].values()
        for name in entry["sha256"]
    }
    assert {p.name for p in out.iterdir()} == listed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onnx"]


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


@pytest.mark.parametrize(
    ("key", "value", "fragment"),
    [
        ("camera", "left", "camera must be an integer from 0 to 3, got 'left'"),
        ("camera", 9, "camera must be an integer from 0 to 3, got 9"),
        ("epoch", -1, "epoch must be an integer >= 0"),
        ("state_reset_period", 2.5, "state_reset_period must be an integer >= 0"),
    ],
)
def test_a_checkpoint_with_wrong_field_types_is_one_line(
    dis_checkpoint, tmp_path, key, value, fragment, snapshot, assert_only_changed
):
    data = torch.load(dis_checkpoint, weights_only=True)
    data[key] = value
    bad = tmp_path / "bad.pt"
    torch.save(data, bad)
    before = snapshot(tmp_path)
    assert_refused(invoke(bad, "--out", tmp_path / "onnx"), fragment)
    assert_only_changed(before, tmp_path)


def test_a_checkpoint_with_a_wrongly_typed_model_config_is_one_line(dis_checkpoint, tmp_path):
    data = torch.load(dis_checkpoint, weights_only=True)
    data["model_config"]["hidden_size"] = 16.0
    bad = tmp_path / "bad.pt"
    torch.save(data, bad)
    assert_refused(invoke(bad, "--out", tmp_path / "onnx"), "hidden_size must be int")


def test_unwritable_out(dis_checkpoint, tmp_path):
    (tmp_path / "file").write_text("")
    code, output = vo_export(dis_checkpoint, "--out", tmp_path / "file" / "onnx")
    assert_one_line_error(code, output, "cannot write an export at")


def test_out_that_is_not_an_export(dis_checkpoint, tmp_path):
    (tmp_path / "notes.txt").write_text("keep")
    code, output = vo_export(dis_checkpoint, "--out", tmp_path)
    assert_one_line_error(code, output, "is not a deepvo export (it holds notes.txt")
    assert (tmp_path / "notes.txt").read_text() == "keep"


def test_a_foreign_folder_with_a_manifest_json_is_never_replaced(
    dis_checkpoint, tmp_path, snapshot, assert_only_changed
):
    app = tmp_path / "x" / "app"
    (app / "src").mkdir(parents=True)
    (app / MANIFEST_FILE).write_text('{"name":"app"}')
    (app / "src" / "index.js").write_text("keep")
    before = snapshot(tmp_path)
    result = invoke(dis_checkpoint, "--out", app)
    assert_refused(result, "is not a deepvo export", "src")
    assert_only_changed(before, tmp_path)


def test_an_export_with_files_its_manifest_does_not_list_is_not_ours(
    dis_checkpoint, dis_export, tmp_path, snapshot, assert_only_changed
):
    out = tmp_path / "onnx"
    shutil.copytree(dis_export, out)
    (out / "notes.txt").write_text("mine")
    before = snapshot(tmp_path)
    assert_refused(invoke(dis_checkpoint, "--out", out), "notes.txt")
    assert_only_changed(before, tmp_path)


@pytest.mark.parametrize("kind", ["file", "symlink"])
def test_an_out_that_is_not_a_folder_is_refused(
    dis_checkpoint, dis_export, tmp_path, kind, snapshot, assert_only_changed
):
    out = tmp_path / "onnx"
    if kind == "file":
        out.write_text("a file")
    else:
        out.symlink_to(dis_export)
    before = snapshot(tmp_path)
    assert_refused(invoke(dis_checkpoint, "--out", out), "is not a folder")
    assert_only_changed(before, tmp_path)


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
