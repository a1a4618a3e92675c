"""vo-export and vo-train's files against the adversarial user: never destroy what isn't ours.

Each case asserts the exit code, a one-line ``vo-export: error: ...`` and that nothing outside the
named output changed (snapshot helpers as in the fixtures of tests/runtime/conftest.py: test files here
are not importable from each other).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat

import pytest
from typer.testing import CliRunner

from deepvo.runtime.files import umask
from deepvo.runtime.model.contract import MANIFEST_FILE

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from deepvo.export import cli  # noqa: E402
from deepvo.training.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from deepvo.training.config import TrainConfig  # noqa: E402
from deepvo.training.model import DeepVO  # noqa: E402


def snapshot(root):
    """Every file and folder under ``root``: (size, sha256) or "dir"/link text, by relative path."""
    files = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            files[rel] = (0, "link:" + os.readlink(path))
        elif path.is_file():
            files[rel] = (path.stat().st_size, hashlib.sha256(path.read_bytes()).hexdigest())
        else:
            files[rel + "/"] = (0, "dir")
    return files


def assert_only_changed(before, root, allowed=frozenset()):
    after = snapshot(root)
    changed = {k for k in before.keys() | after.keys() if before.get(k) != after.get(k)}
    assert changed <= set(allowed), f"unexpected changes: {sorted(changed - set(allowed))}"


def assert_one_line_error(result, prog, *fragments):
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output and result.stdout == "", result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], result.stderr


def vo_export(*args):
    return CliRunner().invoke(cli.app, [str(a) for a in args])


def test_a_foreign_folder_with_a_manifest_json_is_never_replaced(dis_checkpoint, tmp_path):
    app = tmp_path / "x" / "app"
    (app / "src").mkdir(parents=True)
    (app / MANIFEST_FILE).write_text('{"name":"app"}')
    (app / "src" / "index.js").write_text("keep")
    before = snapshot(tmp_path)
    result = vo_export(dis_checkpoint, "--out", app)
    assert_one_line_error(result, "vo-export", "is not a deepvo export", "src")
    assert_only_changed(before, tmp_path)


def test_an_export_with_files_its_manifest_does_not_list_is_not_ours(dis_checkpoint, dis_export, tmp_path):
    out = tmp_path / "onnx"
    shutil.copytree(dis_export, out)
    (out / "notes.txt").write_text("mine")
    before = snapshot(tmp_path)
    assert_one_line_error(vo_export(dis_checkpoint, "--out", out), "vo-export", "notes.txt")
    assert_only_changed(before, tmp_path)


@pytest.mark.parametrize("kind", ["file", "symlink"])
def test_an_out_that_is_not_a_folder_is_refused(dis_checkpoint, dis_export, tmp_path, kind):
    out = tmp_path / "onnx"
    if kind == "file":
        out.write_text("a file")
    else:
        out.symlink_to(dis_export)
    before = snapshot(tmp_path)
    assert_one_line_error(vo_export(dis_checkpoint, "--out", out), "vo-export", "is not a folder")
    assert_only_changed(before, tmp_path)


@pytest.mark.parametrize(
    ("key", "value", "fragment"),
    [
        ("camera", "left", "camera must be an integer from 0 to 3, got 'left'"),
        ("camera", 9, "camera must be an integer from 0 to 3, got 9"),
        ("epoch", -1, "epoch must be an integer >= 0"),
        ("state_reset_period", 2.5, "state_reset_period must be an integer >= 0"),
    ],
)
def test_a_checkpoint_with_wrong_field_types_is_one_line(dis_checkpoint, tmp_path, key, value, fragment):
    data = torch.load(dis_checkpoint, weights_only=True)
    data[key] = value
    bad = tmp_path / "bad.pt"
    torch.save(data, bad)
    before = snapshot(tmp_path)
    assert_one_line_error(vo_export(bad, "--out", tmp_path / "onnx"), "vo-export", fragment)
    assert_only_changed(before, tmp_path)


def test_a_checkpoint_with_a_wrongly_typed_model_config_is_one_line(dis_checkpoint, tmp_path):
    data = torch.load(dis_checkpoint, weights_only=True)
    data["model_config"]["hidden_size"] = 16.0
    bad = tmp_path / "bad.pt"
    torch.save(data, bad)
    assert_one_line_error(vo_export(bad, "--out", tmp_path / "onnx"), "vo-export", "hidden_size must be int")


def test_checkpoints_get_the_usual_file_mode_not_0600(tmp_path, tiny_dis_config):
    model = DeepVO(config=tiny_dis_config, load_flow_weights=False)
    path = save_checkpoint(tmp_path / "run" / "last.pt", model=model, train_config=TrainConfig(), epoch=0)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask()
    assert load_checkpoint(path).epoch == 0
    assert sorted(os.listdir(path.parent)) == ["last.pt"]  # no temporary file left


def test_an_export_replaces_only_an_earlier_export(dis_checkpoint, dis_export, tmp_path):
    out = tmp_path / "onnx"
    shutil.copytree(dis_export, out)
    result = vo_export(dis_checkpoint, "--out", out)
    assert result.exit_code == 0, result.output
    listed = {MANIFEST_FILE} | {
        name
        for entry in json.loads((out / MANIFEST_FILE).read_text())["graphs"].values()
        for name in entry["sha256"]
    }
    assert {p.name for p in out.iterdir()} == listed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onnx"]
