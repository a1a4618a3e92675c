"""Geometry bench: vo-run's hybrid motion on the real KITTI 06 clip, as a folder and as an mp4, and its cost.

At 384x128 it is vo-run's defaults exactly: no ``--model``, so the shipped pretrained model, whose
head the hybrid uses only until the road has given a scale (the first pair) and where a pair has
no usable geometry. At 640x192, for comparison, a random-weight DIS head of that size. Each runs
the real ``vo-run`` CLI on the clip folder (which reads the sequence's calib.txt), with the road
and the head scale, then on mp4s made from the same frames (``cv2.VideoWriter`` 'mp4v', and
ffmpeg's H.264 at crf 18 where ffmpeg is installed), 10 fps, with ``--calib`` and KITTI's camera height. Two randomised
synthetic drives at KITTI's size along held-out KITTI trajectories (one with a stop) run with
vo-run's defaults too, told each drive's camera height (drawn per drive, 1.57-1.73 m). Every
trajectory is scored with ``vo-eval``'s metrics, unaligned, against the clip's ground truth; the
distance ratio is the predicted path length over the true one. The geometry stage is timed twice:
vo-run's own latency line, and ``HybridMotion.pair_motion`` alone over the clip's pairs, the two
resolutions alternating pair by pair (medians). With ``$DEEPVO_BENCH_PAUSE_PGID_FILE`` another
job is stopped while the vo-run cases and that timing run (bench/README.md). The clip is a test:
nothing here tunes anything. Without ``--out`` the report goes to build/bench/geometry.json::

    python bench/geometry.py --out bench/results/geometry.json
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import typer
from common import (
    KITTI_CLIP,
    REPO,
    SHARED_DATA,
    OtherWork,
    command_line,
    export_random_model,
    machine,
    machine_load,
    run_vo,
    write_report,
)

from deepvo.runtime import synth
from deepvo.runtime.camera.calibration import read_calibration
from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.evaluation.metrics import evaluate
from deepvo.runtime.model.config import FlowConfig, ModelConfig
from deepvo.runtime.model.flow_dis import DisFlow
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.motion.hybrid import HybridMotion
from deepvo.runtime.motion.scale import KITTI_CAMERA_HEIGHT_M
from deepvo.runtime.poses.formats import read_kitti_poses
from deepvo.runtime.poses.se3 import path_length
from deepvo.runtime.sources.kitti import open_sequence
from deepvo.runtime.synth import generate_dataset, make_path_sequence

app = make_app(__doc__)
SIZES = ((384, 128), (640, 192))
DEFAULT_SIZE = (384, 128)  # the shipped model's
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-geometry"
RUNS = {
    "hybrid (default: ground scale)": [],
    "hybrid, head scale": ["--scale", "head"],
}


# Randomised synthetic drives at KITTI's size along held-out KITTI trajectories (never 06 or 01):
# name -> (trajectory, first pose, frames). 07 from pose 550 brakes to a 60-frame stop and pulls away.
SYNTHETIC = {"s07": ("07", 550, 300), "s10": ("10", 200, 300)}
SYNTH_SEED = 3
SYNTH_SIZE = (1241, 376)  # KITTI's camera 0


def render_key(name: str) -> dict[str, Any]:
    """What a SYNTHETIC drive's frames depend on: its request and the renderer's source code."""
    digest = hashlib.sha256()
    for path in sorted(Path(synth.__file__).parent.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    trajectory, start, frames = SYNTHETIC[name]
    return {
        "trajectory": trajectory,
        "start": start,
        "frames": frames,
        "seed": SYNTH_SEED,
        "size": list(SYNTH_SIZE),
        "randomize": True,
        "synth_sha256": digest.hexdigest(),
    }


def synthetic_drives(workdir: Path) -> dict[str, Any]:
    """vo-run's defaults on the SYNTHETIC drives, told each drive's true camera height; scored unaligned."""
    results: dict[str, Any] = {}
    data = workdir / "synthetic"
    for name, (trajectory, start, frames) in SYNTHETIC.items():
        poses = read_kitti_poses(SHARED_DATA / "kitti_gt_poses" / f"{trajectory}.txt")[start : start + frames]
        seq = data / "sequences" / name
        key = render_key(name)
        stamp = seq / "render.json"
        # A drive rendered by other renderer code is rendered again: reusing one by its file names
        # alone once put an older render's figures into a recorded report.
        if not (stamp.is_file() and json.loads(stamp.read_text()) == key):
            generate_dataset(
                data,
                sequences=[name],
                frames=frames,
                seed=SYNTH_SEED,
                width=SYNTH_SIZE[0],
                height=SYNTH_SIZE[1],
                path_poses=poses,
                randomize=True,
            )
            stamp.write_text(json.dumps(key, sort_keys=True))
        height_m = make_path_sequence(seed=SYNTH_SEED, sequence=name, poses_world_cam=poses).camera_height_m
        prefix = workdir / "out" / f"synthetic-{name}"
        run = run_vo([str(seq), "--camera-height", f"{height_m:.4f}", "--out", str(prefix)])
        pred = read_kitti_poses(f"{prefix}.kitti.txt")
        result = evaluate(poses, pred, align="none")
        motion = next((line for line in run.stderr.splitlines() if "rows by motion:" in line), "")
        results[name] = {
            "trajectory": f"KITTI {trajectory} poses {start}-{start + frames - 1}",
            "render": key,
            "camera_height_m": height_m,
            "argv": run.argv,
            **score(poses, pred),
            "t_rel_pct": result.t_rel_pct,
            "r_rel_deg_per_100m": result.r_rel_deg_per_100m,
            "motion": motion,
        }
        # The same drive as a dashcam would store it: H.264, run with the drive's calib.
        video = write_h264(seq, workdir / f"synthetic-{name}-h264.mp4")
        if video is not None:
            run = run_vo(
                [str(video), "--calib", str(seq / "calib.txt"), "--camera-height", f"{height_m:.4f}"]
                + ["--out", f"{prefix}-h264"]
            )
            pred = read_kitti_poses(f"{prefix}-h264.kitti.txt")
            mp4 = {
                "argv": run.argv,
                **score(poses, pred),
                "t_rel_pct": evaluate(poses, pred, align="none").t_rel_pct,
            }
            mp4["ate_over_folder_ate"] = mp4["ate_m"] / results[name]["ate_m"]
            results[name]["h264"] = mp4
    return results


def score(gt: np.ndarray, pred: np.ndarray) -> dict[str, Any]:
    result = evaluate(gt, pred, align="none")
    return {
        "ate_m": result.ate_rmse_m,
        "rpe_m_per_frame": result.rpe_trans_m,
        "rpe_deg_per_frame": result.rpe_rot_deg,
        "distance_ratio": float(path_length(pred[:, :3, 3])[-1] / path_length(gt[:, :3, 3])[-1]),
    }


def write_h264(seq_dir: Path, out: Path) -> Path | None:
    """The frames as an H.264 mp4 (ffmpeg, libx264 at crf 18, a dashcam's quality); None without ffmpeg."""
    if shutil.which("ffmpeg") is None:
        return None
    subprocess.run(
        [
            "ffmpeg",
            "-hide_banner",
            "-loglevel",
            "error",
            "-y",
            "-framerate",
            "10",
            "-i",
            str(seq_dir / "image_0" / "%06d.png"),
            # yuv420p needs an even size: an odd last column or row is cropped (K is unchanged by it).
            "-vf",
            "crop=trunc(iw/2)*2:trunc(ih/2)*2:0:0",
            "-c:v",
            "libx264",
            "-crf",
            "18",
            "-pix_fmt",
            "yuv420p",
            str(out),
        ],
        check=True,
    )
    return out


def video_record(path: Path) -> dict[str, Any]:
    """What an mp4's figures depend on beyond the frames: its bytes' hash and size, and the installed ffmpeg's version (the H.264 encoder; OpenCV writes mp4v itself)."""
    record: dict[str, Any] = {
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "bytes": path.stat().st_size,
    }
    if shutil.which("ffmpeg") is not None:
        version = subprocess.run(["ffmpeg", "-version"], capture_output=True, text=True, check=False).stdout
        record["ffmpeg"] = version.splitlines()[0] if version else None
    return record


def write_mp4(paths: list[Path], out: Path) -> Path:
    """The frames as an OpenCV 'mp4v' mp4 (even size, as the codec needs: the odd column is cut, K unchanged)."""
    first = cv2.imread(str(paths[0]))
    h, w = first.shape[:2]
    size = (w - w % 2, h - h % 2)
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter.fourcc(*"mp4v"), 10.0, size)
    for path in paths:
        writer.write(np.ascontiguousarray(cv2.imread(str(path))[: size[1], : size[0]]))
    writer.release()
    return out


def time_geometry(seq_dir: Path, paths: list[Path]) -> dict[str, Any]:
    """Median ms of HybridMotion.pair_motion per pair at each size, the sizes alternating pair by pair."""
    spec = read_calibration(seq_dir / "calib.txt", camera=0)
    images = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in paths]
    state = {}
    for w, h in SIZES:
        estimator = HybridMotion(odometer=None, intrinsics=spec, width=w, height=h)
        estimator.set_source_size(width=images[0].shape[1], height=images[0].shape[0])
        chws = [preprocess_frame(im, width=w, height=h) for im in images]
        dis = DisFlow(preset="medium")
        grays = [dis.gray(c) for c in chws]
        flows = [dis.flow_gray(a, b)[None] for a, b in zip(grays, grays[1:])]
        estimator.start(chws[0], images[0])
        state[f"{w}x{h}"] = (estimator, chws, flows, [])
    for k in range(1, len(images)):
        for estimator, chws, flows, times in state.values():
            start = time.perf_counter()
            estimator.pair_motion(chws[k], flows[k - 1], lambda: np.zeros(6), images[k])
            times.append(1000.0 * (time.perf_counter() - start))
    return {
        size: {"median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)), "pairs": len(t)}
        for size, (_, _, _, t) in state.items()
    }


@app.command()
@reports_errors("bench/geometry.py")
def command(
    out: Annotated[
        Path,
        typer.Option(help="JSON report to write; the committed bench/results/geometry.json only when named."),
    ] = REPO / "build" / "bench" / "geometry.json",
    kitti_clip: Annotated[Path, typer.Option(help="KITTI layout folder with sequence 06.")] = KITTI_CLIP,
    workdir: Annotated[Path, typer.Option(help="Models, videos and outputs.")] = DEFAULT_WORKDIR,
    timing_only: Annotated[
        bool,
        typer.Option(help="Re-time the geometry stage alone into --out's existing report (a quiet moment)."),
    ] = False,
) -> None:
    other = OtherWork()
    if timing_only:
        report = json.loads(out.read_text())
        load = machine_load()
        with other.paused("geometry stage alone"):
            report["geometry_timing_ms"] = time_geometry(
                kitti_clip / "sequences" / "06", list(open_sequence(kitti_clip, "06").image_paths)
            )
        report["geometry_timing_load"] = {
            "start": load,
            "end": machine_load(),
            "command": command_line(),
            "machine": machine(),
            "other_work": other.record(),
        }
        write_report(out, report)
        print({size: f"{t['median_ms']:.2f} ms median" for size, t in report["geometry_timing_ms"].items()})
        return
    load_start = machine_load()
    seq_dir = kitti_clip / "sequences" / "06"
    sequence = open_sequence(kitti_clip, "06")
    gt = sequence.poses_world_cam
    workdir.mkdir(parents=True, exist_ok=True)
    videos = {"mp4 (cv2 mp4v)": write_mp4(list(sequence.image_paths), workdir / "kitti06-mp4v.mp4")}
    h264 = write_h264(seq_dir, workdir / "kitti06-h264.mp4")
    if h264 is not None:
        videos["mp4 (ffmpeg H.264 crf 18)"] = h264
    results: dict[str, Any] = {}
    lines = [
        "| model | source | motion | ATE m | RPE m/frame | RPE deg/frame | distance ratio | geometry ms |"
    ]
    lines.append("|---|---|---|---:|---:|---:|---:|---:|")
    for w, h in SIZES:
        if (w, h) == DEFAULT_SIZE:
            model_args: list[str] = []  # vo-run's own choice: the shipped model
        else:
            config = ModelConfig(
                width=w, height=h, flow=FlowConfig(backend="dis", dis_preset="medium"), hidden_size=128
            )
            _, model = export_random_model(config, workdir / f"model{w}x{h}")
            model_args = ["--model", str(model)]
        runs: dict[str, Any] = {
            "model": "shipped (vo-run's default)" if not model_args else "random-weight DIS head"
        }
        # A video is no KITTI folder: without --camera-height it would get a dashcam's assumed 1.35 m.
        calib = ["--calib", str(seq_dir / "calib.txt"), "--camera-height", f"{KITTI_CAMERA_HEIGHT_M}"]
        cases = [(name, "folder", str(seq_dir), args) for name, args in RUNS.items()]
        cases += [
            (f"hybrid (default), {kind} with --calib --camera-height", kind, str(v), calib)
            for kind, v in videos.items()
        ]
        with other.paused(f"vo-run cases at {w}x{h}"):
            for name, kind, source, args in cases:
                prefix = workdir / "out" / f"{w}x{h}-{len(runs)}"
                run = run_vo([source, *model_args, "--out", str(prefix), *args])
                metrics = score(gt, read_kitti_poses(f"{prefix}.kitti.txt"))
                motion = next((line for line in run.stderr.splitlines() if "rows by motion:" in line), "")
                runs[name] = {
                    "argv": run.argv,
                    **metrics,
                    "stage_ms": run.stage_ms,
                    "fps": run.fps,
                    "motion": motion,
                }
                lines.append(
                    f"| {w}x{h} | {kind} | {name} | {metrics['ate_m']:.2f} | {metrics['rpe_m_per_frame']:.3f} | "
                    f"{metrics['rpe_deg_per_frame']:.3f} | {metrics['distance_ratio']:.3f} | "
                    f"{run.stage_ms.get('geometry', 0.0):.1f} |"
                )
        folder_ate = runs["hybrid (default: ground scale)"]["ate_m"]
        runs["mp4_ate_over_folder_ate"] = {
            kind: runs[f"hybrid (default), {kind} with --calib --camera-height"]["ate_m"] / folder_ate
            for kind in videos
        }
        results[f"{w}x{h}"] = runs
    synthetic = synthetic_drives(workdir)
    for name, r in synthetic.items():
        for kind, entry in (("folder", r), ("H.264 mp4", r.get("h264"))):
            if entry is None:
                continue
            lines.append(
                f"| default | synthetic {name} ({r['trajectory']}), {kind} | hybrid (default) | "
                f"{entry['ate_m']:.2f} | {entry['rpe_m_per_frame']:.3f} | {entry['rpe_deg_per_frame']:.3f} | "
                f"{entry['distance_ratio']:.3f} | |"
            )
    with other.paused("geometry stage alone"):
        timing = time_geometry(seq_dir, list(sequence.image_paths))
    report = {
        "bench": "geometry",
        "command": command_line(),
        "setup": {
            "clip": str(seq_dir),
            "frames": len(sequence),
            "length_m": float(path_length(gt[:, :3, 3])[-1]),
            "models": "384x128: vo-run's default (the shipped model); 640x192: a random-weight DIS head "
            "(hidden 128). The head is the hybrid's stand-in before the first road scale and its fallback",
            "metrics": "evaluate(align='none'); distance_ratio = predicted / true path length",
            "acceptance": "ATE <= 1.5 m, RPE rot <= 0.15 deg/frame, distance within 7 %; mp4 ATE within 20 %",
            # The encoders' output differs between machines and versions, and the mp4 rows with it.
            "videos": {kind: video_record(Path(v)) for kind, v in videos.items()},
        },
        "results": results,
        "synthetic": synthetic,
        "geometry_timing_ms": timing,
        "machine": machine(),
        "load": {"start": load_start, "end": machine_load()},
        "other_work": other.record(),
        "table_markdown": "\n".join(lines),
    }
    write_report(out, report)
    print("\n".join(lines))
    print({size: f"{t['median_ms']:.2f} ms median" for size, t in timing.items()})


if __name__ == "__main__":
    app()
