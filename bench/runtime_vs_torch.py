"""Runtime (onnxruntime) against PyTorch eager: step rate and per-stage latency at 640x192, side by side.

For each front-end a seeded random model is built with its preset's head (raft_small: ``edge``,
6 iterations, hidden 256; raft_large: ``seed``, 12 iterations, hidden 1000; DIS: ``dis``, medium,
hidden 128), all at 640x192. It is saved with ``save_checkpoint`` and exported with
``export_model`` (under ``--workdir``: the seed head's weights alone are ~570 MB). Then the
runtime's ``VisualOdometer.step`` and the PyTorch model loaded from that checkpoint (flow, then one
head step with the LSTM state carried and reset with the same period, ``torch.no_grad``, eval
mode) step the same preprocessed frames of a synthetic 1241x376 drive, taking turns pair by pair
(the order rotating every pair) after a few warm-up pairs; medians are quoted. The runtime runs
twice: the export as written and a copy with ``vo-export --int8``'s head (``quantize_export``,
calibrated on the runtime's flows of the last frames; random weights, so no gate). For RAFT the
flow graph's Conv/MatMul GFLOP are counted and its time is set against the float32 bound at
``FP32_PEAK_GFLOPS``.

PyTorch runs in two worker processes, one with libgomp's default wait policy (its threads spin
at every parallel region's end before they sleep) and one with ``OMP_WAIT_POLICY=PASSIVE`` (they
sleep at once): on a machine whose cores other work also wants, spinning threads hold a core while
the thread they wait for is descheduled, and PyTorch's many small parallel regions slow down
several times over; the variable must be set before torch loads, hence the processes. All sides
use the same number of threads (``torch.set_num_threads``, ``VisualOdometer(threads=)``, OpenCV's
for DIS). The pretrained RAFT weights cannot be downloaded here; timing does not depend on weight
values. CUDA is measured too when both torch and onnxruntime see a GPU.

    python bench/runtime_vs_torch.py --out bench/results/runtime_vs_torch.json
"""

from __future__ import annotations

import gc
import multiprocessing
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import onnxruntime as ort
import torch
import typer
from common import (
    OtherWork,
    command_line,
    describe,
    export_random_model,
    graph_gflop,
    int8_copy,
    machine,
    machine_load,
    median,
    write_report,
)

from deepvo.export.exporter import export_model
from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.errors import InputError
from deepvo.runtime.files import read_image
from deepvo.runtime.model.contract import state_reset_due
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.model.session import VisualOdometer
from deepvo.runtime.sources.kitti import open_sequence
from deepvo.runtime.synth import generate_dataset
from deepvo.training.config import build_model_config, load_preset

app = make_app(__doc__)
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-runtime"
PRESETS = {"raft_small": "edge", "raft_large": "seed", "dis": "dis"}
DEFAULT_PAIRS = "raft_small=10,raft_large=6,dis=40"
STAGES = ("total", "flow", "head")
# The runtime's sides: the export as vo-export writes it, and the same with ``--int8``'s head.
ORT_SIDES = ("onnxruntime", "onnxruntime_int8")
# For RAFT also the unsplit flow graph of earlier exports (``export_model(split_flow=False)``, fp32
# head), which encodes every frame twice: the split's gain, measured in the same turns.
UNSPLIT_SIDE = "onnxruntime_unsplit"
# This CPU's float32 peak on 2 cores (AVX-512, 2 FMA units, at the all-core clock), for the
# time over FLOP-bound ratio of the flow graphs.
FP32_PEAK_GFLOPS = 333.0
CALIBRATION_PAIRS = 4


def parse_pairs(text: str) -> dict[str, int]:
    """'raft_small=10,dis=40' -> {'raft_small': 10, 'dis': 40}."""
    pairs = {}
    for item in text.split(","):
        name, _, count = item.partition("=")
        if name.strip() not in PRESETS or not count.strip().isdigit() or int(count) < 1:
            raise InputError(
                f"bad --pairs item {item!r}; expected BACKEND=N with BACKEND in {', '.join(PRESETS)}"
            )
        pairs[name.strip()] = int(count)
    return pairs


def devices() -> list[str]:
    """CPU always; CUDA where both torch and this onnxruntime build have it."""
    cuda = torch.cuda.is_available() and "CUDAExecutionProvider" in ort.get_available_providers()
    return ["cpu", "cuda"] if cuda else ["cpu"]


def bench_frames(workdir: Path, *, count: int, width: int, height: int) -> list[np.ndarray]:
    """``count`` consecutive frames of a synthetic KITTI-size drive, preprocessed to (3, H, W)."""
    data = workdir / "frames"
    if not (data / "sequences" / "00").is_dir() or len(open_sequence(data, "00").image_paths) < count:
        generate_dataset(data, sequences=["00"], frames=count, seed=0)
    paths = open_sequence(data, "00").image_paths[:count]
    return [preprocess_frame(read_image(p), width=width, height=height) for p in paths]


class TorchStepper:
    """The PyTorch model stepped like the runtime: flow of (previous, current), one head step, state reset."""

    def __init__(self, *, model, device: str, reset_period: int) -> None:
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.reset_period = reset_period
        self.state = None
        self.steps_since_reset = 0
        self.prev: torch.Tensor | None = None

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()

    def prime(self, frame_chw: np.ndarray) -> None:
        self.prev = torch.from_numpy(frame_chw)[None]

    @torch.no_grad()
    def step(self, frame_chw: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        """-> (6,) motion and the seconds of flow and head (host-to-device copies counted in flow)."""
        start = time.perf_counter()
        curr = torch.from_numpy(frame_chw)[None]  # (1, 3, H, W)
        flow = self.model.flow(self.prev.to(self.device), curr.to(self.device))  # (1, 2, H, W)
        self.prev = curr
        self._sync()
        flow_done = time.perf_counter()
        if state_reset_due(steps_since_reset=self.steps_since_reset, period=self.reset_period):
            self.state, self.steps_since_reset = None, 0
        angles, translations, self.state = self.model.head(flow[:, None], self.state)  # (1, 1, 3) each
        motion = torch.cat([angles[0, 0], translations[0, 0]]).double().cpu().numpy()
        self.steps_since_reset += 1
        done = time.perf_counter()
        return motion, {"flow": flow_done - start, "head": done - flow_done, "total": done - start}


# PyTorch sides: name -> OMP_WAIT_POLICY of its worker process (None: libgomp's default).
TORCH_SIDES = {"torch": None, "torch_passive": "PASSIVE"}


def torch_worker(conn, checkpoint_path: str, frames_path: str, device: str, threads: int) -> None:
    """A PyTorch side in its own process: steps frame ``i`` on request, answers (motion, seconds)."""
    from deepvo.training.checkpoint import load_checkpoint

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    checkpoint = load_checkpoint(checkpoint_path)
    frames = np.load(frames_path)  # (N, 3, H, W)
    stepper = TorchStepper(model=checkpoint.model, device=device, reset_period=checkpoint.state_reset_period)
    stepper.prime(frames[0])
    conn.send(torch.get_num_threads())
    while (index := conn.recv()) is not None:
        conn.send(stepper.step(frames[index]))


class TorchSide:
    """Handle on a torch worker process started with the given OpenMP wait policy."""

    def __init__(
        self, *, wait_policy: str | None, checkpoint_path: Path, frames_path: Path, device: str, threads: int
    ) -> None:
        context = multiprocessing.get_context(
            "spawn"
        )  # a fresh interpreter: libgomp reads the policy at load
        self.conn, child = context.Pipe()
        previous = os.environ.pop("OMP_WAIT_POLICY", None)
        if wait_policy is not None:
            os.environ["OMP_WAIT_POLICY"] = wait_policy
        try:
            self.process = context.Process(
                target=torch_worker, args=(child, str(checkpoint_path), str(frames_path), device, threads)
            )
            self.process.start()
        finally:
            os.environ.pop("OMP_WAIT_POLICY", None)
            if previous is not None:
                os.environ["OMP_WAIT_POLICY"] = previous
        self.threads = self.conn.recv()

    def step(self, index: int) -> tuple[np.ndarray, dict[str, float]]:
        self.conn.send(index)
        return self.conn.recv()

    def close(self) -> None:
        self.conn.send(None)
        self.process.join()


def compare(
    *,
    checkpoint_path: Path,
    export_dir: Path,
    int8_dir: Path,
    unsplit_dir: Path | None,
    frames_path: Path,
    pairs: int,
    device: str,
    threads: int,
    warmup: int,
    pause_s: float,
    other: OtherWork,
) -> dict:
    """Step every side over frames 0..pairs+warmup in turns; the first ``warmup`` pairs are not kept."""
    frames = np.load(frames_path, mmap_mode="r")
    folders = dict(zip(ORT_SIDES, (export_dir, int8_dir))) | (
        {UNSPLIT_SIDE: unsplit_dir} if unsplit_dir else {}
    )
    odometers = {
        name: VisualOdometer(model_dir=folder, provider=device, threads=threads)
        for name, folder in folders.items()
    }
    for odometer in odometers.values():
        odometer.prime(np.array(frames[0]))
    torch_sides = {
        name: TorchSide(
            wait_policy=policy,
            checkpoint_path=checkpoint_path,
            frames_path=frames_path,
            device=device,
            threads=threads,
        )
        for name, policy in TORCH_SIDES.items()
    }

    def runner(odometer: VisualOdometer):
        def run_ort(index: int) -> tuple[np.ndarray, dict[str, float]]:
            frame = np.array(frames[index])
            start = time.perf_counter()
            motion, _ = odometer.step(frame)
            return motion, {**odometer.last_step_s, "total": time.perf_counter() - start}

        return run_ort

    sides = [(name, runner(odometer)) for name, odometer in odometers.items()]
    sides += [(name, side.step) for name, side in torch_sides.items()]
    times = {name: {s: [] for s in STAGES} for name, _ in sides}
    # The int8 side's difference says what quantisation moves a (random) head's output by.
    motion_diff = {name: 0.0 for name in (*torch_sides, *list(odometers)[1:])}
    try:
        with other.paused(f"{checkpoint_path.parent.name}/{device}"):
            for i in range(pairs + warmup):
                results = {}
                for name, run in sides[i % len(sides) :] + sides[: i % len(sides)]:
                    # Idle threads of the side that just ran may still spin; let them settle before the next.
                    time.sleep(pause_s)
                    results[name] = run(i + 1)
                for name in motion_diff:
                    diff = float(np.abs(results["onnxruntime"][0] - results[name][0]).max())
                    motion_diff[name] = max(motion_diff[name], diff)
                if i >= warmup:
                    for name, (_, seconds) in results.items():
                        for stage in STAGES:
                            times[name][stage].append(seconds[stage])
    finally:
        for side in torch_sides.values():
            side.close()
    entry = {
        "providers": odometers["onnxruntime"].providers,
        "pairs": pairs,
        "warmup_pairs": warmup,
        "torch_threads": {name: side.threads for name, side in torch_sides.items()},
        "max_abs_motion_difference": motion_diff,
    }
    for name, stages in times.items():
        entry[name] = {f"{stage}_s": describe(values) for stage, values in stages.items()}
        entry[name]["fps"] = 1.0 / median(stages["total"])
    # fps: the runtime's over PyTorch's; per stage: PyTorch's median time over the runtime's.
    if unsplit_dir:
        # The encoder cache's gain: the unsplit graph's time over the split one's, as the median of
        # the per-pair ratios (a slow stretch of the shared machine hits both sides of a pair).
        entry["split_speedup"] = {
            stage: median([u / v for u, v in zip(times[UNSPLIT_SIDE][stage], times["onnxruntime"][stage])])
            for stage in ("total", "flow")
        }
    for ort_side, key in zip(ORT_SIDES, ("ratio_ort_over_torch", "ratio_ort_int8_over_torch")):
        entry[key] = {
            name: {
                "fps": entry[ort_side]["fps"] / entry[name]["fps"],
                **{s: median(times[name][s]) / median(times[ort_side][s]) for s in ("flow", "head")},
            }
            for name in torch_sides
        }
    return entry


@app.command()
@reports_errors("bench/runtime_vs_torch.py")
def command(
    out: Annotated[Path, typer.Option(help="JSON report to write.")],
    workdir: Annotated[
        Path, typer.Option(help="Checkpoints, exports (~600 MB for raft_large) and frames; never the repo.")
    ] = DEFAULT_WORKDIR,
    backends: Annotated[str, typer.Option(help="Front-ends to compare.")] = "raft_small,raft_large,dis",
    pairs: Annotated[str, typer.Option(help="Timed frame pairs per front-end.")] = DEFAULT_PAIRS,
    warmup: Annotated[int, typer.Option(help="Untimed pairs first, per side.")] = 2,
    threads: Annotated[int, typer.Option(help="Threads for both sides.")] = 2,
    pause_ms: Annotated[float, typer.Option(help="Untimed pause before each side's step.")] = 20.0,
    width: Annotated[int, typer.Option(help="Model width.")] = 640,
    height: Annotated[int, typer.Option(help="Model height.")] = 192,
) -> None:
    """Export each front-end's model and time the runtime against PyTorch on the same frames."""
    load_start = machine_load()
    other = OtherWork()
    started = time.perf_counter()
    names = [b.strip() for b in backends.split(",") if b.strip()]
    counts = parse_pairs(pairs)
    unknown = [n for n in names if n not in PRESETS]
    if unknown:
        raise InputError(f"unknown backends {unknown}; expected some of {', '.join(PRESETS)}")
    torch.set_num_threads(threads)
    frames = bench_frames(
        workdir, count=max(counts[n] for n in names) + warmup + 1, width=width, height=height
    )
    frames_path = workdir / "frames.npy"
    np.save(frames_path, np.stack(frames))  # (N, 3, H, W): the very same arrays for every side

    results = {}
    for name in names:
        base = load_preset(PRESETS[name])["model"]
        config = build_model_config(base, {"width": width, "height": height, "weights": "none"})
        export_start = time.perf_counter()
        checkpoint, export_dir = export_random_model(config, workdir / name)
        export_s = time.perf_counter() - export_start
        # The int8 head is calibrated on the runtime's own flows of the last few bench frames.
        calibration = VisualOdometer(model_dir=export_dir, provider="cpu", threads=threads)
        calibration.prime(frames[-1 - CALIBRATION_PAIRS])
        calibration_flows = [calibration.step(frame)[1][0] for frame in frames[-CALIBRATION_PAIRS:]]
        del calibration
        int8_dir = int8_copy(
            export_dir, workdir / name / "export_int8", flows=calibration_flows, source="bench frames"
        )
        unsplit_dir = None
        if config.flow.is_raft:
            unsplit_dir = workdir / name / "export_unsplit"
            shutil.rmtree(unsplit_dir, ignore_errors=True)
            unsplit_dir.mkdir(parents=True)
            export_model(
                checkpoint.model,
                unsplit_dir,
                camera=checkpoint.camera,
                state_reset_period=checkpoint.state_reset_period,
                split_flow=False,
            )
        # The FLOP of one pair's flow in the split graphs: one frame's encoders and the update.
        flow_gflop = (
            sum(graph_gflop(export_dir / f"{role}.onnx") for role in ("encoder", "update"))
            if config.flow.is_raft
            else None
        )
        unsplit_gflop = graph_gflop(unsplit_dir / "flow.onnx") if unsplit_dir else None
        checkpoint_path = checkpoint.path
        del checkpoint  # the workers load their own copy; this process only runs the runtime
        gc.collect()
        for device in devices():
            key = f"{name}/{device}"
            print(f"{key}: {counts[name]} pairs ...", flush=True)
            results[key] = {
                "backend": name,
                "device": device,
                "preset_head": PRESETS[name],
                "model": config.to_dict(),
                "export_s": export_s,
                **compare(
                    checkpoint_path=checkpoint_path,
                    export_dir=export_dir,
                    int8_dir=int8_dir,
                    unsplit_dir=unsplit_dir,
                    frames_path=frames_path,
                    pairs=counts[name],
                    device=device,
                    threads=threads,
                    warmup=warmup,
                    pause_s=pause_ms / 1000.0,
                    other=other,
                ),
            }
            if flow_gflop is not None and device == "cpu":
                bound_s = flow_gflop / FP32_PEAK_GFLOPS
                results[key]["flow_graph_gflop"] = flow_gflop
                results[key]["flow_fp32_bound_s"] = bound_s
                results[key]["flow_time_over_bound"] = (
                    results[key]["onnxruntime"]["flow_s"]["median"] / bound_s
                )
                results[key]["unsplit_flow_graph_gflop"] = unsplit_gflop
                results[key]["unsplit_flow_time_over_bound"] = results[key][UNSPLIT_SIDE]["flow_s"][
                    "median"
                ] / (unsplit_gflop / FP32_PEAK_GFLOPS)

    report = {
        "bench": "runtime_vs_torch",
        "command": command_line(),
        "machine": machine(),
        "load": {"start": load_start, "end": machine_load()},
        "other_work": other.record(),
        "threads": threads,
        "fp32_peak_gflops": FP32_PEAK_GFLOPS,
        "torch_sides": {
            name: f"OMP_WAIT_POLICY={policy or '(unset)'}" for name, policy in TORCH_SIDES.items()
        },
        "resolution": [width, height],
        "frames": "synthetic drive (deepvo.runtime.synth, seed 0, sequence 00), 1241x376, preprocessed once",
        "seconds": time.perf_counter() - started,
        "results": results,
    }
    write_report(out, report)
    print(
        f"{'backend/device':16s} {'ORT':>6s} {'int8':>6s} {'torch':>6s} {'passive':>7s}  {'ratio':>12s}  "
        f"{'int8 ratio':>12s}  {'flow ms ORT/torch/passive':>26s}  {'head ms ORT/int8/torch/passive':>31s}"
    )
    for key, r in results.items():
        sides = ("onnxruntime", *TORCH_SIDES)
        ratio, ratio8 = r["ratio_ort_over_torch"], r["ratio_ort_int8_over_torch"]
        flow = "/".join(f"{1000 * r[s]['flow_s']['median']:.1f}" for s in sides)
        head = "/".join(f"{1000 * r[s]['head_s']['median']:.1f}" for s in (*ORT_SIDES, *TORCH_SIDES))
        print(
            f"{key:16s} {r['onnxruntime']['fps']:6.2f} {r['onnxruntime_int8']['fps']:6.2f} {r['torch']['fps']:6.2f} "
            f"{r['torch_passive']['fps']:7.2f}  {ratio['torch']['fps']:5.2f}/{ratio['torch_passive']['fps']:<5.2f}  "
            f"{ratio8['torch']['fps']:5.2f}/{ratio8['torch_passive']['fps']:<5.2f}  {flow:>26s}  {head:>31s}"
        )
    for key, r in results.items():
        if "split_speedup" in r:
            print(
                f"{key}: split graphs {r['split_speedup']['total']:.3f}x the unsplit graph's step rate "
                f"({r[UNSPLIT_SIDE]['fps']:.2f} fps unsplit); flow time over its fp32 bound "
                f"{r['flow_time_over_bound']:.2f} split, {r['unsplit_flow_time_over_bound']:.2f} unsplit"
            )
    print("fps per side; ratio: ORT fps over torch fps (default OpenMP wait policy / PASSIVE)")


if __name__ == "__main__":
    app()
