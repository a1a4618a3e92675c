"""Real time on the edge: fps and per-stage latency of the default ``vo-run`` with the shipped model.

The real ``vo-run`` (hybrid motion, the shipped model, every output file) on the dash video
(``solidWhiteRight.mp4``, 960x540 at 25 fps) and on the KITTI clip (sequence 06, 1226x370 gray
PNGs at 10 Hz), at ``--threads 1`` and 2, with ``--precision auto`` (what a bare ``vo-run``
runs) and ``fp32`` beside it; ``--motions hybrid,deepvo`` adds the head on every pair, where
the head's precision shows. The runs alternate: each repetition goes once through every case,
its order rotated, so a busy spell of the shared machine falls on all cases alike; medians and
bests are quoted, and the machine's load is recorded before, between and after. The fps is
vo-run's own summary line (the stream, model loading excluded). To time a commit while the
checkout has work in progress, put an unpacked ``git archive`` of it first on ``PYTHONPATH`` and
name its commit with ``--snapshot-of`` (recorded under ``code``).

    python bench/realtime.py --out bench/results/realtime.json
"""

from __future__ import annotations

import itertools
import os
import re
import subprocess
import tempfile
from pathlib import Path
from typing import Annotated

import typer
from common import KITTI_CLIP, command_line, machine, machine_load, median, run_vo, write_report

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import InputError

app = make_app(__doc__)
DASH = KITTI_CLIP.parent / "video" / "solidWhiteRight.mp4"
SOURCES = {"dash": DASH, "kitti_clip": KITTI_CLIP / "sequences" / "06"}
# The head vo-run's first line names, and why: "head int8 (auto: this CPU has avx2)".
_HEAD = re.compile(r"head (\w+) \(([^)]*)\)")


@app.command()
@reports_errors("bench/realtime.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    repeats: Annotated[int, typer.Option(help="Runs of each case.")] = 3,
    threads: Annotated[str, typer.Option(help="Comma-separated --threads values.")] = "1,2",
    precisions: Annotated[str, typer.Option(help="Comma-separated --precision values.")] = "auto,fp32",
    motions: Annotated[
        str, typer.Option(help="Comma-separated --motion values (deepvo runs the head on every pair).")
    ] = "hybrid",
    snapshot_of: Annotated[
        str | None, typer.Option(help="The commit the PYTHONPATH snapshot was archived from, for the record.")
    ] = None,
) -> None:
    missing = [str(path) for path in SOURCES.values() if not path.exists()]
    if missing:
        raise InputError(f"the bench needs ../shared/data beside the checkout; missing {', '.join(missing)}")
    cases = list(
        itertools.product(
            SOURCES, [int(t) for t in threads.split(",")], precisions.split(","), motions.split(",")
        )
    )
    runs: dict[tuple, list] = {case: [] for case in cases}
    # The code vo-run runs: this checkout's commit, or a snapshot put first on PYTHONPATH.
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    code = {"commit": snapshot_of or commit.stdout.strip(), "pythonpath": os.environ.get("PYTHONPATH")}
    loads = [machine_load()]
    with tempfile.TemporaryDirectory() as work:
        for repeat in range(repeats):
            shift = repeat % len(cases)
            for source, n, precision, motion in cases[shift:] + cases[:shift]:
                prefix = Path(work) / f"{source}_{n}_{precision}_{motion}"
                runs[(source, n, precision, motion)].append(
                    run_vo(
                        [
                            str(SOURCES[source]),
                            "--out",
                            str(prefix),
                            "--threads",
                            str(n),
                            "--precision",
                            precision,
                            "--motion",
                            motion,
                        ]
                    )
                )
            loads.append(machine_load())
            print(f"repeat {repeat + 1}/{repeats}: load {loads[-1]['loadavg']}", flush=True)
    results = []
    for (source, n, precision, motion), done in runs.items():
        head = _HEAD.search(done[0].stderr.splitlines()[0])
        results.append(
            {
                "source": source,
                "path": str(SOURCES[source]),
                "threads": n,
                "precision": precision,
                "motion": motion,
                "head": head.group(1) if head else None,
                "why": head.group(2) if head else None,
                "frames": done[0].frames,
                "fps": [run.fps for run in done],
                "fps_median": median([run.fps for run in done]),
                "fps_best": max(run.fps for run in done),
                "stage_ms_median": {
                    stage: median([run.stage_ms[stage] for run in done]) for stage in done[0].stage_ms
                },
                "distance_m": re.search(r"distance ([\d.]+) m", done[0].stderr).group(1),
            }
        )
        print(
            f"{source:10s} {motion:6s} threads {n} {precision:4s} (head {results[-1]['head']}): "
            f"{results[-1]['fps_median']:.1f} fps median, {results[-1]['fps_best']:.1f} best; "
            + ", ".join(f"{s} {ms:.2f}" for s, ms in results[-1]["stage_ms_median"].items())
        )
    write_report(
        out,
        {
            "bench": "realtime",
            "command": command_line(),
            "machine": machine(),
            "code": code,
            "load": loads,
            "repeats": repeats,
            "results": results,
        },
    )


if __name__ == "__main__":
    app()
