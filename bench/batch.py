"""vo-batch's throughput on 8 short videos, 1 local Dask worker against 2, and where the seconds go.

Eight synthetic drives (vo-synth, 384x128, 60 frames each) are run by the real ``vo-batch`` command
with ``--force`` (so every video runs, none is skipped), ``--workers 1`` and ``--workers 2`` taking
turns, the order swapping every round; each worker's threads are vo-batch's default (the physical
cores divided among the workers: 2 for one worker, 1 each for two). A run's time is the whole
command's wall time: imports, the cluster's start with the model loaded per worker, the summary and
the shut-down included. Medians over the rounds; the pairwise ratios show the spread.

Where the seconds go, measured in the same rounds:

* ``cpu_s``: the user + system seconds of the command and all its workers (the OS's accounting of
  the finished processes): what the batch costs the machine, whatever the load;
* ``startup_s``: the same command on as many 3-frame videos as it has workers: everything but the
  videos' work (imports, cluster, model, summary, shut-down);
* ``video_s``: each video's seconds on its worker (summary.csv's ``wall_s``), summed per run;
  ``no_startup_ceiling`` = the 1-worker sum / (the 2-worker sum / 2): the ratio the two would
  reach if starting cost nothing and the workers were evenly loaded;
* ``selfcal_s``: the self-calibration pre-pass alone (one thread) per video, part of ``video_s``;
* ``one_worker_cores``: the cores one worker keeps busy on its videos with its two threads,
  (cpu_s - startup cpu_s) / (wall - startup wall): what a second worker can add is 2 minus it;
* the same command with Dask's default start method (``spawn``: each worker a fresh interpreter
  that imports the runtime again) instead of vo-batch's fork, and 1 worker held to ``--threads 1``.

Reproduces the recorded figure (on a quiet machine; see the load fields):

    python bench/batch.py --out bench/results/batch.json
"""

from __future__ import annotations

import csv
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from common import command_line, machine, machine_load, write_report

from deepvo.runtime.model.locate import shipped_model_dirs
from deepvo.runtime.sources.readers import parse_source
from deepvo.runtime.stream.selfcal_pass import calibrate_focal
from deepvo.runtime.synth import generate_dataset

VIDEOS, FRAMES, WIDTH, HEIGHT = 8, 60, 384, 128
STARTUP_FRAMES = 3
TARGET = 1.6
VO_BATCH = "from deepvo.runtime.cli.batch import main\nmain()\n"
# The same command with the engine's local workers started the way Dask starts them by default.
VO_BATCH_SPAWN = (
    "from deepvo.runtime.batch import dask_engine\n"
    "dask_engine.LOCAL_CONFIG = dask_engine.LOCAL_CONFIG | {'distributed.worker.multiprocessing-method': 'spawn'}\n"
    + VO_BATCH
)


def children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_batch(
    videos: Path, out: Path, model: Path, workers: int, *, threads: int | None = None, code: str = VO_BATCH
) -> dict[str, Any]:
    """One ``vo-batch --force`` over ``videos``: its wall and CPU seconds, and each video's seconds on its worker."""
    argv = [sys.executable, "-c", code, str(videos), "--out", str(out), "--model", str(model)]
    argv += ["--workers", str(workers), "--force"] + ([] if threads is None else ["--threads", str(threads)])
    count = len(list(videos.glob("*.mp4")))
    cpu_before, start = children_cpu_s(), time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True)
    wall_s, cpu_s = time.perf_counter() - start, children_cpu_s() - cpu_before
    if done.returncode != 0 or f"{count} done, 0 skipped, 0 failed" not in done.stderr:
        raise RuntimeError(f"vo-batch failed (exit {done.returncode}):\n{done.stderr}")
    with open(out / "summary.csv", newline="") as handle:
        video_s = [float(row["wall_s"]) for row in csv.DictReader(handle)]
    return {"wall_s": wall_s, "cpu_s": cpu_s, "video_s": sum(video_s)}


def selfcal_seconds(videos: Path) -> list[float]:
    """The self-calibration pre-pass of each video, alone, on one OpenCV thread (as each of two workers runs it)."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return [calibrate_focal(parse_source(str(v))).seconds for v in sorted(videos.glob("*.mp4"))]
    finally:
        cv2.setNumThreads(threads)


def med(values: list[float]) -> float:
    return round(statistics.median(values), 2)


app = typer.Typer(add_completion=False)


@app.command()
def main(
    out: Annotated[Path, typer.Option("--out")] = Path("build/bench/batch.json"),
    rounds: Annotated[int, typer.Option("--rounds")] = 5,
) -> None:
    model = shipped_model_dirs()[0]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        names = [f"{k:02d}" for k in range(VIDEOS)]
        generate_dataset(
            tmp / "synth", sequences=names, frames=FRAMES, seed=0, width=WIDTH, height=HEIGHT, video=True
        )
        videos = tmp / "synth" / "videos"
        tiny = {}
        for workers in (1, 2):
            root = tmp / f"tiny{workers}"
            generate_dataset(
                root,
                sequences=names[:workers],
                frames=STARTUP_FRAMES,
                seed=0,
                width=WIDTH,
                height=HEIGHT,
                video=True,
            )
            tiny[workers] = root / "videos"
        selfcal = selfcal_seconds(videos)
        load_before = machine_load()
        runs: dict[str, list[dict[str, Any]]] = {}

        def timed(name: str, *args, **kwargs) -> None:
            runs.setdefault(name, []).append(run_batch(*args, **kwargs))
            print(f"round {round_index}: {name} {runs[name][-1]['wall_s']:.1f} s", flush=True)

        for round_index in range(rounds):
            for workers in (1, 2) if round_index % 2 == 0 else (2, 1):
                timed(str(workers), videos, tmp / "out", model, workers)
                timed(f"startup_{workers}", tiny[workers], tmp / "out_tiny", model, workers)
            for workers in (1, 2) if round_index % 2 == 0 else (2, 1):
                timed(f"spawn_{workers}", videos, tmp / "out", model, workers, code=VO_BATCH_SPAWN)
            timed("1_thread_1", videos, tmp / "out", model, 1, threads=1)
        load_after = machine_load()

    def column(name: str, key: str) -> list[float]:
        return [round(run[key], 2) for run in runs[name]]

    wall = {name: column(name, "wall_s") for name in runs}
    medians = {name: med(values) for name, values in wall.items()}
    cpu = {name: med(column(name, "cpu_s")) for name in runs}
    video = {name: med(column(name, "video_s")) for name in ("1", "2")}
    busy = [
        (run["cpu_s"] - start["cpu_s"]) / (run["wall_s"] - start["wall_s"])
        for run, start in zip(runs["1"], runs["startup_1"])
    ]
    report = {
        "what": f"vo-batch --force on {VIDEOS} synthetic videos ({WIDTH}x{HEIGHT}, {FRAMES} frames), shipped model, "
        "whole-command wall time, 1 local worker against 2 (each with vo-batch's default threads)",
        "command": command_line(),
        "machine": machine(),
        "load_before": load_before,
        "load_after": load_after,
        "rounds": rounds,
        "wall_s": {name: wall[name] for name in ("1", "2")},
        "median_wall_s": {name: medians[name] for name in ("1", "2")},
        "videos_per_s": {name: round(VIDEOS / medians[name], 3) for name in ("1", "2")},
        "speedup_2_over_1": round(medians["1"] / medians["2"], 3),
        "speedup_pairwise": [round(one / two, 3) for one, two in zip(wall["1"], wall["2"])],
        "target": TARGET,
        "profile": {
            "cpu_s": {name: cpu[name] for name in ("1", "2", "startup_1", "startup_2")},
            "startup_s": {"1": medians["startup_1"], "2": medians["startup_2"]},
            "startup_wall_s": {"1": wall["startup_1"], "2": wall["startup_2"]},
            "video_s": video,
            "no_startup_ceiling": round(video["1"] / (video["2"] / 2), 3),
            "selfcal_s": {"median": med(selfcal), "sum": round(sum(selfcal), 2)},
            "one_worker_cores": round(statistics.median(busy), 2),
        },
        "spawn": {
            "what": "the same command with Dask's default start method (spawn) instead of vo-batch's fork",
            "wall_s": {"1": wall["spawn_1"], "2": wall["spawn_2"]},
            "median_wall_s": {"1": medians["spawn_1"], "2": medians["spawn_2"]},
            "cpu_s": {"1": cpu["spawn_1"], "2": cpu["spawn_2"]},
            "speedup_2_over_1": round(medians["spawn_1"] / medians["spawn_2"], 3),
        },
        "one_worker_one_thread": {
            "wall_s": wall["1_thread_1"],
            "cpu_s": cpu["1_thread_1"],
            "speedup_2_over_it": round(medians["1_thread_1"] / medians["2"], 3),
        },
    }
    write_report(out, report)
    print(
        f"2 workers: {report['speedup_2_over_1']}x the throughput of 1 (target {TARGET}); start-up "
        f"{medians['startup_1']} / {medians['startup_2']} s; without it at most {report['profile']['no_startup_ceiling']}x; "
        f"one worker keeps {report['profile']['one_worker_cores']} cores busy; with spawn {report['spawn']['speedup_2_over_1']}x"
    )


if __name__ == "__main__":
    app()
