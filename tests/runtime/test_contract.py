"""The model contract: manifest round trip and every way load_manifest rejects a model folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deepvo.runtime.core.config import FlowConfig, ModelConfig
from deepvo.runtime.core.contract import (
    FLOW_GRAPH_FILE,
    HEAD_GRAPH_FILE,
    MANIFEST_FILE,
    Manifest,
    flow_io_shapes,
    head_io_shapes,
    load_manifest,
    sha256_file,
)
from deepvo.runtime.core.errors import ContractError, InputError

RAFT = ModelConfig(width=384, height=128, flow=FlowConfig(backend="raft_small", iters=2), hidden_size=16)
DIS = ModelConfig(width=192, height=64, flow=FlowConfig(backend="dis", dis_preset="fast"), hidden_size=16)


@pytest.fixture
def write_folder(model_folder_writer):
    """``write_folder(folder, config) -> Manifest``: graph files of stand-in bytes (hashes are checked, not graphs)."""

    def write(folder: Path, config: ModelConfig) -> Manifest:
        roles = {"head": HEAD_GRAPH_FILE} | ({"flow": FLOW_GRAPH_FILE} if config.flow.is_raft else {})
        files = {
            role: {file: f"{role} graph".encode(), f"{file}.data": f"{role} weights".encode()}
            for role, file in roles.items()
        }
        return model_folder_writer(
            folder,
            config=config,
            files=files,
            state_reset_period=10,
            versions={"onnx": "1.16"},
            export={"exporter": "test", "bytes": {HEAD_GRAPH_FILE: 10}},
        )

    return write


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
    inputs, outputs = head_io_shapes(RAFT)
    assert inputs == {"flow": [1, 2, 128, 384], "h": [2, 1, 16], "c": [2, 1, 16]}
    assert outputs == {"angles": [1, 3], "translations": [1, 3], "h_out": [2, 1, 16], "c_out": [2, 1, 16]}


def test_sha256_file_matches_the_standard_test_vector(tmp_path):
    (tmp_path / "abc").write_bytes(b"abc")
    assert sha256_file(tmp_path / "abc") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


@pytest.mark.parametrize("config", [RAFT, DIS], ids=["raft", "dis"])
def test_written_folder_loads_back_equal(write_folder, tmp_path, config):
    written = write_folder(tmp_path / "model", config)
    loaded = load_manifest(tmp_path / "model")
    assert loaded == written
    assert loaded.has_flow_graph == config.flow.is_raft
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
def test_malformed_manifests(write_folder, tmp_path, edit, message):
    write_folder(tmp_path, RAFT)
    edit_manifest(tmp_path, edit)
    with pytest.raises(ContractError, match=message):
        load_manifest(tmp_path)


def test_raft_model_without_its_flow_graph(write_folder, tmp_path):
    write_folder(tmp_path, RAFT)
    edit_manifest(tmp_path, lambda d: d["graphs"].pop("flow"))
    with pytest.raises(ContractError, match="raft_small expects a flow graph, got graphs \\['head'\\]"):
        load_manifest(tmp_path)


def test_dis_model_with_a_flow_graph(write_folder, tmp_path):
    write_folder(tmp_path / "raft", RAFT)
    write_folder(tmp_path / "dis", DIS)

    def add_flow(data):
        data["graphs"]["flow"] = json.loads((tmp_path / "raft" / MANIFEST_FILE).read_text())["graphs"]["flow"]

    edit_manifest(tmp_path / "dis", add_flow)
    with pytest.raises(ContractError, match="dis expects no flow graph"):
        load_manifest(tmp_path / "dis")


def test_io_shapes_that_do_not_match_the_config(write_folder, tmp_path):
    write_folder(tmp_path, RAFT)
    edit_manifest(tmp_path, lambda d: d["graphs"]["head"]["inputs"]["h"].__setitem__(2, 1000))
    with pytest.raises(ContractError, match="head graph I/O .* does not match the model config"):
        load_manifest(tmp_path)


def test_missing_graph_file(write_folder, tmp_path):
    write_folder(tmp_path, RAFT)
    (tmp_path / f"{HEAD_GRAPH_FILE}.data").unlink()
    with pytest.raises(ContractError, match="head graph file head.onnx.data is missing"):
        load_manifest(tmp_path)


def test_graph_file_without_a_hash(write_folder, tmp_path):
    write_folder(tmp_path, RAFT)
    edit_manifest(tmp_path, lambda d: d["graphs"]["flow"]["sha256"].pop(FLOW_GRAPH_FILE))
    with pytest.raises(ContractError, match="flow graph file flow.onnx has no sha256"):
        load_manifest(tmp_path)


def test_modified_graph_file_fails_its_hash_unless_unchecked(write_folder, tmp_path):
    written = write_folder(tmp_path, RAFT)
    (tmp_path / FLOW_GRAPH_FILE).write_bytes(b"flow graph, edited")
    with pytest.raises(ContractError, match="flow.onnx does not match its sha256"):
        load_manifest(tmp_path)
    assert load_manifest(tmp_path, verify_hashes=False) == written
