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
from deepvo.runtime.core.errors import InputError
from deepvo.runtime.core.poses_io import read_kitti_poses
from deepvo.runtime.evaluation.baselines import (
    constant_motion_trajectory,
    mean_motion,
    zero_motion_trajectory,
)
from deepvo.runtime.evaluation.metrics import evaluate

app = make_app(__doc__)
BIN = Path(sys.executable).parent
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-int8-accuracy"


def run(tool: str, *args) -> str:
    result = subprocess.run([str(BIN / tool), *map(str, args)], capture_output=True, text=True)
    if result.returncode != 0:
        raise InputError(f"{tool} {' '.join(map(str, args))} failed:\n{result.stdout}\n{result.stderr}")
    return result.stdout + result.stderr


def poses_of(sequence_dir: Path) -> Path:
    """KITTI layout: SEQ/../../poses/SEQ.txt."""
    path = sequence_dir.parent.parent / "poses" / f"{sequence_dir.name}.txt"
    if not path.is_file():
        raise InputError(f"{sequence_dir}: no ground truth at {path}")
    return path


@app.command()
@reports_errors("bench/int8_accuracy.py")
def command(
    run_dir: Annotated[Path, typer.Argument(help="A vo-train run folder.")],
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    gate_data: Annotated[
        Path, typer.Option(help="KITTI-layout folder for the parity/int8 gate and calibration.")
    ],
    gate_sequence: Annotated[str, typer.Option(help="Its validation sequence.")],
    test: Annotated[list[Path], typer.Option(help="KITTI sequence folders to score (repeatable).")],
    baselines_from: Annotated[list[Path], typer.Option(help="Training pose files for the baselines.")],
    workdir: Annotated[Path, typer.Option(help="Exports and trajectories.")] = DEFAULT_WORKDIR,
) -> None:
    load_start = machine_load()
    started = time.perf_counter()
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
        for precision, model in exports.items():
            prefix = workdir / "out" / f"{sequence.parent.parent.name}_{sequence.name}_{precision}"
            prefix.parent.mkdir(parents=True, exist_ok=True)
            run("vo-run", sequence, "--model", model, "--out", prefix)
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
                results.setdefault(name, {}).setdefault(precision, {})[align] = json.loads(report.read_text())
        print(f"{name}: scored fp32 and int8", flush=True)
    write_report(
        out,
        {
            "bench": "int8_accuracy",
            "command": command_line(),
            "machine": machine(),
            "load": {"start": load_start, "end": machine_load()},
            "run": str(run_dir),
            "int8_gate": manifest["quantization"]["head"]["gate"],
            "calibration": manifest["quantization"]["head"]["calibration"],
            "export_logs": logs,
            "seconds": time.perf_counter() - started,
            "results": results,
        },
    )


if __name__ == "__main__":
    app()
