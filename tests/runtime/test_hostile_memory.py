"""Hostile streams against memory: 10,000 frames, plain or odd, stay within 1.5x a short plain run's.

Each run is a subprocess under ``RLIMIT_DATA``, so a regression that holds frames fails at the limit
instead of swapping the machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)
if not Path("/proc/self/status").exists():
    pytest.skip("reads the data size from Linux's /proc/self/status", allow_module_level=True)

FRAMES = 10_000
# The child: track(FOLDER) to its end under a data limit, then its peak RSS, its data size at the end
# (Linux keeps no peak of it) and its rows by motion, as JSON. --motion deepvo: the head alone keeps
# 10,000 frames to seconds.
CHILD = """
import json, resource, sys
limit = int(sys.argv[3])
if limit:
    resource.setrlimit(resource.RLIMIT_DATA, (limit, limit))
import numpy as np
from deepvo.runtime.stream.track import track, track_frames

def odd_arrays(count):
    # float32/float64 in [0, 1], uint16, gray, sizes 16x128..200x400; every 7th frame all NaN.
    rng = np.random.default_rng(0)
    sizes = [(48, 144), (200, 400), (16, 128), (120, 90), (62, 496)]
    for k in range(count):
        h, w = sizes[k % len(sizes)]
        image = rng.random((h, w, 3), dtype=np.float32)
        if k % 7 == 6:
            image[:] = np.nan
        yield [image, image.astype(np.float64), (image * 65535).astype(np.uint16), image[:, :, 0]][k % 4]

if sys.argv[1].startswith("arrays:"):
    poses = track_frames(odd_arrays(int(sys.argv[1][7:])), model=sys.argv[2], motion="deepvo")
else:
    poses = track(sys.argv[1], model=sys.argv[2], motion="deepvo", on_warning=lambda message: None)
motions = {}
with poses:
    for record in poses:
        motions[record.motion] = motions.get(record.motion, 0) + 1
peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
data_kib = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmData:"))
print(json.dumps({"rss_kib": peak_kib, "data_kib": data_kib, "motions": motions}))
"""


def _run(folder: Path | str, model: Path, limit_bytes: int = 0) -> dict:
    # glibc reserves a malloc arena per busy thread: two keep the data size comparable between runs.
    env = {**os.environ, "MALLOC_ARENA_MAX": "2", "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-c", CHILD, str(folder), str(model), str(limit_bytes)],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-2000:]  # a MemoryError at the limit fails here
    return json.loads(result.stdout.strip().splitlines()[-1])


def _linked_folder(folder: Path, files: list[Path], count: int) -> Path:
    """COUNT frames cycling through FILES, as hard links (10,000 frames on disk for a few distinct ones)."""
    folder.mkdir()
    for k in range(count):
        source = files[k % len(files)]
        os.link(source, folder / f"{k:06d}{source.suffix}")
    return folder


def _odd_files(store: Path, make_frames) -> list[Path]:
    """One file of each odd kind: sizes across the accepted range, 16-bit gray, BGRA, and four unusable ones."""
    texture = make_frames(1, height=200, width=500)[0]
    files = {}
    for height, width in ((48, 144), (200, 400), (16, 128), (120, 90), (62, 496), (17, 31)):
        files[f"size{height}x{width}.png"] = cv2.resize(texture, (width, height))
    files["gray16.png"] = cv2.cvtColor(files["size48x144.png"], cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257
    files["bgra.png"] = cv2.cvtColor(files["size120x90.png"], cv2.COLOR_BGR2BGRA)
    files["tiny8x8.png"] = texture[:8, :8]  # skipped: under 16 px a side
    files["wide16x200.png"] = texture[:16, :200]  # skipped: past 8:1
    nan = np.full((48, 144), np.nan, np.float32)
    files["nan.tiff"] = nan  # skipped: not finite
    paths = []
    for name, image in files.items():
        assert cv2.imwrite(str(store / name), image), name
        paths.append(store / name)
    (store / "broken.png").write_bytes(b"\x89PNG not really")  # skipped: undecodable
    return [*paths, store / "broken.png"]


@pytest.mark.slow  # three runs of 500 and 10,000 frames: 20-50 s on two loaded cores
def test_ten_thousand_odd_frames_stay_within_one_and_a_half_times_a_plain_runs_memory(
    tmp_path, tiny_model, make_frames
):
    # Input: track(FOLDER) on 500 plain 48x144 frames, then on 10,000 of them, then on 10,000 frames
    # cycling through 12 odd files (six sizes from 16x128 to 200x400, 16-bit gray, BGRA; tiny, 16:1,
    # NaN and undecodable ones, each a skipped row). Expected: both long runs end under RLIMIT_DATA at
    # 1.5x the short run's data size, with 10,000 rows; the plain long run's peak RSS is under 1.5x the
    # short run's (memory does not grow with the stream), and the odd run's under 1.5x the plain one's.
    store = tmp_path / "store"
    store.mkdir()
    plain = []
    for k, frame in enumerate(make_frames(8, height=48, width=144)):
        plain.append(store / f"plain{k}.png")
        cv2.imwrite(str(plain[-1]), frame)
    odd = _odd_files(store, make_frames)
    short = _run(_linked_folder(tmp_path / "short", plain, 500), tiny_model)
    limit = int(1.5 * short["data_kib"] * 1024)
    normal = _run(_linked_folder(tmp_path / "plain", plain, FRAMES), tiny_model, limit)
    hostile = _run(_linked_folder(tmp_path / "odd", odd, FRAMES), tiny_model, limit)
    print(
        f"peak RSS {hostile['rss_kib']} KiB odd, {normal['rss_kib']} KiB plain, {short['rss_kib']} KiB short"
    )
    assert sum(normal["motions"].values()) == sum(hostile["motions"].values()) == FRAMES
    unusable = {"tiny8x8.png", "wide16x200.png", "nan.tiff", "broken.png"}
    assert hostile["motions"]["skipped"] == sum(odd[k % len(odd)].name in unusable for k in range(FRAMES))
    assert normal["rss_kib"] < 1.5 * short["rss_kib"], (normal, short)
    assert hostile["rss_kib"] < 1.5 * normal["rss_kib"], (hostile, normal)


@pytest.mark.slow  # two runs of 500 and 10,000 frames: 10-30 s on two loaded cores
def test_ten_thousand_odd_arrays_through_track_frames_stay_within_one_and_a_half_times_a_short_run(
    tiny_model,
):
    # Input: track_frames on a generator of 500, then 10,000 odd arrays (float32, float64, uint16 and
    # gray; sizes 16x128..200x400; every 7th all NaN, a skipped row unless cast to uint16). Expected: the long run ends under
    # RLIMIT_DATA at 1.5x the short run's data size with 10,000 rows, and its peak RSS is under 1.5x.
    short = _run("arrays:500", tiny_model)
    long = _run(f"arrays:{FRAMES}", tiny_model, int(1.5 * short["data_kib"] * 1024))
    print(f"peak RSS {long['rss_kib']} KiB long, {short['rss_kib']} KiB short")
    assert sum(long["motions"].values()) == FRAMES
    # The NaN frames but the uint16 ones (a cast NaN is a number there).
    assert long["motions"]["skipped"] == sum(k % 7 == 6 and k % 4 != 2 for k in range(FRAMES))
    assert long["rss_kib"] < 1.5 * short["rss_kib"], (long, short)
