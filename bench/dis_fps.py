"""DIS end to end: frames per second of the real ``vo-run`` with a DIS model, and its per-stage latency.

The whole pipeline per frame: decode, ``preprocess_frame``, DIS flow (OpenCV), the head on
onnxruntime and every writer (CSV, KITTI, TUM and, with ``--origin``, GeoJSON). Models are seeded
random exports (timing does not depend on weight values): DIS medium at 640x192 with the ``dis``
preset's hidden 128 and with the seed's hidden 1000, and the ``dis`` preset as it ships (384x128,
hidden 128) for comparison. Sources: a synthetic 1241x376 drive (``generate_dataset``) as an mp4
(camera 2, colour) and as a KITTI sequence folder (camera 0, gray PNG), and the real KITTI clip
(sequence 06, 1226x370 gray, 51 frames) when ``shared/data`` is beside the checkout. Every
(model, source) run is repeated, the order rotating each repetition; medians are quoted. vo-run's
fps counts the stream only (model loading excluded). A KITTI camera runs at 10 Hz.

    python bench/dis_fps.py --out bench/results/dis_fps.json
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Annotated

import typer
from common import (
    KITTI_CLIP,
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
from deepvo.runtime.core.camera import KITTI_INTRINSICS
from deepvo.runtime.core.errors import InputError
from deepvo.runtime.stream.pipeline import STAGES
from deepvo.training.config import build_model_config, load_preset

app = make_app(__doc__)
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-dis-fps"
ORIGIN = "48.137,11.575"
GOAL_FPS = 30.0
WIDTH, HEIGHT = KITTI_INTRINSICS.width, KITTI_INTRINSICS.height
# name: (width, height, hidden)
MODELS = {
    "640x192_h128": (640, 192, 128),
    "640x192_h1000": (640, 192, 1000),
    "384x128_h128": (384, 128, 128),
}


@app.command()
@reports_errors("bench/dis_fps.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    workdir: Annotated[
        Path, typer.Option(help="Synthetic drive, models (~600 MB for hidden 1000) and trajectory files.")
    ] = DEFAULT_WORKDIR,
    models: Annotated[str, typer.Option(help=f"Models, some of {', '.join(MODELS)}.")] = ",".join(MODELS),
    frames: Annotated[int, typer.Option(help="Frames of the synthetic drive.")] = 100,
    repeats: Annotated[int, typer.Option(help="Runs of each model on each source.")] = 2,
    threads: Annotated[int, typer.Option(help="vo-run --threads (onnxruntime).")] = 2,
    dis_preset: Annotated[str, typer.Option(help="DIS preset: ultrafast, fast or medium.")] = "medium",
) -> None:
    """vo-run fps and per-stage latency of DIS models on synthetic and real KITTI-size frames."""
    load_start = machine_load()
    started = time.perf_counter()
    names = [m.strip() for m in models.split(",") if m.strip()]
    unknown = [n for n in names if n not in MODELS]
    if unknown:
        raise InputError(f"unknown models {unknown}; expected some of {', '.join(MODELS)}")
    data = workdir / "data"
    seq_dir, video, render_s = synthetic_drive(data, frames=frames, width=WIDTH, height=HEIGHT)
    sources = {"synthetic_mp4": video, "synthetic_kitti": seq_dir}
    real = KITTI_CLIP / "sequences" / "06"
    if real.is_dir():
        sources["kitti_06"] = real

    base = load_preset("dis")["model"]
    configs, model_dirs = {}, {}
    for name in names:
        width, height, hidden = MODELS[name]
        configs[name] = build_model_config(
            base, {"width": width, "height": height, "hidden_size": hidden, "dis_preset": dis_preset}
        )
        _, model_dirs[name] = export_random_model(configs[name], workdir / "models" / name)

    cases = [(m, s) for m in names for s in sources]
    runs: dict[tuple[str, str], list] = {case: [] for case in cases}
    for repeat in range(repeats):
        shift = repeat * len(cases) // max(1, repeats)
        for model, source in cases[shift:] + cases[:shift]:
            prefix = workdir / "out" / f"{model}_{source}"
            prefix.parent.mkdir(parents=True, exist_ok=True)
            run = run_vo(
                [str(sources[source]), "--model", str(model_dirs[model]), "--out", str(prefix)]
                + ["--threads", str(threads), "--origin", ORIGIN]
            )
            print(f"{model:14s} {source:16s} {run.frames:4d} frames {run.fps:6.1f} fps", flush=True)
            runs[(model, source)].append(run)

    results = {}
    for (model, source), rs in runs.items():
        results[f"{model}/{source}"] = {
            "model": model,
            "source": source,
            "source_path": str(sources[source]),
            "frames": rs[0].frames,
            "fps": median([r.fps for r in rs]),
            "fps_samples": [r.fps for r in rs],
            "stage_ms": {s: median([r.stage_ms[s] for r in rs]) for s in STAGES},
            "peak_rss_mib": median([r.peak_rss_kib / 1024 for r in rs]),
            "meets_goal": median([r.fps for r in rs]) >= GOAL_FPS,
        }
    report = {
        "bench": "dis_fps",
        "command": command_line(),
        "machine": machine(),
        "load": {"start": load_start, "end": machine_load()},
        "goal_fps": GOAL_FPS,
        "threads": threads,
        "models": {name: configs[name].to_dict() for name in names},
        "render": {"frames": frames, "width": WIDTH, "height": HEIGHT, "seconds": render_s},
        "repeats": repeats,
        "seconds": time.perf_counter() - started,
        "results": results,
    }
    write_report(out, report)
    print(f"{'model':14s} {'source':16s} {'fps':>6s}  " + "  ".join(f"{s + ' ms':>13s}" for s in STAGES))
    for r in results.values():
        print(
            f"{r['model']:14s} {r['source']:16s} {r['fps']:6.1f}  "
            + "  ".join(f"{r['stage_ms'][s]:13.2f}" for s in STAGES)
        )


if __name__ == "__main__":
    app()
