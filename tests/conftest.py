"""What every test folder shares: the real data, the one torch blocker, model-folder and video writers.

Helpers are handed out as fixtures (``--import-mode=importlib`` makes conftest unimportable).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
# CI sets this (.ci/run): there the real data is always present, so a test needing it must fail, not skip.
REQUIRE_DATA_ENV = "DEEPVO_REQUIRE_DATA"

# The one torch blocker. `make test` runs tests/runtime a second time with DEEPVO_BLOCK_TORCH=1, in
# this process: the runtime's tests must pass on an install without the train extra. The `torch_free`
# fixture puts the same code in front of a subprocess, where every attempt also fails the run (exit 3).
TORCH_BLOCKER = """
import atexit, os, sys


class BlockTorch:
    '''Make torch unimportable, as on a base (runtime-only) install, and remember each attempt.'''

    attempts = []

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "torchvision"):
            BlockTorch.attempts.append(name)
            raise ModuleNotFoundError(f"No module named {name!r} (torch is not installed here)")
        return None


sys.meta_path.insert(0, BlockTorch())
"""
_REPORT_ATTEMPTS = """
@atexit.register
def _report_torch_attempts():
    if BlockTorch.attempts:
        print("TORCH IMPORTED:", BlockTorch.attempts, file=sys.stderr, flush=True)
        os._exit(3)
"""
VO_RUN_MAIN = "from deepvo.runtime.cli.run import main\nmain()\n"

if os.environ.get("DEEPVO_BLOCK_TORCH") == "1":
    exec(TORCH_BLOCKER)

# vo-eval's JSON report: the keys a consumer may rely on.
EVAL_JSON_KEYS = frozenset(
    {
        "reasons",
        "t_rel_pct",
        "r_rel_deg_per_100m",
        "segments",
        "per_length",
        "ate_rmse_m",
        "rpe_trans_m",
        "rpe_rot_deg",
        "align",
        "scale",
        "frames",
        "gt_length_m",
    }
)


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "slow: takes more than a few seconds; `make test-fast` leaves it out")


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real test data beside the checkout (`../shared/data`): skips where a clone has none, fails in CI."""
    if not SHARED_DATA.is_dir():
        message = f"real test data not present at {SHARED_DATA}"
        if os.environ.get(REQUIRE_DATA_ENV) == "1":
            pytest.fail(f"{message}, and {REQUIRE_DATA_ENV}=1 requires it")
        pytest.skip(message)
    return SHARED_DATA


@dataclass(frozen=True)
class TorchFree:
    """Python subprocesses in which torch cannot be imported (exit 3 if anything tried)."""

    def script(self, code: str = VO_RUN_MAIN) -> str:
        return TORCH_BLOCKER + _REPORT_ATTEMPTS + code

    def argv(self, *args, code: str = VO_RUN_MAIN) -> list[str]:
        return [sys.executable, "-c", self.script(code), *map(str, args)]

    def run(
        self, *args, env: dict[str, str] | None = None, timeout: float = 120, code: str = VO_RUN_MAIN
    ) -> subprocess.CompletedProcess:
        """``code`` (vo-run's main by default) with ``args``; DEEPVO_MODEL only where ``env`` sets it."""
        full_env = {k: v for k, v in os.environ.items() if k != "DEEPVO_MODEL"} | (env or {})
        argv = self.argv(*args, code=code)
        return subprocess.run(argv, capture_output=True, text=True, env=full_env, timeout=timeout)

    def start(self, *args) -> subprocess.Popen:
        """vo-run with ``args``, running in the background."""
        return subprocess.Popen(self.argv(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="session")
def torch_free() -> TorchFree:
    return TorchFree()


def write_video(path: Path, frames: list, *, fourcc: str = "mp4v", fps: float = 10.0) -> Path:
    """BGR uint8 frames -> a video file (``fourcc`` picks the codec: mp4v, MJPG, ...)."""
    import cv2

    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert writer.isOpened(), f"OpenCV cannot write {fourcc} to {path}"
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


@pytest.fixture(scope="session")
def video_writer() -> Callable[..., Path]:
    """``video_writer(path, frames, *, fourcc='mp4v', fps=10.0) -> path``."""
    return write_video


def write_model_folder(
    folder: Path,
    *,
    config,
    files: dict[str, dict[str, bytes]],
    camera: int = 0,
    state_reset_period: int = 0,
    **manifest_fields,
):
    """A model folder: each role's files (the graph file first) written and hashed, and its manifest.

    ``files`` maps a role ("head", "flow", "encoder", "update") to {file name: content}; the contents may be real ONNX
    graphs or stand-in bytes (load_manifest checks hashes, not graphs). Returns the Manifest.
    """
    from deepvo.runtime.model.contract import MANIFEST_FILE, io_shapes
    from deepvo.runtime.model.manifest import GraphEntry, Manifest

    folder.mkdir(parents=True, exist_ok=True)
    graphs = {}
    for role, contents in files.items():
        for name, content in contents.items():
            (folder / name).write_bytes(content)
        inputs, outputs = io_shapes(role, config)
        graphs[role] = GraphEntry(
            file=next(iter(contents)),
            sha256={name: hashlib.sha256(content).hexdigest() for name, content in contents.items()},
            inputs=inputs,
            outputs=outputs,
        )
    manifest = Manifest(
        model=config,
        camera=camera,
        state_reset_period=state_reset_period,
        graphs=graphs,
        opset=manifest_fields.pop("opset", 17),
        **manifest_fields,
    )
    (folder / MANIFEST_FILE).write_text(json.dumps(manifest.to_dict(), indent=2))
    return manifest


@pytest.fixture(scope="session")
def model_folder_writer() -> Callable:
    """``model_folder_writer(folder, *, config, files, camera=0, state_reset_period=0, **manifest)``."""
    return write_model_folder


@pytest.fixture(scope="session")
def eval_json_keys() -> frozenset[str]:
    return EVAL_JSON_KEYS


# A dashcam drive's defaults for tests: what a real one looks like (deepvo.runtime.synth.dashcam).
DASHCAM_TEST_DEFAULTS = {"frames": 60, "distortion": (-0.267, 0.103, -0.196)}


@pytest.fixture(scope="session")
def dashcam(tmp_path_factory) -> Callable:
    """``dashcam(*, video='h264', **config) -> DashcamDrive``: rendered once per session per arguments.

    ``config``: DashcamConfig's fields (frames, fps, width, height, hfov_deg, pitch_down_deg, roll_deg,
    camera_height_m, speed_mps, min_curve_radius_m, distortion, roadside, seed), over 60 frames with the
    Udacity dashcam's barrel distortion. ``video`` 'h264' (skips without ffmpeg), 'mp4v' or None. The
    drive's ``truth`` holds the true pitch, roll, height and speed; see its ``truth_json``.
    """
    from deepvo.runtime.synth.dashcam import DashcamConfig, render_dashcam

    drives: dict = {}

    def render(*, video: str | None = "h264", **config):
        if video == "h264" and shutil.which("ffmpeg") is None:
            pytest.skip("an H.264 dashcam video needs the ffmpeg binary (apt install ffmpeg)")
        fields = DASHCAM_TEST_DEFAULTS | config
        key = (video, tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in fields.items())))
        if key not in drives:
            out = tmp_path_factory.mktemp("dashcam")
            drives[key] = render_dashcam(out, config=DashcamConfig(**fields), video=video)
        return drives[key]

    return render


pytest_plugins = ["pytester"]
