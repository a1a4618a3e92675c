"""vo-export --int8: the head graph's convolutions in int8, calibrated on real flow fields, with its own accuracy gate.

The head's cost is its convolutions (bench/dis_fps.py profile: about 95 % of the float32 head's
kernel time at 640x192, hidden 128). They have int8 kernels in onnxruntime that use AVX-512 VNNI
and AMX where the CPU has them:

* convolutions 2 to 5: static QDQ, weights signed 8-bit per output channel, activations unsigned
  8-bit per tensor with MinMax ranges from the calibration flows. Conv 1 stays float32: its
  input is the flow itself (pixels, signed, long-tailed), which 8 bits represent badly, and it is
  a small share of the work. ``quantize_dynamic`` on convolutions (ConvInteger) measured slower
  than float32 (0.38x), so they are never quantised dynamically.
* the LSTM and the two hidden -> 3 output layers stay float32. Dynamic int8 on the LSTM (the first
  recipe tried) made the trained shipped model's heading drift from the float32 model's by about
  4e-4 rad every step, systematically (8 % of the path over a 500-step held-out drive, the gate's
  rotation-drift figure 10x over its limit), for about 15 % of the head's time; with the LSTM in
  float32 the drift was 8e-6 rad per step.

int8 cannot meet the float32 parity tolerances (the outputs move by a few per cent of their
magnitude), so the int8 graph has its own gate, on the trajectory it produces (``parity.INT8_GATE``).

``python -m deepvo.export.quantize MODEL --data DIR --sequence XX`` adds the int8 head to a float32
model folder beside its float32 one (the manifest's ``alternatives``), for the runtime to choose
per CPU; the gate then compares it with the folder's own float32 graph, whose parity with PyTorch
the manifest records:

    python -m deepvo.export.quantize models/pretrained/deepvo-dis-384x128 --data DATA --sequence v04
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import onnx
import typer
from onnx import numpy_helper
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import ContractError, InputError
from deepvo.runtime.model.contract import GRAPH_FILES, HEAD_INPUTS, META_PRECISION
from deepvo.runtime.model.folder import load_manifest
from deepvo.runtime.model.manifest import GraphEntry, Manifest
from deepvo.runtime.model.session import VisualOdometer

from .folder import save_graph, write_manifest
from .fp16 import float16_weights
from .limits import DEFAULT_CALIBRATION_PAIRS, CheckOptions
from .parity import INT8_GATE, Int8Gate, ParityError, ParityReport, int8_gate_figures, read_frames, roll

METHOD = (
    "static QDQ on conv 2-5 (per-channel s8 weights, u8 activations, MinMax calibration; conv 1, the LSTM "
    "and the output layers fp32) (onnxruntime.quantization)"
)


# The int8 head beside a float32 one in the same folder.
INT8_HEAD_FILE = "head_int8.onnx"


class FlowCalibration(CalibrationDataReader):
    """Head inputs for onnxruntime's calibrator: each (2, H, W) flow with a zero LSTM state.

    The static quantiser only quantises the convolutions, whose ranges depend on the flow alone.
    """

    def __init__(self, flows: list[np.ndarray], *, state_shape: tuple[int, int, int]) -> None:
        self.flows = flows
        self.state = np.zeros(state_shape, np.float32)
        self._feeds: Iterator[dict[str, np.ndarray]] | None = None

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self._feeds is None:
            self._feeds = (
                dict(zip(HEAD_INPUTS, (flow[None].astype(np.float32), self.state, self.state)))
                for flow in self.flows
            )
        return next(self._feeds, None)

    def rewind(self) -> None:
        self._feeds = None


@contextmanager
def _quiet_quantizer() -> Iterator[None]:
    """onnxruntime.quantization logs advice to the root logger on every call (pre-processing, "already
    quantized?" for the second pass); the export prints its own summary instead."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)


def _quantize_convs(fp32, out, flows, *, state_shape: tuple[int, int, int], first_conv: str) -> None:
    """Static QDQ int8 of the head's convolutions 2-5 (and their ReLUs), calibrated on ``flows``; conv 1 stays float32."""
    quantize_static(
        fp32,
        out,
        FlowCalibration(flows, state_shape=state_shape),
        quant_format=QuantFormat.QDQ,
        op_types_to_quantize=["Conv", "Relu"],
        nodes_to_exclude=[first_conv],
        per_channel=True,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        calibrate_method=CalibrationMethod.MinMax,
        use_external_data_format=True,
    )


def conv_nodes(graph: onnx.ModelProto) -> list[str]:
    """Names of the graph's Conv nodes in order; the first reads the flow input."""
    return [node.name for node in graph.graph.node if node.op_type == "Conv"]


def _quantization_info(
    graph: onnx.ModelProto, *, first_conv: str, source: str, flows: list[np.ndarray]
) -> dict[str, Any]:
    """The manifest's record of how ``graph`` was quantised and on what."""
    return {
        "method": METHOD,
        "float32_conv_nodes": [first_conv],
        "ops": sorted({node.op_type for node in graph.graph.node}),
        "calibration": {"source": source, "flow_fields": len(flows)},
    }


def quantize_head(
    folder: Path, *, config, flows: list[np.ndarray], calibration_source: str
) -> tuple[GraphEntry, dict[str, int], dict[str, Any]]:
    """Replace ``folder``'s float32 head graph by its int8 version; -> entry, {file: bytes}, quantization info."""
    if not flows:
        raise ContractError("int8 calibration needs at least one flow field")
    source = folder / GRAPH_FILES["head"]
    work = Path(tempfile.mkdtemp(prefix=".head-int8-", dir=folder))
    try:
        with _quiet_quantizer():
            fp32 = onnx.load(str(source))
            convs = conv_nodes(fp32)
            if len(convs) < 2:
                raise ContractError(f"{source}: expected the head's conv encoder, found Conv nodes {convs}")
            static = work / "int8.onnx"
            _quantize_convs(
                fp32,
                static,
                flows,
                state_shape=(config.num_layers, 1, config.hidden_size),
                first_conv=convs[0],
            )
            graph = onnx.load(str(static))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    props = {p.key: p.value for p in fp32.metadata_props}
    onnx.helper.set_model_props(graph, {**props, META_PRECISION: "int8"})
    entry, sizes = save_graph(graph, folder, role="head", config=config)
    return (
        entry,
        sizes,
        _quantization_info(graph, first_conv=convs[0], source=calibration_source, flows=flows),
    )


def quantize_export(
    folder: Path, manifest: Manifest, *, flows: list[np.ndarray], calibration_source: str
) -> tuple[Manifest, dict[str, int]]:
    """Quantise the head of the export in ``folder`` and rewrite its manifest; -> it and {file: bytes}.

    The manifest describes the int8 graph and its calibration; the gate's report is added by the caller.
    """
    entry, sizes, info = quantize_head(
        folder, config=manifest.model, flows=flows, calibration_source=calibration_source
    )
    manifest = replace(
        manifest,
        graphs={**manifest.graphs, "head": entry},
        precision={"head": "int8"},
        quantization={"head": info},
        export={**manifest.export, "bytes": {**manifest.export.get("bytes", {}), **sizes}},
    )
    write_manifest(folder, manifest)
    return manifest, sizes


def float32_initializers(graph: onnx.ModelProto) -> onnx.ModelProto:
    """A copy of ``graph`` whose float16-stored weights (export/fp16.py: NAME.float16 -> Cast -> NAME) are
    float32 initializers again, holding the same rounded values: the quantiser reads weights as initializers."""
    out = onnx.ModelProto()
    out.CopyFrom(graph)
    stored = {init.name: init for init in out.graph.initializer}
    casts = [n for n in out.graph.node if n.op_type == "Cast" and n.input[0] in stored]
    for node in casts:
        values = numpy_helper.to_array(stored[node.input[0]]).astype(np.float32)
        out.graph.initializer.remove(stored.pop(node.input[0]))
        out.graph.initializer.append(numpy_helper.from_array(values, node.output[0]))
        out.graph.node.remove(node)
    return out


def share_weights(graph: onnx.ModelProto, folder: Path, entry: GraphEntry) -> str | None:
    """Point ``graph``'s weights that ``folder``'s ``entry`` graph stores byte for byte (the LSTM, the output
    layers) at that graph's external data, so the two heads ship them once; -> that file, or None if nothing is shared.
    """
    reference = onnx.load(str(folder / entry.file), load_external_data=False)
    stored = {
        init.name: init
        for init in reference.graph.initializer
        if init.data_location == onnx.TensorProto.EXTERNAL
    }
    shared = None
    for init in graph.graph.initializer:
        other = stored.get(init.name)
        if other is None or (other.data_type, list(other.dims)) != (init.data_type, list(init.dims)):
            continue
        where = {item.key: item.value for item in other.external_data}
        with open(folder / where["location"], "rb") as f:
            f.seek(int(where.get("offset", 0)))
            if f.read(int(where["length"])) != init.raw_data:
                continue
        init.ClearField("raw_data")
        init.data_location = onnx.TensorProto.EXTERNAL
        init.external_data.extend(other.external_data)
        shared = where["location"]
    return shared


def _int8_graph(
    folder: Path, manifest: Manifest, work: Path, *, flows: list[np.ndarray], float16_stored: bool
) -> tuple[onnx.ModelProto, str]:
    """``folder``'s float32 head with convolutions 2-5 in int8, calibrated on ``flows``; -> it and conv 1."""
    if not flows:
        raise ContractError("int8 calibration needs at least one flow field")
    with _quiet_quantizer():
        source = float32_initializers(onnx.load(str(folder / manifest.graphs["head"].file)))
        convs = conv_nodes(source)
        if len(convs) < 2:
            raise ContractError(f"{folder}: expected the head's conv encoder, found Conv nodes {convs}")
        onnx.save_model(
            source, str(work / "fp32.onnx"), save_as_external_data=True, location="fp32.onnx.data"
        )
        _quantize_convs(
            str(work / "fp32.onnx"),
            work / "int8.onnx",
            flows,
            state_shape=(manifest.model.num_layers, 1, manifest.model.hidden_size),
            first_conv=convs[0],
        )
        graph = onnx.load(str(work / "int8.onnx"))
    onnx.helper.set_model_props(
        graph, {**{p.key: p.value for p in source.metadata_props}, META_PRECISION: "int8"}
    )
    if float16_stored:
        # What stays float32 (conv 1, the LSTM, the output layers) is stored as the float32 graph stores it.
        graph, _ = float16_weights(graph)
    return graph, convs[0]


def _stage_int8_head(
    folder: Path, manifest: Manifest, graph: onnx.ModelProto, staging: Path, *, info: dict[str, Any]
) -> tuple[GraphEntry, dict[str, int], dict[str, Any]]:
    """Write ``graph`` into the new folder ``staging`` as the main head of a model folder of its own, which
    is how the gate runs it; -> its entry, {file: bytes} and ``info`` with the float32 head's file it shares."""
    staging.mkdir()
    shared = share_weights(graph, folder, manifest.graphs["head"])
    if shared is not None:
        # The graph reads it from beside itself (a copy: onnx's checker refuses hard links).
        shutil.copyfile(folder / shared, staging / shared)
    entry, sizes = save_graph(graph, staging, role="head", config=manifest.model, file=INT8_HEAD_FILE)
    if shared is not None:
        entry = replace(entry, sha256={**entry.sha256, shared: manifest.graphs["head"].sha256[shared]})
    info = {**info, "shares": shared}
    write_manifest(
        staging,
        replace(manifest, graphs={"head": entry}, precision={"head": "int8"}, quantization={"head": info}),
    )
    return entry, sizes, info


def _ship_int8_head(
    folder: Path, staging: Path, manifest: Manifest, entry: GraphEntry, sizes: dict[str, int], info: dict
) -> None:
    """Move the staged int8 head beside ``folder``'s float32 one and list it as the head's int8 alternative."""
    for name in entry.sha256:
        if name != info["shares"]:
            (staging / name).replace(folder / name)
    write_manifest(
        folder,
        replace(
            manifest,
            alternatives={"head": {"int8": entry}},
            quantization={"head": info},
            export={**manifest.export, "bytes": {**manifest.export.get("bytes", {}), **sizes}},
        ),
    )


def add_int8_head(
    folder: Path,
    *,
    frames: list[np.ndarray],
    frames_source: str,
    calibration_frames: list[np.ndarray],
    calibration_source: str,
    gate: Int8Gate = INT8_GATE,
):
    """Quantise ``folder``'s float32 head and, if it passes ``gate``, ship it beside it; -> the gate's report.

    The gate rolls ``frames`` through the runtime with each graph; a failed gate leaves the folder as it was.
    """
    manifest = load_manifest(folder)
    if manifest.precision_of("head") != "fp32" or manifest.alternatives:
        raise InputError(
            f"{folder}: expected a float32 head and no alternative graphs, got {manifest.precisions_of('head')}"
        )
    if len(frames) - 1 < gate.steps:
        raise InputError(f"the int8 gate needs at least {gate.steps + 1} frames, got {len(frames)}")
    fp32 = VisualOdometer(model_dir=folder, provider="cpu", precision="fp32")
    flows, _ = roll(fp32, calibration_frames)
    float16_stored = manifest.export.get("weights", {}).get("storage") == "float16"
    work = Path(tempfile.mkdtemp(prefix=".head-int8-", dir=folder))
    try:
        graph, first_conv = _int8_graph(folder, manifest, work, flows=flows, float16_stored=float16_stored)
        info = {
            **_quantization_info(graph, first_conv=first_conv, source=calibration_source, flows=flows),
            "weights": "float16 storage for the float32 parts" if float16_stored else "float32",
        }
        staging = work / "staging"
        entry, sizes, info = _stage_int8_head(folder, manifest, graph, staging, info=info)
        int8 = VisualOdometer(model_dir=staging, provider="cpu", precision="int8")
        report = ParityReport(
            figures=tuple(int8_gate_figures(roll(fp32, frames)[1], roll(int8, frames)[1], gate=gate)),
            frames=frames_source,
            steps=len(frames) - 1,
            head_steps=len(frames) - 1,
            state_reset_period=manifest.state_reset_period,
            notes=("reference: this folder's float32 head graph (its parity with PyTorch: manifest parity)",),
        )
        if report.passed:
            _ship_int8_head(folder, staging, manifest, entry, sizes, {**info, "gate": report.to_dict()})
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return report


app = make_app("Add the int8 head, behind its accuracy gate, beside the float32 head of a model folder.")


@app.command()
@reports_errors("deepvo.export.quantize")
def command(
    model_dir: Annotated[Path, typer.Argument(help="A model folder with a float32 head (vo-export --out).")],
    data: Annotated[Path, typer.Option("--data", help="KITTI-layout folder with the gate's frames.")],
    sequence: Annotated[str, typer.Option("--sequence", help="Its sequence (a validation drive).")],
    calibration_pairs: Annotated[
        int, typer.Option("--calibration-pairs", help="Flow fields to calibrate on, after the gate's frames.")
    ] = DEFAULT_CALIBRATION_PAIRS,
) -> None:
    """Calibrate on the frames after the gate's, quantise, gate against the folder's float32 head, write."""
    CheckOptions(data=data, sequence=sequence, calibration_pairs=calibration_pairs)
    manifest = load_manifest(model_dir)
    count = INT8_GATE.steps + 1 + calibration_pairs + 1
    frames = read_frames(data, sequence, camera=manifest.camera, count=count, config=manifest.model)
    frames_source = f"{data} sequence {sequence} camera {manifest.camera}"
    report = add_int8_head(
        model_dir,
        frames=frames[: INT8_GATE.steps + 1],
        frames_source=frames_source,
        calibration_frames=frames[INT8_GATE.steps + 1 :],
        calibration_source=f"{frames_source}, frames {INT8_GATE.steps + 1} to {count - 1}",
    )
    typer.echo(report.table().replace("parity:", "int8 gate:"))
    if not report.passed:
        figures = "; ".join(f.describe() for f in report.failures)
        raise ParityError(f"int8 gate failed: {figures}; {model_dir} was left as it was")
    typer.echo(f"wrote {model_dir / INT8_HEAD_FILE} beside the float32 head")


if __name__ == "__main__":
    app()
