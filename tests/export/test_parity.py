"""Parity passes for honest exports and fails, naming the figure, for broken or foreign graphs."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")
onnx = pytest.importorskip("onnx", reason="needs the export extra: pip install 'deepvo[export]'")

from onnx import numpy_helper  # noqa: E402

from deepvo.export import parity as parity_module  # noqa: E402
from deepvo.export.exporter import export_model  # noqa: E402
from deepvo.export.limits import MIN_STEPS  # noqa: E402
from deepvo.export.parity import (  # noqa: E402
    FLOAT32,
    STEPS_AFTER_RESET,
    Figure,
    check_parity,
    parity_providers,
    read_frames,
    trajectory_limit,
)
from deepvo.runtime.errors import ContractError, InputError  # noqa: E402
from deepvo.runtime.model.config import FlowConfig, ModelConfig  # noqa: E402
from deepvo.runtime.model.contract import MANIFEST_FILE  # noqa: E402
from deepvo.runtime.model.folder import sha256_file  # noqa: E402
from deepvo.runtime.model.session import VisualOdometer  # noqa: E402
from deepvo.training.checkpoint import load_checkpoint  # noqa: E402


def run(checkpoint_path: Path, model_dir: Path, frames, **kwargs):
    checkpoint = load_checkpoint(checkpoint_path)
    return check_parity(
        checkpoint.model,
        model_dir,
        frames=frames,
        frames_source="test clip",
        state_reset_period=checkpoint.state_reset_period,
        camera=checkpoint.camera,
        providers=["cpu"],
        **kwargs,
    )


def edited_copy(model_dir: Path, dest: Path, role: str, edit, name: str | None = None) -> Path:
    """Copy an export, apply ``edit`` to one initializer of a graph (``name``, else the largest),
    and re-hash it in the manifest (so the contract check passes and only parity can tell)."""
    shutil.copytree(model_dir, dest)
    path = dest / f"{role}.onnx"
    graph = onnx.load(str(path))
    initializers = graph.graph.initializer
    if name is None:
        tensor = max(initializers, key=lambda t: int(np.prod(t.dims)))
    else:
        tensor = next(t for t in initializers if t.name == name)
    tensor.CopyFrom(numpy_helper.from_array(edit(numpy_helper.to_array(tensor)), tensor.name))
    onnx.save_model(
        graph,
        str(path),
        save_as_external_data=True,
        all_tensors_to_one_file=True,
        location=f"{role}.onnx.data",
        size_threshold=1024,
    )
    manifest = json.loads((dest / MANIFEST_FILE).read_text())
    entry = manifest["graphs"][role]
    entry["sha256"] = {name: sha256_file(dest / name) for name in entry["sha256"]}
    (dest / MANIFEST_FILE).write_text(json.dumps(manifest))
    return dest


def scaled(array: np.ndarray) -> np.ndarray:
    return array * np.float32(1.01)


def failed_names(report) -> set[str]:
    return {f.name for f in report.failures}


@pytest.fixture(scope="module")
def raft_report(raft_checkpoint, raft_export, raft_frames):
    return run(raft_checkpoint, raft_export, raft_frames)


@pytest.mark.slow
def test_honest_raft_export_passes(raft_report):
    assert raft_report.passed, raft_report.table()
    assert raft_report.steps == MIN_STEPS and raft_report.head_steps == MIN_STEPS
    assert raft_report.state_reset_period == 4
    names = [f.name for f in raft_report.figures]
    assert names == [
        "flow max |diff|",
        "flow mean EPE",
        "head angles max |diff|",
        "head translations max |diff|",
        "head h max |diff|",
        "head c max |diff|",
        "trajectory end position |diff|",
    ]
    assert all(f.provider == "cpu" for f in raft_report.figures)
    # Random RAFT weights still give a deterministic, nonzero flow; ORT reproduces it closely.
    epe = next(f for f in raft_report.figures if f.name == "flow mean EPE")
    assert 0 < epe.value < FLOAT32.flow_epe.atol


def test_report_table_and_dict(raft_report):
    table = raft_report.table()
    assert "test clip; 20 frame pairs, head rolled 20 steps, state reset every 4 steps" in table
    assert "FAIL" not in table and table.endswith("parity: passed")
    data = json.loads(json.dumps(raft_report.to_dict()))
    assert data["passed"] is True and len(data["figures"]) == 7
    assert all(f["value"] <= f["limit"] for f in data["figures"])


@pytest.mark.slow
def test_honest_dis_export_passes_with_identical_flow(dis_checkpoint, dis_export, dis_frames):
    report = run(dis_checkpoint, dis_export, dis_frames)
    assert report.passed, report.table()
    flow = {f.name: f.value for f in report.figures}
    # Both sides run the very same OpenCV DIS with the manifest's preset.
    assert flow["flow max |diff|"] == 0.0 and flow["flow mean EPE"] == 0.0


@pytest.mark.slow
def test_head_weight_scaled_by_one_percent_fails(dis_checkpoint, dis_export, dis_frames, tmp_path):
    broken = edited_copy(dis_export, tmp_path / "onnx", "head", scaled)
    report = run(dis_checkpoint, broken, dis_frames)
    assert not report.passed
    assert {"head h max |diff|", "head c max |diff|"} <= failed_names(report)
    assert "FAIL" in report.table() and report.table().endswith("parity: FAILED")


def trained_batch_norm(model) -> None:
    """Give every BatchNorm of the head statistics and an affine map far from their identity init."""
    generator = torch.Generator().manual_seed(1)
    for layer in model.head.encoder:
        if isinstance(layer, torch.nn.BatchNorm2d):
            n = layer.num_features
            layer.running_mean.copy_(torch.randn(n, generator=generator))
            layer.running_var.copy_(torch.rand(n, generator=generator) * 4 + 0.1)
            layer.weight.data.copy_(torch.rand(n, generator=generator) + 0.5)
            layer.bias.data.copy_(0.1 * torch.randn(n, generator=generator))


def standardising_statistics(model) -> None:
    """Feature statistics far from the identity, as a trained encoder's are."""
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        model.head.feature_mean.uniform_(0.0, 0.5, generator=generator)
        model.head.feature_scale.uniform_(1.0, 20.0, generator=generator)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("setting", "set_statistics", "statistic"),
    [
        ({"conv_norm": "batch"}, trained_batch_norm, lambda head: head.encoder[1].running_var),
        ({"feature_norm": "standardize"}, standardising_statistics, lambda head: head.feature_scale),
    ],
    ids=["batch_norm", "feature_standardisation"],
)
def test_a_head_s_statistics_are_exported_into_its_graph(
    setting, set_statistics, statistic, tiny_dis_config, dis_frames, tmp_path, checkpoint_factory
):
    from deepvo.training.checkpoint import save_checkpoint
    from deepvo.training.config import TrainConfig

    def saved(model, name: str) -> Path:
        return save_checkpoint(
            tmp_path / name, model=model, train_config=TrainConfig(chunk_frames=5), epoch=2
        )

    config = replace(tiny_dis_config, **setting)
    model = load_checkpoint(checkpoint_factory(tmp_path / "fresh.pt", config, seed=0)).model
    set_statistics(model)
    checkpoint = saved(model, "best.pt")
    (tmp_path / "onnx").mkdir()
    export_model(model, tmp_path / "onnx", camera=0, state_reset_period=4)
    report = run(checkpoint, tmp_path / "onnx", dis_frames)
    assert report.passed, report.table()
    # The statistics are in the graph: a checkpoint with them 2 % larger disagrees with it.
    with torch.no_grad():
        statistic(model.head).mul_(1.02)
    assert not run(saved(model, "moved.pt"), tmp_path / "onnx", dis_frames).passed


@pytest.mark.slow
@pytest.mark.parametrize("role", ["encoder", "update"])
def test_flow_weight_scaled_by_one_percent_fails(raft_checkpoint, raft_export, raft_frames, tmp_path, role):
    broken = edited_copy(raft_export, tmp_path / "onnx", role, scaled)
    report = run(raft_checkpoint, broken, raft_frames[:6])  # flow figures are per pair: a few pairs suffice
    assert {"flow max |diff|", "flow mean EPE"} <= failed_names(report)


@pytest.mark.slow
def test_graph_exported_from_another_checkpoint_fails(
    dis_export, dis_frames, tmp_path, checkpoint_factory, tiny_dis_config
):
    other = checkpoint_factory(tmp_path / "other.pt", tiny_dis_config, seed=1)
    report = run(other, dis_export, dis_frames)
    assert not report.passed
    assert {"head angles max |diff|", "head h max |diff|", "trajectory end position |diff|"} <= failed_names(
        report
    )


def test_a_runtime_that_skipped_the_state_reset_would_fail(
    dis_checkpoint, dis_export, dis_frames, monkeypatch
):
    class NoReset(VisualOdometer):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.reset_period = 0

    monkeypatch.setattr(parity_module, "VisualOdometer", NoReset)
    report = run(dis_checkpoint, dis_export, dis_frames)
    assert {"head h max |diff|", "head c max |diff|"} <= failed_names(report)


@pytest.mark.slow
def test_head_roll_runs_past_a_reset_longer_than_the_clip(
    dis_frames, tmp_path, tiny_dis_config, checkpoint_factory
):
    path = checkpoint_factory(tmp_path / "long.pt", tiny_dis_config, seed=0, chunk_frames=31)
    checkpoint = load_checkpoint(path)
    export_model(checkpoint.model, tmp_path, camera=0, state_reset_period=30)
    report = run(path, tmp_path, dis_frames)
    assert report.passed, report.table()
    assert (report.steps, report.head_steps) == (20, 30 + STEPS_AFTER_RESET)


@pytest.mark.slow
def test_non_finite_head_output_fails(dis_checkpoint, dis_export, dis_frames, tmp_path):
    # A NaN bias reaches the output (a NaN conv weight would not: Relu turns NaN into 0).
    nan = edited_copy(
        dis_export, tmp_path / "onnx", "head", lambda a: np.full_like(a, np.nan), "head.angles.bias"
    )
    report = run(dis_checkpoint, nan, dis_frames)
    assert failed_names(report) == {"head output finite"}
    assert any("non-finite" in note for note in report.notes)


def other_export(kind: str, dis_checkpoint: Path, dis_export: Path, tmp_path: Path, factory) -> Path:
    """An export that is whole and consistent, but of a different setup than ``dis_checkpoint``."""
    folder = tmp_path / "onnx"
    if kind == "camera":
        # The camera is recorded in the manifest only, so an edit there is a different, consistent setup.
        shutil.copytree(dis_export, folder)
        manifest = json.loads((folder / MANIFEST_FILE).read_text())
        manifest["camera"] = 2
        (folder / MANIFEST_FILE).write_text(json.dumps(manifest))
        return folder
    checkpoint = load_checkpoint(dis_checkpoint)
    model, period = checkpoint.model, checkpoint.state_reset_period
    if kind == "model config":
        model = load_checkpoint(
            factory(tmp_path / "other.pt", replace(checkpoint.model_config, hidden_size=8), seed=1)
        ).model
    else:
        period += 3
    folder.mkdir()
    export_model(model, folder, camera=checkpoint.camera, state_reset_period=period)
    return folder


@pytest.mark.parametrize("field", ["model config", "state reset period", "camera"])
def test_export_from_a_different_setup_is_a_contract_error(
    dis_checkpoint, dis_export, dis_frames, tmp_path, checkpoint_factory, field
):
    folder = other_export(field, dis_checkpoint, dis_export, tmp_path, checkpoint_factory)
    with pytest.raises(
        ContractError, match=f"the export's {field} is .* exported from a different checkpoint"
    ):
        run(dis_checkpoint, folder, dis_frames)


def test_a_manifest_edited_away_from_its_graphs_is_a_contract_error(
    dis_checkpoint, dis_export, dis_frames, tmp_path
):
    folder = tmp_path / "onnx"
    shutil.copytree(dis_export, folder)
    manifest = json.loads((folder / MANIFEST_FILE).read_text())
    manifest["state_reset_period"] = 7
    (folder / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(
        ContractError, match="graph metadata deepvo_state_reset_period is '4', the manifest says '7'"
    ):
        run(dis_checkpoint, folder, dis_frames)


@pytest.mark.slow
def test_raft_large_export_passes(kitti_clip, tmp_path, checkpoint_factory):
    config = ModelConfig(
        width=128, height=128, flow=FlowConfig(backend="raft_large", iters=1, weights="none"), hidden_size=16
    )
    path = checkpoint_factory(tmp_path / "large.pt", config, seed=0)
    checkpoint = load_checkpoint(path)
    (tmp_path / "onnx").mkdir()
    export_model(checkpoint.model, tmp_path / "onnx", camera=0, state_reset_period=4)
    frames = read_frames(kitti_clip, "00", camera=0, count=3, config=config)
    report = run(path, tmp_path / "onnx", frames)
    assert report.passed, report.table()


def test_figure_limits():
    assert Figure("x", "cpu", 1e-5, 1e-4, "m").passed
    assert not Figure("x", "cpu", 2e-4, 1e-4, "m").passed
    assert not Figure("x", "cpu", math.nan, 1e-4, "m").passed
    assert Figure("x", "cpu", math.inf, 1.0, "").to_dict()["value"] == "inf"
    assert FLOAT32.pose.limit(2.0) == pytest.approx(1e-4 + 2e-4)
    # 10 steps of 1e-4 along a 5 m path: 10 * 1e-4 * (1 + 5).
    assert trajectory_limit(10, 1e-4, 5.0) == pytest.approx(6e-3)


def test_read_frames_from_a_kitti_folder(kitti_clip, raft_frames, tiny_raft_config):
    frames = read_frames(kitti_clip, "00", camera=0, count=21, config=tiny_raft_config)
    assert len(frames) == 21
    np.testing.assert_array_equal(frames[5], raft_frames[5])
    with pytest.raises(InputError, match="parity needs 40 frames, the sequence has 21"):
        read_frames(kitti_clip, "00", camera=0, count=40, config=tiny_raft_config)


@pytest.mark.parametrize(
    ("available", "expected"),
    [
        (["CPUExecutionProvider"], ["cpu"]),
        (["CUDAExecutionProvider", "CPUExecutionProvider"], ["cpu", "cuda"]),
    ],
)
def test_parity_runs_on_cpu_and_on_cuda_where_onnxruntime_has_it(available, expected, monkeypatch):
    monkeypatch.setattr(parity_module.ort, "get_available_providers", lambda: available)
    assert parity_providers() == expected
