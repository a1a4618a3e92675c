"""vo-export --int8: an int8 head behind its own gate, recorded in the manifest, run by the runtime as is."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")
onnx = pytest.importorskip("onnx", reason="needs the export extra: pip install 'deepvo[export]'")

from typer.testing import CliRunner  # noqa: E402

from deepvo.export import cli, parity, quantize  # noqa: E402
from deepvo.runtime.errors import InputError  # noqa: E402
from deepvo.runtime.model.contract import MANIFEST_FILE, META_PRECISION  # noqa: E402
from deepvo.runtime.model.folder import load_manifest  # noqa: E402
from deepvo.runtime.model.session import VisualOdometer  # noqa: E402


def vo_export(*args) -> tuple[int, str]:
    result = CliRunner().invoke(cli.app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    return result.exit_code, result.output


# A random head quantises far worse than a trained one (its heading drifts ~1e-4 rad per step
# against the trained shipped model's 6e-6, bench/results/int8_accuracy.json), so the tests of the
# int8 plumbing gate it with a short horizon; the real gate's figures are tested on their own below.
LENIENT_GATE = parity.Int8Gate(horizon_steps=parity.INT8_GATE.steps)


@pytest.fixture(scope="module")
def int8_export(dis_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "onnx"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(parity, "INT8_GATE", LENIENT_GATE)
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
    assert head["gate"]["passed"] and [f["unit"] for f in head["gate"]["figures"]] == ["m", "rad", "", "rad"]
    assert head["gate"]["head_steps"] == parity.INT8_GATE.steps
    assert manifest.parity["passed"]  # the float32 report is kept beside the int8 one
    data = json.loads((out / MANIFEST_FILE).read_text())
    assert data["precision"] == {"head": "int8"}


def test_int8_head_quantises_conv_2_to_5_and_keeps_the_lstm_float(int8_export, dis_export):
    out, _ = int8_export
    graph = onnx.load(str(out / "head.onnx"))
    nodes = graph.graph.node
    ops = [n.op_type for n in nodes]
    # The LSTM stays float32: dynamic int8 on it made a trained head's heading drift (quantize.py).
    assert ops.count("LSTM") == 2 and not any("Dynamic" in op or "Integer" in op for op in ops)
    produced_by = {output: n for n in nodes for output in n.output}
    convs = [n for n in nodes if n.op_type == "Conv"]
    assert len(convs) == 5
    # Conv 1 reads the (reshaped) flow and its weights in float32; the others read dequantised int8
    # activations and weights.
    assert produced_by[convs[0].input[0]].op_type == "Reshape" and convs[0].input[1] not in produced_by
    for conv in convs[1:]:
        assert [produced_by[name].op_type for name in conv.input[:2]] == ["DequantizeLinear"] * 2
    assert {p.key: p.value for p in graph.metadata_props}[META_PRECISION] == "int8"
    # Conv 2-5's weights are stored in 8 bits: the data file shrinks by at least 70 % of their float32 bytes.
    fp32 = onnx.load(str(dis_export / "head.onnx"))
    conv_bytes = sum(
        4 * int(np.prod(t.dims)) for t in fp32.graph.initializer if t.name in {c.input[1] for c in convs[1:]}
    )
    saved = (dis_export / "head.onnx.data").stat().st_size - (out / "head.onnx.data").stat().st_size
    assert saved > 0.7 * conv_bytes


def test_runtime_runs_the_int8_export_without_flags(int8_export, dis_export, dis_frames):
    out, _ = int8_export
    motions = {}
    for name, folder in (("int8", out), ("fp32", dis_export)):
        odometer = VisualOdometer(model_dir=folder, provider="cpu")
        odometer.prime(dis_frames[0])
        motions[name] = np.stack([odometer.step(frame)[0] for frame in dis_frames[1:]])
    difference = np.abs(motions["int8"] - motions["fp32"])
    assert 0 < difference.max() < 0.05 * np.abs(motions["fp32"]).max()


def test_check_only_gates_an_int8_export_with_the_int8_gate(dis_checkpoint, int8_export, monkeypatch):
    out, _ = int8_export
    code, output = vo_export(dis_checkpoint, "--out", out, "--check-only")
    # The real gate: the random head's heading drift would leave a 1000-step run > 2 % off its path.
    assert code == 1 and "int8 rotation drift per step" in output.strip().splitlines()[-1], output
    monkeypatch.setattr(parity, "INT8_GATE", LENIENT_GATE)
    code, output = vo_export(dis_checkpoint, "--out", out, "--check-only")
    assert code == 0, output
    assert "int8 gate: passed" in output and "parity: passed" not in output


def test_an_int8_head_that_misses_the_gate_is_refused(dis_checkpoint, dis_export, tmp_path, monkeypatch):
    out = tmp_path / "onnx"
    shutil.copytree(dis_export, out)
    before = (out / MANIFEST_FILE).read_text()
    monkeypatch.setattr(parity, "INT8_GATE", parity.Int8Gate(position_fraction=1e-9, angle_rad=1e-9))
    code, output = vo_export(dis_checkpoint, "--out", out, "--int8", "--calibration-pairs", "2")
    assert code == 1, output
    last = output.strip().splitlines()[-1]
    assert last.startswith("vo-export: error: parity failed: int8 position max |diff|"), output
    assert f"the int8 head misses its accuracy gate; nothing was written to {out}" in last
    assert (out / MANIFEST_FILE).read_text() == before  # the earlier float32 export stays
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onnx"]


def test_calibration_frames_follow_the_parity_frames_in_data(dis_checkpoint, kitti_clip, tmp_path):
    # The clip has 21 frames: the 20 parity pairs, short of the gate's 100 rolled steps and the
    # 24 calibration pairs after them.
    code, output = vo_export(
        dis_checkpoint, "--out", tmp_path / "onnx", "--int8", "--data", kitti_clip, "--sequence", "00"
    )
    count = parity.INT8_GATE.steps + 1 + 25
    assert code == 1 and f"parity needs {count} frames, the sequence has 21" in output, output


def test_the_int8_gate_needs_a_rolled_sequence(dis_checkpoint, int8_export, dis_frames):
    from deepvo.training.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(dis_checkpoint)
    with pytest.raises(parity.InputError, match=f"needs at least {parity.INT8_GATE.steps + 1} frames"):
        parity.check_int8_gate(
            checkpoint.model,
            int8_export[0],
            frames=dis_frames[:10],
            frames_source="test",
            state_reset_period=checkpoint.state_reset_period,
            camera=checkpoint.camera,
        )


def edited_output_copy(model_dir, dest, output: str, op: str, value: list[float]):
    """A copy of an export whose head applies ``op`` (Add or Mul) with ``value`` to its ``output`` (1, 3)."""
    from onnx import helper, numpy_helper

    from deepvo.runtime.model.folder import sha256_file

    shutil.copytree(model_dir, dest)
    graph = onnx.load(str(dest / "head.onnx"))
    producer = next(node for node in graph.graph.node if output in node.output)
    producer.output[list(producer.output).index(output)] = f"{output}_raw"
    graph.graph.initializer.append(numpy_helper.from_array(np.array([value], np.float32), f"{output}_edit"))
    graph.graph.node.append(helper.make_node(op, [f"{output}_raw", f"{output}_edit"], [output]))
    (dest / "head.onnx.data").unlink()
    onnx.save_model(graph, str(dest / "head.onnx"), save_as_external_data=True, location="head.onnx.data")
    manifest = json.loads((dest / MANIFEST_FILE).read_text())
    entry = manifest["graphs"]["head"]
    entry["sha256"] = {file: sha256_file(dest / file) for file in entry["sha256"]}
    (dest / MANIFEST_FILE).write_text(json.dumps(manifest))
    return dest


def test_the_gate_catches_a_small_bias_that_grows_over_a_long_run(dis_checkpoint, dis_export, tmp_path):
    """A heading or distance bias that the per-step angle figure lets through still fails the gate."""
    from deepvo.training.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(dis_checkpoint)
    gate = parity.INT8_GATE
    frames = parity.synthetic_frames(count=gate.steps + 1, config=checkpoint.model_config)

    def figures(folder):
        report = parity.check_int8_gate(
            checkpoint.model,
            folder,
            frames=frames,
            frames_source="test",
            state_reset_period=checkpoint.state_reset_period,
            camera=checkpoint.camera,
        )
        return {f.name.split(" (")[0]: f for f in report.figures}

    honest = figures(dis_export)
    assert all(f.passed for f in honest.values()) and honest["int8 rotation drift per step"].value < 1e-6
    # A yaw bias of 10x the drift limit per step: far inside the 5e-3 rad allowed per step.
    bias = 10 * gate.rotation_drift_rad_per_step
    yaw = figures(edited_output_copy(dis_export, tmp_path / "yaw", "angles", "Add", [bias, 0.0, 0.0]))
    assert yaw["int8 angles max |diff| per step"].passed
    assert not yaw["int8 rotation drift per step"].passed
    # Every step 3 % longer: a distance bias that no per-step angle shows.
    longer = figures(edited_output_copy(dis_export, tmp_path / "t", "translations", "Mul", [1.03] * 3))
    assert longer["int8 angles max |diff| per step"].passed
    assert not longer["int8 path length |ratio - 1|"].passed
    assert longer["int8 path length |ratio - 1|"].value == pytest.approx(0.03, rel=1e-3)


def test_bad_calibration_options(dis_checkpoint, tmp_path):
    code, output = vo_export(dis_checkpoint, "--out", tmp_path / "o", "--int8", "--calibration-pairs", "0")
    assert code == 1 and "--calibration-pairs must be at least 1, got 0" in output
    code, output = vo_export(dis_checkpoint, "--out", tmp_path / "o", "--int8", "--check-only")
    assert code == 1 and "drop --int8" in output


def test_vo_run_names_each_graphs_precision(int8_export, dis_export):
    from deepvo.runtime.stream.track import precision_text

    assert (
        precision_text(VisualOdometer(model_dir=int8_export[0], provider="cpu"))
        == "head int8 (the model's only head)"
    )
    assert (
        precision_text(VisualOdometer(model_dir=dis_export, provider="cpu"))
        == "head fp32 (the model's only head)"
    )


def test_an_int8_head_ships_beside_the_float32_one_behind_its_gate(dis_export, tmp_path):
    folder = tmp_path / "model"
    shutil.copytree(dis_export, folder)
    config = load_manifest(folder).model
    frames = parity.synthetic_frames(count=LENIENT_GATE.steps + 1, config=config)
    calibration = parity.synthetic_frames(count=7, config=config, seed=1)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}

    def add(gate):
        return quantize.add_int8_head(
            folder,
            frames=frames,
            frames_source="test drive",
            calibration_frames=calibration,
            calibration_source="test calibration",
            gate=gate,
        )

    # A gate no int8 graph can meet: the folder is left exactly as it was.
    strict = parity.Int8Gate(position_fraction=1e-12, angle_rad=1e-12)
    assert not add(strict).passed
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before

    assert add(LENIENT_GATE).passed
    manifest = load_manifest(folder)
    assert manifest.precisions_of("head") == ("fp32", "int8")
    assert manifest.graphs["head"] == load_manifest(dis_export).graphs["head"]  # the float32 head untouched
    head = manifest.quantization["head"]
    assert head["calibration"] == {"source": "test calibration", "flow_fields": 6}
    assert head["gate"]["passed"] and head["gate"]["frames"] == "test drive"
    int8 = onnx.load(str(folder / quantize.INT8_HEAD_FILE), load_external_data=False)
    assert {p.key: p.value for p in int8.metadata_props}[META_PRECISION] == "int8"
    assert "QuantizeLinear" in {node.op_type for node in int8.graph.node}
    # The runtime runs either from the one folder, and the two differ only by quantisation.
    odometers = {p: VisualOdometer(model_dir=folder, provider="cpu", precision=p) for p in ("fp32", "int8")}
    motions = {precision: parity.roll(odometer, frames)[1] for precision, odometer in odometers.items()}
    assert 0 < np.max(np.abs(motions["int8"][:, :3] - motions["fp32"][:, :3])) < LENIENT_GATE.angle_rad
    with pytest.raises(InputError, match="expected a float32 head and no alternative graphs"):
        add(LENIENT_GATE)
    from deepvo.export.folder import foreign_entries

    assert (
        foreign_entries(folder) is None
    )  # a later vo-export --out may replace the folder, int8 head and all
