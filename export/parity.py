"""Parity of an exported model folder with the PyTorch model it came from.

The ONNX side is the runtime's own :class:`~deepvo.runtime.model.session.VisualOdometer`, so the check
covers what vo-run executes: the manifest's flow graph or DIS settings, the head graph with its
state fed back, and the state reset period the manifest records. Three groups of figures:

* flow: the same frame pairs through the PyTorch front-end and the runtime's flow;
* head: a rolled sequence (the PyTorch flows fed to both sides) comparing angles, translations
  and the LSTM state after every step, long enough to pass at least one state reset;
* trajectory: each side end to end (its own flow, its own head), integrated with
  ``relative_to_absolute``; the PyTorch motions come from training's ``predict_motions_from_flow``,
  so the training side's reset semantics are checked against the runtime's too.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch

from deepvo.runtime.errors import ContractError, InputError
from deepvo.runtime.files import read_image
from deepvo.runtime.model.config import ModelConfig
from deepvo.runtime.model.folder import load_manifest
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.model.session import NonFiniteOutput, VisualOdometer
from deepvo.runtime.poses.se3 import path_length, relative_to_absolute, rotation_angle
from deepvo.runtime.sources.kitti import open_sequence
from deepvo.runtime.synth import generate_dataset
from deepvo.training.model import DeepVO
from deepvo.training.predict import predict_motions_from_flow

# Head steps run past the first state reset, so the reset itself is compared, not only the roll.
STEPS_AFTER_RESET = 5


class ParityError(ContractError):
    """An export whose outputs differ from its checkpoint's beyond the tolerances."""


@dataclass(frozen=True)
class Tolerance:
    """``|difference| <= atol + rtol * scale``, scale being the PyTorch reference's own magnitude."""

    atol: float
    rtol: float

    def limit(self, scale: float) -> float:
        return self.atol + self.rtol * scale


@dataclass(frozen=True)
class Tolerances:
    """The limits of one provider's figures."""

    flow_epe: Tolerance
    flow_max: Tolerance
    pose: Tolerance
    state: Tolerance


# Why these limits (CPU). Both sides compute in float32 (unit roundoff 6e-8) and differ only in
# the order of additions (oneDNN vs MLAS kernels, fused vs unfused LSTM gates). Measured on honest
# exports (random raft_small 384x128 iters 2, random raft_large 640x192 iters 12, real KITTI
# frames): flow mean EPE 2e-6 to 4e-6 px and max 6e-5 px; head and LSTM state within 1e-6. A
# wrong graph is far off: scaling one RAFT weight by 1% moved the flow by EPE 4e-3 to 1.6e-2 px and
# max 2e-2 to 7e-2 px; scaling one head weight by 1% moved h and c by 2e-3 to 6e-3. The limits sit
# between, two to three orders above the honest differences.
#
# Flow: 1e-3 px mean end-point error (tighter than the 0.01 px first proposed, which let a 1%
# RAFT weight change through on small random flows), 1e-2 px for the worst pixel. RAFT feeds each
# estimate back into a bilinear correlation lookup, so float32 differences grow with the flow's
# size; large flows (real weights, fast motion, or random weights gone wild) get the relative
# term, 1e-4 of the reference's mean magnitude (EPE) or its largest component (max).
# Pose, per step: 1e-4 rad (0.006 deg) and 1e-4 m (0.1 mm) per frame plus 1e-4 relative for
# untrained heads with large outputs. LSTM state: h is bounded by 1; c grows with the steps since
# a reset, hence the same relative form.
FLOAT32 = Tolerances(
    flow_epe=Tolerance(atol=1e-3, rtol=1e-4),
    flow_max=Tolerance(atol=1e-2, rtol=1e-4),
    pose=Tolerance(atol=1e-4, rtol=1e-4),
    state=Tolerance(atol=1e-4, rtol=1e-4),
)
# CUDA: onnxruntime's CUDA provider runs float32 GEMMs and cuDNN convolutions in TF32 on Ampere and
# newer GPUs by default (10 mantissa bits, unit roundoff 4.9e-4), so its figures get a TF32 budget:
# 1e-2 relative and matching absolute terms. The CPU figures, always computed, are the ones tight
# enough to catch a broken graph; the CUDA ones check that the CUDA provider runs it and agrees.
TF32 = Tolerances(
    flow_epe=Tolerance(atol=5e-2, rtol=1e-2),
    flow_max=Tolerance(atol=5e-1, rtol=1e-2),
    pose=Tolerance(atol=1e-3, rtol=1e-2),
    state=Tolerance(atol=1e-3, rtol=1e-2),
)
TOLERANCES = {"cpu": FLOAT32, "cuda": TF32}


@dataclass(frozen=True)
class Int8Gate:
    """How far the int8 model's trajectory may move from the float32 model's on the gate frames.

    End to end over at least ``steps`` steps (the runtime's own session, state fed back and reset
    as trained): every integrated position within ``position_fraction`` of the float32 path length,
    and every step's angles within ``angle_rad``. At 2 % a 1 km drive may drift 20 m further than
    the float32 model does: about the float32 model's own error on KITTI, so int8 at most doubles
    it; 5e-3 rad (0.29 deg) per step is a tenth of a typical KITTI step's turn at speed.

    A roll of a hundred steps does not bound a long run by itself: a small systematic error grows
    with the length. Two more figures bound it at ``horizon_steps``. A distance bias (int8 steps
    a fixed fraction longer or shorter) keeps its fraction at every length, so the int8 path may
    differ from the float32 one by at most ``position_fraction``. A heading bias of r rad per step
    moves the end of an n-step path sideways by about r n / 2 of its length, so the rotation the
    int8 model has drifted from the float32 one by the end of the roll, per step, may be at most
    ``2 position_fraction / horizon_steps``.
    """

    position_fraction: float = 0.02
    angle_rad: float = 5e-3
    steps: int = 100
    horizon_steps: int = 1000

    @property
    def rotation_drift_rad_per_step(self) -> float:
        return 2.0 * self.position_fraction / self.horizon_steps


INT8_GATE = Int8Gate()


def reset_text(period: int) -> str:
    return f"state reset every {period} steps" if period else "state never reset"


def trajectory_limit(steps: int, step_limit: float, path_length_m: float) -> float:
    """End-position bound implied by a per-step motion limit over ``steps`` steps.

    A translation error adds to the end point directly; a rotation error turns the rest of the
    path, at most ``path_length_m``, by that angle. So the end point can move by at most
    ``steps * step_limit * (1 + path_length_m)``.
    """
    return steps * step_limit * (1.0 + path_length_m)


@dataclass(frozen=True)
class Figure:
    """One compared quantity: its difference, the limit it must stay within, and where it ran."""

    name: str
    provider: str
    value: float
    limit: float
    unit: str

    @property
    def passed(self) -> bool:
        return math.isfinite(self.value) and self.value <= self.limit

    def describe(self) -> str:
        return f"{self.name} [{self.provider}] {self.value:.3g} {self.unit} > limit {self.limit:.3g}"

    def to_dict(self) -> dict[str, Any]:
        value = self.value if math.isfinite(self.value) else str(self.value)
        return {
            "name": self.name,
            "provider": self.provider,
            "value": value,
            "limit": self.limit,
            "unit": self.unit,
            "passed": self.passed,
        }


@dataclass(frozen=True)
class ParityReport:
    """Every figure of a parity check and what it ran on."""

    figures: tuple[Figure, ...]
    frames: str
    steps: int
    head_steps: int
    state_reset_period: int
    notes: tuple[str, ...] = ()

    @property
    def passed(self) -> bool:
        return all(f.passed for f in self.figures)

    @property
    def failures(self) -> list[Figure]:
        return [f for f in self.figures if not f.passed]

    def table(self) -> str:
        rows = [("figure", "provider", "difference", "limit", "unit", "")]
        rows += [
            (f.name, f.provider, f"{f.value:.3g}", f"{f.limit:.3g}", f.unit, "ok" if f.passed else "FAIL")
            for f in self.figures
        ]
        widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
        lines = [
            f"parity: {self.frames}; {self.steps} frame pairs, head rolled {self.head_steps} steps, "
            f"{reset_text(self.state_reset_period)}"
        ]
        lines += ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
        lines += [f"note: {note}" for note in self.notes]
        lines.append("parity: passed" if self.passed else "parity: FAILED")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "frames": self.frames,
            "steps": self.steps,
            "head_steps": self.head_steps,
            "state_reset_period": self.state_reset_period,
            "figures": [f.to_dict() for f in self.figures],
            "notes": list(self.notes),
        }


def parity_providers() -> list[str]:
    """CPU always; CUDA as well where this onnxruntime build has it."""
    return ["cpu"] + (["cuda"] if "CUDAExecutionProvider" in ort.get_available_providers() else [])


def read_frames(
    root: str | Path, sequence: str, *, camera: int, count: int, config: ModelConfig
) -> list[np.ndarray]:
    """The first ``count`` frames of a KITTI-layout sequence, preprocessed as vo-run does."""
    kitti = open_sequence(root, sequence, camera=camera, require_poses=False)
    if len(kitti) < count:
        raise InputError(
            f"{root}/sequences/{sequence}: parity needs {count} frames, the sequence has {len(kitti)}"
        )
    frames = []
    for path in kitti.image_paths[:count]:
        image = read_image(path)
        if image is None:
            raise InputError(f"{path}: cannot decode the image")
        frames.append(preprocess_frame(image, width=config.width, height=config.height))
    return frames


# The synthetic generator renders KITTI's camera 0 (gray) and camera 2 (colour).
SYNTHETIC_CAMERAS = (0, 2)


def synthetic_frames(*, count: int, config: ModelConfig, camera: int = 0, seed: int = 0) -> list[np.ndarray]:
    """``count`` frames of one synthetic drive from the runtime's generator, at the model's resolution.

    The camera the model was trained on where the generator renders it (gray 0, colour 2), else camera 0.
    """
    with tempfile.TemporaryDirectory(prefix="deepvo-parity-") as tmp:
        generate_dataset(
            tmp, sequences=["00"], frames=count, seed=seed, width=config.width, height=config.height
        )
        camera = camera if camera in SYNTHETIC_CAMERAS else 0
        return read_frames(tmp, "00", camera=camera, count=count, config=config)


def _max_abs(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


@torch.no_grad()
def torch_flows(model: DeepVO, frames: list[np.ndarray]) -> list[np.ndarray]:
    """(2, H, W) float32 flow of each consecutive pair, one pair at a time as the runtime runs it."""
    out = []
    for prev, curr in zip(frames, frames[1:]):
        flow = model.flow(torch.from_numpy(prev)[None], torch.from_numpy(curr)[None])  # (1, 2, H, W)
        out.append(flow[0].float().numpy())
    return out


@torch.no_grad()
def _torch_head_roll(model: DeepVO, flows: list[np.ndarray], *, period: int) -> dict[str, np.ndarray]:
    """One head step per flow, the state fed back and zeroed before every ``period``-th step."""
    state = None
    rows: dict[str, list[np.ndarray]] = {"angles": [], "translations": [], "h": [], "c": []}
    for step, flow in enumerate(flows):
        if period and step % period == 0:
            state = None  # the runtime zeroes the state once `period` steps have run since the last reset
        angles, translations, state = model.head(torch.from_numpy(flow)[None, None], state)  # (1, 1, 3) each
        for name, value in zip(rows, (angles[0, 0], translations[0, 0], *state)):
            rows[name].append(value.double().numpy())
    return {name: np.stack(values) for name, values in rows.items()}


def _onnx_head_roll(odometer: VisualOdometer, flows: list[np.ndarray]) -> dict[str, np.ndarray]:
    odometer.reset()
    rows: dict[str, list[np.ndarray]] = {"angles": [], "translations": [], "h": [], "c": []}
    for flow in flows:
        motion = odometer.head_step(flow[None])
        for name, value in zip(rows, (motion[:3], motion[3:], odometer.h, odometer.c)):
            rows[name].append(np.asarray(value, np.float64).copy())
    return {name: np.stack(values) for name, values in rows.items()}


def roll(odometer: VisualOdometer, frames: list[np.ndarray]) -> tuple[list[np.ndarray], np.ndarray]:
    """Preprocessed ``frames`` through the runtime's session as vo-run rolls them -> ((2, H, W) flows, (steps, 6) motions)."""
    odometer.reset()
    odometer.prime(frames[0])
    steps = [odometer.step(frame) for frame in frames[1:]]
    return [flow[0] for _, flow in steps], np.stack([motion for motion, _ in steps])


def check_model_matches(model: DeepVO, manifest, *, state_reset_period: int, camera: int) -> None:
    """The export must describe the checkpoint's model; otherwise no figure would mean anything."""
    expected = {"model config": model.config, "state reset period": state_reset_period, "camera": camera}
    got = {
        "model config": manifest.model,
        "state reset period": manifest.state_reset_period,
        "camera": manifest.camera,
    }
    for name in expected:
        if expected[name] != got[name]:
            raise ContractError(
                f"the export's {name} is {got[name]!r}, the checkpoint's is {expected[name]!r}: "
                "it was exported from a different checkpoint"
            )


@dataclass(frozen=True)
class _Reference:
    """The PyTorch side of a parity check, computed once for every provider."""

    flows: np.ndarray  # (steps, 2, H, W) per pair
    head: dict[str, np.ndarray]  # per head step: angles, translations (3,), h, c (layers, 1, hidden)
    head_flows: list[np.ndarray]  # the (2, H, W) flow fed at each head step
    positions_xyz: np.ndarray  # (steps + 1, 3) end-to-end trajectory
    motions: np.ndarray  # (steps, 6)


def _reference(model: DeepVO, frames: list[np.ndarray], *, period: int) -> _Reference:
    steps = len(frames) - 1
    flows = torch_flows(model, frames)
    head_steps = max(steps, period + STEPS_AFTER_RESET) if period else steps
    # The head roll recycles the pairs' flows when it must run past a reset longer than the clip.
    head_flows = [flows[i % steps] for i in range(head_steps)]
    motions = predict_motions_from_flow(
        model.head, (torch.from_numpy(f) for f in flows), state_reset_period=period
    )
    return _Reference(
        flows=np.stack(flows).astype(np.float64),
        head=_torch_head_roll(model, head_flows, period=period),
        head_flows=head_flows,
        positions_xyz=relative_to_absolute(motions)[:, :3, 3],
        motions=motions,
    )


def _provider_figures(
    provider: str, odometer: VisualOdometer, frames: list[np.ndarray], ref: _Reference, tolerances: Tolerances
) -> list[Figure]:
    """Every figure of one provider; NonFiniteOutput propagates from the odometer."""
    onnx_flows, onnx_motions = roll(odometer, frames)
    onnx_head = _onnx_head_roll(odometer, ref.head_flows)

    flow_diff = np.stack(onnx_flows).astype(np.float64) - ref.flows  # (steps, 2, H, W)
    flow_max = tolerances.flow_max.limit(float(np.max(np.abs(ref.flows))))
    flow_epe = tolerances.flow_epe.limit(float(np.mean(np.linalg.norm(ref.flows, axis=1))))
    figures = [
        Figure("flow max |diff|", provider, float(np.max(np.abs(flow_diff))), flow_max, "px"),
        Figure("flow mean EPE", provider, float(np.mean(np.linalg.norm(flow_diff, axis=1))), flow_epe, "px"),
    ]
    for name, unit, tolerance in (
        ("angles", "rad", tolerances.pose),
        ("translations", "m", tolerances.pose),
        ("h", "", tolerances.state),
        ("c", "", tolerances.state),
    ):
        limit = tolerance.limit(float(np.max(np.abs(ref.head[name]))))
        difference = _max_abs(onnx_head[name], ref.head[name])
        figures.append(Figure(f"head {name} max |diff|", provider, difference, limit, unit))

    onnx_positions = relative_to_absolute(onnx_motions)[:, :3, 3]
    step_limit = tolerances.pose.limit(float(np.max(np.abs(ref.motions))))
    end_limit = trajectory_limit(len(ref.motions), step_limit, float(path_length(ref.positions_xyz)[-1]))
    end_difference = float(np.linalg.norm(onnx_positions[-1] - ref.positions_xyz[-1]))
    figures.append(Figure("trajectory end position |diff|", provider, end_difference, end_limit, "m"))
    return figures


def check_parity(
    model: DeepVO,
    model_dir: str | Path,
    *,
    frames: list[np.ndarray],
    frames_source: str,
    state_reset_period: int,
    camera: int,
    providers: list[str] | None = None,
    tolerances: dict[str, Tolerances] | None = None,
) -> ParityReport:
    """Compare ``model`` (PyTorch, CPU) with the export in ``model_dir`` on ``frames``, per provider.

    ``tolerances`` per provider default to :data:`TOLERANCES` (float32 graphs).
    """
    tolerances = TOLERANCES if tolerances is None else tolerances
    if len(frames) < 2:
        raise InputError(f"parity needs at least 2 frames, got {len(frames)}")
    manifest = load_manifest(model_dir)
    check_model_matches(model, manifest, state_reset_period=state_reset_period, camera=camera)
    ref = _reference(model.eval(), frames, period=state_reset_period)
    figures: list[Figure] = []
    notes: list[str] = []
    for provider in providers or parity_providers():
        # The folder's main graphs: an alternative (the int8 head beside it) has its own gate.
        odometer = VisualOdometer(
            model_dir=model_dir, provider=provider, precision=manifest.precision_of("head")
        )
        if provider == "cuda" and odometer.providers[0] != "CUDAExecutionProvider":
            notes.append(f"cuda: onnxruntime ran on {odometer.providers[0]}")
        try:
            figures += _provider_figures(provider, odometer, frames, ref, tolerances[provider])
        except NonFiniteOutput as exc:
            notes.append(f"{provider}: {exc}")
            figures.append(Figure("head output finite", provider, math.inf, 0.0, ""))
    return ParityReport(
        figures=tuple(figures),
        frames=frames_source,
        steps=len(frames) - 1,
        head_steps=len(ref.head_flows),
        state_reset_period=state_reset_period,
        notes=tuple(notes),
    )


def int8_gate_figures(motions: np.ndarray, int8_motions: np.ndarray, *, gate: Int8Gate) -> list[Figure]:
    """The gate's figures: the int8 model's (steps, 6) motions, integrated, against the float32 model's."""
    poses = relative_to_absolute(motions)  # (steps + 1, 4, 4)
    positions = poses[:, :3, 3]
    path_m = float(path_length(positions)[-1])
    int8_poses = relative_to_absolute(int8_motions)
    int8_positions = int8_poses[:, :3, 3]
    position_difference = float(np.max(np.linalg.norm(int8_positions - positions, axis=1)))
    angle_difference = _max_abs(int8_motions[:, :3], motions[:, :3])
    distance_bias = abs(float(path_length(int8_positions)[-1]) / path_m - 1.0) if path_m > 0 else math.inf
    end_rotation = poses[-1, :3, :3].T @ int8_poses[-1, :3, :3]  # R_fp32_int8 after the last step
    rotation_drift = float(rotation_angle(end_rotation)) / len(motions)
    return [
        Figure(
            f"int8 position max |diff| (<= {100 * gate.position_fraction:g} % of the {path_m:.3g} m path)",
            "cpu",
            position_difference,
            gate.position_fraction * path_m,
            "m",
        ),
        Figure("int8 angles max |diff| per step", "cpu", angle_difference, gate.angle_rad, "rad"),
        Figure(
            "int8 path length |ratio - 1| (a distance bias, the same at any length)",
            "cpu",
            distance_bias,
            gate.position_fraction,
            "",
        ),
        Figure(
            f"int8 rotation drift per step (<= {100 * gate.position_fraction:g} % of the path "
            f"at {gate.horizon_steps} steps)",
            "cpu",
            rotation_drift,
            gate.rotation_drift_rad_per_step,
            "rad",
        ),
    ]


def check_int8_gate(
    model: DeepVO,
    model_dir: str | Path,
    *,
    frames: list[np.ndarray],
    frames_source: str,
    state_reset_period: int,
    camera: int,
    gate: Int8Gate | None = None,
) -> ParityReport:
    """The int8 export in ``model_dir`` against ``model`` (PyTorch, float32) on ``frames``, end to end.

    The runtime's own session runs the int8 graphs on CPU, flow and state fed back and reset as in
    vo-run; its trajectory is compared with the float32 model's under :data:`INT8_GATE`.
    """
    gate = gate or INT8_GATE
    if len(frames) - 1 < gate.steps:
        raise InputError(f"the int8 gate needs at least {gate.steps + 1} frames, got {len(frames)}")
    manifest = load_manifest(model_dir)
    check_model_matches(model, manifest, state_reset_period=state_reset_period, camera=camera)
    flows = torch_flows(model.eval(), frames)
    motions = predict_motions_from_flow(
        model.head, (torch.from_numpy(f) for f in flows), state_reset_period=state_reset_period
    )
    odometer = VisualOdometer(model_dir=model_dir, provider="cpu", precision=manifest.precision_of("head"))
    notes: list[str] = []
    try:
        _, int8_motions = roll(odometer, frames)
    except NonFiniteOutput as exc:
        notes.append(f"cpu: {exc}")
        figures = [Figure("head output finite", "cpu", math.inf, 0.0, "")]
    else:
        figures = int8_gate_figures(motions, int8_motions, gate=gate)
    return ParityReport(
        figures=tuple(figures),
        frames=frames_source,
        steps=len(frames) - 1,
        head_steps=len(frames) - 1,
        state_reset_period=state_reset_period,
        notes=tuple(notes),
    )
