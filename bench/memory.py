"""Flat memory: the peak resident memory of the real ``vo-run`` over 300 frames against 3000 frames.

Renders one synthetic drive of ``--frames`` frames at 384x128 (``generate_dataset``, KITTI layout
and an mp4 of the same drive; kept in ``--workdir`` for the next run), exports a seeded random
model of the ``dis`` preset (DIS medium, hidden 128, 384x128), and runs ``vo-run`` in a
subprocess on each source (the KITTI sequence folder and the video) with ``--max-frames 300``
and without a limit, alternating the lengths and flipping their order every repetition. Every
writer runs (``--origin`` places the GeoJSON and adds the CSV's lat,lon). Peak RSS is the kernel's ``ru_maxrss`` of the
process (``os.wait4``); VmRSS is also sampled while it runs, and the peak in each quarter of the
long run shows whether memory creeps up with the stream.

    python bench/memory.py --out bench/results/memory.json
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Annotated

import typer
from common import (
    command_line,
    export_random_model,
    machine,
    machine_load,
    median,
    run_vo,
    synthetic_drive,
    write_report,
)

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.training.config import build_model_config, load_preset

app = make_app(__doc__)
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-memory"
ORIGIN = "48.137,11.575"


def quarter_peaks_mib(samples: list[tuple[float, int]]) -> list[float]:
    """Peak sampled VmRSS in each quarter of a run (MiB): equal values mean memory stayed flat."""
    if not samples:
        return []
    end = samples[-1][0]
    quarters = [[rss for t, rss in samples if q * end / 4 <= t <= (q + 1) * end / 4] for q in range(4)]
    return [round(max(q) / 1024, 1) if q else None for q in quarters]


@app.command()
@reports_errors("bench/memory.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    workdir: Annotated[
        Path, typer.Option(help="Synthetic frames, model and trajectory files.")
    ] = DEFAULT_WORKDIR,
    short: Annotated[int, typer.Option(help="Frames of the short run.")] = 300,
    frames: Annotated[int, typer.Option(help="Frames of the long run (the rendered drive).")] = 3000,
    width: Annotated[int, typer.Option(help="Image and model width.")] = 384,
    height: Annotated[int, typer.Option(help="Image and model height.")] = 128,
    repeats: Annotated[int, typer.Option(help="Runs of each length and source.")] = 2,
    threads: Annotated[int, typer.Option(help="vo-run --threads.")] = 2,
) -> None:
    """Peak RSS of vo-run over a short and a long stream of the same drive."""
    load_start = machine_load()
    started = time.perf_counter()
    data = workdir / "data"
    seq_dir, video, render_s = synthetic_drive(data, frames=frames, width=width, height=height)

    config = build_model_config(load_preset("dis")["model"], {"width": width, "height": height})
    _, model_dir = export_random_model(config, workdir / "model")

    sources = {"kitti_folder": seq_dir, "video": video}
    runs: dict[str, dict[int, list]] = {name: {short: [], frames: []} for name in sources}
    for repeat in range(repeats):
        lengths = [short, frames] if repeat % 2 == 0 else [frames, short]
        for name, source in sources.items():
            for length in lengths:
                prefix = workdir / "out" / f"{name}_{length}"
                prefix.parent.mkdir(parents=True, exist_ok=True)
                args = [
                    str(source),
                    "--model",
                    str(model_dir),
                    "--out",
                    str(prefix),
                    "--threads",
                    str(threads),
                ]
                args += ["--origin", ORIGIN] + (["--max-frames", str(length)] if length < frames else [])
                run = run_vo(args)
                print(
                    f"{name:12s} {run.frames:5d} frames: peak RSS {run.peak_rss_kib / 1024:6.1f} MiB, "
                    f"{run.fps:6.1f} fps",
                    flush=True,
                )
                runs[name][length].append(run)

    results = {}
    for name, by_length in runs.items():
        peak = {n: median([r.peak_rss_kib / 1024 for r in rs]) for n, rs in by_length.items()}
        results[name] = {
            "source": str(sources[name]),
            "peak_rss_mib": {str(n): p for n, p in peak.items()},
            "peak_rss_mib_samples": {
                str(n): [r.peak_rss_kib / 1024 for r in rs] for n, rs in by_length.items()
            },
            "growth_mib": peak[frames] - peak[short],
            "growth_pct": 100.0 * (peak[frames] - peak[short]) / peak[short],
            "long_run_quarter_peak_rss_mib": quarter_peaks_mib(by_length[frames][0].rss_samples_kib),
            "frames": {str(n): rs[0].frames for n, rs in by_length.items()},
            "fps": {str(n): median([r.fps for r in rs]) for n, rs in by_length.items()},
            "wall_s": {str(n): median([r.wall_s for r in rs]) for n, rs in by_length.items()},
            "argv": {str(n): rs[0].argv for n, rs in by_length.items()},
        }
    report = {
        "bench": "memory",
        "command": command_line(),
        "machine": machine(),
        "load": {"start": load_start, "end": machine_load()},
        "model": config.to_dict(),
        "render": {"frames": frames, "width": width, "height": height, "seconds": render_s},
        "repeats": repeats,
        "threads": threads,
        "seconds": time.perf_counter() - started,
        "results": results,
    }
    write_report(out, report)
    print(
        f"{'source':12s} {'peak ' + str(short):>10s} {'peak ' + str(frames):>10s} {'growth':>8s}  quarters of the long run"
    )
    for name, r in results.items():
        p = r["peak_rss_mib"]
        print(
            f"{name:12s} {p[str(short)]:8.1f}MB {p[str(frames)]:8.1f}MB {r['growth_mib']:+7.1f}MB  "
            f"{r['long_run_quarter_peak_rss_mib']}"
        )


if __name__ == "__main__":
    app()
