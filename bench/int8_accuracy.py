"""What the int8 head costs in accuracy: a trained run exported in fp32 and with --int8, scored alike.

Both exports come from the same checkpoint through the real ``vo-export`` (the int8 one gated and
calibrated on ``--gate-data``/``--gate-sequence``, a validation drive: never a test sequence). Each
is run with the real ``vo-run`` on every test sequence and scored with ``vo-eval --align none``
(and sim3) against its ground truth, beside zero motion and constant velocity from the training
poses. Sequences whose path is under 100 m get no t_rel; ATE and RPE are quoted for all.

    python bench/int8_accuracy.py RUN --gate-data DATA --gate-sequence 03 \\
        --test DATA/sequences/04 --test ../shared/data/kitti_clip/sequences/06 \\
        --baselines-from DATA/poses/00.txt --out bench/results/int8_accuracy.json
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated

import typer
from common import command_line, machine, machine_load, write_report

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import InputError
from deepvo.runtime.evaluation.baselines import (
    constant_motion_trajectory,
    mean_motion,
    zero_motion_trajectory,
)
from deepvo.runtime.evaluation.metrics import evaluate
from deepvo.runtime.poses.formats import read_kitti_poses

app = make_app(__doc__)
BIN = Path(sys.executable).parent
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-int8-accuracy"
# vo-run --motion: the head alone (what int8 changes) and vo-run's default, the hybrid.
MOTIONS = ("deepvo", "hybrid")


def run(tool: str, *args) -> str:
    result = subprocess.run([str(BIN / tool), *map(str, args)], capture_output=True, text=True)
    if result.returncode != 0:
        raise InputError(f"{tool} {' '.join(map(str, args))} failed:\n{result.stdout}\n{result.stderr}")
    return result.stdout + result.stderr


def checkpoint_from_export(export_dir: Path, path: Path) -> Path:
    """A checkpoint holding the head weights of a DIS export (float32 or float16-stored), for vo-export.

    The shipped model comes as an export without its checkpoint; its graph's weights are the
    trained head's (float16 storage rounds them: those rounded values become the checkpoint's).
    Conv and Gemm weights carry their PyTorch names or feed the angle and translation biases;
    ONNX LSTM gates run (i, o, f, c), PyTorch's (i, f, g, o).
    """
    import numpy as np
    import onnx
    import torch
    from onnx import numpy_helper

    from deepvo.runtime.model.folder import load_manifest
    from deepvo.training.checkpoint import save_checkpoint
    from deepvo.training.config import TrainConfig
    from deepvo.training.model import DeepVO

    manifest = load_manifest(export_dir)
    if manifest.has_flow_graph:
        raise InputError(f"{export_dir}: only DIS exports (a head graph alone) are converted")
    if manifest.model.conv_norm != "none":
        # The exporter folded its BatchNorms into the convs, under names that no longer say which.
        raise InputError(
            f"{export_dir}: a head with conv_norm {manifest.model.conv_norm!r} is not converted; "
            "give its vo-train run folder (models/recipes/pretrained.sh makes the shipped model's)"
        )
    graph = onnx.load(str(export_dir / manifest.graphs["head"].file))
    values = {t.name: numpy_helper.to_array(t).astype(np.float32) for t in graph.graph.initializer}
    # float16-stored weights reach their node through a Cast named NAME.cast: NAME.float16 -> NAME.
    for node in graph.graph.node:
        if node.op_type == "Cast" and node.input[0] in values:
            values[node.output[0]] = values.pop(node.input[0])
    model = DeepVO(config=manifest.model, load_flow_weights=False)
    state = {}
    for name in model.head.state_dict():
        if f"head.{name}" in values:
            state[name] = torch.from_numpy(values[f"head.{name}"])
    order = [0, 2, 3, 1]  # ONNX (i, o, f, c) -> PyTorch (i, f, g, o), per block of hidden rows
    hidden = manifest.model.hidden_size

    def gates(array: np.ndarray) -> torch.Tensor:
        blocks = np.split(array, 4, axis=0)
        return torch.from_numpy(np.concatenate([blocks[i] for i in order], axis=0))

    lstms = [node for node in graph.graph.node if node.op_type == "LSTM"]
    for layer, node in enumerate(lstms):
        w, r, b = (values[name][0] for name in node.input[1:4])
        state[f"lstm.weight_ih_l{layer}"], state[f"lstm.weight_hh_l{layer}"] = gates(w), gates(r)
        state[f"lstm.bias_ih_l{layer}"], state[f"lstm.bias_hh_l{layer}"] = (
            gates(b[: 4 * hidden]),
            gates(b[4 * hidden :]),
        )
    producers = {out: node for node in graph.graph.node for out in node.output}
    for node in graph.graph.node:
        bias = next((i for i in node.input if i in ("head.angles.bias", "head.translations.bias")), None)
        if node.op_type == "Add" and bias:
            matmul = next(
                producers[i] for i in node.input if i in producers and producers[i].op_type == "MatMul"
            )
            layer = bias.split(".")[1]
            state[f"{layer}.weight"] = torch.from_numpy(values[matmul.input[1]].T.copy())
    missing = set(model.head.state_dict()) - set(state)
    if missing:
        raise InputError(f"{export_dir}: no weights found for {sorted(missing)}")
    model.head.load_state_dict(state)
    period = manifest.state_reset_period
    train_config = TrainConfig(chunk_frames=period + 1) if period else TrainConfig(stateful=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_checkpoint(path, model=model, train_config=train_config, epoch=0)


def poses_of(sequence_dir: Path) -> Path:
    """KITTI layout: SEQ/../../poses/SEQ.txt."""
    path = sequence_dir.parent.parent / "poses" / f"{sequence_dir.name}.txt"
    if not path.is_file():
        raise InputError(f"{sequence_dir}: no ground truth at {path}")
    return path


@app.command()
@reports_errors("bench/int8_accuracy.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    gate_data: Annotated[
        Path, typer.Option(help="KITTI-layout folder for the parity/int8 gate and calibration.")
    ],
    gate_sequence: Annotated[str, typer.Option(help="Its validation sequence.")],
    test: Annotated[list[Path], typer.Option(help="KITTI sequence folders to score (repeatable).")],
    baselines_from: Annotated[list[Path], typer.Option(help="Training pose files for the baselines.")],
    workdir: Annotated[Path, typer.Option(help="Exports and trajectories.")] = DEFAULT_WORKDIR,
    from_export: Annotated[
        Path | None,
        typer.Option(help="A DIS export without its checkpoint (the shipped model): its head becomes one."),
    ] = None,
    run_dir: Annotated[
        Path | None, typer.Argument(help="A vo-train run folder (or give --from-export).")
    ] = None,
) -> None:
    load_start = machine_load()
    started = time.perf_counter()
    if (run_dir is None) == (from_export is None):
        raise InputError("give a run folder or --from-export, not both")
    if from_export is not None:
        run_dir = checkpoint_from_export(from_export, workdir / "run" / "best.pt")
    exports = {"fp32": workdir / "fp32", "int8": workdir / "int8"}
    gate = ["--data", gate_data, "--sequence", gate_sequence]
    logs = {
        "fp32": run("vo-export", run_dir, "--out", exports["fp32"], "--check-parity", *gate),
        "int8": run("vo-export", run_dir, "--out", exports["int8"], "--int8", *gate),
    }
    manifest = json.loads((exports["int8"] / "manifest.json").read_text())
    velocity = mean_motion(read_kitti_poses(path) for path in baselines_from)
    results = {}
    for sequence in test:
        gt = poses_of(sequence)
        name = f"{sequence.parent.parent.name}/{sequence.name}"
        gt_poses = read_kitti_poses(gt)
        results[name] = {
            baseline: {
                align: evaluate(gt_poses, trajectory, align=align).to_json_dict()
                for align in ("none", "sim3")
            }
            for baseline, trajectory in (
                ("constant velocity", constant_motion_trajectory(velocity, len(gt_poses))),
                ("zero motion", zero_motion_trajectory(len(gt_poses))),
            )
        }
        for (precision, model), motion in itertools.product(exports.items(), MOTIONS):
            key = precision if motion == "deepvo" else f"{precision} {motion}"
            prefix = workdir / "out" / f"{sequence.parent.parent.name}_{sequence.name}_{precision}_{motion}"
            prefix.parent.mkdir(parents=True, exist_ok=True)
            run("vo-run", sequence, "--model", model, "--out", prefix, "--motion", motion)
            for align in ("none", "sim3"):
                report = prefix.with_name(f"{prefix.name}.{align}.json")
                baselines = [arg for path in baselines_from for arg in ("--baselines-from", path)]
                run(
                    "vo-eval",
                    "--gt",
                    gt,
                    "--pred",
                    f"{prefix}.kitti.txt",
                    "--align",
                    align,
                    "--json",
                    report,
                    *baselines,
                )
                results.setdefault(name, {}).setdefault(key, {})[align] = json.loads(report.read_text())
        print(f"{name}: scored fp32 and int8", flush=True)
    write_report(
        out,
        {
            "bench": "int8_accuracy",
            "command": command_line(),
            "machine": machine(),
            "load": {"start": load_start, "end": machine_load()},
            "run": str(run_dir),
            "from_export": None if from_export is None else str(from_export),
            "int8_gate": manifest["quantization"]["head"]["gate"],
            "calibration": manifest["quantization"]["head"]["calibration"],
            "export_logs": logs,
            "seconds": time.perf_counter() - started,
            "results": results,
        },
    )


if __name__ == "__main__":
    app()
