"""Tiny valid model folders built with the onnx helper API (no torch), for runtime tests.

The head computes something known in closed form, so trajectories can be checked exactly:

* ``angles = motion[:3]`` and ``translations = motion[3:] + state_gain * steps * [0, 1, 0]``, where
  ``steps`` is the number of head steps since the last state reset (``h_out = h + 1``, so
  ``max(h)`` counts them): with ``state_gain`` set, resets show in the trajectory;
* ``nan_at=k`` makes the step taken with ``k`` steps since the reset non-finite;
* ``flow_gain`` adds ``flow_gain * mean(flow)`` to ``tx``, so the flow input matters.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from deepvo.runtime.model.config import FlowConfig, ModelConfig
from deepvo.runtime.model.contract import HEAD_GRAPH_FILE, graph_metadata, head_io_shapes

CONSTANT_MOTION = (0.01, 0.0, 0.0, 0.0, 0.0, 1.0)  # yaw 0.01 rad and 1 m forward per frame
TINY_CONFIG = ModelConfig(
    width=192, height=64, flow=FlowConfig(backend="dis", dis_preset="ultrafast"), hidden_size=4, num_layers=2
)


def head_model(config: ModelConfig, *, motion, state_gain: float, nan_at: int | None, flow_gain: float):
    from onnx import TensorProto, helper

    inputs, outputs = head_io_shapes(config)

    def const(name: str, values, shape):
        return helper.make_tensor(name, TensorProto.FLOAT, shape, list(values))

    nodes = [
        helper.make_node("Add", ["h", "one"], ["h_out"]),
        helper.make_node("Identity", ["c"], ["c_out"]),
        helper.make_node("ReduceMax", ["h"], ["steps"], keepdims=0),
        helper.make_node("Mul", ["steps", "state_gain"], ["state_term"]),  # (1, 3)
        helper.make_node("ReduceMean", ["flow"], ["flow_mean"], keepdims=0),
        helper.make_node("Mul", ["flow_mean", "flow_gain"], ["flow_term"]),  # (1, 3)
        helper.make_node("Add", ["base_t", "state_term"], ["t1"]),
        helper.make_node("Add", ["t1", "flow_term"], ["t2"]),
        helper.make_node("Identity", ["base_angles"], ["angles"]),
    ]
    initializers = [
        const("one", [1.0], []),
        const("base_angles", motion[:3], [1, 3]),
        const("base_t", motion[3:], [1, 3]),
        const("state_gain", [0.0, state_gain, 0.0], [1, 3]),
        const("flow_gain", [flow_gain, 0.0, 0.0], [1, 3]),
    ]
    if nan_at is None:
        nodes.append(helper.make_node("Identity", ["t2"], ["translations"]))
    else:
        # 0 * log(nan_at - 0.5 - steps) is 0 until steps reaches nan_at, then NaN.
        nodes += [
            helper.make_node("Sub", ["nan_threshold", "steps"], ["margin"]),
            helper.make_node("Log", ["margin"], ["log_margin"]),
            helper.make_node("Mul", ["log_margin", "zero"], ["nan_term"]),
            helper.make_node("Add", ["t2", "nan_term"], ["translations"]),
        ]
        initializers += [const("nan_threshold", [nan_at - 0.5], []), const("zero", [0.0], [])]
    graph = helper.make_graph(
        nodes,
        "head",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs.items()],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in outputs.items()],
        initializers,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


@pytest.fixture(scope="session")
def make_model(tmp_path_factory, model_folder_writer) -> Callable[..., Path]:
    """``make_model(**options)`` -> a fresh DIS-backed model folder (manifest + head.onnx).

    Options: ``config``, ``motion``, ``state_reset_period``, ``state_gain``, ``nan_at``, ``flow_gain``
    and ``camera``, as described at the top of this file.
    """
    onnx = pytest.importorskip(
        "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
    )

    def make(
        *,
        config: ModelConfig = TINY_CONFIG,
        motion=CONSTANT_MOTION,
        state_reset_period: int = 0,
        state_gain: float = 0.0,
        nan_at: int | None = None,
        flow_gain: float = 0.0,
        camera: int = 0,
    ) -> Path:
        model = head_model(config, motion=motion, state_gain=state_gain, nan_at=nan_at, flow_gain=flow_gain)
        onnx.helper.set_model_props(model, graph_metadata("head", config, state_reset_period))
        onnx.checker.check_model(model)
        folder = tmp_path_factory.mktemp("model")
        model_folder_writer(
            folder,
            config=config,
            files={"head": {HEAD_GRAPH_FILE: model.SerializeToString()}},
            camera=camera,
            state_reset_period=state_reset_period,
        )
        return folder

    return make


@pytest.fixture(scope="session")
def tiny_model(make_model) -> Path:
    """A 64x192 DIS model moving 1 m forward and yawing 0.01 rad per frame."""
    return make_model()


def textured_frames(
    count: int, *, height: int = 96, width: int = 160, shift_px: int = 2, seed: int = 0
) -> list:
    """``count`` BGR uint8 frames of one smooth random texture panning right by ``shift_px`` per frame."""
    import cv2

    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(
        rng.integers(0, 256, (height, width + shift_px * count, 3), dtype=np.uint8), (5, 5), 0
    )
    return [np.ascontiguousarray(texture[:, k * shift_px : k * shift_px + width]) for k in range(count)]


@pytest.fixture(scope="session")
def make_frames() -> Callable[..., list]:
    """``make_frames(count, ...)`` -> textured BGR frames (see :func:`textured_frames`)."""
    return textured_frames


@pytest.fixture(scope="session")
def long_folder(tmp_path_factory, make_frames) -> Path:
    """2000 tiny frames: a run on them is still going when a test acts on it (kill, signal, second run)."""
    folder = tmp_path_factory.mktemp("long") / "frames"
    folder.mkdir()
    frames = make_frames(8, height=24, width=40)
    for k in range(2000):
        cv2.imwrite(str(folder / f"{k:06d}.png"), frames[k % 8])
    return folder


@pytest.fixture(scope="session")
def wait_for_rows():
    """``wait_for_rows(path, rows, process)``: block until a running vo-run has written more than ``rows`` lines.

    A run writes ``path`` as ``path.part`` until it ends, so that is the file watched.
    """

    def wait_for_rows(path: Path, rows: int, process: subprocess.Popen, timeout_s: float = 60.0) -> None:
        part = Path(f"{path}.part")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if part.exists() and part.read_text().count("\n") > rows:
                return
            assert process.poll() is None, process.communicate()
            time.sleep(0.05)
        process.kill()
        pytest.fail(f"{path} did not reach {rows} rows in {timeout_s} s")

    return wait_for_rows


@pytest.fixture(scope="session")
def vo_run() -> Callable:
    """``vo_run(*args)`` -> vo-run's CliRunner result, in this process."""
    from typer.testing import CliRunner

    from deepvo.runtime.cli.run import app

    return lambda *args: CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="session")
def vo_eval() -> Callable:
    """``vo_eval(*args)`` -> vo-eval's CliRunner result, in this process."""
    from typer.testing import CliRunner

    from deepvo.runtime.cli.eval import app

    return lambda *args: CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="session")
def vo_run_process() -> Callable[..., subprocess.Popen]:
    """``vo_run_process(*args, **popen_options)`` -> vo-run started in a subprocess (text pipes)."""
    import sys

    def vo_run_process(*args, **options) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-c", "from deepvo.runtime.cli.run import main; main()", *map(str, args)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            **options,
        )

    return vo_run_process


def _write_frames(folder: Path, frames: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"{k:06d}.png"), frame)
    return folder


@pytest.fixture(scope="session")
def write_frames() -> Callable[[Path, list], Path]:
    """``write_frames(folder, frames)`` -> the folder, holding the frames as 000000.png, 000001.png ..."""
    return _write_frames


@pytest.fixture()
def work(tmp_path, tiny_model, make_frames, video_writer) -> Path:
    """A scratch folder holding a copy of the tiny model (model/), a 6-frame video (in.avi) and frames/."""
    import shutil

    model = tmp_path / "model"
    shutil.copytree(tiny_model, model)
    frames = make_frames(6)
    video_writer(tmp_path / "in.avi", frames, fourcc="MJPG")
    _write_frames(tmp_path / "frames", frames)
    return tmp_path
