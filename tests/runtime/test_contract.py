"""The model contract: manifest round trip and every way load_manifest rejects a model folder."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from deepvo.runtime.errors import ContractError, InputError
from deepvo.runtime.model.config import FlowConfig, ModelConfig
from deepvo.runtime.model.contract import (
    ENCODER_GRAPH_FILE,
    FLOW_GRAPH_FILE,
    HEAD_GRAPH_FILE,
    MANIFEST_FILE,
    UPDATE_GRAPH_FILE,
    flow_io_shapes,
    graph_metadata,
    head_io_shapes,
    io_shapes,
)
from deepvo.runtime.model.folder import load_manifest, sha256_file
from deepvo.runtime.model.manifest import GraphEntry, Manifest

RAFT = ModelConfig(width=384, height=128, flow=FlowConfig(backend="raft_small", iters=2), hidden_size=16)
DIS = ModelConfig(width=192, height=64, flow=FlowConfig(backend="dis", dis_preset="fast"), hidden_size=16)


PERIOD = 10


def stand_in_graph(path: Path, role: str, config: ModelConfig, *, metadata: dict | None = None) -> None:
    """A small ONNX file like an export's: one weight in ``NAME.data`` and the deepvo metadata.

    load_manifest reads a graph's external-data locations and metadata, not its computation, so
    the graph need not compute the real thing (onnxruntime's own checks are the session's job).
    """
    onnx = pytest.importorskip(
        "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
    )
    from onnx import TensorProto, helper, numpy_helper

    weight = numpy_helper.from_array(np.arange(64, dtype=np.float32).reshape(8, 8), "weight")
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "weight"], ["y"])],
        role,
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [8, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [8, 8])],
        [weight],
    )
    model = helper.make_model(graph)
    helper.set_model_props(model, graph_metadata(role, config, PERIOD) if metadata is None else metadata)
    onnx.save_model(
        model, str(path), save_as_external_data=True, location=f"{path.name}.data", size_threshold=0
    )


def write_folder(folder: Path, config: ModelConfig, *, split: bool = False) -> Manifest:
    """A model folder with stand-in graphs (see :func:`stand_in_graph`) and its manifest.

    A RAFT model gets the one flow graph, or with ``split`` the encoder and update graphs.
    """
    folder.mkdir(parents=True, exist_ok=True)
    roles = {"head": HEAD_GRAPH_FILE}
    if config.flow.is_raft:
        roles |= (
            {"encoder": ENCODER_GRAPH_FILE, "update": UPDATE_GRAPH_FILE}
            if split
            else {"flow": FLOW_GRAPH_FILE}
        )
    graphs = {}
    for role, file in roles.items():
        stand_in_graph(folder / file, role, config)
        inputs, outputs = io_shapes(role, config)
        digests = {name: sha256_file(folder / name) for name in (file, f"{file}.data")}
        graphs[role] = GraphEntry(file=file, sha256=digests, inputs=inputs, outputs=outputs)
    manifest = Manifest(
        model=config,
        camera=0,
        state_reset_period=PERIOD,
        graphs=graphs,
        opset=17,
        versions={"onnx": "1.16"},
        export={"exporter": "test", "bytes": {HEAD_GRAPH_FILE: 10}},
    )
    (folder / MANIFEST_FILE).write_text(json.dumps(manifest.to_dict()))
    return manifest


def edit_manifest(folder: Path, edit) -> None:
    path = folder / MANIFEST_FILE
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_io_shapes_follow_the_config():
    assert flow_io_shapes(RAFT) == (
        {"image1": [1, 3, 128, 384], "image2": [1, 3, 128, 384]},
        {"flow": [1, 2, 128, 384]},
    )
    # raft_small's encoders: 128 feature and 96 + 64 context channels at 1/8 of 384x128.
    assert io_shapes("encoder", RAFT) == (
        {"image": [1, 3, 128, 384]},
        {"features": [1, 128, 16, 48], "context": [1, 160, 16, 48]},
    )
    assert io_shapes("update", RAFT) == (
        {"features1": [1, 128, 16, 48], "features2": [1, 128, 16, 48], "context1": [1, 160, 16, 48]},
        {"flow": [1, 2, 128, 384]},
    )
    large = replace(RAFT, flow=FlowConfig(backend="raft_large", iters=2))
    assert io_shapes("encoder", large)[1] == {"features": [1, 256, 16, 48], "context": [1, 256, 16, 48]}
    inputs, outputs = head_io_shapes(RAFT)
    assert inputs == {"flow": [1, 2, 128, 384], "h": [2, 1, 16], "c": [2, 1, 16]}
    assert outputs == {"angles": [1, 3], "translations": [1, 3], "h_out": [2, 1, 16], "c_out": [2, 1, 16]}


def test_sha256_file_matches_the_standard_test_vector(tmp_path):
    (tmp_path / "abc").write_bytes(b"abc")
    assert sha256_file(tmp_path / "abc") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


@pytest.mark.parametrize(
    ("config", "split"), [(RAFT, False), (RAFT, True), (DIS, False)], ids=["raft", "raft-split", "dis"]
)
def test_written_folder_loads_back_equal(tmp_path, config, split):
    written = write_folder(tmp_path / "model", config, split=split)
    loaded = load_manifest(tmp_path / "model")
    assert loaded == written
    assert loaded.has_flow_graph == config.flow.is_raft
    assert loaded.split_flow == split
    assert json.loads(json.dumps(loaded.to_dict())) == written.to_dict()


def test_missing_folder_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_manifest(tmp_path / "nowhere")


def test_folder_without_manifest(tmp_path):
    with pytest.raises(ContractError, match="no manifest.json"):
        load_manifest(tmp_path)


@pytest.mark.parametrize("text", ["{not json", "[1, 2]"], ids=["corrupt", "not-an-object"])
def test_unreadable_manifest(tmp_path, text):
    (tmp_path / MANIFEST_FILE).write_text(text)
    with pytest.raises(ContractError, match="unreadable manifest|expected a JSON object"):
        load_manifest(tmp_path)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(format="other"), "expected format 'deepvo-onnx', got 'other'"),
        (lambda d: d.update(format_version=2), "expected manifest version 1, got 2"),
        (lambda d: d.pop("opset"), "missing manifest fields opset"),
        (lambda d: d["graphs"]["head"].pop("sha256"), "malformed graph entry"),
        (lambda d: d["graphs"].pop("head"), "expected a 'head' graph"),
        (lambda d: d["model"].update(colour="red"), "does not match ModelConfig"),
    ],
    ids=["format", "version", "missing-field", "malformed-entry", "no-head", "foreign-model-key"],
)
def test_malformed_manifests(tmp_path, edit, message):
    write_folder(tmp_path, RAFT)
    edit_manifest(tmp_path, edit)
    with pytest.raises(ContractError, match=message):
        load_manifest(tmp_path)


def test_raft_model_without_its_flow_graph(tmp_path):
    write_folder(tmp_path, RAFT)
    edit_manifest(tmp_path, lambda d: d["graphs"].pop("flow"))
    with pytest.raises(
        ContractError,
        match="raft_small expects the flow graphs flow or encoder \\+ update beside the head, got graphs \\['head'\\]",
    ):
        load_manifest(tmp_path)


@pytest.mark.parametrize(
    ("drop", "add"),
    [(["update"], []), (["encoder"], []), ([], ["flow"])],
    ids=["no-update", "no-encoder", "both-forms"],
)
def test_split_raft_needs_exactly_one_form_of_its_flow(tmp_path, drop, add):
    write_folder(tmp_path / "whole", RAFT)
    write_folder(tmp_path / "split", RAFT, split=True)
    whole = json.loads((tmp_path / "whole" / MANIFEST_FILE).read_text())["graphs"]

    def edit(data):
        for role in drop:
            data["graphs"].pop(role)
        for role in add:
            data["graphs"][role] = whole[role]

    edit_manifest(tmp_path / "split", edit)
    with pytest.raises(ContractError, match="raft_small expects the flow graphs flow or encoder \\+ update"):
        load_manifest(tmp_path / "split")


def test_split_graph_io_must_match_the_backends_encoders(tmp_path):
    write_folder(tmp_path, RAFT, split=True)
    # raft_large's 256 feature channels in a raft_small model: a graph from another backend.
    edit_manifest(tmp_path, lambda d: d["graphs"]["update"]["inputs"]["features1"].__setitem__(1, 256))
    with pytest.raises(ContractError, match="update graph I/O .* does not match the model config"):
        load_manifest(tmp_path)


def test_dis_model_with_a_flow_graph(tmp_path):
    write_folder(tmp_path / "raft", RAFT)
    write_folder(tmp_path / "dis", DIS)

    def add_flow(data):
        data["graphs"]["flow"] = json.loads((tmp_path / "raft" / MANIFEST_FILE).read_text())["graphs"]["flow"]

    edit_manifest(tmp_path / "dis", add_flow)
    with pytest.raises(ContractError, match="dis expects no flow graph \\(the runtime runs OpenCV\\)"):
        load_manifest(tmp_path / "dis")


def test_io_shapes_that_do_not_match_the_config(tmp_path):
    write_folder(tmp_path, RAFT)
    edit_manifest(tmp_path, lambda d: d["graphs"]["head"]["inputs"]["h"].__setitem__(2, 1000))
    with pytest.raises(ContractError, match="head graph I/O .* does not match the model config"):
        load_manifest(tmp_path)


def test_missing_graph_file(tmp_path):
    write_folder(tmp_path, RAFT)
    (tmp_path / f"{HEAD_GRAPH_FILE}.data").unlink()
    with pytest.raises(ContractError, match="head graph file head.onnx.data is missing"):
        load_manifest(tmp_path)


def test_graph_file_without_a_hash(tmp_path):
    write_folder(tmp_path, RAFT)
    edit_manifest(tmp_path, lambda d: d["graphs"]["flow"]["sha256"].pop(FLOW_GRAPH_FILE))
    with pytest.raises(ContractError, match="flow graph file flow.onnx has no sha256"):
        load_manifest(tmp_path)


def test_modified_graph_file_fails_its_hash_unless_unchecked(tmp_path):
    written = write_folder(tmp_path, RAFT)
    data = tmp_path / f"{FLOW_GRAPH_FILE}.data"
    data.write_bytes(bytes(len(data.read_bytes())))  # the weights zeroed
    with pytest.raises(ContractError, match="flow.onnx.data does not match its sha256"):
        load_manifest(tmp_path)
    assert load_manifest(tmp_path, verify_hashes=False) == written


INT8_HEAD = {
    "head": {"method": "test", "calibration": {"source": "synthetic drive", "flow_fields": 24}, "gate": {}}
}


def test_older_manifests_without_precision_are_float32(tmp_path):
    write_folder(tmp_path, RAFT)
    edit_manifest(tmp_path, lambda d: [d.pop("precision"), d.pop("quantization")])
    manifest = load_manifest(tmp_path)
    assert manifest.precision_of("flow") == manifest.precision_of("head") == "fp32"
    assert manifest.to_dict()["precision"] == {"flow": "fp32", "head": "fp32"}


def int8_head_folder(folder: Path, *, graph_precision: str = "int8") -> None:
    """A DIS folder whose manifest says int8 head, its head graph's metadata ``graph_precision``."""
    write_folder(folder, DIS)
    stand_in_graph(
        folder / HEAD_GRAPH_FILE,
        "head",
        DIS,
        metadata=graph_metadata("head", DIS, PERIOD, precision=graph_precision),
    )

    def edit(data):
        data.update(precision={"head": "int8"}, quantization=INT8_HEAD)
        entry = data["graphs"]["head"]
        entry["sha256"] = {name: sha256_file(folder / name) for name in entry["sha256"]}

    edit_manifest(folder, edit)


def test_an_int8_head_with_its_calibration_loads(tmp_path):
    int8_head_folder(tmp_path)
    manifest = load_manifest(tmp_path)
    assert manifest.precision_of("head") == "int8"
    assert manifest.quantization["head"]["calibration"]["flow_fields"] == 24


def test_graph_precision_must_match_the_manifest(tmp_path):
    int8_head_folder(tmp_path, graph_precision="fp32")
    with pytest.raises(
        ContractError, match="graph metadata deepvo_precision is 'fp32', the manifest says 'int8'"
    ):
        load_manifest(tmp_path)


@pytest.mark.parametrize(
    ("precision", "quantization", "message"),
    [
        ({"head": "int4"}, None, "head graph precision must be one of fp32, int8, got 'int4'"),
        ({"flow": "fp32"}, None, "expected precision {role: precision} for graphs \\['head'\\]"),
        ({"head": "int8"}, None, "int8 head graph needs quantization.head.calibration"),
        (
            {"head": "int8"},
            {"head": {"calibration": {"source": "x", "flow_fields": 0}}},
            "positive flow_fields",
        ),
        ({"head": "int8"}, {"head": {"calibration": {"source": "", "flow_fields": 3}}}, "with a source"),
        ({"head": "int8"}, [], "expected quantization to be an object or null, got list"),
    ],
    ids=["unknown-precision", "foreign-role", "no-calibration", "no-fields", "no-source", "not-an-object"],
)
def test_malformed_precision(tmp_path, precision, quantization, message):
    write_folder(tmp_path, DIS)
    edit_manifest(tmp_path, lambda d: d.update(precision=precision, quantization=quantization))
    with pytest.raises(ContractError, match=message):
        load_manifest(tmp_path)


GATED_INT8_HEAD = {
    "head": {
        "method": "test",
        "calibration": {"source": "synthetic drive", "flow_fields": 24},
        "gate": {"passed": True, "figures": []},
    }
}


def int8_alternative_folder(folder: Path, *, graph_precision: str = "int8") -> None:
    """A DIS folder with its float32 head and an int8 head beside it, that graph's metadata ``graph_precision``."""
    write_folder(folder, DIS)
    stand_in_graph(
        folder / "head_int8.onnx",
        "head",
        DIS,
        metadata=graph_metadata("head", DIS, PERIOD, precision=graph_precision),
    )
    inputs, outputs = head_io_shapes(DIS)
    entry = {
        "file": "head_int8.onnx",
        "sha256": {name: sha256_file(folder / name) for name in ("head_int8.onnx", "head_int8.onnx.data")},
        "inputs": inputs,
        "outputs": outputs,
    }
    edit_manifest(
        folder, lambda d: d.update(alternatives={"head": {"int8": entry}}, quantization=GATED_INT8_HEAD)
    )


def test_an_int8_head_beside_the_float32_one_loads_and_round_trips(tmp_path):
    int8_alternative_folder(tmp_path)
    manifest = load_manifest(tmp_path)
    assert manifest.precisions_of("head") == ("fp32", "int8")
    assert manifest.graph("head").file == HEAD_GRAPH_FILE
    assert manifest.graph("head", "int8").file == "head_int8.onnx"
    assert Manifest.from_dict(json.loads(json.dumps(manifest.to_dict()))) == manifest


def test_asking_for_a_precision_the_folder_lacks_says_what_it_has(tmp_path):
    manifest = write_folder(tmp_path, DIS)
    assert manifest.precisions_of("head") == ("fp32",)
    with pytest.raises(InputError, match="head graph in fp32 only, not int8"):
        manifest.graph("head", "int8")


def test_an_alternative_graph_is_checked_like_a_main_one(tmp_path):
    int8_alternative_folder(tmp_path, graph_precision="fp32")
    with pytest.raises(ContractError, match="deepvo_precision is 'fp32', the manifest says 'int8'"):
        load_manifest(tmp_path)
    int8_alternative_folder(tmp_path)
    (tmp_path / "head_int8.onnx.data").write_bytes(b"changed")
    with pytest.raises(ContractError, match="head_int8.onnx.data does not match its sha256"):
        load_manifest(tmp_path)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(alternatives=[]), "alternatives must be an object"),
        (
            lambda d: d["alternatives"].update(flow=d["alternatives"]["head"]),
            "alternatives for 'flow', which is not",
        ),
        (
            lambda d: d["alternatives"]["head"].update(fp32=d["alternatives"]["head"]["int8"]),
            "other than the main",
        ),
        (lambda d: d["alternatives"]["head"].update(int4=d["alternatives"]["head"]["int8"]), "got 'int4'"),
        (
            lambda d: d["alternatives"]["head"]["int8"].update(file=HEAD_GRAPH_FILE),
            "names the main graph's file",
        ),
        (lambda d: d["alternatives"]["head"]["int8"].pop("sha256"), "malformed graph entry"),
        (
            lambda d: d["quantization"]["head"].pop("calibration"),
            "int8 head alternative needs quantization.head.calib",
        ),
        (lambda d: d["quantization"]["head"]["gate"].update(passed=False), "gate with passed: true"),
        (lambda d: d["quantization"]["head"]["gate"].update(passed="yes"), "gate with passed: true"),
        (lambda d: d.update(quantization=None), "needs quantization.head.calibration"),
    ],
    ids=[
        "not-an-object",
        "foreign-role",
        "main-precision",
        "unknown-precision",
        "main-file",
        "no-hashes",
        "no-calibration",
        "gate-failed",
        "gate-not-bool",
        "no-quantization",
    ],
)
def test_malformed_alternatives(tmp_path, edit, message):
    int8_alternative_folder(tmp_path)
    edit_manifest(tmp_path, edit)
    with pytest.raises(ContractError, match=message):
        load_manifest(tmp_path)


def test_training_camera_is_recorded_and_older_manifests_fall_back(tmp_path):
    from deepvo.runtime.camera.intrinsics import KITTI_INTRINSICS, CameraIntrinsics

    written = write_folder(tmp_path, DIS)
    camera = CameraIntrinsics(200.0, 210.0, 96.0, 32.0, DIS.width, DIS.height)
    (tmp_path / MANIFEST_FILE).write_text(json.dumps(replace(written, intrinsics=camera).to_dict()))
    assert load_manifest(tmp_path).training_camera == camera
    # A manifest from before the field: KITTI's camera 0 at the model's size.
    edit_manifest(tmp_path, lambda data: data.pop("intrinsics"))
    assert load_manifest(tmp_path).training_camera == KITTI_INTRINSICS.scaled(
        width=DIS.width, height=DIS.height
    )


@pytest.mark.parametrize(
    "intrinsics, message",
    [
        (
            {"fx": 200.0, "fy": 210.0, "cx": 96.0, "cy": 32.0, "width": 640, "height": 192},
            "expected the model's",
        ),
        ({"fx": -1.0, "fy": 210.0, "cx": 96.0, "cy": 32.0, "width": 192, "height": 64}, "focal length"),
        ({"fx": 200.0}, "bad intrinsics"),
    ],
)
def test_bad_training_camera_is_a_contract_error(tmp_path, intrinsics, message):
    write_folder(tmp_path, DIS)
    edit_manifest(tmp_path, lambda data: data.update(intrinsics=intrinsics))
    with pytest.raises(ContractError, match=message):
        load_manifest(tmp_path)
