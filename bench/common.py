"""What the benches share: the machine they ran on, medians, a freshly exported model and the JSON report.

Not a bench itself; the bench scripts import it from their own folder (``python bench/NAME.py``
puts ``bench/`` first on the module path).
"""

from __future__ import annotations

import json
import os
import platform
import re
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from deepvo.runtime import synth as synth_package
from deepvo.runtime.model.config import ModelConfig
from deepvo.runtime.sources.kitti import list_images
from deepvo.runtime.synth import generate_dataset

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
KITTI_CLIP = SHARED_DATA / "kitti_clip"


# The vector and matrix extensions the conv and LSTM kernels can use.
CPU_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8", "hypervisor")


def _cpuinfo_field(name: str) -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == name:
                return value.strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    return _cpuinfo_field("model name") or platform.processor() or platform.machine()


def cpu_flags() -> list[str]:
    flags = set((_cpuinfo_field("flags") or "").split())
    return [f for f in CPU_FLAGS if f in flags]


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def machine() -> dict[str, Any]:
    """The CPU, core count, memory, GPU and library versions a result depends on."""
    import cv2
    import onnxruntime

    info: dict[str, Any] = {
        "cpu": cpu_model(),
        # A virtual CPU's model name can be as bare as "AMD EPYC": family and model tell its generation.
        "cpu_family_model": [_cpuinfo_field("cpu family"), _cpuinfo_field("model")],
        "cpu_flags": cpu_flags(),
        "nproc": len(os.sched_getaffinity(0)),
        "cpu_count": os.cpu_count(),
        "memory_gib": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": {
            "numpy": _version("numpy"),
            "opencv": cv2.__version__,
            "onnxruntime": onnxruntime.__version__,
            "torch": _version("torch"),
            "torchvision": _version("torchvision"),
        },
        "onnxruntime_providers": onnxruntime.get_available_providers(),
        "opencv_threads": cv2.getNumThreads(),
    }
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        info["torch_threads"] = torch.get_num_threads()
        info["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return info


def command_line() -> str:
    return shlex.join(["python", *sys.argv])


def machine_load() -> dict[str, Any]:
    """Load averages (1, 5, 15 min) and the kernel's CPU pressure: other work on the machine skews timings.

    ``cpu_pressure_pct`` is the share of the last 10 and 60 s in which some runnable task waited
    for a CPU (``/proc/pressure/cpu``); near 100 the benches shared the cores with other work.
    ``cpu_ticks`` are the clock ticks since boot that the hypervisor stole from this guest and all
    ticks (``/proc/stat``): between two snapshots, steal / all is the share of the CPU that other
    guests took, which no load figure inside this one shows (12 % in one recorded run here).
    """
    load: dict[str, Any] = {"loadavg": [round(x, 2) for x in os.getloadavg()]}
    try:
        ticks = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        load["cpu_ticks"] = {"steal": ticks[7], "all": sum(ticks[:8])}
    except (OSError, IndexError, ValueError):
        pass
    try:
        some = Path("/proc/pressure/cpu").read_text().splitlines()[0].split()
        fields = dict(item.split("=") for item in some[1:])
        load["cpu_pressure_pct"] = {"avg10": float(fields["avg10"]), "avg60": float(fields["avg60"])}
    except (OSError, IndexError, KeyError, ValueError):
        pass
    return load


def _proc_stats() -> dict[int, tuple[str, int, int]]:
    """{pid: (command name, parent pid, user + system clock ticks so far)} of every readable process."""
    stats = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        fields = text[text.rindex(")") + 2 :].split()
        name = text[text.index("(") + 1 : text.rindex(")")]
        stats[int(stat.parent.name)] = (name, int(fields[1]), int(fields[11]) + int(fields[12]))
    return stats


def busy_processes(*, window_s: float = 1.0, top: int = 4) -> list[dict[str, Any]]:
    """The processes that used the most CPU over ``window_s``, this bench and its workers excluded."""
    before = _proc_stats()
    time.sleep(window_s)
    after = _proc_stats()
    mine, frontier = {os.getpid()}, {os.getpid()}
    while frontier:
        frontier = {pid for pid, (_, parent, _) in after.items() if parent in frontier} - mine
        mine |= frontier
    hz = os.sysconf("SC_CLK_TCK")
    usage = [
        {"pid": pid, "name": name, "cpu_pct": round(100 * (ticks - before[pid][2]) / hz / window_s)}
        for pid, (name, _, ticks) in after.items()
        if pid in before and pid not in mine and ticks > before[pid][2]
    ]
    return sorted(usage, key=lambda u: -u["cpu_pct"])[:top]


# A file holding the process-group id of another long job (a training run) that the timed parts of
# a bench may stop with SIGSTOP and must resume: the team's rule for timing on the shared machine.
PAUSE_ENV = "DEEPVO_BENCH_PAUSE_PGID_FILE"
# No job is kept stopped longer than this in one bench, and a watchdog resumes it after the
# longest single pause even if the bench itself is killed.
MAX_PAUSE_S = 840.0


class OtherWork:
    """The stopping of another job's process group around a bench's timed parts, and its record for the JSON.

    Without ``$DEEPVO_BENCH_PAUSE_PGID_FILE`` (or with no job in that file) nothing is stopped, and
    the record says so; the load is sampled at the start and end of every timed part either way.
    """

    def __init__(self) -> None:
        path = os.environ.get(PAUSE_ENV)
        self.pgid: int | None = None
        if path and Path(path).is_file():
            text = Path(path).read_text().strip()
            self.pgid = int(text) if text.isdigit() else None
        self.paused_s = 0.0
        self.parts: list[dict[str, Any]] = []

    def _signal(self, sig: int) -> bool:
        try:
            os.killpg(self.pgid, sig)
            return True
        except (ProcessLookupError, PermissionError, TypeError):
            return False

    @contextmanager
    def paused(self, label: str) -> Iterator[None]:
        """Stop the other job (if any, and while the bench's pause budget lasts) for the block; always resume."""
        budget = MAX_PAUSE_S - self.paused_s
        stopped = self.pgid is not None and budget > 0 and self._signal(signal.SIGSTOP)
        watchdog = None
        if stopped:
            # Resumes the job even if this process dies without running the finally below.
            watchdog = subprocess.Popen(
                ["sh", "-c", f"sleep {budget:.0f}; kill -CONT -- -{self.pgid}"], start_new_session=True
            )
            time.sleep(1.0)  # the stopped job's last time slice ends
        start = time.perf_counter()
        part = {
            "label": label,
            "other_job_stopped": stopped,
            "load_start": machine_load(),
            "busy_processes_start": busy_processes(),
        }
        try:
            yield
        finally:
            seconds = time.perf_counter() - start
            part["load_end"] = machine_load()
            if stopped:
                self._signal(signal.SIGCONT)
                watchdog.kill()
                watchdog.wait()
                self.paused_s += seconds
            part["seconds"] = round(seconds, 1)
            self.parts.append(part)

    def record(self) -> dict[str, Any]:
        return {
            "pgid_file": os.environ.get(PAUSE_ENV),
            "pgid": self.pgid,
            "paused_s": round(self.paused_s, 1),
            "timed_parts": self.parts,
        }


def median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


def yaw_gain(yaw_pred: Any, yaw_true: Any) -> float | None:
    """Least-squares slope through the origin of the predicted per-frame yaw on the true one.

    1 follows every turn in full, 0 none of them (zero motion); None when the truth never turns.
    """
    energy = float(yaw_true @ yaw_true)
    return float(yaw_pred @ yaw_true) / energy if energy > 0 else None


def describe(values: list[float]) -> dict[str, Any]:
    """Median, spread and the raw samples of a timing, so a reader can judge its noise."""
    return {
        "median": median(values),
        "min": min(values) if values else None,
        "max": max(values) if values else None,
        "n": len(values),
        "samples": [round(v, 6) for v in values],
    }


def export_random_model(
    config: ModelConfig, folder: Path, *, seed: int = 0, chunk_frames: int = 5, split_flow: bool = True
):
    """A seeded random DeepVO saved as a checkpoint in ``folder`` and exported to ``folder/export``.

    Returns (the checkpoint as loaded back, the export folder): the PyTorch side and the runtime
    side of a comparison then come from the same file. Timings do not depend on weight values, so
    random RAFT weights ('none') stand in for the pretrained ones that cannot be downloaded here.
    ``split_flow=False`` writes RAFT as the one flow graph instead of the encoder and update graphs.
    """
    import torch

    from deepvo.export.exporter import export_model
    from deepvo.training.checkpoint import load_checkpoint, save_checkpoint
    from deepvo.training.config import TrainConfig
    from deepvo.training.model import DeepVO

    folder.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    model = DeepVO(config=config)
    path = save_checkpoint(
        folder / "model.pt", model=model, train_config=TrainConfig(chunk_frames=chunk_frames), epoch=0
    )
    checkpoint = load_checkpoint(path)
    export_dir = folder / "export"
    shutil.rmtree(export_dir, ignore_errors=True)
    export_dir.mkdir()
    export_model(
        checkpoint.model,
        export_dir,
        camera=checkpoint.camera,
        state_reset_period=checkpoint.state_reset_period,
        source={"checkpoint": str(path), "bench": "random weights"},
        split_flow=split_flow,
    )
    return checkpoint, export_dir


def int8_copy(export_dir: Path, dest: Path, *, flows: list, source: str) -> Path:
    """A copy of ``export_dir`` with the head quantised as ``vo-export --int8`` does (no gate: random weights)."""
    from deepvo.export.quantize import quantize_export
    from deepvo.runtime.model.folder import load_manifest

    shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(export_dir, dest)
    quantize_export(dest, load_manifest(dest), flows=flows, calibration_source=source)
    return dest


def graph_gflop(path: Path) -> float:
    """Float multiply-adds (x2) of the Conv, MatMul and Gemm nodes of an ONNX graph with fixed shapes, in GFLOP."""
    import numpy as np
    import onnx

    model = onnx.shape_inference.infer_shapes(onnx.load(str(path)))
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim] for v in model.graph.value_info}
    for v in list(model.graph.input) + list(model.graph.output):
        shapes[v.name] = [d.dim_value for d in v.type.tensor_type.shape.dim]
    for t in model.graph.initializer:
        shapes[t.name] = list(t.dims)
    flop = 0
    for node in model.graph.node:
        if node.op_type == "Conv":
            weight, output = shapes[node.input[1]], shapes[node.output[0]]
            flop += 2 * int(np.prod(output)) * int(np.prod(weight[1:]))
        elif node.op_type in ("MatMul", "Gemm"):
            a, output = shapes[node.input[0]], shapes[node.output[0]]
            flop += 2 * int(np.prod(output)) * a[-1]
    return flop / 1e9


# The venv's console script beside this interpreter: the installed CLI, exactly as users run it.
VO_RUN = Path(sys.executable).with_name("vo-run")
_SUMMARY = re.compile(r"vo-run: (\d+) frames in ([\d.]+) s \(([\d.]+) fps\)")
_STAGE = re.compile(r"(\w+) ([\d.]+) ms")


@dataclass
class VoRun:
    """One ``vo-run`` process: its exit code, stderr, peak RSS and the speed it reported."""

    argv: list[str]
    returncode: int
    stderr: str
    wall_s: float
    peak_rss_kib: int  # VmHWM, the high-water mark of the process's own memory since its exec
    rss_samples_kib: list[tuple[float, int]] = field(default_factory=list)  # (seconds since start, VmRSS)
    frames: int | None = None
    fps: float | None = None
    stage_ms: dict[str, float] = field(default_factory=dict)


def _memory_kib(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM of a running process; empty once it has exited."""
    values = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, rest = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                values[key] = int(rest.split()[0])
    except (OSError, ValueError, IndexError):
        return {}
    return values


def run_vo(args: list[str], *, sample_s: float = 0.05, vo_run: Path = VO_RUN) -> VoRun:
    """Run the real ``vo-run`` CLI (``vo_run``: another install's) with ``args``, sampling its resident memory while it runs.

    The peak is the last VmHWM read before the process exits (at most ``sample_s`` early), not the
    kernel's ``ru_maxrss``: a child forked from this process counts the parent's memory (torch and a
    model loaded) in ``ru_maxrss``, since exec keeps the high-water mark of the memory it replaces.
    """
    argv = [str(vo_run), *args]
    samples: list[tuple[float, int]] = []
    peak = 0
    with tempfile.TemporaryFile(mode="w+") as err:
        start = time.perf_counter()
        process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err, text=True)
        while process.poll() is None:
            memory = _memory_kib(process.pid)
            if memory:
                samples.append((time.perf_counter() - start, memory["VmRSS"]))
                peak = max(peak, memory["VmHWM"])
            time.sleep(sample_s)
        wall_s = time.perf_counter() - start
        err.seek(0)
        stderr = err.read()
    run = VoRun(argv, process.returncode, stderr, wall_s, peak, samples)
    summary = _SUMMARY.search(stderr)
    if summary:
        run.frames, run.fps = int(summary.group(1)), float(summary.group(3))
    for line in stderr.splitlines():
        if "latency per frame:" in line:
            run.stage_ms = {m.group(1): float(m.group(2)) for m in _STAGE.finditer(line.split(":", 2)[2])}
    if run.returncode != 0 or run.fps is None:
        raise RuntimeError(f"{shlex.join(argv)} failed (exit {run.returncode}):\n{stderr}")
    return run


def synthetic_drive(data: Path, *, frames: int, width: int, height: int) -> tuple[Path, Path, float | None]:
    """``(sequence folder, mp4, render seconds or None)`` of drive 00 in ``data``, rendered only if missing."""
    seq_dir = data / "sequences" / "00"
    video = data / "videos" / "00.mp4"
    if video.is_file() and (seq_dir / "image_0").is_dir() and len(list_images(seq_dir / "image_0")) == frames:
        return seq_dir, video, None
    render_start = time.perf_counter()
    generate_dataset(data, sequences=["00"], frames=frames, seed=0, width=width, height=height, video=True)
    return seq_dir, video, time.perf_counter() - render_start


def code_state() -> dict[str, Any]:
    """The checkout's commit, where the runtime was imported from, and the checkout's uncommitted code paths."""

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout

    # Porcelain lines are "XY path": the status letters may start with a space, so nothing is stripped.
    status = git("status", "--porcelain", "--", "runtime", "deepvo", "models").splitlines()
    imported = Path(synth_package.__file__).resolve().parents[1]
    return {
        "commit": git("rev-parse", "HEAD").strip(),
        # With PYTHONPATH on an unpacked `git archive` of a commit, that code ran, not the checkout's.
        "pythonpath": os.environ.get("PYTHONPATH"),
        "runtime_imported_from": str(imported),
        "uncommitted_code": [line[3:] for line in status] if imported == REPO / "runtime" else None,
    }


def write_report(out: Path, report: dict[str, Any]) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")
