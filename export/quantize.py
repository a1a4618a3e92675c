"""vo-export --int8: the head graph's convolutions in int8, calibrated on real flow fields, with its own accuracy gate.

The head's cost is its convolutions (bench/dis_fps.py profile: about 95 % of the float32 head's
kernel time at 640x192, hidden 128). They have int8 kernels in onnxruntime that use AVX-512 VNNI
and AMX where the CPU has them:

* convolutions 2 to 5: static QDQ, weights signed 8-bit per output channel, activations unsigned
  8-bit per tensor with MinMax ranges from the calibration flows. Conv 1 stays float32: its
  input is the flow itself (pixels, signed, long-tailed), which 8 bits represent badly, and it is
  a small share of the work. ``quantize_dynamic`` on convolutions (ConvInteger) measured slower
  than float32 (0.38x, issue 12), so they are never quantised dynamically.
* the LSTM and the two hidden -> 3 output layers stay float32. Dynamic int8 on the LSTM (issue 12's
  first recipe) made the trained shipped model's heading drift from the float32 model's by about
  4e-4 rad every step, systematically (8 % of the path over a 500-step held-out drive, the gate's
  rotation-drift figure 10x over its limit), for about 15 % of the head's time; with the LSTM in
  float32 the drift was 8e-6 rad per step.

int8 cannot meet the float32 parity tolerances (the outputs move by a few per cent of their
magnitude), so the int8 graph has its own gate, on the trajectory it produces (``INT8_GATE``).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)

from deepvo.runtime.core.contract import HEAD_INPUTS, META_PRECISION, GraphEntry, Manifest
from deepvo.runtime.core.errors import ContractError

from .exporter import GRAPH_FILES, save_graph, write_manifest

METHOD = (
    "static QDQ on conv 2-5 (per-channel s8 weights, u8 activations, MinMax calibration; conv 1, the LSTM "
    "and the output layers fp32) (onnxruntime.quantization)"
)


@dataclass(frozen=True)
class Int8Gate:
    """How far the int8 model's trajectory may move from the float32 model's on the gate frames.

    End to end over at least ``steps`` steps (the runtime's own session, state fed back and reset
    as trained): every integrated position within ``position_fraction`` of the float32 path length,
    and every step's angles within ``angle_rad``. At 2 % a 1 km drive may drift 20 m further than
    the float32 model does: about the float32 model's own error on KITTI, so int8 at most doubles
    it; 5e-3 rad (0.29 deg) per step is a tenth of a typical KITTI step's turn at speed.

    A roll of a hundred steps does not bound a long run by itself: a small systematic error grows
    with the length. Two more figures bound it at ``horizon_steps``. A distance bias (int8 steps
    a fixed fraction longer or shorter) keeps its fraction at every length, so the int8 path may
    differ from the float32 one by at most ``position_fraction``. A heading bias of r rad per step
    moves the end of an n-step path sideways by about r n / 2 of its length, so the rotation the
    int8 model has drifted from the float32 one by the end of the roll, per step, may be at most
    ``2 position_fraction / horizon_steps``.
    """

    position_fraction: float = 0.02
    angle_rad: float = 5e-3
    steps: int = 100
    horizon_steps: int = 1000

    @property
    def rotation_drift_rad_per_step(self) -> float:
        return 2.0 * self.position_fraction / self.horizon_steps


INT8_GATE = Int8Gate()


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


def conv_nodes(graph: onnx.ModelProto) -> list[str]:
    """Names of the graph's Conv nodes in order; the first reads the flow input."""
    return [node.name for node in graph.graph.node if node.op_type == "Conv"]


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
            quantize_static(
                fp32,
                static,
                FlowCalibration(flows, state_shape=(config.num_layers, 1, config.hidden_size)),
                quant_format=QuantFormat.QDQ,
                op_types_to_quantize=["Conv", "Relu"],
                nodes_to_exclude=[convs[0]],
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                calibrate_method=CalibrationMethod.MinMax,
                use_external_data_format=True,
            )
            graph = onnx.load(str(static))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    props = {p.key: p.value for p in fp32.metadata_props}
    onnx.helper.set_model_props(graph, {**props, META_PRECISION: "int8"})
    entry, sizes = save_graph(graph, folder, role="head", config=config)
    ops = sorted({node.op_type for node in graph.graph.node})
    info = {
        "method": METHOD,
        "float32_conv_nodes": [convs[0]],
        "ops": ops,
        "calibration": {"source": calibration_source, "flow_fields": len(flows)},
    }
    return entry, sizes, info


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
