"""vo-export --int8: an int8 head behind its own gate, recorded in the manifest, run by the runtime as is."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from typer.testing import CliRunner  # noqa: E402

from deepvo.export import cli, parity, quantize  # noqa: E402
from deepvo.runtime.core.contract import MANIFEST_FILE, META_PRECISION, load_manifest  # noqa: E402
from deepvo.runtime.stream.session import VisualOdometer  # noqa: E402


def vo_export(*args) -> tuple[int, str]:
    result = CliRunner().invoke(cli.app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    return result.exit_code, result.output


@pytest.fixture(scope="module")
def int8_export(dis_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "onnx"
    code, output = vo_export(dis_checkpoint, "--out", out, "--int8", "--calibration-pairs", "6")
    assert code == 0, output
    return out, output


def test_int8_export_passes_parity_then_its_gate(int8_export):
    out, output = int8_export
    assert "parity: passed" in output  # the float32 graphs first, at the float32 tolerances
    assert "quantised the head to int8 on 6 flow fields" in output
    assert "int8 position max |diff|" in output and "int8 gate: passed" in output
    manifest = load_manifest(out)
    assert manifest.precision_of("head") == "int8"
    head = manifest.quantization["head"]
    assert head["calibration"] == {
        "source": "synthetic drive (deepvo.runtime.synth, seed 1), 7 frames",
        "flow_fields": 6,
    }
    assert head["gate"]["passed"] and {f["unit"] for f in head["gate"]["figures"]} == {"m", "rad"}
    assert manifest.parity["passed"]  # the float32 report is kept beside the int8 one
    data = json.loads((out / MANIFEST_FILE).read_text())
    assert data["precision"] == {"head": "int8"}


def test_int8_head_quantises_conv_2_to_5_and_the_lstm(int8_export, dis_export):
    out, _ = int8_export
    graph = onnx.load(str(out / "head.onnx"))
    nodes = graph.graph.node
    ops = [n.op_type for n in nodes]
    assert "DynamicQuantizeLSTM" in ops and "LSTM" not in ops
    produced_by = {output: n for n in nodes for output in n.output}
    convs = [n for n in nodes if n.op_type == "Conv"]
    assert len(convs) == 5
    # Conv 1 reads the (reshaped) flow and its weights in float32; the others read dequantised int8
    # activations and weights.
    assert produced_by[convs[0].input[0]].op_type == "Reshape" and convs[0].input[1] not in produced_by
    for conv in convs[1:]:
        assert [produced_by[name].op_type for name in conv.input[:2]] == ["DequantizeLinear"] * 2
    assert {p.key: p.value for p in graph.metadata_props}[META_PRECISION] == "int8"
    # int8 weights take a quarter of the float32 bytes, conv 1 and the small output layers aside.
    assert (out / "head.onnx.data").stat().st_size < 0.4 * (dis_export / "head.onnx.data").stat().st_size


def test_runtime_runs_the_int8_export_without_flags(int8_export, dis_export, dis_frames):
    out, _ = int8_export
    motions = {}
    for name, folder in (("int8", out), ("fp32", dis_export)):
        odometer = VisualOdometer(model_dir=folder, provider="cpu")
        odometer.prime(dis_frames[0])
        motions[name] = np.stack([odometer.step(frame)[0] for frame in dis_frames[1:]])
    difference = np.abs(motions["int8"] - motions["fp32"])
    assert 0 < difference.max() < 0.05 * np.abs(motions["fp32"]).max()


def test_check_only_gates_an_int8_export_with_the_int8_gate(dis_checkpoint, int8_export):
    out, _ = int8_export
    code, output = vo_export(dis_checkpoint, "--out", out, "--check-only")
    assert code == 0, output
    assert "int8 gate: passed" in output and "parity: passed" not in output


def test_an_int8_head_that_misses_the_gate_is_refused(dis_checkpoint, dis_export, tmp_path, monkeypatch):
    out = tmp_path / "onnx"
    shutil.copytree(dis_export, out)
    before = (out / MANIFEST_FILE).read_text()
    monkeypatch.setattr(quantize, "INT8_GATE", quantize.Int8Gate(position_fraction=1e-9, angle_rad=1e-9))
    code, output = vo_export(dis_checkpoint, "--out", out, "--int8", "--calibration-pairs", "2")
    assert code == 1, output
    last = output.strip().splitlines()[-1]
    assert last.startswith("vo-export: error: parity failed: int8 position max |diff|"), output
    assert f"the int8 head misses its accuracy gate; nothing was written to {out}" in last
    assert (out / MANIFEST_FILE).read_text() == before  # the earlier float32 export stays
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onnx"]


def test_calibration_frames_follow_the_parity_frames_in_data(dis_checkpoint, kitti_clip, tmp_path):
    # The clip has 21 frames: exactly the 20 parity pairs, none left to calibrate on.
    code, output = vo_export(
        dis_checkpoint, "--out", tmp_path / "onnx", "--int8", "--data", kitti_clip, "--sequence", "00"
    )
    assert code == 1 and "parity needs 46 frames, the sequence has 21" in output, output


def test_the_int8_gate_needs_a_rolled_sequence(dis_checkpoint, int8_export, dis_frames):
    from deepvo.training.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(dis_checkpoint)
    with pytest.raises(parity.InputError, match="needs at least 21 frames"):
        parity.check_int8_gate(
            checkpoint.model,
            int8_export[0],
            frames=dis_frames[:10],
            frames_source="test",
            state_reset_period=checkpoint.state_reset_period,
            camera=checkpoint.camera,
        )


def test_bad_calibration_options(dis_checkpoint, tmp_path):
    code, output = vo_export(dis_checkpoint, "--out", tmp_path / "o", "--int8", "--calibration-pairs", "0")
    assert code == 1 and "--calibration-pairs must be at least 1, got 0" in output
    code, output = vo_export(dis_checkpoint, "--out", tmp_path / "o", "--int8", "--check-only")
    assert code == 1 and "drop --int8" in output


def test_vo_run_names_each_graphs_precision(int8_export, dis_export):
    from deepvo.runtime.cli.run import precision_text

    assert precision_text(VisualOdometer(model_dir=int8_export[0], provider="cpu")) == "head int8"
    assert precision_text(VisualOdometer(model_dir=dis_export, provider="cpu")) == "fp32"
