"""Flow cache: training epoch time with a warm flow cache against recomputing the flow every epoch.

Runs the ordinary training loop (``deepvo.training.train.train``) on a synthetic train sequence and
a validation sequence about a third of its length (the seed's KITTI split has that ratio), once with
``cache_dir`` and once without, for each front-end: DIS (``dis`` preset: medium, hidden 128) and
raft_small (``edge`` preset's head, hidden 256, random weights, ``--raft-iters`` iterations), both at
384x128, CPU, no data-loader workers. An epoch's time is the ``seconds`` column of metrics.csv:
the training pass, the validation loss and the validation trajectories, checkpoint writes excluded.
A first cached run fills the cache (its fill time is reported); then warm-cache and uncached runs
alternate, the order flipping every repetition, and the medians of their epoch times are compared.

    python bench/flow_cache.py --out bench/results/flow_cache.json
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Annotated

import torch
import typer
from common import command_line, describe, machine, machine_load, median, write_report

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import InputError
from deepvo.runtime.sources.kitti import list_images
from deepvo.runtime.synth import generate_dataset
from deepvo.training.config import build_model_config, build_train_config, load_preset
from deepvo.training.train import train

app = make_app(__doc__)
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-flow-cache"
PRESETS = {"dis": "dis", "raft_small": "edge", "raft_large": "seed"}
TRAIN_SEQ, VAL_SEQ = "00", "01"


def ensure_data(data: Path, *, train_frames: int, val_frames: int, width: int, height: int) -> float | None:
    """Render the two sequences unless they are there at this length; -> seconds spent rendering."""
    wanted = {TRAIN_SEQ: train_frames, VAL_SEQ: val_frames}
    missing = [
        name
        for name, n in wanted.items()
        if not (data / "sequences" / name / "image_0").is_dir()
        or len(list_images(data / "sequences" / name / "image_0")) != n
    ]
    if not missing:
        return None
    start = time.perf_counter()
    for name in missing:
        generate_dataset(data, sequences=[name], frames=wanted[name], seed=0, width=width, height=height)
    return time.perf_counter() - start


def timed_train(model_config, train_config, out_dir: Path) -> dict:
    """One train() call -> its epoch seconds (metrics.csv) and the whole call's wall time."""
    shutil.rmtree(out_dir, ignore_errors=True)
    start = time.perf_counter()
    result = train(model_config, train_config, out_dir=out_dir)
    wall_s = time.perf_counter() - start
    return {"epoch_s": [float(row["seconds"]) for row in result.history], "wall_s": wall_s}


@app.command()
@reports_errors("bench/flow_cache.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    workdir: Annotated[Path, typer.Option(help="Synthetic data, caches and run folders.")] = DEFAULT_WORKDIR,
    backends: Annotated[
        str, typer.Option(help="Front-ends: dis, raft_small, raft_large.")
    ] = "dis,raft_small",
    train_frames: Annotated[int, typer.Option(help="Frames of the training sequence.")] = 65,
    val_frames: Annotated[int, typer.Option(help="Frames of the validation sequence.")] = 21,
    width: Annotated[int, typer.Option(help="Image and model width.")] = 384,
    height: Annotated[int, typer.Option(help="Image and model height.")] = 128,
    raft_iters: Annotated[int, typer.Option(help="RAFT flow iterations.")] = 6,
    epochs: Annotated[int, typer.Option(help="Epochs per training run.")] = 2,
    repeats: Annotated[int, typer.Option(help="Warm-cache and uncached runs each, alternating.")] = 2,
    limit_train_batches: Annotated[
        int | None, typer.Option(help="Training batches per epoch at most (all by default).")
    ] = None,
    threads: Annotated[int, typer.Option(help="torch threads.")] = 2,
) -> None:
    """Epoch time of the training loop with a warm flow cache and without one."""
    load_start = machine_load()
    started = time.perf_counter()
    names = [b.strip() for b in backends.split(",") if b.strip()]
    unknown = [n for n in names if n not in PRESETS]
    if unknown:
        raise InputError(f"unknown backends {unknown}; expected some of {', '.join(PRESETS)}")
    torch.set_num_threads(threads)
    data = workdir / "data"
    render_s = ensure_data(data, train_frames=train_frames, val_frames=val_frames, width=width, height=height)

    results = {}
    for name in names:
        sections = load_preset(PRESETS[name])
        overrides = {"width": width, "height": height}
        if name != "dis":
            overrides |= {"weights": "none", "iters": raft_iters}
        model_config = build_model_config(sections["model"], overrides)
        cache_dir = workdir / "cache" / name
        shutil.rmtree(cache_dir, ignore_errors=True)

        def config(*, cached: bool, sections=sections, cache_dir=cache_dir):
            settings = {
                "data": str(data),
                "train_seqs": (TRAIN_SEQ,),
                "val_seqs": (VAL_SEQ,),
                "max_epochs": epochs,
                "workers": 0,
                "device": "cpu",
                "seed": 0,
                "limit_train_batches": limit_train_batches,
                "cache_dir": str(cache_dir) if cached else None,
                # The RAFT presets augment their training frames, which bypasses the cache this times.
                "augment": {},
            }
            return build_train_config(sections["train"], settings)

        print(f"{name}: filling the cache ...", flush=True)
        cold = timed_train(model_config, config(cached=True), workdir / "runs" / name / "cold")
        runs = {"warm_cache": [], "no_cache": []}
        for repeat in range(repeats):
            order = ["warm_cache", "no_cache"] if repeat % 2 == 0 else ["no_cache", "warm_cache"]
            for mode in order:
                print(f"{name}: {mode} run {repeat + 1}/{repeats} ...", flush=True)
                run = timed_train(
                    model_config, config(cached=mode == "warm_cache"), workdir / "runs" / name / mode
                )
                runs[mode].append(run)
        epoch_s = {mode: [s for run in rs for s in run["epoch_s"]] for mode, rs in runs.items()}
        results[name] = {
            "preset_head": PRESETS[name],
            "model": model_config.to_dict(),
            "frame_pairs": {"train": train_frames - 1, "val": val_frames - 1},
            # The cold run's time beyond its epochs: the cache fill, plus setup (data, model) any run has.
            "cold_run": {**cold, "fill_and_setup_s": cold["wall_s"] - sum(cold["epoch_s"])},
            "epoch_s": {mode: describe(values) for mode, values in epoch_s.items()},
            "run_wall_s": {mode: [run["wall_s"] for run in rs] for mode, rs in runs.items()},
            "speedup_no_cache_over_warm": median(epoch_s["no_cache"]) / median(epoch_s["warm_cache"]),
        }

    report = {
        "bench": "flow_cache",
        "command": command_line(),
        "machine": machine(),
        "load": {"start": load_start, "end": machine_load()},
        "data": {
            "train_frames": train_frames,
            "val_frames": val_frames,
            "width": width,
            "height": height,
            "render_s": render_s,
        },
        "epochs_per_run": epochs,
        "repeats": repeats,
        "threads": threads,
        "limit_train_batches": limit_train_batches,
        "seconds": time.perf_counter() - started,
        "results": results,
    }
    write_report(out, report)
    print(
        f"{'backend':12s} {'warm cache s/epoch':>19s} {'no cache s/epoch':>17s} {'speed-up':>9s} {'cache fill s':>13s}"
    )
    for name, r in results.items():
        print(
            f"{name:12s} {r['epoch_s']['warm_cache']['median']:19.1f} {r['epoch_s']['no_cache']['median']:17.1f} "
            f"{r['speedup_no_cache_over_warm']:8.2f}x {r['cold_run']['fill_and_setup_s']:13.1f}"
        )


if __name__ == "__main__":
    app()
