"""What encoder caching gains: the runtime's flow with the split RAFT graphs against the one flow graph.

vo-export writes RAFT as an encoder graph (run once per frame) and an update graph (once per pair);
exports before the split hold one flow graph that encodes both frames of every pair. Both forms of
one seeded random model (``export_model(split_flow=True/False)``; raft_small with 6 iterations and
raft_large with 12, as the edge and seed presets; timing does not depend on weight values) step
the same preprocessed frames of a synthetic drive through ``VisualOdometer``, taking turns, the
order alternating each round. The flow stage's time is kept (the head is the same graph in both).
On a shared machine whole stretches run slower, so besides the two medians the gain is quoted as the
median of the per-round ratios (unsplit time over split time of the same round), which cancels a
slow stretch that both sides of a round share. The split is kept if it saves at least 5 %.

    python bench/encoder_cache.py --out bench/results/encoder_cache.json
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from common import OtherWork, command_line, describe, machine, machine_load, median, write_report

from deepvo.export.exporter import export_model
from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.files import read_image
from deepvo.runtime.model.config import FlowConfig, ModelConfig
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.model.session import VisualOdometer
from deepvo.runtime.sources.kitti import open_sequence
from deepvo.runtime.synth import generate_dataset

app = make_app(__doc__)
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-encoder-cache"
GOAL = 0.05
ITERS = {"raft_small": 6, "raft_large": 12}  # the edge and seed presets' iterations, as the other benches
ROUNDS = {"raft_small": 30, "raft_large": 12}
FORMS = ("split", "unsplit")


@app.command()
@reports_errors("bench/encoder_cache.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    workdir: Annotated[Path, typer.Option(help="Exports and frames.")] = DEFAULT_WORKDIR,
    backends: Annotated[str, typer.Option(help="RAFT variants.")] = "raft_small,raft_large",
    threads: Annotated[int, typer.Option(help="onnxruntime intra-op threads.")] = 2,
    width: Annotated[int, typer.Option(help="Model width.")] = 640,
    height: Annotated[int, typer.Option(help="Model height.")] = 192,
) -> None:
    import torch

    from deepvo.training.model import DeepVO

    load_start = machine_load()
    other = OtherWork()
    started = time.perf_counter()
    names = [b.strip() for b in backends.split(",") if b.strip()]
    count = max(ROUNDS[n] for n in names) + 2
    data = workdir / "frames"
    if not (data / "sequences" / "00").is_dir() or len(open_sequence(data, "00").image_paths) < count:
        generate_dataset(data, sequences=["00"], frames=count, seed=0)
    frames = [
        preprocess_frame(read_image(p), width=width, height=height)
        for p in open_sequence(data, "00").image_paths[:count]
    ]
    results = {}
    for name in names:
        torch.manual_seed(0)
        # A small head: only the flow stage is timed, and a large head would only slow the export.
        config = ModelConfig(
            width=width,
            height=height,
            flow=FlowConfig(backend=name, iters=ITERS[name], weights="none"),
            hidden_size=16,
        )
        model = DeepVO(config=config, load_flow_weights=False).eval()
        odometers = {}
        for form in FORMS:
            folder = workdir / name / form
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir(parents=True)
            export_model(model, folder, camera=0, state_reset_period=4, split_flow=form == "split")
            odometers[form] = VisualOdometer(model_dir=folder, provider="cpu", threads=threads)
            odometers[form].prime(frames[0])
        times: dict[str, list[float]] = {form: [] for form in FORMS}
        largest_difference = 0.0
        with other.paused(name):
            for r in range(ROUNDS[name] + 1):  # round 0 warms up
                flows = {}
                for form in FORMS if r % 2 == 0 else FORMS[::-1]:
                    time.sleep(0.02)  # the other session's threads settle
                    _, flows[form] = odometers[form].step(frames[r + 1])
                    if r:
                        times[form].append(odometers[form].last_step_s["flow"])
                largest_difference = max(
                    largest_difference, float(np.abs(flows["split"] - flows["unsplit"]).max())
                )
        ratios = [u / s for u, s in zip(times["unsplit"], times["split"])]
        saving = 1.0 - 1.0 / median(ratios)
        results[name] = {
            "iters": ITERS[name],
            "rounds": ROUNDS[name],
            "split_flow_s": describe(times["split"]),
            "unsplit_flow_s": describe(times["unsplit"]),
            "per_round_unsplit_over_split": [round(x, 4) for x in ratios],
            "speedup_median_of_ratios": median(ratios),
            "speedup_ratio_of_medians": median(times["unsplit"]) / median(times["split"]),
            "saving_fraction": saving,
            "meets_goal": saving >= GOAL,
            "max_abs_flow_difference_px": largest_difference,
        }
        print(
            f"{name}: flow {1000 * median(times['unsplit']):.0f} ms unsplit, {1000 * median(times['split']):.0f} ms "
            f"split; per-round speed-up {median(ratios):.3f}x (saves {100 * saving:.1f} %); "
            f"flows agree to {largest_difference:.1e} px",
            flush=True,
        )
    write_report(
        out,
        {
            "bench": "encoder_cache",
            "command": command_line(),
            "machine": machine(),
            "load": {"start": load_start, "end": machine_load()},
            "other_work": other.record(),
            "threads": threads,
            "resolution": [width, height],
            "goal_saving_fraction": GOAL,
            "seconds": time.perf_counter() - started,
            "results": results,
            "note": "random weights; both forms use the gather correlation lookup (export/correlation.py)",
        },
    )


if __name__ == "__main__":
    app()
