"""vo-run against another install of it, alternating, on one source: the frames per second each reports.

A is this environment's ``vo-run``, B the one given (a virtual environment with an older commit
installed, e.g. from a ``git worktree``). The runs alternate, one warm-up each and then A B A B ...,
so a busy spell of the shared machine falls on both; the medians of vo-run's own fps (the stream,
model loading and the self-calibration pre-pass excluded) and of the whole process's wall time are
quoted, with the pairwise ratios and the machine's load before and after.

    python bench/speed_ab.py --b /tmp/base-venv/bin/vo-run --b-commit 9eaf7cc --out bench/results/speed_ab.json
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated

import typer
from common import (
    SHARED_DATA,
    VO_RUN,
    code_state,
    command_line,
    machine,
    machine_load,
    median,
    run_vo,
    write_report,
)

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import InputError

app = make_app(__doc__)
DASH = SHARED_DATA / "video" / "solidWhiteRight.mp4"


@app.command()
@reports_errors("bench/speed_ab.py")
def main(
    b: Annotated[Path, typer.Option(help="B: the other install's vo-run console script")],
    b_commit: Annotated[str, typer.Option(help="the commit B was installed from, for the record")],
    source: Annotated[Path, typer.Option(help="what both run on")] = DASH,
    pairs: Annotated[int, typer.Option(min=1, help="timed A-B pairs after the warm-ups")] = 6,
    out: Annotated[Path, typer.Option(help="the report")] = Path("build/bench/speed_ab.json"),
) -> None:
    """Time A (this checkout) and B (``--b``) alternating on ``--source``."""
    if not b.is_file():
        raise InputError(f"expected B's vo-run at {b}, found nothing")
    runs: dict[str, list] = {"A": [], "B": []}
    load_start = machine_load()
    with tempfile.TemporaryDirectory() as work:
        for k in range(pairs + 1):
            for name, script in (("A", VO_RUN), ("B", b)):
                run = run_vo([str(source), "--out", f"{work}/{name}"], vo_run=script)
                if k:  # the first of each is the warm-up
                    runs[name].append(run)
    fps = {name: [run.fps for run in rs] for name, rs in runs.items()}
    wall = {name: [run.wall_s for run in rs] for name, rs in runs.items()}
    report = {
        "bench": "speed_ab",
        "command": command_line(),
        "source": str(source),
        "A": {"vo_run": str(VO_RUN), "code": code_state()},
        "B": {"vo_run": str(b), "commit": b_commit},
        "fps": fps,
        "fps_median": {name: median(values) for name, values in fps.items()},
        "fps_ratio_A_over_B_pairwise": [a / b_ for a, b_ in zip(fps["A"], fps["B"])],
        "wall_s": wall,
        "wall_ratio_A_over_B_median": median([a / b_ for a, b_ in zip(wall["A"], wall["B"])]),
        "stage_ms": {name: [run.stage_ms for run in rs] for name, rs in runs.items()},
        "machine": machine(),
        "load": {"start": load_start, "end": machine_load()},
    }
    report["fps_ratio_A_over_B_median"] = median(report["fps_ratio_A_over_B_pairwise"])
    write_report(out, report)
    print(
        f"fps median A {report['fps_median']['A']:.1f}, B {report['fps_median']['B']:.1f}; "
        f"A/B {report['fps_ratio_A_over_B_median']:.3f} (pairwise median)"
    )


if __name__ == "__main__":
    app()
