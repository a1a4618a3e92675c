"""What every test folder shares: the real data, the one torch blocker, model-folder and video writers,
and the checks of a refused command (one error line, nothing else changed).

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


def _missing_data(message: str) -> None:
    if os.environ.get(REQUIRE_DATA_ENV) == "1":
        pytest.fail(f"{message}, and {REQUIRE_DATA_ENV}=1 requires it")
    pytest.skip(message)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real test data beside the checkout (`../shared/data`): skips where a clone has none, fails in CI."""
    if not SHARED_DATA.is_dir():
        _missing_data(f"real test data not present at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def shared_file(shared_data) -> Callable[[str], Path]:
    """``shared_file("video/x.mp4")`` -> that file of the real data; skips where it is missing, fails in CI."""

    def find(relative: str) -> Path:
        path = shared_data / relative
        if not path.is_file():
            _missing_data(f"{path} is not in the real test data")
        return path

    return find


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


# ------------------------------------------------------- a refused command: its one error line, nothing else changed


def _snapshot(root: Path) -> dict[str, tuple[int, str]]:
    """Every file under ``root``: (size, sha256), keyed by relative path (links by their target text)."""
    files = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            files[rel] = (0, "link:" + os.readlink(path))
        elif path.is_file():
            files[rel] = (path.stat().st_size, hashlib.sha256(path.read_bytes()).hexdigest())
        elif path.is_dir():
            files[rel + "/"] = (0, "dir")
    return files


@pytest.fixture(scope="session")
def snapshot() -> Callable[[Path], dict]:
    """``snapshot(root)`` -> every file under ``root`` as (size, sha256), to compare with a later one."""
    return _snapshot


@pytest.fixture(scope="session")
def assert_only_changed() -> Callable[..., None]:
    """``assert_only_changed(before, root, allowed)``: nothing under ``root`` changed but ``allowed``."""

    def assert_only_changed(before: dict, root: Path, allowed: set[str] = frozenset()) -> None:
        after = _snapshot(root)
        changed = {k for k in before.keys() | after.keys() if before.get(k) != after.get(k)}
        assert changed <= set(allowed), f"unexpected changes: {sorted(changed - set(allowed))}"

    return assert_only_changed


@pytest.fixture(scope="session")
def assert_one_line_error() -> Callable[..., str]:
    """``assert_one_line_error(result, prog, *fragments)``: exit 1 and one ``prog: error:`` line holding them.

    ``result`` is a CliRunner result or (returncode, stderr).
    """

    def assert_one_line_error(result, prog: str, *fragments: str) -> str:
        code, stderr = (result.exit_code, result.stderr) if hasattr(result, "exit_code") else result
        assert code == 1, stderr
        assert "Traceback" not in stderr, stderr
        lines = stderr.strip().splitlines()
        assert len(lines) == 1, stderr
        assert lines[0].startswith(f"{prog}: error: "), stderr
        for fragment in fragments:
            assert fragment in lines[0], stderr
        return lines[0]

    return assert_one_line_error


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
def help_text() -> Callable[..., str]:
    """``help_text(app, columns=200)`` -> a typer app's ``--help``, its words joined by single spaces."""

    def text(app, columns: int = 200) -> str:
        from typer.testing import CliRunner

        result = CliRunner().invoke(app, ["--help"], env={"COLUMNS": str(columns)})
        assert result.exit_code == 0, result.output
        return " ".join(result.output.split())

    return text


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
