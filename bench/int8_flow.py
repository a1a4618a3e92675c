"""Would an int8 RAFT flow graph pass the float32 parity gate? Quantise one and measure its flow error.

The flow graph is exported as vo-export writes it (gather correlation lookup), its convolutions
quantised as the int8 head's are (static QDQ, per-channel s8 weights, u8 activations, MinMax
calibration on frames of a second synthetic drive), and its flow compared with the float32 graph's
on the parity frames under the float32 parity limits (``parity.FLOAT32``). vo-export ships a
quantised flow graph only if it would pass; this records whether it does.

    python bench/int8_flow.py --out bench/results/int8_flow.json
"""

from __future__ import annotations

import tempfile
import time
import warnings
from pathlib import Path
from typing import Annotated

import numpy as np
import onnxruntime as ort
import torch
import typer
from common import command_line, machine, machine_load, write_report
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

from deepvo.export.graphs import FlowGraph
from deepvo.export.parity import FLOAT32, synthetic_frames
from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.model.config import FlowConfig, ModelConfig
from deepvo.training.model import RaftFlow

app = make_app(__doc__)


class Frames(CalibrationDataReader):
    def __init__(self, frames: list[np.ndarray]) -> None:
        self.pairs = list(zip(frames, frames[1:]))
        self.rewind()

    def get_next(self):
        pair = next(self._iter, None)
        return None if pair is None else {"image1": pair[0][None], "image2": pair[1][None]}

    def rewind(self) -> None:
        self._iter = iter(self.pairs)


@app.command()
@reports_errors("bench/int8_flow.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    backend: Annotated[str, typer.Option(help="raft_small or raft_large.")] = "raft_small",
    iters: Annotated[int, typer.Option(help="RAFT iterations.")] = 6,
    width: Annotated[int, typer.Option(help="Model width.")] = 384,
    height: Annotated[int, typer.Option(help="Model height.")] = 128,
    pairs: Annotated[int, typer.Option(help="Parity and calibration pairs each.")] = 6,
) -> None:
    load_start = machine_load()
    started = time.perf_counter()
    config = ModelConfig(
        width=width, height=height, flow=FlowConfig(backend=backend, iters=iters, weights="none")
    )
    torch.manual_seed(0)
    flow = RaftFlow(config=config.flow)
    frames = synthetic_frames(count=pairs + 1, config=config)
    calibration = synthetic_frames(count=pairs + 1, config=config, seed=1)
    with tempfile.TemporaryDirectory(prefix="deepvo-int8-flow-") as tmp:
        fp32_path, int8_path = Path(tmp) / "flow.onnx", Path(tmp) / "flow_int8.onnx"
        example = tuple(torch.from_numpy(f)[None] for f in frames[:2])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                FlowGraph(flow=flow).eval(),
                example,
                str(fp32_path),
                input_names=["image1", "image2"],
                output_names=["flow"],
                opset_version=17,
                dynamo=False,
            )
        quantize_static(
            str(fp32_path),
            str(int8_path),
            Frames(calibration),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=["Conv"],
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
        )
        sessions = {
            name: ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
            for name, path in (("fp32", fp32_path), ("int8", int8_path))
        }
        flows = {
            name: np.stack(
                [
                    s.run(None, {"image1": a[None], "image2": b[None]})[0][0]
                    for a, b in zip(frames, frames[1:])
                ]
            )
            for name, s in sessions.items()
        }
    reference = flows["fp32"].astype(np.float64)
    diff = flows["int8"] - reference
    epe = float(np.mean(np.linalg.norm(diff, axis=1)))
    worst = float(np.max(np.abs(diff)))
    epe_limit = FLOAT32.flow_epe.limit(float(np.mean(np.linalg.norm(reference, axis=1))))
    max_limit = FLOAT32.flow_max.limit(float(np.max(np.abs(reference))))
    passed = epe <= epe_limit and worst <= max_limit
    print(
        f"int8 {backend} flow: mean EPE {epe:.3g} px (limit {epe_limit:.3g}), max {worst:.3g} px (limit {max_limit:.3g}): "
        + ("passes" if passed else "fails")
        + " the float32 gate"
    )
    write_report(
        out,
        {
            "bench": "int8_flow",
            "command": command_line(),
            "machine": machine(),
            "load": {"start": load_start, "end": machine_load()},
            "model": config.to_dict(),
            "pairs": pairs,
            "flow_mean_magnitude_px": float(np.mean(np.linalg.norm(reference, axis=1))),
            "mean_epe_px": epe,
            "epe_limit_px": epe_limit,
            "max_abs_px": worst,
            "max_limit_px": max_limit,
            "passes_float32_gate": passed,
            "seconds": time.perf_counter() - started,
            "note": "random RAFT weights (pretrained ones cannot be downloaded here)",
        },
    )


if __name__ == "__main__":
    app()
