"""Accuracy bench: trained DeepVO presets against constant velocity and zero motion on held-out sequences.

Generates synthetic KITTI-format sequences (deepvo.runtime.synth) at 384x128, trains each preset with
the ordinary training loop (its own settings, on the bench's synthetic split: train 00-02, validate
03), then predicts held-out synthetic sequences (04, 05) and the real KITTI 06 clip beside the repo
(../shared/data/kitti_clip, when present) the way the runtime does: deepvo.training.predict with the
checkpoint's state reset period, frames through the runtime's preprocessing. Beside the head's own
motions (deepvo), the runtime's hybrid motion (deepvo.runtime.motion.hybrid.HybridMotion: rotation
and direction from the essential matrix of the DIS flow, the head's motion as the fallback) is scored
with each scale source: the head's translation norm and the road (runtime/motion/road.py). Each prediction
and the two baselines of deepvo.runtime.evaluation.baselines (constant velocity: the mean motion of the synthetic
training sequences; zero motion) are scored with deepvo.runtime.evaluation.metrics, unaligned and sim3-aligned.

The run keeps to a wall-clock budget: each preset trains one epoch, then as many more (up to its own
max_epochs) as its measured epoch time leaves room for, resuming from its last.pt, which trains exactly
what one uninterrupted run would. A preset that no longer fits is skipped, and the report says so.
The first epoch's time is the whole estimate, so a machine that gets busier later overruns the budget.
Writes a JSON report and prints one markdown table per test sequence::

    python bench/accuracy.py --out bench/results/accuracy.json

With ``--model DIR`` it trains nothing: it scores that exported model folder (the shipped pretrained
model) through the API ``vo-run`` is a loop over (deepvo.runtime.stream.track.track on each sequence
folder, its calib.txt as the camera), in pure DeepVO mode (``--motion deepvo``: the head's motion
composed every frame) and in the hybrid mode (``--motion hybrid``, vo-run's default, with the
road scale and with the head's), on held-out sequences of ``--data`` (drives rendered along
KITTI trajectories the model never saw) and the real KITTI 06 clip; constant velocity is the mean
motion of the model's training drives in ``--data``::

    python bench/accuracy.py --model models/pretrained/deepvo-dis-384x128 --data build/pretrained/data \
        --test-seqs h07,h10 --train-seqs 't*,u*' --out bench/results/pretrained_accuracy.json
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import shlex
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
    code_state,
    command_line,
    machine,
    machine_load,
    write_report,
    yaw_gain,
)

from deepvo.runtime import synth as synth_package
from deepvo.runtime.camera.calibration import read_calibration
from deepvo.runtime.camera.selfcal import hfov_from_focal
from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.evaluation.alignment import relative_to_first
from deepvo.runtime.evaluation.baselines import (
    constant_motion_trajectory,
    mean_motion,
    zero_motion_trajectory,
)
from deepvo.runtime.evaluation.metrics import evaluate, format_metric
from deepvo.runtime.model.config import ModelConfig
from deepvo.runtime.model.flow_dis import DisFlow
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.motion.hybrid import HybridMotion
from deepvo.runtime.motion.scale import KITTI_CAMERA_HEIGHT_M
from deepvo.runtime.poses.formats import read_kitti_poses
from deepvo.runtime.poses.se3 import absolute_to_relative, path_length, relative_to_absolute
from deepvo.runtime.sources.kitti import KittiSequence, is_sequence_dir, open_sequence
from deepvo.runtime.synth import UDACITY_DISTORTION, DashcamConfig, generate_dataset, render_dashcam
from deepvo.runtime.synth.kitti_views import derive_kitti_view
from deepvo.training.checkpoint import BEST_FILE, LAST_FILE, Checkpoint, load_checkpoint
from deepvo.training.config import TrainConfig, build_model_config, build_train_config, load_preset
from deepvo.training.data import read_frame
from deepvo.training.predict import endpoint_drift_pct, predict_motions
from deepvo.training.train import train

app = make_app(__doc__)
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "deepvo-bench-accuracy"
KITTI_CLIP_SEQUENCE = "06"
KITTI_CLIP_KEY = "kitti_06"
ALIGNS = ("none", "sim3")
# Seconds kept back from a preset's training for predicting and scoring its test sequences.
EVAL_RESERVE_S = 60.0
METHODS = ("deepvo", "hybrid_head_scale", "hybrid_ground_scale", "constant_velocity", "zero_motion")
HYBRID_SCALES = {"hybrid_head_scale": "head", "hybrid_ground_scale": "ground"}


def _names(value: str) -> list[str]:
    return [s.strip() for s in value.split(",") if s.strip()]


def score(gt_poses_world_cam: np.ndarray, pred_poses_world_cam: np.ndarray) -> dict[str, Any]:
    """Per-frame motion errors and the trajectory metrics, unaligned and sim3, of two (N, 4, 4) trajectories."""
    motion_gt = absolute_to_relative(gt_poses_world_cam)  # (N-1, 6): yaw, pitch, roll, tx, ty, tz
    motion_pred = absolute_to_relative(pred_poses_world_cam)
    error = motion_pred - motion_gt
    report: dict[str, Any] = {
        # A low gain is a head that has not learnt to turn.
        "yaw_gain": yaw_gain(motion_pred[:, 0], motion_gt[:, 0]),
        "loss": float(
            TrainConfig.angle_weight * np.mean(error[:, :3] ** 2)
            + TrainConfig.translation_weight * np.mean(error[:, 3:] ** 2)
        ),
        "rot_rmse_deg_per_frame": float(np.degrees(np.sqrt(np.mean(error[:, :3] ** 2)))),
        "trans_rmse_m_per_frame": float(np.sqrt(np.mean(error[:, 3:] ** 2))),
        "endpoint_drift_pct": endpoint_drift_pct(
            relative_to_first(gt_poses_world_cam), relative_to_first(pred_poses_world_cam)
        ),
    }
    for align in ALIGNS:
        result = evaluate(gt_poses_world_cam, pred_poses_world_cam, align=align)
        report[f"align_{align}"] = {**result.to_json_dict(), "null_reasons": result.reasons}
    return report


def hybrid_motions(
    seq: KittiSequence, head_motions: np.ndarray, config: ModelConfig, *, scale: str
) -> tuple[np.ndarray, dict[str, dict[str, int]]]:
    """(N-1, 6) motions of vo-run's hybrid mode given the head's, and how many pairs took each motion and scale label.

    The flow is OpenCV DIS with the model's preset (the flow a DIS model's head got), the camera the
    sequence's own calib.txt, and the road is tracked on the source frames, as vo-run does.
    """
    spec = read_calibration(seq.root / "sequences" / seq.sequence / "calib.txt", camera=seq.camera)
    estimator = HybridMotion(
        odometer=None, intrinsics=spec, width=config.width, height=config.height, scale=scale
    )
    dis = DisFlow(preset=config.flow.dis_preset)
    motions, labels, scales = [], {}, {}
    prev = None
    for k, path in enumerate(seq.image_paths):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        chw = preprocess_frame(image, width=config.width, height=config.height)
        estimator.set_source_size(width=image.shape[1], height=image.shape[0])
        gray = dis.gray(chw)
        if prev is None:
            estimator.start(chw, image)
        else:
            head = head_motions[k - 1]
            motion, label, scale_label = estimator.pair_motion(
                chw, dis.flow_gray(prev, gray)[None], lambda head=head: head, image
            )
            motions.append(motion)
            labels[label] = labels.get(label, 0) + 1
            scales[scale_label] = scales.get(scale_label, 0) + 1
        prev = gray
    return np.array(motions), {"motion": labels, "scale": scales}


def baseline_trajectories(velocity_6: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    return {
        "constant_velocity": constant_motion_trajectory(velocity_6, frames),
        "zero_motion": zero_motion_trajectory(frames),
    }


def sequence_info(seq: KittiSequence, *, source: str) -> dict[str, Any]:
    length_m = float(path_length(seq.poses_world_cam[:, :3, 3])[-1])
    return {
        "source": source,
        "frames": len(seq),
        "length_m": length_m,
        "images": str(seq.image_paths[0].parent),
    }


def train_within_budget(
    model_config: ModelConfig, train_config: TrainConfig, *, run_dir: Path, deadline: float
) -> tuple[Checkpoint, dict[str, Any]]:
    """Train one epoch, then as many of the preset's max_epochs as the measured epoch time fits in."""
    shutil.rmtree(run_dir, ignore_errors=True)
    started = time.perf_counter()
    first = train(
        model_config, build_train_config(train_config.to_dict(), {"max_epochs": 1}), out_dir=run_dir
    )
    first_s = time.perf_counter() - started
    epoch_s = float(first.history[0]["seconds"])
    fits = 1 + max(0, math.floor((deadline - EVAL_RESERVE_S - time.perf_counter()) / epoch_s))
    cap = min(train_config.max_epochs, fits)
    result = first
    if cap > 1:
        resumed = build_train_config(train_config.to_dict(), {"max_epochs": cap})
        result = train(
            model_config, resumed, out_dir=run_dir, resume_from=load_checkpoint(run_dir / LAST_FILE)
        )
    best = load_checkpoint(run_dir / BEST_FILE)
    return best, {
        "preset_max_epochs": train_config.max_epochs,
        "epoch_cap": cap,
        "budget_limited": cap < train_config.max_epochs,
        "epochs_run": result.epochs,
        "stopped_early": result.stopped_early,
        "best_epoch": best.epoch,
        "best_metric": train_config.best_metric,
        "best_value": result.best_value,
        "first_epoch_s": epoch_s,
        "first_call_s_with_flow_cache": first_s,
        "history": result.history,
    }


TABLE_COLUMNS = (
    ("t_rel % (none)", lambda m: m["align_none"]["t_rel_pct"], ".2f"),
    ("t_rel % (sim3)", lambda m: m["align_sim3"]["t_rel_pct"], ".2f"),
    ("r_rel deg/100m", lambda m: m["align_none"]["r_rel_deg_per_100m"], ".2f"),
    ("ATE m (none)", lambda m: m["align_none"]["ate_rmse_m"], ".2f"),
    ("ATE m (sim3)", lambda m: m["align_sim3"]["ate_rmse_m"], ".2f"),
    ("sim3 scale", lambda m: m["align_sim3"]["scale"], ".3f"),
    ("distance ratio", lambda m: m.get("distance_ratio"), ".3f"),
    ("RPE m/frame", lambda m: m["align_none"]["rpe_trans_m"], ".4f"),
    ("RPE deg/frame", lambda m: m["align_none"]["rpe_rot_deg"], ".4f"),
    ("drift %", lambda m: m["endpoint_drift_pct"], ".1f"),
    ("loss", lambda m: m["loss"], ".4f"),
    ("rot rmse deg/frame", lambda m: m["rot_rmse_deg_per_frame"], ".3f"),
    ("trans rmse m/frame", lambda m: m["trans_rmse_m_per_frame"], ".4f"),
    ("yaw gain", lambda m: m.get("yaw_gain"), ".2f"),
)


def markdown_table(name: str, info: dict[str, Any], rows: dict[str, dict[str, Any]]) -> str:
    """Methods as rows, metrics as columns; below the table, each reason for a null and where it applies."""
    lines = [
        f"### {name} ({info['source']}, {info['frames']} frames, {info['length_m']:.1f} m)",
        "",
        "| method | " + " | ".join(c[0] for c in TABLE_COLUMNS) + " |",
        "|---|" + "---:|" * len(TABLE_COLUMNS),
    ]
    where: dict[str, dict[str, list[str]]] = {}  # reason -> {"metrics": [...], "methods": [...]}
    for method, metrics in rows.items():
        cells = [format_metric(get(metrics), spec) for _, get, spec in TABLE_COLUMNS]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
        for align in ALIGNS:
            for key, reason in metrics[f"align_{align}"]["null_reasons"].items():
                if key == "per_length":
                    continue
                entry = where.setdefault(reason, {"metrics": [], "methods": []})
                for group, value in (("metrics", f"{key} ({align})"), ("methods", method)):
                    if value not in entry[group]:
                        entry[group].append(value)
    lines.append("")
    for reason, entry in where.items():
        lines.append(f"- null {', '.join(entry['metrics'])} for {', '.join(entry['methods'])}: {reason}")
    return "\n".join(lines)


def runtime_trajectory(
    model_dir: Path, seq: KittiSequence, *, motion: str, scale: str = "ground"
) -> tuple[np.ndarray, dict[str, dict[str, int]]]:
    """(N, 4, 4) poses of ``seq`` from an exported model as ``vo-run SEQUENCE --motion MOTION --scale SCALE``
    computes them (deepvo.runtime.stream.track.track on the sequence folder, which reads its calib.txt),
    and how many rows took each motion and scale label."""
    from deepvo.runtime.stream.track import track

    folder = seq.root / "sequences" / seq.sequence
    with track(folder, model=model_dir, provider="cpu", motion=motion, scale=scale) as poses:
        trajectory = np.stack([pose.T_world_cam for pose in poses])
        labels = {"motion": dict(poses.stats.motions), "scale": dict(poses.stats.scales)}
    if len(trajectory) != len(seq):
        raise RuntimeError(f"{folder}: {len(trajectory)} poses for {len(seq)} frames")
    return trajectory, labels


# Modes of the exported model scored by --model: (motion, scale) as vo-run's --motion and --scale.
MODEL_MODES = {
    "deepvo": ("deepvo", "ground"),
    "hybrid_ground_scale": ("hybrid", "ground"),
    "hybrid_head_scale": ("hybrid", "head"),
}


def score_model(
    *, out: Path, model: Path, data: Path, test_seqs: list[str], train_seqs: list[str], kitti_clip: Path
) -> None:
    """Score an exported model and the baselines on held-out sequences of ``data`` and the KITTI clip."""
    import fnmatch
    import json

    started = time.perf_counter()
    load_start = machine_load()
    available = sorted(p.name for p in (data / "sequences").iterdir() if p.is_dir())
    train = [n for n in available if any(fnmatch.fnmatch(n, pattern) for pattern in train_seqs)]
    if not train or set(train) & set(test_seqs):
        raise typer.BadParameter(
            f"--train-seqs {train_seqs} match {train} in {data}; expected some, none a test one"
        )
    velocity = mean_motion(open_sequence(data, n).poses_world_cam for n in train)
    tests = {
        n: (open_sequence(data, n), "synthetic, randomised, along an unseen KITTI trajectory")
        for n in test_seqs
    }
    clip_note: dict[str, Any] = {"path": str(kitti_clip)}
    if is_sequence_dir(kitti_clip / "sequences" / KITTI_CLIP_SEQUENCE):
        tests[KITTI_CLIP_KEY] = (open_sequence(kitti_clip, KITTI_CLIP_SEQUENCE), "real KITTI")
        clip_note["present"] = True
    else:
        clip_note.update(present=False, reason=f"no KITTI sequence {KITTI_CLIP_SEQUENCE} at {kitti_clip}")
    seconds: dict[str, float] = {}
    per_seq, infos, tables = {}, {}, []
    for name, (seq, source) in tests.items():
        gt = seq.poses_world_cam
        gt_length = float(path_length(gt[:, :3, 3])[-1])
        rows = {}
        trajectories = {}
        for method, (motion, scale) in MODEL_MODES.items():
            stage = time.perf_counter()
            trajectories[method], labels = runtime_trajectory(model, seq, motion=motion, scale=scale)
            seconds[f"{method}/{name}"] = time.perf_counter() - stage
            rows[method] = {**score(gt, trajectories[method]), **labels}
        for method, poses in baseline_trajectories(velocity, len(gt)).items():
            trajectories[method] = poses
            rows[method] = score(gt, poses)
        for method, poses in trajectories.items():
            rows[method]["distance_ratio"] = float(path_length(poses[:, :3, 3])[-1]) / gt_length
        per_seq[name] = rows
        infos[name] = sequence_info(seq, source=source)
        tables.append(markdown_table(name, infos[name], {m.replace("_", " "): r for m, r in rows.items()}))
    manifest = json.loads((model / "manifest.json").read_text())
    report = {
        "bench": "accuracy",
        "command": command_line(),
        "setup": {
            "model": str(model),
            "model_config": manifest["model"],
            "modes": {m: {"motion": mo, "scale": sc} for m, (mo, sc) in MODEL_MODES.items()},
            "data": str(data),
            "train_seqs": train,
            "test_sequences": infos,
            "kitti_clip": clip_note,
            "constant_velocity_6": velocity.tolist(),
            "methods": {
                "deepvo": "vo-run --motion deepvo: the exported head's motion composed every frame "
                "(deepvo.runtime.stream.track.track on the sequence folder, CPU)",
                "hybrid_ground_scale": "vo-run --motion hybrid --scale ground (vo-run's default): rotation and "
                "direction from the essential matrix of the DIS flow, length from the road (runtime/motion/road.py), "
                "the "
                "head's motion where a pair has no geometry; the sequence's calib.txt as K",
                "hybrid_head_scale": "vo-run --motion hybrid --scale head: the same with the head's "
                "translation norm as the length",
                "constant_velocity": "the mean per-frame motion of the model's training drives",
                "zero_motion": "identity poses: a camera that never moves",
            },
            "metrics": "evaluate(align='none') first, then 'sim3'; distance_ratio is the predicted path "
            "length over the true one; yaw_gain the least-squares slope of the predicted per-frame yaw "
            "on the true one; a null metric has its reason in null_reasons",
        },
        "results": per_seq,
        "seconds": {**seconds, "total": time.perf_counter() - started},
        "machine": machine(),
        "load": {"start": load_start, "end": machine_load()},
        "tables_markdown": tables,
    }
    write_report(out, report)
    print("\n\n".join(tables))


# --footage: vo-run's defaults on dashcam-like footage and on real footage, scored unaligned first.
FOOTAGE_OUT = REPO / "build" / "bench" / "real_footage.json"
ACCURACY_OUT = REPO / "build" / "bench" / "accuracy.json"
DASH_VIDEO = SHARED_DATA / "video" / "solidWhiteRight.mp4"
# The dash video's cross-check: the lane dashes pass one cycle every 12 frames (counted by eye), and a
# cycle is 10 + 30 ft (12.2 m, US) or 12 + 36 ft (14.6 m, California).
DASH_CYCLE_FRAMES = 12
DASH_CYCLE_M = {"us_12.2m": 12.192, "california_14.6m": 14.6304}
# Dashcam-like drives, standing in for real dashcam footage: 960x540 at 25 fps, H.264, the Udacity
# dashcam's barrel distortion, pitched down and rolled, at a car's camera height and highway speed.
# Fixed here, never tuned.
DASHCAM_DRIVES = {
    "dash58_p4.5_r1.5_h1.35_27mps": DashcamConfig(
        frames=150,
        hfov_deg=58.0,
        pitch_down_deg=4.5,
        roll_deg=1.5,
        camera_height_m=1.35,
        speed_mps=27.0,
        distortion=UDACITY_DISTORTION,
        seed=11,
    ),
    "dash55_p6_r-2_h1.2_30mps_r800": DashcamConfig(
        frames=150,
        hfov_deg=55.0,
        pitch_down_deg=6.0,
        roll_deg=-2.0,
        camera_height_m=1.2,
        speed_mps=30.0,
        min_curve_radius_m=800.0,
        distortion=UDACITY_DISTORTION,
        seed=12,
    ),
    "dash60_p3_r1_h1.5_25mps": DashcamConfig(
        frames=150,
        hfov_deg=60.0,
        pitch_down_deg=3.0,
        roll_deg=1.0,
        camera_height_m=1.5,
        speed_mps=25.0,
        distortion=UDACITY_DISTORTION,
        seed=13,
    ),
}
# A winding road at town speed, through the first drive's camera: the drive that turns enough for
# the focal self-calibration to have something to see (up to 13.8 deg/s, 1.4 deg between frames
# 0.1 s apart).
DASHCAM_DRIVES["dash58_p4.5_r1.5_h1.35_12mps_r50"] = dataclasses.replace(
    DASHCAM_DRIVES["dash58_p4.5_r1.5_h1.35_27mps"],
    speed_mps=12.0,
    min_curve_radius_m=50.0,
    curve_wavelength_m=400.0,
    seed=14,
)
KITTI_H264_CRF = "23"
# The KITTI 06 clip as other cameras (runtime/synth/kitti_views.py): a centred crop to a 55 deg
# lens, and the camera turned 8 deg down and rolled 3 deg (as large a crop as stays inside the
# frames). The acceptance kinds, made from real frames.
KITTI_VIEWS = {
    "kitti_06_crop_55deg": {"width": 736, "height": 370},
    "kitti_06_pitched_8_rolled_3": {"width": 700, "height": 120, "pitch_down_deg": 8.0, "roll_deg": 3.0},
}


def run_default(source: Path, **options: Any) -> dict[str, Any]:
    """vo-run SOURCE [options] through the API it is a loop over (track, the shipped model, CPU): poses and what it said."""
    from deepvo.runtime.stream.track import track

    warnings: list[str] = []
    argv = ["vo-run", str(source)]
    flags = {"calib": "--calib", "camera_height_m": "--camera-height"}
    for key, value in options.items():
        argv += [flags[key], str(value)]
    start = time.perf_counter()
    with track(source, provider="cpu", on_warning=warnings.append, **options) as poses:
        trajectory = np.stack([pose.T_world_cam for pose in poses])
        stats, estimator = poses.stats, poses.estimator
    attitude = estimator.attitude
    return {
        "command": shlex.join(argv),
        "poses": trajectory,
        "frames": stats.frames,
        "seconds": time.perf_counter() - start,
        "fps": stats.fps,
        "distance_m": float(path_length(trajectory[:, :3, 3])[-1]),
        "motion": dict(stats.motions),
        "scale": dict(stats.scales),
        "road_scaled_share": stats.road_scaled_share,
        "ground_share": (
            stats.scales.get("ground", 0) / sum(stats.scales.get(k, 0) for k in ("ground", "carried", "head"))
            if stats.road_scaled_share is not None
            else None
        ),
        "camera": {
            "origin": estimator.intrinsics.origin,
            "hfov_deg": estimator.source_camera.hfov_deg if estimator.source_camera else None,
            "fx_px": estimator.source_camera.fx if estimator.source_camera else None,
            "defaulted": estimator.intrinsics_defaulted,
            "height_m": estimator.camera_height_m,
            "height_origin": estimator.camera_height_origin,
        },
        "attitude": {
            "pitch_down_deg": attitude.pitch_deg,
            "roll_deg": attitude.roll_deg,
            "road_readings": attitude.readings,
        },
        "summary": stats.summary() + estimator.report(),
        "warnings": warnings,
    }


def score_unaligned_first(gt: np.ndarray, pred: np.ndarray) -> dict[str, Any]:
    """vo-eval's metrics, align none first, then sim3; the distance ratio and ATE over the path."""
    length = float(path_length(gt[:, :3, 3])[-1])
    report: dict[str, Any] = {}
    for align in ALIGNS:
        result = evaluate(gt, pred, align=align)
        report[f"align_{align}"] = {**result.to_json_dict(), "null_reasons": result.reasons}
        report[f"align_{align}"].pop("per_length", None)
    ate = report["align_none"]["ate_rmse_m"]
    report["ate_none_pct_of_path"] = 100.0 * ate / length if ate is not None else None
    report["distance_ratio"] = float(path_length(pred[:, :3, 3])[-1]) / length
    return report


def scored_runs(gt: np.ndarray, runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Each run (without its poses) with its scores, then constant velocity at the truth's mean motion and zero motion."""
    rows = {}
    for name, run in runs.items():
        if len(run["poses"]) != len(gt):
            raise RuntimeError(f"{run['command']}: {len(run['poses'])} poses for {len(gt)} frames of truth")
        rows[name] = {
            **{k: v for k, v in run.items() if k != "poses"},
            **score_unaligned_first(gt, run["poses"]),
        }
    velocity = mean_motion([gt])
    for name, poses in baseline_trajectories(velocity, len(gt)).items():
        rows[name] = score_unaligned_first(gt, poses)
    return rows


def render_drive(workdir: Path, name: str, config: DashcamConfig):
    """Render a DASHCAM_DRIVES drive into workdir, again only when its config or the renderer changed."""
    digest = hashlib.sha256()
    for path in sorted(Path(synth_package.__file__).parent.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    key = {"config": dataclasses.asdict(config), "synth_sha256": digest.hexdigest(), "video": "h264"}
    key = json.loads(json.dumps(key))  # as the stamp reads back (the distortion tuple becomes a list)
    folder = workdir / "dashcam" / name
    stamp = folder / "render.json"
    if not (stamp.is_file() and json.loads(stamp.read_text()) == key):
        shutil.rmtree(folder, ignore_errors=True)
        render_dashcam(folder, config=config, name="00", video="h264")
        stamp.write_text(json.dumps(key, sort_keys=True))
    seq = folder / "sequences" / "00"  # render_dashcam's layout
    return {
        "video": folder / "videos" / "00.mp4",
        "calib_yaml": seq / "calib.yaml",
        "poses": read_kitti_poses(folder / "poses" / "00.txt"),
        "truth": json.loads((seq / "truth.json").read_text()),
    }, key


def dashcam_section(workdir: Path) -> dict[str, Any]:
    results = {}
    for name, config in DASHCAM_DRIVES.items():
        stage = time.perf_counter()
        drive, key = render_drive(workdir, name, config)
        render_s = time.perf_counter() - stage
        gt, truth = drive["poses"], drive["truth"]
        normal = np.asarray(truth["road_normal_cam"])
        true_attitude = {
            # The same definitions as RoadAttitude's, from the road normal the renderer used.
            "pitch_down_deg": float(np.degrees(np.arcsin(normal[2]))),
            "roll_deg": float(np.degrees(np.arctan2(normal[0], normal[1]))),
        }
        runs = {
            "vo-run, --calib YAML and --camera-height": run_default(
                drive["video"], calib=drive["calib_yaml"], camera_height_m=config.camera_height_m
            ),
            "vo-run, no calibration (default camera)": run_default(drive["video"]),
        }
        rows = scored_runs(gt, runs)
        for run_name in runs:
            learnt = rows[run_name]["attitude"]
            learnt["pitch_error_deg"] = learnt["pitch_down_deg"] - true_attitude["pitch_down_deg"]
            learnt["roll_error_deg"] = learnt["roll_deg"] - true_attitude["roll_deg"]
        results[name] = {
            "config": dataclasses.asdict(config),
            "render": key,
            "render_s": render_s,
            "video": str(drive["video"]),
            "true_length_m": float(path_length(gt[:, :3, 3])[-1]),
            "true_attitude": true_attitude,
            "rows": rows,
        }
    return results


def dash_video_section() -> dict[str, Any]:
    if not DASH_VIDEO.is_file():
        return {"present": False, "reason": f"no {DASH_VIDEO}"}
    run = run_default(DASH_VIDEO)
    run.pop("poses")
    cycles = (run["frames"] - 1) / DASH_CYCLE_FRAMES
    cross = {name: cycles * metres for name, metres in DASH_CYCLE_M.items()}
    return {
        "present": True,
        "video": str(DASH_VIDEO),
        **run,
        "cross_check_m": cross,
        "distance_over_cross_check": {name: run["distance_m"] / m for name, m in cross.items()},
        "cross_check": f"one lane-dash cycle every {DASH_CYCLE_FRAMES} frames over {run['frames'] - 1} frame "
        "steps; a cycle is 12.2 m (US, 10 + 30 ft) or 14.6 m (California, 12 + 36 ft)",
    }


def kitti_section(kitti_clip: Path, workdir: Path) -> dict[str, Any]:
    seq_dir = kitti_clip / "sequences" / KITTI_CLIP_SEQUENCE
    if not is_sequence_dir(seq_dir):
        return {"present": False, "reason": f"no KITTI sequence {KITTI_CLIP_SEQUENCE} at {kitti_clip}"}
    gt = open_sequence(kitti_clip, KITTI_CLIP_SEQUENCE).poses_world_cam
    runs = {"vo-run, the folder (its calib.txt, KITTI's 1.65 m)": run_default(seq_dir)}
    ffmpeg = None
    if shutil.which("ffmpeg") is not None:
        video = workdir / "kitti06-h264-crf23.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        ffmpeg = [
            "ffmpeg", "-hide_banner", "-loglevel", "error", "-y", "-framerate", "10",
            "-i", str(seq_dir / "image_0" / "%06d.png"),
            "-c:v", "libx264", "-crf", KITTI_H264_CRF, "-pix_fmt", "yuv420p", str(video),
        ]  # fmt: skip
        subprocess.run(ffmpeg, check=True)
        runs["vo-run, H.264 mp4 (crf 23), --calib calib.txt --camera-height 1.65"] = run_default(
            video, calib=seq_dir / "calib.txt", camera_height_m=KITTI_CAMERA_HEIGHT_M
        )
    rows = scored_runs(gt, runs)
    result: dict[str, Any] = {
        "present": True,
        "clip": str(seq_dir),
        "frames": len(gt),
        "true_length_m": float(path_length(gt[:, :3, 3])[-1]),
        "ffmpeg_command": shlex.join(ffmpeg) if ffmpeg else None,
        "rows": rows,
    }
    if len(runs) == 2:
        folder, mp4 = (rows[name] for name in runs)
        result["mp4_over_folder"] = {
            "ate_none": mp4["align_none"]["ate_rmse_m"] / folder["align_none"]["ate_rmse_m"],
            "distance": mp4["distance_m"] / folder["distance_m"],
        }
    return result


def kitti_views_section(kitti_clip: Path, workdir: Path) -> dict[str, Any]:
    """vo-run on KITTI_VIEWS of the clip: the crop with nothing, the height, and both given; the turned view with its calib."""
    if not is_sequence_dir(kitti_clip / "sequences" / KITTI_CLIP_SEQUENCE):
        return {"present": False, "reason": f"no KITTI sequence {KITTI_CLIP_SEQUENCE} at {kitti_clip}"}
    results: dict[str, Any] = {"present": True}
    for name, view_args in KITTI_VIEWS.items():
        view = derive_kitti_view(kitti_clip, workdir / "kitti_views" / name, **view_args)
        seq_dir = view.root / "sequences" / KITTI_CLIP_SEQUENCE
        gt = read_kitti_poses(view.root / "poses" / f"{KITTI_CLIP_SEQUENCE}.txt")
        calib = {"calib": seq_dir / "calib.txt", "camera_height_m": KITTI_CAMERA_HEIGHT_M}
        if "pitch_down_deg" in view_args:
            runs = {
                "vo-run, --calib calib.txt --camera-height 1.65": run_default(seq_dir / "image_0", **calib)
            }
        else:
            runs = {
                "vo-run, nothing given (the frames alone)": run_default(seq_dir / "image_0"),
                "vo-run, --camera-height 1.65": run_default(
                    seq_dir / "image_0", camera_height_m=KITTI_CAMERA_HEIGHT_M
                ),
                "vo-run, --calib calib.txt --camera-height 1.65": run_default(seq_dir / "image_0", **calib),
            }
        results[name] = {
            "view": view_args,
            "true_hfov_deg": hfov_from_focal(view.intrinsics.fx, view.intrinsics.width),
            "true_length_m": float(path_length(gt[:, :3, 3])[-1]),
            "rows": scored_runs(gt, runs),
        }
    return results


def footage_table(report: dict[str, Any]) -> str:
    lines = [
        "| footage | run | distance ratio | ATE m (none) | ATE % of path | ATE m (sim3) | ground+carried % | "
        "ground % | pitch err deg | roll err deg |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def pct(value):
        return format_metric(None if value is None else 100.0 * value, ".0f")

    sections = list(report["dashcam_synthetic"].items())
    if report["kitti_06"].get("present"):
        sections.append(("kitti_06", report["kitti_06"]))
    if report["kitti_06_views"].get("present"):
        sections += [(name, report["kitti_06_views"][name]) for name in KITTI_VIEWS]
    for name, section in sections:
        for run, row in section["rows"].items():
            attitude = row.get("attitude", {})
            lines.append(
                f"| {name} | {run} | {row['distance_ratio']:.3f} | "
                f"{format_metric(row['align_none']['ate_rmse_m'], '.2f')} | "
                f"{format_metric(row['ate_none_pct_of_path'], '.1f')} | "
                f"{format_metric(row['align_sim3']['ate_rmse_m'], '.2f')} | "
                f"{pct(row.get('road_scaled_share'))} | {pct(row.get('ground_share'))} | "
                f"{format_metric(attitude.get('pitch_error_deg'), '+.1f')} | "
                f"{format_metric(attitude.get('roll_error_deg'), '+.1f')} |"
            )
    dash = report["dash_video"]
    if dash.get("present"):
        cross = dash["cross_check_m"]
        lines += [
            "",
            f"solidWhiteRight.mp4, default options: {dash['distance_m']:.0f} m over {dash['frames']} frames; "
            f"lane-dash cross-check {min(cross.values()):.0f}-{max(cross.values()):.0f} m; "
            f"ground+carried {pct(dash['road_scaled_share'])} %, ground {pct(dash['ground_share'])} % of moving rows",
        ]
    return "\n".join(lines)


def score_footage(*, out: Path, kitti_clip: Path, workdir: Path) -> None:
    """vo-run's defaults on the dashcam-like drives, the dash video, the KITTI 06 clip (folder and H.264) and its views."""
    started = time.perf_counter()
    load_start = machine_load()
    report: dict[str, Any] = {
        "bench": "accuracy --footage",
        "command": command_line(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "code": code_state(),
        "setup": {
            "model": "the shipped model (vo-run's default), CPU, --precision auto",
            "runs": "deepvo.runtime.stream.track.track, the API vo-run is a loop over; each row's `command` is "
            "the vo-run command it equals",
            "metrics": "evaluate(align='none') first, then 'sim3'; distance_ratio = predicted / true path "
            "length; road_scaled_share = (ground + carried) / moving rows (ground, carried, head), "
            "ground_share = ground / moving rows; pitch/roll errors: Track.estimator.attitude against the "
            "renderer's road normal (truth.json's road_normal_cam, the same definitions)",
            "baselines": "constant_velocity: the truth's own mean per-frame motion (an oracle that knows the "
            "speed); zero_motion: identity poses",
            "kitti_clip": "a test: nothing here is tuned on it",
        },
    }
    report["dashcam_synthetic"] = dashcam_section(workdir)
    report["dash_video"] = dash_video_section()
    report["kitti_06"] = kitti_section(kitti_clip, workdir)
    report["kitti_06_views"] = kitti_views_section(kitti_clip, workdir)
    report["seconds"] = time.perf_counter() - started
    report["machine"] = machine()
    report["load"] = {"start": load_start, "end": machine_load()}
    report["table_markdown"] = footage_table(report)
    write_report(out, report)
    print(report["table_markdown"])


@app.command()
@reports_errors("bench/accuracy.py")
def command(
    out: Annotated[
        Path | None,
        typer.Option(
            help=f"JSON report to write (default {ACCURACY_OUT.relative_to(REPO)}, with --footage "
            f"{FOOTAGE_OUT.relative_to(REPO)}); the committed bench/results/ files only when named."
        ),
    ] = None,
    footage: Annotated[
        bool,
        typer.Option(
            help="Score vo-run's defaults on dashcam-like synthetic drives, the dash video and the KITTI 06 "
            "clip (folder and H.264) instead; trains nothing."
        ),
    ] = False,
    model: Annotated[
        Path | None, typer.Option(help="Score this exported model folder instead of training presets.")
    ] = None,
    data: Annotated[
        Path | None,
        typer.Option(help="With --model: KITTI-layout folder holding the test and training drives."),
    ] = None,
    presets: Annotated[
        str, typer.Option(help="Presets to train, in order; a later one runs only if the budget allows.")
    ] = "quickstart,dis",
    budget_min: Annotated[
        float, typer.Option(help="Wall-clock budget of the whole run in minutes; caps the training epochs.")
    ] = 20.0,
    workdir: Annotated[
        Path, typer.Option(help="Synthetic data, flow cache and run folders.")
    ] = DEFAULT_WORKDIR,
    train_seqs: Annotated[
        str, typer.Option(help="Synthetic training sequences (with --model: names or patterns like 't*').")
    ] = "00,01,02",
    val_seqs: Annotated[str, typer.Option(help="Synthetic validation sequence(s).")] = "03",
    test_seqs: Annotated[str, typer.Option(help="Held-out synthetic test sequences.")] = "04,05",
    frames: Annotated[int, typer.Option(help="Frames per synthetic sequence.")] = 200,
    width: Annotated[int, typer.Option(help="Synthetic image width (each model resizes).")] = 384,
    height: Annotated[int, typer.Option(help="Synthetic image height.")] = 128,
    lr: Annotated[
        float | None, typer.Option(help="Adam learning rate for every preset (default: each preset's).")
    ] = None,
    kitti_clip: Annotated[
        Path, typer.Option(help="KITTI layout folder with sequence 06; skipped when absent.")
    ] = KITTI_CLIP,
    seed: Annotated[int, typer.Option(help="Seed of the data and the training.")] = 0,
) -> None:
    """Train the presets on synthetic data (or take --model); score them and the baselines on held-out sequences."""
    if footage:
        score_footage(out=out or FOOTAGE_OUT, kitti_clip=kitti_clip, workdir=workdir)
        return
    out = out or ACCURACY_OUT
    if model is not None:
        if data is None:
            raise typer.BadParameter("--model needs --data (the folder of its training and test drives)")
        score_model(
            out=out,
            model=model,
            data=data,
            test_seqs=_names(test_seqs),
            train_seqs=_names(train_seqs),
            kitti_clip=kitti_clip,
        )
        return
    started = time.perf_counter()
    deadline = started + 60.0 * budget_min
    load_start = machine_load()
    preset_names = _names(presets)
    sections = {name: load_preset(name) for name in preset_names}  # a bad name fails before any work
    seconds: dict[str, Any] = {}

    # Data: one folder per size, length and seed, so an earlier run's data is reused only when identical.
    data = workdir / f"data-{width}x{height}-{frames}f-seed{seed}"
    split = {"train": _names(train_seqs), "val": _names(val_seqs), "test": _names(test_seqs)}
    names = split["train"] + split["val"] + split["test"]
    missing = [n for n in names if not (data / "sequences" / n).is_dir()]
    if missing:
        generate_dataset(data, sequences=missing, frames=frames, seed=seed, width=width, height=height)
    seconds["generate"] = time.perf_counter() - started

    velocity = mean_motion(open_sequence(data, n).poses_world_cam for n in split["train"])
    tests = {n: (open_sequence(data, n), "synthetic") for n in split["test"]}
    clip_note: dict[str, Any] = {"path": str(kitti_clip)}
    if is_sequence_dir(kitti_clip / "sequences" / KITTI_CLIP_SEQUENCE):
        tests[KITTI_CLIP_KEY] = (open_sequence(kitti_clip, KITTI_CLIP_SEQUENCE), "real KITTI")
        clip_note["present"] = True
    else:
        clip_note.update(present=False, reason=f"no KITTI sequence {KITTI_CLIP_SEQUENCE} at {kitti_clip}")
    infos = {n: sequence_info(seq, source=source) for n, (seq, source) in tests.items()}
    gt = {n: seq.poses_world_cam for n, (seq, _) in tests.items()}
    baselines = {
        n: {m: score(gt[n], poses) for m, poses in baseline_trajectories(velocity, len(gt[n])).items()}
        for n in tests
    }

    results: dict[str, Any] = {}
    skipped: dict[str, str] = {}
    for name in preset_names:
        left_s = deadline - time.perf_counter()
        # The first preset always runs, so every report holds at least one trained model.
        if results and left_s < 2 * EVAL_RESERVE_S:
            skipped[name] = f"{max(left_s, 0):.0f} s of the {budget_min:g} min budget left"
            continue
        model_config = build_model_config(sections[name]["model"], {})
        overrides = {
            "data": str(data),
            "train_seqs": tuple(split["train"]),
            "val_seqs": tuple(split["val"]),
            "seed": seed,
            # Cached flow is read in the main process: worker processes only compete for the two cores.
            "workers": 0,
            "cache_dir": str(workdir / "cache"),
        }
        if lr is not None:
            overrides["lr"] = lr
        train_config = build_train_config(sections[name]["train"], overrides)
        stage = time.perf_counter()
        checkpoint, training = train_within_budget(
            model_config, train_config, run_dir=workdir / "runs" / name, deadline=deadline
        )
        seconds[f"{name}/train"] = time.perf_counter() - stage
        per_seq = {}
        for seq_name, (seq, _) in tests.items():
            stage = time.perf_counter()
            frames_chw = (
                read_frame(p, width=model_config.width, height=model_config.height) for p in seq.image_paths
            )
            motions = predict_motions(
                checkpoint.model, frames_chw, state_reset_period=checkpoint.state_reset_period
            )  # (N-1, 6)
            seconds[f"{name}/predict/{seq_name}"] = time.perf_counter() - stage
            per_seq[seq_name] = {"deepvo": score(gt[seq_name], relative_to_absolute(motions))}
            for method, scale in HYBRID_SCALES.items():
                stage = time.perf_counter()
                hybrid, labels = hybrid_motions(seq, motions, model_config, scale=scale)
                seconds[f"{name}/{method}/{seq_name}"] = time.perf_counter() - stage
                per_seq[seq_name][method] = {
                    **score(gt[seq_name], relative_to_absolute(hybrid)),
                    **labels,
                }
            per_seq[seq_name].update(baselines[seq_name])
        results[name] = {
            "model": model_config.to_dict(),
            "train": train_config.to_dict(),
            "training": training,
            "sequences": per_seq,
        }

    tables = []
    for seq_name, info in infos.items():
        rows = {}
        for p in results:
            rows.update(
                {f"{m.replace('_', ' ')} ({p})": results[p]["sequences"][seq_name][m] for m in METHODS[:3]}
            )
        rows.update({m.replace("_", " "): baselines[seq_name][m] for m in METHODS[3:]})
        tables.append(markdown_table(seq_name, info, rows))
    seconds["total"] = time.perf_counter() - started
    report = {
        "bench": "accuracy",
        "command": command_line(),
        "setup": {
            "presets_requested": preset_names,
            "presets_run": list(results),
            "presets_skipped": skipped,
            "budget_min": budget_min,
            "lr_override": lr,
            "data": {"path": str(data), "width": width, "height": height, "frames": frames, "seed": seed},
            "split": split,
            "test_sequences": infos,
            "kitti_clip": clip_note,
            "constant_velocity_6": velocity.tolist(),
            "methods": {
                "deepvo": "the preset's best.pt, predicted with its state reset period",
                "hybrid_head_scale": "vo-run --motion hybrid --scale head: essential matrix of the DIS flow, "
                "the head's translation norm as the scale, the head's motion where a pair has no geometry",
                "hybrid_ground_scale": "vo-run --motion hybrid (the default): the same with the road "
                "scale (camera height 1.65 m)",
                "constant_velocity": f"the mean per-frame motion of training sequences {', '.join(split['train'])}",
                "zero_motion": "identity poses: a camera that never moves",
            },
            "metrics": "evaluate(align='none') and evaluate(align='sim3'); a null metric has its reason "
            "in null_reasons; loss and rmse figures are per frame on the 6-vector motions",
        },
        "results": results,
        "seconds": seconds,
        "machine": machine(),
        "load": {"start": load_start, "end": machine_load()},
        "tables_markdown": tables,
    }
    write_report(out, report)
    print("\n\n".join(tables))


if __name__ == "__main__":
    app()
