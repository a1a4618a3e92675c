"""Where a DIS model's frame time goes at 640x192: decode, preprocess, DIS per preset, and the head by operator.

In one process, on the frames of a synthetic drive (gray KITTI-layout PNGs): PNG decode and
``preprocess_frame``; OpenCV DIS (``DisFlow``) at each preset with 1 and 2 OpenCV threads; and the
head graph of a random ``dis``-preset model (640x192, hidden 128) in float32 and with
``vo-export --int8``'s recipe, at 1 and 2 onnxruntime threads, with onnxruntime's profiler summing
kernel time per operator type. The cases take turns round by round; medians are quoted. Random
weights: the cost does not depend on them.

    python bench/dis_profile.py --out bench/results/dis_profile.json
"""

from __future__ import annotations

import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import onnxruntime as ort
import typer
from common import (
    OtherWork,
    command_line,
    describe,
    export_random_model,
    int8_copy,
    machine,
    machine_load,
    median,
    synthetic_drive,
    write_report,
)

from deepvo.runtime.camera.intrinsics import KITTI_INTRINSICS
from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.files import read_image
from deepvo.runtime.model.config import DIS_PRESETS
from deepvo.runtime.model.contract import HEAD_INPUTS
from deepvo.runtime.model.flow_dis import DisFlow
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.sources.kitti import list_images
from deepvo.training.config import build_model_config, load_preset

app = make_app(__doc__)
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-dis-profile"
WIDTH, HEIGHT = 640, 192
THREADS = (1, 2)


def head_session(path: Path, threads: int, profile_prefix: Path) -> ort.InferenceSession:
    """A session set up as the runtime's (sleeping threads, all optimisations), with profiling on."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.enable_profiling = True
    options.profile_file_prefix = str(profile_prefix)
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def kernel_ms_by_op(profile: Path, runs: int) -> dict[str, float]:
    """Mean kernel milliseconds per run of each operator type, from an onnxruntime profile."""
    totals: dict[str, float] = defaultdict(float)
    for event in json.loads(profile.read_text()):
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            totals[event["args"]["op_name"]] += event["dur"] / 1000.0
    return {
        op: round(ms / runs, 3)
        for op, ms in sorted(totals.items(), key=lambda kv: -kv[1])
        if ms / runs >= 0.05
    }


@app.command()
@reports_errors("bench/dis_profile.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    workdir: Annotated[Path, typer.Option(help="Synthetic drive and models.")] = DEFAULT_WORKDIR,
    rounds: Annotated[int, typer.Option(help="Timed rounds.")] = 10,
) -> None:
    load_start = machine_load()
    other = OtherWork()
    started = time.perf_counter()
    seq_dir, _, _ = synthetic_drive(
        workdir / "data", frames=rounds + 2, width=KITTI_INTRINSICS.width, height=KITTI_INTRINSICS.height
    )
    paths = list_images(seq_dir / "image_0")[: rounds + 2]
    config = build_model_config(load_preset("dis")["model"], {"width": WIDTH, "height": HEIGHT})
    _, fp32_dir = export_random_model(config, workdir / "model")
    frames = [preprocess_frame(read_image(p), width=WIDTH, height=HEIGHT) for p in paths]
    dis = {preset: DisFlow(preset=preset) for preset in DIS_PRESETS}
    grays = [dis["medium"].gray(f) for f in frames]
    flows = [dis["medium"].flow_gray(a, b) for a, b in zip(grays, grays[1:])]
    int8_dir = int8_copy(fp32_dir, workdir / "model" / "export_int8", flows=flows, source="bench frames")
    state = np.zeros((config.num_layers, 1, config.hidden_size), np.float32)
    sessions = {
        (precision, threads): head_session(
            folder / "head.onnx", threads, workdir / f"profile_{precision}_{threads}"
        )
        for precision, folder in (("fp32", fp32_dir), ("int8", int8_dir))
        for threads in THREADS
    }
    times: dict[str, list[float]] = defaultdict(list)
    with other.paused("every case"):
        for r in range(rounds + 1):  # round 0 warms up
            marks = {}
            start = time.perf_counter()
            image = read_image(paths[r + 1])
            marks["decode png"] = time.perf_counter() - start
            start = time.perf_counter()
            preprocess_frame(image, width=WIDTH, height=HEIGHT)
            marks["preprocess"] = time.perf_counter() - start
            for threads in THREADS:
                cv2.setNumThreads(threads)
                for preset, flow in dis.items():
                    start = time.perf_counter()
                    flow.flow_gray(grays[r], grays[r + 1])
                    marks[f"DIS {preset}, {threads} OpenCV threads"] = time.perf_counter() - start
            feeds = dict(zip(HEAD_INPUTS, (flows[r][None], state, state)))
            for (precision, threads), session in sessions.items():
                time.sleep(0.02)  # the previous session's threads settle
                start = time.perf_counter()
                session.run(None, feeds)
                marks[f"head {precision}, {threads} onnxruntime threads"] = time.perf_counter() - start
            if r:
                for name, seconds in marks.items():
                    times[name].append(seconds)
    operators = {
        f"head {precision}, {threads} onnxruntime threads": kernel_ms_by_op(
            Path(session.end_profiling()), rounds + 1
        )
        for (precision, threads), session in sessions.items()
    }
    results = {name: {"ms": 1000 * median(values), "s": describe(values)} for name, values in times.items()}
    write_report(
        out,
        {
            "bench": "dis_profile",
            "command": command_line(),
            "machine": machine(),
            "load": {"start": load_start, "end": machine_load()},
            "other_work": other.record(),
            "resolution": [WIDTH, HEIGHT],
            "model": config.to_dict(),
            "seconds": time.perf_counter() - started,
            "results": results,
            "head_kernel_ms_by_operator": operators,
        },
    )
    for name, result in results.items():
        print(f"{name:40s} {result['ms']:7.1f} ms", flush=True)
    for name, ops in operators.items():
        print(name + ": " + ", ".join(f"{op} {ms:.1f}" for op, ms in list(ops.items())[:5]))


if __name__ == "__main__":
    app()
