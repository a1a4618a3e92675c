"""onnxruntime sessions for an exported model, checked against the contract, and the rolling step.

``VisualOdometer`` is the one place that turns preprocessed frames into relative motions: each
frame's flow input, the flow of a pair (ONNX graphs or DIS, as the manifest says), and one head
step with an LSTM state (:class:`HeadState`) fed back, reset with the period the model was trained
with. A split RAFT export encodes each frame once (encoder graph) and pairs the encodings of two
frames (update graph). vo-run's motion strategies (:mod:`deepvo.runtime.motion.strategy`) keep
their own previous frame and head state and call these, and vo-export's parity check rolls a
sequence through the odometer's own (``prime``, ``step``), so the check covers the code users run.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from ..errors import ContractError, InputError
from .contract import ENCODER_INPUTS, FLOW_INPUTS, HEAD_INPUTS, UPDATE_INPUTS, state_reset_due
from .flow_dis import DisFlow
from .folder import load_manifest
from .manifest import Manifest

PROVIDERS = ("auto", "cpu", "cuda")
_ORT_PROVIDERS = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider"}


def resolve_providers(provider: str) -> list[str]:
    """onnxruntime provider list for ``auto|cpu|cuda``; ``auto`` takes CUDA where this build has it."""
    if provider not in PROVIDERS:
        raise InputError(f"unknown provider {provider!r}; expected one of {', '.join(PROVIDERS)}")
    available = ort.get_available_providers()
    if provider == "auto":
        provider = "cuda" if _ORT_PROVIDERS["cuda"] in available else "cpu"
    if _ORT_PROVIDERS[provider] not in available:
        raise InputError(
            f"provider {provider} is not available in this onnxruntime build (it has {', '.join(available)}); "
            "install onnxruntime-gpu for cuda"
        )
    # CPU stays as the fallback for any node the CUDA provider does not implement.
    return [_ORT_PROVIDERS[provider]] + ([] if provider == "cpu" else [_ORT_PROVIDERS["cpu"]])


# One frame pair is too little work to spread over many cores: onnxruntime's per-node
# synchronisation outgrows the gain past a handful of threads, and the rest of the machine (decode,
# writers, other programs) needs cores too.
MAX_DEFAULT_THREADS = 8


def physical_cores(cpus: set[int] | None = None, *, sysfs: Path = Path("/sys/devices/system/cpu")) -> int:
    """Physical cores among the CPUs this process may run on (SMT siblings counted once)."""
    cpus = os.sched_getaffinity(0) if cpus is None else cpus
    cores = set()
    for cpu in cpus:
        topology = sysfs / f"cpu{cpu}" / "topology"
        try:
            package = (topology / "physical_package_id").read_text().strip()
            core = (topology / "core_id").read_text().strip()
        except OSError:
            return len(cpus)  # no topology (containers, other kernels): every CPU its own core
        cores.add((package, core))
    return max(1, len(cores))


# vo-run --precision: which head graph runs, where a model ships it in more than one precision.
HEAD_PRECISIONS = ("auto", "fp32", "int8")
# x86 features under which onnxruntime's int8 convolutions (u8 x s8) beat float32: VNNI and AMX do
# the 8-bit dot products in one instruction; plain AVX2 widens them in two (vpmaddubsw, vpmaddwd),
# and still measured about 1.9x faster than float32 on the shipped head (bench/realtime.py on an
# AVX2-only EPYC). Elsewhere (no AVX2, other architectures) int8 is unmeasured: fp32 stays.
INT8_CPU_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni", "avx2")


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The first processor's feature flags (Linux); empty where the file or its flags line is missing."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "flags":
                    return frozenset(value.split())
    except OSError:
        pass
    return frozenset()


def choose_precision(
    requested: str, available: tuple[str, ...], *, provider: str, flags: frozenset[str]
) -> tuple[str, str]:
    """The head precision to run -> (precision, why), from ``available`` (the main graph's first).

    ``auto`` decides by the CPU's features, not by timing a probe: the choice, and so the
    trajectory, is the same on every run on one machine, however busy it is.
    """
    if requested not in HEAD_PRECISIONS:
        raise InputError(f"precision must be one of {', '.join(HEAD_PRECISIONS)}, got {requested!r}")
    if requested != "auto":
        if requested not in available:
            raise InputError(f"this model has its head in {' and '.join(available)} only, not {requested}")
        return requested, "as asked"
    if len(available) == 1:
        return available[0], "the model's only head"
    fallback = "fp32" if "fp32" in available else available[0]
    if "int8" not in available:
        return fallback, "auto"
    if provider != "CPUExecutionProvider":
        return fallback, f"auto: {provider} runs the float32 graph"
    flag = next((f for f in INT8_CPU_FLAGS if f in flags), None)
    if flag is None:
        return fallback, "auto: this CPU has no int8 dot-product kernels (AVX2, VNNI or AMX)"
    return "int8", f"auto: this CPU has {flag}"


def default_threads() -> int:
    """vo-run's onnxruntime intra-op threads: the physical cores it may use, at most MAX_DEFAULT_THREADS."""
    return min(physical_cores(), MAX_DEFAULT_THREADS)


class NonFiniteOutput(ContractError):
    """The head returned NaN or infinity; the state was reset and the step must be held."""


@dataclass
class HeadState:
    """The head's LSTM state in one stream and the steps it has taken since its last reset."""

    h: np.ndarray  # (layers, 1, hidden) float32
    c: np.ndarray
    steps_since_reset: int = 0

    def clear(self) -> None:
        """Zero the state, as at the start of a stream and at each periodic reset."""
        self.h.fill(0.0)
        self.c.fill(0.0)
        self.steps_since_reset = 0


class GraphSession:
    """One onnxruntime session whose input and output names and shapes match the contract."""

    def __init__(
        self,
        *,
        path: str | Path,
        expected_inputs: dict[str, list[int]],
        expected_outputs: dict[str, list[int]],
        provider: str = "auto",
        threads: int | None = None,
    ) -> None:
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
        # Worker threads sleep as soon as a node's work is done instead of spinning for the next:
        # on a shared machine a spinning thread holds the core the thread it waits for needs
        # (bench/threads.py: the raft_small flow graph 1.3x faster on a busy 2-core machine).
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(str(path), options, providers=resolve_providers(provider))
        except InputError:
            raise
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph/NoSuchFile types
            raise ContractError(f"{path}: onnxruntime cannot load the graph ({exc})") from None
        self.path = Path(path)
        self._check("inputs", self.session.get_inputs(), expected_inputs)
        self._check("outputs", self.session.get_outputs(), expected_outputs)
        self.output_names = list(expected_outputs)

    def _check(self, kind: str, actual, expected: dict[str, list[int]]) -> None:
        got = {a.name: list(a.shape) for a in actual}
        if got != expected:
            raise ContractError(f"{self.path.name}: expected {kind} {expected}, got {got}")

    @property
    def providers(self) -> list[str]:
        return self.session.get_providers()

    def run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.session.run(self.output_names, feeds)


class VisualOdometer:
    """Preprocessed frames -> flow and head motions ``[yaw, pitch, roll, tx, ty, tz]`` (T_prev_curr).

    ``flow_input``, ``flow`` and ``head_step`` with a caller's :class:`HeadState` keep nothing of a
    stream; ``prime`` and ``step`` roll one sequence through the odometer's own previous frame and
    state (``state``).
    """

    def __init__(
        self,
        *,
        model_dir: str | Path,
        provider: str = "auto",
        threads: int | None = None,
        precision: str = "auto",
    ) -> None:
        self.model_dir = Path(model_dir)
        self.manifest: Manifest = load_manifest(self.model_dir)
        config = self.manifest.model
        self.width, self.height = config.width, config.height
        self.flow_session: GraphSession | None = None
        self.encoder_session: GraphSession | None = None
        self.update_session: GraphSession | None = None
        self.dis: DisFlow | None = None
        if self.manifest.split_flow:
            self.encoder_session = self._session("encoder", provider, threads)
            self.update_session = self._session("update", provider, threads)
        elif self.manifest.has_flow_graph:
            self.flow_session = self._session("flow", provider, threads)
        else:
            self.dis = DisFlow(preset=config.flow.dis_preset)
        # The head's precision (HEAD_PRECISIONS) and why, for the run's header line.
        self.head_precision, self.precision_reason = choose_precision(
            precision,
            self.manifest.precisions_of("head"),
            provider=resolve_providers(provider)[0],
            flags=cpu_flags(),
        )
        self.head_session = self._session("head", provider, threads, precision=self.head_precision)
        self.reset_period = self.manifest.state_reset_period
        self._state_shape = (config.num_layers, 1, config.hidden_size)
        # Seconds the last step() spent on flow and on the head, for per-stage latency reports.
        self.last_step_s = {"flow": 0.0, "head": 0.0}
        self.reset()

    def _session(
        self, role: str, provider: str, threads: int | None, *, precision: str | None = None
    ) -> GraphSession:
        entry = self.manifest.graph(role, precision)
        inputs, outputs = self.manifest.expected_io(role)
        return GraphSession(
            path=self.model_dir / entry.file,
            expected_inputs=inputs,
            expected_outputs=outputs,
            provider=provider,
            threads=threads,
        )

    @property
    def providers(self) -> list[str]:
        return self.head_session.providers

    def new_head_state(self) -> HeadState:
        """A zero LSTM state for a new stream."""
        return HeadState(np.zeros(self._state_shape, np.float32), np.zeros(self._state_shape, np.float32))

    @property
    def h(self) -> np.ndarray:
        return self.state.h

    @property
    def c(self) -> np.ndarray:
        return self.state.c

    @property
    def steps_since_reset(self) -> int:
        return self.state.steps_since_reset

    def reset(self) -> None:
        """Zero the odometer's own LSTM state and forget its previous frame (a new sequence)."""
        self.state = self.new_head_state()
        self._prev: np.ndarray | tuple[np.ndarray, ...] | None = None

    def prime(self, frame_chw: np.ndarray) -> None:
        """Take the first frame of a sequence (or a new previous frame after a skipped one)."""
        self._prev = self.flow_input(frame_chw)

    def flow_input(self, frame_chw: np.ndarray):
        """What a preprocessed (3, H, W) frame contributes to both of its pairs, computed once."""
        # DIS's gray image, or the split RAFT's (features, context); the whole-RAFT graph takes the
        # frame itself.
        if self.dis is not None:
            return self.dis.gray(frame_chw)
        if self.encoder_session is not None:
            return tuple(self.encoder_session.run(dict(zip(ENCODER_INPUTS, (frame_chw[None],)))))
        return frame_chw[None]  # (1, 3, H, W)

    def flow(self, prev, curr) -> np.ndarray:
        """Flow between two flow inputs (from :meth:`flow_input`) -> (1, 2, H, W) float32."""
        if self.dis is not None:
            return self.dis.flow_gray(prev, curr)[None]
        if self.update_session is not None:
            (features1, context1), (features2, _) = prev, curr
            return self.update_session.run(dict(zip(UPDATE_INPUTS, (features1, features2, context1))))[0]
        return self.flow_session.run(dict(zip(FLOW_INPUTS, (prev, curr))))[0]

    def head_step(self, flow: np.ndarray, state: HeadState | None = None) -> np.ndarray:
        """One head step on ``state`` (None: the odometer's own), reset with the trained period -> (6,) motion."""
        state = self.state if state is None else state
        if state_reset_due(steps_since_reset=state.steps_since_reset, period=self.reset_period):
            state.clear()
        angles, translations, h, c = self.head_session.run(dict(zip(HEAD_INPUTS, (flow, state.h, state.c))))
        motion = np.concatenate([angles[0], translations[0]]).astype(np.float64)
        if not np.all(np.isfinite(motion)) or not (np.all(np.isfinite(h)) and np.all(np.isfinite(c))):
            # A non-finite output must never reach a trajectory: drop the poisoned state and report it.
            steps = state.steps_since_reset
            state.clear()
            raise NonFiniteOutput(
                f"head produced a non-finite output after {steps} steps since the last reset"
            )
        state.h, state.c = h, c
        state.steps_since_reset += 1
        return motion

    def step(self, frame_chw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Next preprocessed (3, H, W) frame -> ((6,) motion from the previous frame, (1, 2, H, W) flow)."""
        if self._prev is None:
            raise InputError("VisualOdometer.step needs a previous frame: call prime() with the first frame")
        start = time.perf_counter()
        curr = self.flow_input(frame_chw)
        flow = self.flow(self._prev, curr)
        self._prev = curr
        flow_done = time.perf_counter()
        self.last_step_s["flow"] = flow_done - start
        try:
            return self.head_step(flow), flow
        finally:
            self.last_step_s["head"] = time.perf_counter() - flow_done
