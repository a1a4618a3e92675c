"""Hostile model folders: malformed manifests, unhashed external weights, graphs that are not ONNX.

Each case states the edit to the model and the fragment of the one-line ``vo-run: error: ...`` expected,
with nothing written.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deepvo.runtime.model.contract import HEAD_GRAPH_FILE, MANIFEST_FILE
from deepvo.runtime.model.folder import sha256_file

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)


# ---------------------------------------------------------------- vo-run: malformed models


def edit_manifest(model: Path, edit) -> None:
    data = json.loads((model / MANIFEST_FILE).read_text())
    edit(data)
    (model / MANIFEST_FILE).write_text(json.dumps(data))


MANIFEST_EDITS = {
    "camera abc": (lambda d: d.update(camera="abc"), "camera must be an integer from 0 to 3, got str"),
    "camera 7": (lambda d: d.update(camera=7), "camera must be an integer from 0 to 3, got 7"),
    "period four": (
        lambda d: d.update(state_reset_period="four"),
        "state_reset_period must be an integer >= 0, got str",
    ),
    "period -1": (
        lambda d: d.update(state_reset_period=-1),
        "state_reset_period must be an integer >= 0, got -1",
    ),
    "opset null": (lambda d: d.update(opset=None), "opset must be an integer from 17 to 20, got NoneType"),
    "graphs list": (lambda d: d.update(graphs=[]), "graphs must be an object"),
    "hidden float": (lambda d: d["model"].update(hidden_size=4.0), "hidden_size must be int, got float"),
    "dropout text": (lambda d: d["model"].update(dropout="half"), "dropout must be float, got str"),
    "backend number": (lambda d: d["model"]["flow"].update(backend=3), "backend must be str, got int"),
    "model list": (lambda d: d.update(model=[1]), "model must be an object"),
    "absolute key": (
        lambda d: d["graphs"]["head"]["sha256"].update({"/etc/hostname": "0" * 64}),
        "must be a relative path inside the model folder",
    ),
    "dotdot key": (
        lambda d: d["graphs"]["head"]["sha256"].update({"../manifest.json": "0" * 64}),
        "must be a relative path inside the model folder",
    ),
    "bad digest": (
        lambda d: d["graphs"]["head"]["sha256"].update({HEAD_GRAPH_FILE: "abc"}),
        "must be 64 lowercase hex digits",
    ),
    "unknown role": (
        lambda d: d["graphs"].update(depth=d["graphs"]["head"]),
        "graph 'depth' is not one of flow, encoder, update, head",
    ),
    "preprocessing": (
        lambda d: d["preprocessing"].update(color="BGR"),
        "is not the one this runtime implements",
    ),
    "period differs from the graph": (
        lambda d: d.update(state_reset_period=5),
        "graph metadata deepvo_state_reset_period is '0', the manifest says '5'",
    ),
    "config differs from the graph": (
        lambda d: d["model"]["flow"].update(dis_preset="medium"),
        "the graph was exported for dis",
    ),
}


@pytest.mark.parametrize("case", list(MANIFEST_EDITS))
def test_malformed_manifests_are_one_contract_line(
    work, case, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    edit, fragment = MANIFEST_EDITS[case]
    edit_manifest(work / "model", edit)
    before = snapshot(work)
    result = vo_run(work / "frames", "--model", work / "model", "--out", work / "o")
    assert_one_line_error(result, "vo-run", fragment)
    assert_only_changed(before, work)


def test_external_weights_cannot_escape_the_hash(
    work, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    """Deleting the .data entry from sha256 used to skip hashing the weights."""
    import onnx
    from onnx import numpy_helper

    model = work / "model"
    graph = onnx.load(str(model / HEAD_GRAPH_FILE))
    for tensor in graph.graph.initializer:  # raw_data tensors, which onnx can move to an external file
        tensor.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(tensor), tensor.name))
    onnx.save_model(
        graph,
        str(model / HEAD_GRAPH_FILE),
        save_as_external_data=True,
        location="head.onnx.data",
        size_threshold=0,
    )
    assert (model / "head.onnx.data").stat().st_size > 0

    def rehash(data):
        data["graphs"]["head"]["sha256"] = {HEAD_GRAPH_FILE: sha256_file(model / HEAD_GRAPH_FILE)}

    edit_manifest(model, rehash)
    before = snapshot(work)
    result = vo_run(work / "frames", "--model", model, "--out", work / "o")
    assert_one_line_error(result, "vo-run", "reads external data from head.onnx.data, which has no sha256")
    assert_only_changed(before, work)
    # Listed and hashed, the same model runs; tampered weights then fail their hash.
    edit_manifest(
        model,
        lambda d: d["graphs"]["head"]["sha256"].update(
            {"head.onnx.data": sha256_file(model / "head.onnx.data")}
        ),
    )
    assert vo_run(work / "frames", "--model", model, "--out", work / "o").exit_code == 0
    data = bytearray((model / "head.onnx.data").read_bytes())
    data[0] ^= 0xFF
    (model / "head.onnx.data").write_bytes(bytes(data))
    assert_one_line_error(
        vo_run(work / "frames", "--model", model, "--out", work / "o"), "vo-run", "does not match its sha256"
    )


def test_a_graph_file_that_is_not_onnx_is_one_line(work, assert_one_line_error, vo_run):
    (work / "model" / HEAD_GRAPH_FILE).write_bytes(b"\xff" * 64)
    edit_manifest(
        work / "model",
        lambda d: d["graphs"]["head"]["sha256"].update(
            {HEAD_GRAPH_FILE: sha256_file(work / "model" / HEAD_GRAPH_FILE)}
        ),
    )
    assert_one_line_error(
        vo_run(work / "frames", "--model", work / "model"), "vo-run", "not an ONNX model file"
    )
