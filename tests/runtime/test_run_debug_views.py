"""vo-run --debug-video and --flow-preview end to end, torch-free, on the dash video and on tiny frames."""

from __future__ import annotations

import cv2
import pytest

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)


def read_video(path) -> list:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while (grabbed := capture.read())[0]:
        frames.append(grabbed[1])
    capture.release()
    return frames


@pytest.mark.slow
def test_dash_video_gets_a_debug_video_of_every_frame_and_a_flow_grid(
    shared_data, tiny_model, torch_free, tmp_path
):
    video, grid = tmp_path / "d.mp4", tmp_path / "f.png"
    source = shared_data / "video" / "solidWhiteRight.mp4"
    ran = torch_free.run(
        source,
        "--model",
        tiny_model,
        "--out",
        tmp_path / "run",
        "--debug-video",
        video,
        "--flow-preview",
        grid,
    )
    assert ran.returncode == 0, ran.stderr
    assert f"{video}" in ran.stderr and f"{grid}" in ran.stderr  # the 'wrote' line names both
    frames = read_video(video)
    assert len(frames) == 221 and frames[0].shape == (540, 960, 3)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no partial file left
    image = cv2.imread(str(grid))
    assert image is not None and image.shape[1] == 960 and image.shape[0] > 5 * 270


def test_the_views_are_refused_before_any_work_and_cost_nothing_unasked(
    tiny_model, make_frames, torch_free, tmp_path
):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, frame in enumerate(make_frames(4)):
        cv2.imwrite(str(folder / f"{k:06d}.png"), frame)
    bad = torch_free.run(
        folder, "--model", tiny_model, "--out", tmp_path / "run", "--debug-video", tmp_path / "d.gif"
    )
    assert bad.returncode == 1 and bad.stderr.strip().startswith("vo-run: error: --debug-video")
    assert not (tmp_path / "run.csv").exists()
    same = torch_free.run(
        folder, "--model", tiny_model, "--out", tmp_path / "run", "--flow-preview", tmp_path / "run.csv"
    )
    assert same.returncode == 1 and "same file" in same.stderr
    plain = torch_free.run(folder, "--model", tiny_model, "--out", tmp_path / "run")
    assert plain.returncode == 0, plain.stderr
    assert sorted(p.suffix for p in tmp_path.iterdir() if p.is_file()) == [".csv", ".geojson", ".txt", ".txt"]
