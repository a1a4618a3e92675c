"""float16 weight storage: half the bytes, the runtime loads it, parity with the checkpoint within budget."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")
onnx = pytest.importorskip("onnx", reason="needs the export extra: pip install 'deepvo[export]'")

from deepvo.export.fp16 import FLOAT16_WEIGHTS, app, convert  # noqa: E402
from deepvo.export.parity import check_parity  # noqa: E402
from deepvo.runtime.model.folder import load_manifest  # noqa: E402
from deepvo.runtime.model.session import VisualOdometer  # noqa: E402
from deepvo.training.checkpoint import load_checkpoint  # noqa: E402


def _bytes(folder) -> int:
    return sum((folder / f).stat().st_size for f in load_manifest(folder).graphs["head"].sha256)


def test_float16_head_halves_loads_and_keeps_parity(dis_checkpoint, dis_export, dis_frames, tmp_path):
    out = tmp_path / "half"
    out.mkdir()
    count = convert(dis_export, out)
    assert count > 0
    assert _bytes(out) < 0.55 * _bytes(dis_export)
    graph = onnx.load(str(out / "head.onnx"), load_external_data=False)
    halves = [i for i in graph.graph.initializer if i.data_type == onnx.TensorProto.FLOAT16]
    assert len(halves) == count
    # The runtime's own session class runs it, in float32.
    odometer = VisualOdometer(model_dir=out)
    odometer.prime(dis_frames[0])
    motion, _ = odometer.step(dis_frames[1])
    assert motion.shape == (6,) and np.all(np.isfinite(motion))

    checkpoint = load_checkpoint(dis_checkpoint)
    args = dict(
        frames_source="test", state_reset_period=checkpoint.state_reset_period, camera=checkpoint.camera
    )
    report = check_parity(checkpoint.model, out, frames=dis_frames, tolerances=FLOAT16_WEIGHTS, **args)
    assert report.passed, report.table()
    # Float16 rounding is visible: the graph computes with the rounded weights, not a float32 copy.
    translations = next(f for f in report.figures if f.name.startswith("head translations"))
    assert translations.value > 1e-7


def test_cli_writes_the_parity_report_and_refuses_a_bad_source(dis_checkpoint, dis_export, tmp_path):
    from typer.testing import CliRunner

    out = tmp_path / "model"
    result = CliRunner().invoke(
        app, [str(dis_export), "--checkpoint", str(dis_checkpoint), "--out", str(out), "--steps", "20"]
    )
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["parity"]["tolerances"].startswith("float16")
    assert manifest["export"]["weights"]["storage"] == "float16"
    assert all(f["passed"] for f in manifest["parity"]["figures"])
    bad = CliRunner().invoke(
        app, [str(tmp_path / "nothing"), "--checkpoint", str(dis_checkpoint), "--out", str(out)]
    )
    assert bad.exit_code == 1 and "error:" in bad.output
