"""vo-batch's throughput on 8 short videos: 1 local Dask worker against 2, on this machine.

Eight synthetic drives (vo-synth, 384x128, 60 frames each) are run by the real ``vo-batch`` command
with ``--force`` (so every video is run, none skipped), ``--workers 1`` and ``--workers 2`` taking
turns, the order swapping every round; each worker's threads are vo-batch's default (the physical
cores divided among the workers). A run's time is the whole command's wall time: cluster start-up,
the model loaded per worker and the summary included. Medians, the load before and after. Each
round also runs 1 worker held to ``--threads 1``: the default single worker takes both cores'
threads, and already keeps part of the second core busy.

    python bench/batch.py --out bench/results/batch.json
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated

import typer
from common import command_line, machine, machine_load, write_report

from deepvo.runtime.model.locate import shipped_model_dirs
from deepvo.runtime.synth import generate_dataset

VIDEOS, FRAMES, WIDTH, HEIGHT = 8, 60, 384, 128
VO_BATCH = "from deepvo.runtime.cli.batch import main\nmain()\n"


def run_batch(videos: Path, out: Path, model: Path, workers: int, threads: int | None = None) -> float:
    argv = [sys.executable, "-c", VO_BATCH, str(videos), "--out", str(out), "--model", str(model)]
    argv += ["--workers", str(workers), "--force"] + ([] if threads is None else ["--threads", str(threads)])
    start = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True)
    wall_s = time.perf_counter() - start
    if done.returncode != 0 or f"{VIDEOS} done, 0 skipped, 0 failed" not in done.stderr:
        raise RuntimeError(f"vo-batch failed (exit {done.returncode}):\n{done.stderr}")
    return wall_s


app = typer.Typer(add_completion=False)


@app.command()
def main(
    out: Annotated[Path, typer.Option("--out")] = Path("bench/results/batch.json"),
    rounds: Annotated[int, typer.Option("--rounds")] = 3,
) -> None:
    model = shipped_model_dirs()[0]
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "synth"
        names = [f"{k:02d}" for k in range(VIDEOS)]
        generate_dataset(data, sequences=names, frames=FRAMES, seed=0, width=WIDTH, height=HEIGHT, video=True)
        load_before = machine_load()
        walls: dict[int, list[float]] = {1: [], 2: []}
        single_thread: list[float] = []  # 1 worker held to one thread: how the engine itself scales
        for round_index in range(rounds):
            for workers in (1, 2) if round_index % 2 == 0 else (2, 1):
                walls[workers].append(run_batch(data / "videos", Path(tmp) / "out", model, workers))
                print(f"round {round_index}: {workers} worker(s) {walls[workers][-1]:.1f} s", flush=True)
            single_thread.append(run_batch(data / "videos", Path(tmp) / "out", model, 1, threads=1))
            print(f"round {round_index}: 1 worker, 1 thread {single_thread[-1]:.1f} s", flush=True)
        load_after = machine_load()
    medians = {w: statistics.median(v) for w, v in walls.items()}
    pairwise = [one / two for one, two in zip(walls[1], walls[2])]
    report = {
        "what": f"vo-batch --force on {VIDEOS} synthetic videos ({WIDTH}x{HEIGHT}, {FRAMES} frames), shipped model, "
        "whole-command wall time, 1 local worker against 2",
        "command": command_line(),
        "machine": machine(),
        "load_before": load_before,
        "load_after": load_after,
        "wall_s": {str(w): [round(x, 2) for x in v] for w, v in walls.items()},
        "median_wall_s": {str(w): round(m, 2) for w, m in medians.items()},
        "videos_per_s": {str(w): round(VIDEOS / m, 3) for w, m in medians.items()},
        "speedup_2_over_1": round(medians[1] / medians[2], 3),
        "speedup_pairwise_median": round(statistics.median(pairwise), 3),
        "target": 1.6,
        # One worker on the default two threads already keeps part of the second core busy (OpenCV's
        # warps and onnxruntime run in parallel): against one held to one thread, two workers show
        # what the engine adds.
        "wall_s_1_worker_1_thread": [round(x, 2) for x in single_thread],
        "speedup_2_over_1_single_thread": round(statistics.median(single_thread) / medians[2], 3),
    }
    write_report(out, report)
    print(
        f"2 workers: {report['speedup_2_over_1']}x the throughput of 1 (target 1.6); "
        f"{report['speedup_2_over_1_single_thread']}x that of 1 held to one thread"
    )


if __name__ == "__main__":
    app()
