"""The exported folder: graphs onnx.checker accepts, external data listed and hashed, metadata, manifest, staging."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnxruntime as ort
import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")
onnx = pytest.importorskip("onnx", reason="needs the export extra: pip install 'deepvo[export]'")

from deepvo.export.exporter import EXPORTER, export_model  # noqa: E402
from deepvo.export.folder import EXTERNAL_DATA_THRESHOLD, staged_folder  # noqa: E402
from deepvo.export.graphs import graph_modules  # noqa: E402
from deepvo.export.limits import DEFAULT_OPSET, check_opset  # noqa: E402
from deepvo.runtime.errors import InputError  # noqa: E402
from deepvo.runtime.model.config import FlowConfig, ModelConfig  # noqa: E402
from deepvo.runtime.model.contract import (  # noqa: E402
    HEAD_INPUTS,
    MANIFEST_FILE,
    META_FORMAT,
    META_MODEL_CONFIG,
    META_ROLE,
    META_STATE_RESET,
    META_VERSION,
)
from deepvo.runtime.model.folder import load_manifest, sha256_file  # noqa: E402
from deepvo.training.checkpoint import load_checkpoint  # noqa: E402


def test_raft_export_has_its_split_flow_and_head_graphs_with_external_data(raft_export, tiny_raft_config):
    manifest = load_manifest(raft_export)
    assert manifest.model == tiny_raft_config and manifest.opset == DEFAULT_OPSET
    assert manifest.state_reset_period == 4 and manifest.camera == 0
    assert sorted(manifest.graphs) == ["encoder", "head", "update"] and manifest.split_flow
    for role, entry in manifest.graphs.items():
        assert sorted(entry.sha256) == [f"{role}.onnx", f"{role}.onnx.data"]
        for name, digest in entry.sha256.items():
            assert sha256_file(raft_export / name) == digest
            assert manifest.export["bytes"][name] == (raft_export / name).stat().st_size
        # The weights live in the data file, not the graph: no tensor above the threshold is inline.
        graph = onnx.load(str(raft_export / entry.file), load_external_data=False)
        inline = [t.name for t in graph.graph.initializer if len(t.raw_data) > EXTERNAL_DATA_THRESHOLD]
        assert inline == [] and (raft_export / f"{role}.onnx.data").stat().st_size > 0
        onnx.checker.check_model(str(raft_export / entry.file), full_check=True)
    assert manifest.export["exporter"] == EXPORTER
    assert set(manifest.export["seconds"]) == {"encoder", "update", "head"}
    assert {"torch", "torchvision", "onnx", "onnxruntime"} <= set(manifest.versions)
    assert manifest.versions["torch"] == torch.__version__


def test_only_the_folder_is_left_behind(raft_export):
    assert sorted(p.name for p in raft_export.iterdir()) == sorted(
        [f"{role}.onnx{ext}" for role in ("encoder", "update", "head") for ext in ("", ".data")]
        + [MANIFEST_FILE]
    )


def test_dis_export_has_no_flow_graph(dis_export, tiny_dis_config):
    manifest = load_manifest(dis_export)
    assert list(manifest.graphs) == ["head"] and manifest.model == tiny_dis_config
    assert sorted(p.name for p in dis_export.iterdir()) == ["head.onnx", "head.onnx.data", MANIFEST_FILE]


def test_each_graph_describes_itself(raft_export, tiny_raft_config):
    for role in ("encoder", "update", "head"):
        graph = onnx.load(str(raft_export / f"{role}.onnx"), load_external_data=False)
        props = {p.key: p.value for p in graph.metadata_props}
        assert props[META_FORMAT] == "deepvo-onnx" and props[META_VERSION] == "1"
        assert props[META_ROLE] == role and props[META_STATE_RESET] == "4"
        assert ModelConfig.from_dict(json.loads(props[META_MODEL_CONFIG])) == tiny_raft_config
        assert {o.version for o in graph.opset_import if o.domain in ("", "ai.onnx")} == {DEFAULT_OPSET}


@pytest.mark.slow
def test_an_unsplit_export_gives_the_split_exports_flow(raft_export, raft_checkpoint, raft_frames, tmp_path):
    from deepvo.runtime.model.session import VisualOdometer

    checkpoint = load_checkpoint(raft_checkpoint)
    whole = tmp_path / "whole"
    whole.mkdir()
    export_model(
        checkpoint.model, whole, camera=0, state_reset_period=checkpoint.state_reset_period, split_flow=False
    )
    assert sorted(load_manifest(whole).graphs) == ["flow", "head"]
    odometers = [VisualOdometer(model_dir=d, provider="cpu") for d in (whole, raft_export)]
    flows = []
    for odometer in odometers:
        odometer.prime(raft_frames[0])
        flows.append([odometer.step(frame)[1] for frame in raft_frames[1:4]])
    assert odometers[0].flow_session is not None and odometers[1].encoder_session is not None
    for whole_flow, split_flow in zip(*flows):
        assert float(np.abs(whole_flow).mean()) > 1e-3  # random weights still give a nonzero flow
        np.testing.assert_allclose(split_flow, whole_flow, atol=1e-4)


def test_head_graph_computes_the_head_step(raft_export, raft_checkpoint, tiny_raft_config):
    module = graph_modules(load_checkpoint(raft_checkpoint).model)["head"][0]
    rng = np.random.default_rng(3)
    flow = rng.normal(0, 5, (1, 2, tiny_raft_config.height, tiny_raft_config.width)).astype(np.float32)
    h, c = (rng.normal(0, 0.5, (2, 1, 16)).astype(np.float32) for _ in range(2))
    session = ort.InferenceSession(str(raft_export / "head.onnx"), providers=["CPUExecutionProvider"])
    got = session.run(None, dict(zip(HEAD_INPUTS, (flow, h, c))))
    with torch.no_grad():
        expected = module(*(torch.from_numpy(a) for a in (flow, h, c)))
    for a, b in zip(got, expected):
        np.testing.assert_allclose(a, b.numpy(), atol=1e-5, rtol=1e-4)


def test_other_opsets(dis_checkpoint, tmp_path):
    checkpoint = load_checkpoint(dis_checkpoint)
    export_model(checkpoint.model, tmp_path, camera=0, state_reset_period=4, opset=18)
    assert load_manifest(tmp_path).opset == 18
    graph = onnx.load(str(tmp_path / "head.onnx"), load_external_data=False)
    assert {o.version for o in graph.opset_import if o.domain in ("", "ai.onnx")} == {18}


@pytest.mark.parametrize("opset", [16, 21])
def test_opsets_out_of_range(opset):
    with pytest.raises(InputError, match=f"opset must be between 17 and 20, got {opset}"):
        check_opset(opset)


def test_staged_folder_replaces_an_earlier_export_only_at_the_end(raft_export, tmp_path):
    out = tmp_path / "onnx"
    shutil.copytree(raft_export, out)
    before = (out / MANIFEST_FILE).read_text()
    with staged_folder(out) as staging:
        assert staging.parent == out.parent and staging != out
        (staging / MANIFEST_FILE).write_text("{}")
        assert (out / MANIFEST_FILE).read_text() == before  # the old export stays until the swap
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST_FILE]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onnx"]  # no staging or old folder left


def test_a_failed_export_leaves_the_earlier_one_untouched(raft_export, tmp_path):
    out = tmp_path / "onnx"
    shutil.copytree(raft_export, out)
    with pytest.raises(RuntimeError, match="boom"), staged_folder(out) as staging:
        (staging / "head.onnx").write_bytes(b"half")
        raise RuntimeError("boom")
    assert load_manifest(out) == load_manifest(raft_export)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onnx"]


def test_a_failed_first_export_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError), staged_folder(tmp_path / "new" / "onnx") as staging:
        (staging / MANIFEST_FILE).write_text("{}")
        raise RuntimeError("boom")
    assert list((tmp_path / "new").iterdir()) == []


def test_staged_folder_gets_ordinary_permissions(tmp_path):
    with staged_folder(tmp_path / "onnx"):
        pass
    (tmp_path / "plain").mkdir()
    assert (tmp_path / "onnx").stat().st_mode == (tmp_path / "plain").stat().st_mode


def test_refuses_to_replace_a_folder_that_is_not_an_export(tmp_path):
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="exists and is not a deepvo export"), staged_folder(tmp_path):
        pass
    assert (tmp_path / "notes.txt").read_text() == "keep me"


def test_unwritable_out(tmp_path):
    (tmp_path / "file").write_text("")
    with (
        pytest.raises(InputError, match="cannot write an export at"),
        staged_folder(tmp_path / "file" / "onnx"),
    ):
        pass


def test_manifest_records_the_training_camera_at_model_resolution(kitti_clip, dis_checkpoint, tmp_path):
    from deepvo.export.exporter import training_intrinsics
    from deepvo.runtime.camera.intrinsics import CameraIntrinsics
    from deepvo.runtime.model.contract import fallback_intrinsics

    config = ModelConfig(width=192, height=64, flow=FlowConfig(backend="dis"))
    # The clip's frames are 384x128 with K = [700 0 192; 0 700 64]: halved at 192x64.
    camera = training_intrinsics(data=kitti_clip, sequences=("00",), camera=0, config=config)
    assert camera == CameraIntrinsics(350.0, 350.0, 96.0, 32.0, 192, 64)
    missing = training_intrinsics(data=tmp_path / "gone", sequences=("00",), camera=0, config=config)
    assert missing == fallback_intrinsics(config)
    checkpoint = load_checkpoint(dis_checkpoint)
    out = tmp_path / "export"
    out.mkdir()
    trained = CameraIntrinsics(
        300.0, 310.0, 96.0, 32.0, checkpoint.model_config.width, checkpoint.model_config.height
    )
    export_model(checkpoint.model, out, camera=0, state_reset_period=0, intrinsics=trained)
    assert load_manifest(out).training_camera == trained
