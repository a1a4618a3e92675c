"""What caching RAFT's feature encoder would save: one frame's encoder against the whole flow graph.

The exported flow graph encodes both frames of every pair (``feature_encoder(cat(image1, image2))``),
so a stream encodes each frame twice. Split graphs (encoder; correlation and updates) would encode
it once: the saving per pair is one frame's feature encoding, exactly. Both graphs are exported
here as vo-export writes them (TorchScript exporter, opset 17, the gather correlation lookup), with
random weights (timing does not depend on them), and timed in onnxruntime taking turns, the order
alternating each round; medians are quoted. Issue 12 builds the split only if it saves >= 5 %.

    python bench/encoder_cache.py --out bench/results/encoder_cache.json
"""

from __future__ import annotations

import tempfile
import time
import warnings
from pathlib import Path
from typing import Annotated

import onnxruntime as ort
import torch
import typer
from common import OtherWork, command_line, describe, machine, machine_load, median, write_report
from torch import nn

from deepvo.export.graphs import FlowGraph
from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.core.config import FlowConfig
from deepvo.training.model import RaftFlow

app = make_app(__doc__)
GOAL = 0.05
ITERS = {"raft_small": 6, "raft_large": 12}  # the edge and seed presets' iterations, as the other benches


class FeatureEncoder(nn.Module):
    """One frame (1, 3, H, W) -> its RAFT features (1, C, H/8, W/8): what a cache would keep."""

    def __init__(self, raft) -> None:
        super().__init__()
        self.encoder = raft.feature_encoder

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.encoder(image)


def export(module: nn.Module, inputs: tuple[torch.Tensor, ...], path: Path, names: list[str]) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, inputs, str(path), input_names=names, opset_version=17, dynamo=False)


@app.command()
@reports_errors("bench/encoder_cache.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    backends: Annotated[str, typer.Option(help="RAFT variants.")] = "raft_small,raft_large",
    rounds: Annotated[int, typer.Option(help="Timed rounds (each graph once per round).")] = 8,
    threads: Annotated[int, typer.Option(help="onnxruntime intra-op threads.")] = 2,
    width: Annotated[int, typer.Option(help="Model width.")] = 640,
    height: Annotated[int, typer.Option(help="Model height.")] = 192,
) -> None:
    load_start = machine_load()
    other = OtherWork()
    started = time.perf_counter()
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    generator = torch.Generator().manual_seed(0)
    images = tuple(torch.rand(1, 3, height, width, generator=generator) * 2 - 1 for _ in range(2))
    results = {}
    with tempfile.TemporaryDirectory(prefix="deepvo-encoder-cache-") as tmp:
        for name in [b.strip() for b in backends.split(",") if b.strip()]:
            torch.manual_seed(0)
            flow = RaftFlow(config=FlowConfig(backend=name, iters=ITERS[name], weights="none"))
            export(FlowGraph(flow=flow).eval(), images, Path(tmp) / f"{name}_flow.onnx", ["image1", "image2"])
            export(FeatureEncoder(flow.raft).eval(), images[:1], Path(tmp) / f"{name}_enc.onnx", ["image"])
            sessions = {
                graph: ort.InferenceSession(
                    str(Path(tmp) / f"{name}_{graph}.onnx"), options, providers=["CPUExecutionProvider"]
                )
                for graph in ("flow", "enc")
            }
            feeds = {
                "flow": {"image1": images[0].numpy(), "image2": images[1].numpy()},
                "enc": {"image": images[0].numpy()},
            }
            times: dict[str, list[float]] = {graph: [] for graph in sessions}
            with other.paused(name):
                for r in range(rounds + 1):  # round 0 warms up
                    order = list(sessions) if r % 2 == 0 else list(sessions)[::-1]
                    for graph in order:
                        start = time.perf_counter()
                        sessions[graph].run(None, feeds[graph])
                        if r:
                            times[graph].append(time.perf_counter() - start)
            saving = median(times["enc"]) / median(times["flow"])
            results[name] = {
                "iters": ITERS[name],
                "flow_graph_s": describe(times["flow"]),
                "one_frame_encoder_s": describe(times["enc"]),
                "saving_fraction": saving,
                "meets_goal": saving >= GOAL,
            }
            print(
                f"{name}: flow {1000 * median(times['flow']):.0f} ms, one-frame encoder "
                f"{1000 * median(times['enc']):.0f} ms: caching saves {100 * saving:.1f} %",
                flush=True,
            )
    write_report(
        out,
        {
            "bench": "encoder_cache",
            "command": command_line(),
            "machine": machine(),
            "load": {"start": load_start, "end": machine_load()},
            "other_work": other.record(),
            "threads": threads,
            "resolution": [width, height],
            "goal_saving_fraction": GOAL,
            "seconds": time.perf_counter() - started,
            "results": results,
            "note": "random weights; the flow graph uses the gather correlation lookup (export/correlation.py)",
        },
    )


if __name__ == "__main__":
    app()
