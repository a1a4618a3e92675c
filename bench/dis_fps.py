"""DIS end to end: frames per second of the real ``vo-run`` with a DIS model, and its per-stage latency.

The whole pipeline per frame: decode, ``preprocess_frame``, DIS flow (OpenCV), the head on
onnxruntime and every writer (CSV, KITTI, TUM and GeoJSON, placed by ``--origin``). Models are seeded
random exports (timing does not depend on weight values): DIS medium at 640x192 with the ``dis``
preset's hidden 128 and with the seed's hidden 1000, each also with ``vo-export --int8``'s head
(calibrated on the drive's DIS flows; random weights, so no gate), and the ``dis`` preset as it
ships (384x128, hidden 128) for comparison. ``--threads 1,2`` runs every case at each thread
count, so that they are compared within one run. Sources: a synthetic 1241x376 drive (``generate_dataset``) as an mp4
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
    OtherWork,
    command_line,
    export_random_model,
    int8_copy,
    machine,
    machine_load,
    median,
    run_vo,
    synthetic_drive,
    write_report,
)

from deepvo.runtime.camera.intrinsics import KITTI_INTRINSICS
from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import InputError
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
    "640x192_h128_int8": (640, 192, 128),
    "640x192_h1000": (640, 192, 1000),
    "640x192_h1000_int8": (640, 192, 1000),
    "384x128_h128": (384, 128, 128),
}
# Models whose head is quantised as vo-export --int8 does, calibrated on the drive's DIS flows.
INT8_MODELS = {"640x192_h128_int8", "640x192_h1000_int8"}
CALIBRATION_PAIRS = 8


def calibration_flows(model_dir: Path, seq_dir: Path) -> list:
    """DIS flows of the drive's first pairs, through the runtime's session, to calibrate an int8 head."""
    from deepvo.runtime.files import read_image
    from deepvo.runtime.model.preprocess import preprocess_frame
    from deepvo.runtime.model.session import VisualOdometer
    from deepvo.runtime.sources.kitti import list_images

    odometer = VisualOdometer(model_dir=model_dir, provider="cpu")
    config = odometer.manifest.model
    frames = [
        preprocess_frame(read_image(path), width=config.width, height=config.height)
        for path in list_images(seq_dir / "image_0")[: CALIBRATION_PAIRS + 1]
    ]
    odometer.prime(frames[0])
    return [odometer.step(frame)[1][0] for frame in frames[1:]]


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
    threads: Annotated[
        str, typer.Option(help="vo-run --threads (onnxruntime), one run per value, e.g. 1,2.")
    ] = "2",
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
        if name in INT8_MODELS:
            model_dirs[name] = int8_copy(
                model_dirs[name],
                workdir / "models" / name / "export_int8",
                flows=calibration_flows(model_dirs[name], seq_dir),
                source=f"{seq_dir} frames 0 to {CALIBRATION_PAIRS}",
            )

    thread_counts = [int(t) for t in threads.split(",")]
    cases = [(m, s, t) for m in names for s in sources for t in thread_counts]
    runs: dict[tuple[str, str, int], list] = {case: [] for case in cases}
    other = OtherWork()
    with other.paused("every vo-run case"):
        for repeat in range(repeats):
            shift = repeat * len(cases) // max(1, repeats)
            for model, source, count in cases[shift:] + cases[:shift]:
                prefix = workdir / "out" / f"{model}_{source}"
                prefix.parent.mkdir(parents=True, exist_ok=True)
                run = run_vo(
                    [str(sources[source]), "--model", str(model_dirs[model]), "--out", str(prefix)]
                    + ["--threads", str(count), "--origin", ORIGIN]
                )
                print(
                    f"{model:18s} {source:16s} threads {count} {run.frames:4d} frames {run.fps:6.1f} fps",
                    flush=True,
                )
                runs[(model, source, count)].append(run)

    results = {}
    for (model, source, count), rs in runs.items():
        key = f"{model}/{source}" + (f"/threads{count}" if len(thread_counts) > 1 else "")
        results[key] = {
            "model": model,
            "threads": count,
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
        "other_work": other.record(),
        "goal_fps": GOAL_FPS,
        "threads": thread_counts,
        "int8_models": sorted(INT8_MODELS & set(names)),
        "models": {name: configs[name].to_dict() for name in names},
        "render": {"frames": frames, "width": WIDTH, "height": HEIGHT, "seconds": render_s},
        "repeats": repeats,
        "seconds": time.perf_counter() - started,
        "results": results,
    }
    write_report(out, report)
    print(
        f"{'model':18s} {'source':16s} {'thr':>3s} {'fps':>6s}  "
        + "  ".join(f"{s + ' ms':>13s}" for s in STAGES)
    )
    for r in results.values():
        print(
            f"{r['model']:18s} {r['source']:16s} {r['threads']:3d} {r['fps']:6.1f}  "
            + "  ".join(f"{r['stage_ms'][s]:13.2f}" for s in STAGES)
        )


if __name__ == "__main__":
    app()
