"""Dask against Ray for vo-batch: start-up, memory per worker and throughput on 8 short videos, 2 workers.

Both engines run the same work: 2 worker processes, each loading the shipped model once (Dask: a
worker plugin; Ray: an actor), then the same 8 synthetic videos (384x128, 40 frames) through
``jobs.run_video``, vo-batch's per-video function. Each measurement is a fresh subprocess (one
engine at a time), the engines taking turns, ``--rounds`` each; medians.

* start-up: from nothing to both workers holding the model (cluster, processes, imports, model);
* memory: resident memory (VmRSS) of each worker process after the batch, and of all the
  engine's processes together (scheduler/nanny or GCS/raylet/...), this driver excluded;
* throughput: videos per second of the batch, after start-up.

    python bench/batch_engines.py --out bench/results/batch_engines.json   # needs dask and ray
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated

import typer
from common import command_line, machine, machine_load, write_report

from deepvo.runtime.batch.jobs import RunOptions, find_videos, plan_jobs, run_video
from deepvo.runtime.model.locate import shipped_model_dirs
from deepvo.runtime.synth import generate_dataset

WORKERS = 2
VIDEOS = 8


def _children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (from /proc)."""
    parents: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            parents.setdefault(ppid, []).append(int(entry.name))
    found, todo = [], [pid]
    while todo:
        kids = parents.get(todo.pop(), [])
        found += kids
        todo += kids
    return found


def _rss_mib(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _dask(jobs, options, fingerprint) -> dict:
    import dask  # noqa: F401
    from distributed import Client, LocalCluster

    from deepvo.runtime.batch.dask_engine import OdometerPlugin, _run_on_worker

    start = time.perf_counter()
    cluster = LocalCluster(
        n_workers=WORKERS, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=50
    )
    client = Client(cluster)
    client.register_plugin(OdometerPlugin(model_dir=options.model_dir, provider="cpu", threads=1))
    startup_s = time.perf_counter() - start
    worker_pids = list(client.run(os.getpid).values())
    start = time.perf_counter()
    results = client.gather(
        [client.submit(_run_on_worker, j, options, fingerprint, pure=False) for j in jobs]
    )
    batch_s = time.perf_counter() - start
    memory = _memory(worker_pids)
    client.close()
    cluster.close()
    return {"startup_s": startup_s, "batch_s": batch_s, "statuses": [r.status for r in results], **memory}


def _ray(jobs, options, fingerprint) -> dict:
    import ray
    from ray.util import ActorPool

    from deepvo.runtime.model.session import VisualOdometer

    @ray.remote(num_cpus=1)
    class Runner:
        def __init__(self, model_dir: str) -> None:
            self.odometer = VisualOdometer(model_dir=model_dir, provider="cpu", threads=1)

        def pid(self) -> int:
            return os.getpid()

        def run(self, job, opts, fp):
            return run_video(job, opts, self.odometer, fingerprint=fp)

    start = time.perf_counter()
    ray.init(num_cpus=WORKERS, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    runners = [Runner.remote(str(options.model_dir)) for _ in range(WORKERS)]
    worker_pids = ray.get([r.pid.remote() for r in runners])
    startup_s = time.perf_counter() - start
    start = time.perf_counter()
    pool = ActorPool(runners)
    results = list(pool.map_unordered(lambda a, j: a.run.remote(j, options, fingerprint), jobs))
    batch_s = time.perf_counter() - start
    memory = _memory(worker_pids)
    ray.shutdown()
    return {"startup_s": startup_s, "batch_s": batch_s, "statuses": [r.status for r in results], **memory}


def _memory(worker_pids: list[int]) -> dict:
    engine = [p for p in _children(os.getpid())]
    return {
        "worker_rss_mib": [round(_rss_mib(p), 1) for p in worker_pids],
        "engine_processes": len(engine),
        "engine_rss_mib": round(sum(_rss_mib(p) for p in engine), 1),
    }


def measure(engine: str, videos: Path, out: Path) -> dict:
    """One engine's start-up, batch and memory (run in a fresh process)."""
    model_dir = shipped_model_dirs()[0]
    options = RunOptions(model_dir=model_dir)
    jobs = plan_jobs(find_videos([str(videos)]), out)
    fingerprint = options.fingerprint()
    return (_dask if engine == "dask" else _ray)(jobs, options, fingerprint)


app = typer.Typer(add_completion=False)


@app.command()
def main(
    out: Annotated[Path, typer.Option("--out")] = Path("build/bench/batch_engines.json"),
    rounds: Annotated[int, typer.Option("--rounds")] = 3,
    one: Annotated[str | None, typer.Option("--one", hidden=True)] = None,
    videos: Annotated[Path | None, typer.Option("--videos", hidden=True)] = None,
) -> None:
    if one is not None:  # the measuring subprocess
        with tempfile.TemporaryDirectory() as tmp:
            print(json.dumps(measure(one, videos, Path(tmp))))
        return
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "synth"
        names = [f"{k:02d}" for k in range(VIDEOS)]
        generate_dataset(data, sequences=names, frames=40, seed=0, width=384, height=128, video=True)
        load_before = machine_load()
        runs: dict[str, list[dict]] = {"dask": [], "ray": []}
        for round_index in range(rounds):
            order = ("dask", "ray") if round_index % 2 == 0 else ("ray", "dask")
            for engine in order:
                argv = [sys.executable, __file__, "--one", engine, "--videos", str(data / "videos")]
                done = subprocess.run(argv, capture_output=True, text=True, check=True)
                runs[engine].append(json.loads(done.stdout.strip().splitlines()[-1]))
                print(engine, runs[engine][-1], flush=True)
        load_after = machine_load()
    summary = {}
    for engine, results in runs.items():
        summary[engine] = {
            "startup_s": round(statistics.median(r["startup_s"] for r in results), 2),
            "batch_s": round(statistics.median(r["batch_s"] for r in results), 2),
            "videos_per_s": round(VIDEOS / statistics.median(r["batch_s"] for r in results), 3),
            "worker_rss_mib": round(statistics.median(m for r in results for m in r["worker_rss_mib"]), 1),
            "engine_rss_mib": round(statistics.median(r["engine_rss_mib"] for r in results), 1),
            "engine_processes": statistics.median(r["engine_processes"] for r in results),
        }
    report = {
        "what": f"{VIDEOS} synthetic videos (384x128, 40 frames), {WORKERS} workers, shipped model, 1 thread each",
        "command": command_line(),
        "machine": machine(),
        "load_before": load_before,
        "load_after": load_after,
        "summary": summary,
        "runs": runs,
    }
    write_report(out, report)


if __name__ == "__main__":
    app()
