"""Calibration files: a KITTI ``calib.txt``, a plain 3x3 K, and OpenCV or ROS ``camera_info`` YAML.

:func:`read_calibration` is the one reader, for ``vo-run --calib``, a KITTI sequence's own file, the
exporter and the benches: each format becomes a :class:`Calibration` (K in the file's pixels, the
distortion in OpenCV's order k1, k2, p1, p2[, k3[, k4, k5, k6]], and the image size the file states,
if it does), returned as the :class:`~.intrinsics.IntrinsicsSpec` the pipeline resolves per frame
size. :func:`read_kitti_calib` gives a KITTI file's whole projection matrices, for the offsets
between its cameras.

YAML goes through ``cv2.FileStorage``, which reads both the ``!!opencv-matrix`` form that OpenCV
writes and the plain ``rows``/``cols``/``data`` maps and lists of ROS, so no YAML library is needed.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .intrinsics import DISTORTION_LENGTHS, IntrinsicsSpec

YAML_SUFFIXES = (".yaml", ".yml")
# The first key found wins: OpenCV / ROS camera_calibration_parsers names, then the CameraInfo message's.
K_KEYS = ("camera_matrix", "K", "k")
DISTORTION_KEYS = ("distortion_coefficients", "D", "d")
WIDTH_KEYS, HEIGHT_KEYS = ("image_width", "width"), ("image_height", "height")
# ROS distortion models and how many OpenCV coefficients each writes (an empty list means none).
DISTORTION_MODELS = {"plumb_bob": (4, 5), "rational_polynomial": (8,)}


@dataclass(frozen=True)
class Calibration:
    """What a calibration file says: a pinhole K, its distortion and the (width, height) it is for, if stated."""

    K: np.ndarray
    distortion: tuple[float, ...] = ()
    size: tuple[int, int] | None = None


def read_calibration(path: str | Path, *, camera: int) -> IntrinsicsSpec:
    """The spec a calibration file gives: its KITTI ``P<camera>`` line, its 3x3 K, or its OpenCV or ROS YAML.

    A file that states its image size is checked whole (principal point, distortion) against it now.
    """
    calibration = _read_file(path, camera=camera)
    K = calibration.K
    spec = IntrinsicsSpec(
        str(path),
        fx_fy_cx_cy=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
        distortion=calibration.distortion,
        size=calibration.size,
    )
    if calibration.size is not None:
        spec.resolve(width=calibration.size[0], height=calibration.size[1])
    return spec


def _read_file(path: str | Path, *, camera: int) -> Calibration:
    """Read any supported calibration file; ``camera`` picks a KITTI file's ``P<camera>`` line."""
    path = Path(path)
    text = _read_text(path)
    if _is_yaml(path, text):
        calibration = _read_yaml(path, text)
    else:
        lines = [
            line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")
        ]
        if lines and all(":" in line for line in lines):
            rows = read_kitti_calib(path)
            key = f"P{camera}"
            if key not in rows:
                raise InputError(
                    f"{path}: no {key} line for camera {camera} (the model's camera); it has {', '.join(sorted(rows))}"
                )
            calibration = Calibration(rows[key][:, :3])
        else:
            numbers = _numbers(" ".join(lines), path, 9, " (a 3x3 K, or a KITTI calib.txt)")
            calibration = Calibration(np.array(numbers).reshape(3, 3))
    _check_K(calibration.K, path)
    return calibration


def read_kitti_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI ``calib.txt`` into {name: (3, 4)} matrices (keys like 'P0'...'P3', 'Tr')."""
    path = Path(path)
    calib = {}
    for line_no, line in enumerate(_read_text(path).splitlines(), start=1):
        if not line.strip() or line.strip().startswith("#"):
            continue
        name, _, values = line.partition(":")
        name = name.strip()
        calib[name] = np.array(_numbers(values, f"{path}:{line_no}", 12, f" for {name}")).reshape(3, 4)
    return calib


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: missing calibration file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the calibration file ({exc})") from None


def _is_yaml(path: Path, text: str) -> bool:
    return (
        path.suffix.lower() in YAML_SUFFIXES
        or text.lstrip().startswith("%YAML")
        or re.search(rf"^({'|'.join(K_KEYS)})\s*:", text, re.MULTILINE) is not None
    )


def _numbers(text: str, where: Path | str, count: int, what: str) -> list[float]:
    """``count`` finite numbers from whitespace- or comma-separated text; ``what`` says what they are."""
    try:
        numbers = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise InputError(
            f"{where}: unparsable calibration: expected {count} numbers{what}, got {text.strip()[:60]!r}"
        ) from None
    if len(numbers) != count:
        raise InputError(
            f"{where}: unparsable calibration: expected {count} numbers{what}, got {len(numbers)}"
        )
    if not all(math.isfinite(v) for v in numbers):
        raise InputError(f"{where}: expected {count} finite numbers{what}, got {numbers}")
    return numbers


def _check_K(K: np.ndarray, path: Path) -> None:
    if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise InputError(f"{path}: expected a pinhole K [[fx 0 cx] [0 fy cy] [0 0 1]], got {K.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(
            f"{path}: K has fx={K[0, 0]:g}, fy={K[1, 1]:g}; expected positive focal lengths (a zero one makes K singular)"
        )


def _read_yaml(path: Path, text: str) -> Calibration:
    """An OpenCV FileStorage or ROS ``camera_info`` YAML: K, distortion (with its model) and image size."""
    storage = _open_yaml(path, text)  # its nodes read from its memory: keep it alive until done
    root = storage.root()
    k_key, K = _yaml_matrix(root, K_KEYS, path)
    if K is None:
        raise InputError(f"{path}: no camera matrix; expected one of the keys {', '.join(K_KEYS)}")
    if len(K) != 9:
        raise InputError(f"{path}: expected 9 numbers in {k_key}, got {len(K)}")
    d_key, distortion = _yaml_matrix(root, DISTORTION_KEYS, path)
    model_node = root.getNode("distortion_model")
    if not model_node.empty():
        model = model_node.string()
        if model not in DISTORTION_MODELS:
            raise InputError(
                f"{path}: unknown distortion_model {model!r}; expected one of {', '.join(DISTORTION_MODELS)}"
            )
        if distortion is None:
            raise InputError(
                f"{path}: distortion_model {model} but no coefficients ({', '.join(DISTORTION_KEYS)})"
            )
        lengths = DISTORTION_MODELS[model]
    else:
        model, lengths = "OpenCV's", DISTORTION_LENGTHS
    distortion = distortion or []
    if distortion and len(distortion) not in lengths:
        raise InputError(
            f"{path}: expected {' or '.join(map(str, lengths))} {model} coefficients in {d_key}, got {len(distortion)}"
        )
    for key, values in ((k_key, K), (d_key, distortion)):
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"{path}: {key} holds non-finite values {values}; expected finite numbers")
    width, height = _yaml_int(root, WIDTH_KEYS, path), _yaml_int(root, HEIGHT_KEYS, path)
    if (width is None) != (height is None):
        raise InputError(f"{path}: states only one of the image width and height; expected both or neither")
    size = None if width is None else (width, height)
    storage.release()
    return Calibration(np.array(K).reshape(3, 3), tuple(distortion), size)


def _open_yaml(path: Path, text: str) -> cv2.FileStorage:
    # cv2's parser takes one document: cut at a second one's marker (``rostopic echo`` ends with ``---``).
    lines, started = [], False
    for line in text.splitlines():
        if started and line.strip() in ("---", "..."):
            break
        lines.append(line)
        started = started or (bool(line.strip()) and not line.lstrip().startswith(("%", "#", "---")))
    try:
        storage = cv2.FileStorage("\n".join(lines) + "\n", cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        if not (storage.isOpened() and storage.root().isMap()):
            raise InputError(f"{path}: expected a YAML mapping of calibration keys, got an empty document")
        return storage
    except (cv2.error, SystemError) as exc:  # cv2's binding raises SystemError over a parse error
        detail = str(exc.__cause__ or exc).strip().splitlines()[-1]
        located = re.search(r"\((\d+)\): (.*)'$", detail)  # cv2 ends with "in function '<name>(LINE): WHAT'"
        detail = f"line {located[1]}: {located[2]}" if located else detail.split(" error: ", 1)[-1]
        raise InputError(f"{path}: unparsable YAML calibration ({detail})") from None


def _yaml_matrix(root: cv2.FileNode, keys: tuple[str, ...], path: Path) -> tuple[str, list[float] | None]:
    """The numbers of the first key present: a list, or a rows/cols/data map (``!!opencv-matrix`` or ROS)."""
    for key in keys:
        node = root.getNode(key)
        if node.empty():
            continue
        data = node.getNode("data") if node.isMap() else node
        if not data.isSeq():
            raise InputError(f"{path}: {key} is not a list of numbers or a rows/cols/data matrix")
        items = [data.at(i) for i in range(data.size())]
        if not all(item.isReal() or item.isInt() for item in items):
            raise InputError(f"{path}: {key} holds non-numeric values; expected numbers")
        values = [item.real() for item in items]
        if node.isMap():
            rows, cols = node.getNode("rows"), node.getNode("cols")
            if not (rows.isInt() and cols.isInt()) or rows.real() * cols.real() != len(values):
                raise InputError(
                    f"{path}: {key} says rows {rows.real():g} x cols {cols.real():g} but holds {len(values)} "
                    "numbers; expected a complete matrix (is the file truncated?)"
                )
        return key, values
    return keys[0], None


def _yaml_int(root: cv2.FileNode, keys: tuple[str, ...], path: Path) -> int | None:
    for key in keys:
        node = root.getNode(key)
        if not node.empty():
            if not node.isInt():
                raise InputError(
                    f"{path}: {key} must be a whole number of pixels, got {node.string() or node.real()}"
                )
            return int(node.real())
    return None
