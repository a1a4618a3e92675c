"""vo-run --debug-video's parts: the overlay of one pair, and the video written as the run goes."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.outputs.debug_video import (
    HORIZON_BGR,
    INLIER_BGR,
    OUTLIER_BGR,
    DebugVideo,
    draw_pair,
    status_text,
)
from deepvo.runtime.poses.records import PairDiagnostics, PoseRecord
from deepvo.runtime.sources.frames import Frame

PAIR = PairDiagnostics(
    road_prev_px=np.array([[100.0, 150.0], [200.0, 160.0], [300.0, 170.0]]),
    road_curr_px=np.array([[90.0, 170.0], [205.0, 180.0], [330.0, 190.0]]),
    road_inlier=np.array([True, True, False]),
    horizon_px=((0.0, 80.0), (100.0, 90.0)),  # sloping down to the right: y = 80 + x / 10
)


def record(frame: int, *, distance_m: float = 0.0, motion: str = "essential") -> PoseRecord:
    return PoseRecord(
        frame=frame, time_s=frame / 10.0, T_world_cam=np.eye(4), distance_m=distance_m, motion=motion
    )


def near(image: np.ndarray, xy, colour, radius: int = 2) -> bool:
    x, y = xy
    patch = image[y - radius : y + radius + 1, x - radius : x + radius + 1].reshape(-1, 3).astype(int)
    return bool((np.abs(patch - colour).sum(axis=1) < 60).any())


def test_the_tracks_and_horizon_are_drawn_where_the_pair_says():
    image = np.zeros((240, 400, 3), np.uint8)
    draw_pair(image, PAIR)
    assert near(image, (90, 170), INLIER_BGR) and near(image, (205, 180), INLIER_BGR)
    assert near(image, (330, 190), OUTLIER_BGR) and not near(image, (330, 190), INLIER_BGR)
    assert near(image, (95, 160), INLIER_BGR)  # the track's line, halfway from before to after
    for x in (0, 200, 399):  # the horizon spans the frame on its line
        assert near(image, (min(max(x, 2), 397), round(80 + x / 10)), HORIZON_BGR)
    assert not near(image, (200, 40), HORIZON_BGR, radius=20)


def test_nothing_known_draws_nothing():
    image = np.zeros((240, 400, 3), np.uint8)
    draw_pair(image, None)
    empty = PairDiagnostics(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool), None)
    draw_pair(image, empty)
    assert not image.any()


def test_the_text_says_frame_motion_scale_speed_and_distance():
    pose = record(7, distance_m=12.34)
    assert status_text(pose, 8.25) == "frame 7  essential  scale none  8.2 m/s  12.3 m"


def test_the_video_has_every_row_at_source_size_and_appears_whole(tmp_path):
    path = tmp_path / "d.mp4"
    estimator = SimpleNamespace(last_pair=PAIR)
    video = DebugVideo(path=path, estimator=estimator, fps=10.0)
    image = np.full((240, 400, 3), 128, np.uint8)
    flow = np.zeros((1, 2, 8, 16), np.float32)
    video(Frame(0, 0.0, None, "broken"), record(0, motion="skipped"), None)  # before any size is known
    for k in range(1, 9):
        video(Frame(k, k / 10.0, image), record(k, distance_m=k * 1.5), None if k == 1 else flow)
    assert not path.exists()  # written under a temporary name until the run ends
    assert video.close() == path
    assert [p.name for p in tmp_path.iterdir()] == ["d.mp4"]
    capture = cv2.VideoCapture(str(path))
    frames = []
    while (grabbed := capture.read())[0]:
        frames.append(grabbed[1])
    capture.release()
    assert len(frames) == 9 and frames[0].shape == (240, 400, 3)
    assert frames[0][120:].max() < 30  # the undecodable first row is black
    # The start (no pair) shows no tracks although the estimator still holds an old pair; the others do.
    assert not near(frames[1], (90, 170), INLIER_BGR, radius=3)
    assert near(frames[5], (90, 170), INLIER_BGR, radius=3)


def test_a_video_name_opencv_cannot_write_is_refused(tmp_path):
    with pytest.raises(InputError, match=r"expected a \.mp4 or \.avi"):
        DebugVideo(path=tmp_path / "d.gif")
