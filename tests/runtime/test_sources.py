"""Frame sources: what SOURCE names, frames as stored, timestamps, and undecodable frames reported."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.sources.frames import Frame, ReadAhead
from deepvo.runtime.sources.live import CameraSource
from deepvo.runtime.sources.readers import ImageSequenceSource, open_source, parse_source
from deepvo.runtime.sources.video import VideoSource

KITTI_SEQ = Path("kitti_clip") / "sequences" / "06"
DASH = Path("video") / "solidWhiteRight.mp4"


def corrupt_jpeg_frames(path: Path, indices: list[int]) -> None:
    """Zero the given MJPG frames' JPEG data (from their start marker to their end marker)."""
    data = bytearray(path.read_bytes())
    starts = [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xD8]
    for k in indices:
        end = data.index(b"\xff\xd9", starts[k]) + 2
        data[starts[k] : end] = bytes(end - starts[k])
    path.write_bytes(bytes(data))


def test_parse_source_kinds(video_writer, tmp_path, make_frames):
    (tmp_path / "seq" / "image_0").mkdir(parents=True)
    (tmp_path / "seq" / "calib.txt").write_text("P0: " + " ".join(["1"] * 12) + "\n")
    (tmp_path / "imgs").mkdir()
    cv2.imwrite(str(tmp_path / "imgs" / "a.png"), make_frames(1)[0])
    video = video_writer(tmp_path / "v.avi", make_frames(3), fourcc="MJPG")
    assert parse_source("0").kind == "camera" and parse_source("0").camera_index == 0
    assert parse_source(str(tmp_path / "seq")).kind == "kitti"
    assert parse_source(str(tmp_path / "imgs")).kind == "images"
    assert parse_source(str(video)).kind == "video"
    spec = parse_source(str(tmp_path / "imgs" / "*.png"))
    assert spec.kind == "glob" and spec.path == tmp_path / "imgs"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("does/not/exist.mp4", "does not exist"),
        ("nowhere/*.png", "matches no files"),
        ("/dev/video99", "cannot be opened: no such device"),
    ],
)
def test_parse_source_rejects_missing_sources(text, message):
    with pytest.raises(InputError, match=message):
        parse_source(text)


def test_default_prefix_is_the_sources_name_in_the_current_folder(video_writer, tmp_path, make_frames):
    video = video_writer(tmp_path / "clip.avi", make_frames(2), fourcc="MJPG")
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "0.png"), make_frames(1)[0])
    assert parse_source(str(video)).default_prefix() == Path("clip")
    assert parse_source(str(tmp_path / "frames")).default_prefix() == Path("frames")
    assert parse_source(str(tmp_path / "frames") + "/").default_prefix() == Path("frames")
    assert parse_source(str(tmp_path / "frames" / "*.png")).default_prefix() == Path("frames")
    assert parse_source("0").default_prefix() == Path("camera0")
    assert parse_source("3").default_prefix() == Path("camera3")


def test_image_folder_keeps_gray_16bit_bgra_and_odd_sizes(tmp_path):
    rng = np.random.default_rng(0)
    images = {
        "b_gray8.png": rng.integers(0, 256, (37, 53), dtype=np.uint8),
        "a_gray16.png": rng.integers(0, 65536, (41, 67), dtype=np.uint16),
        "c_bgra.png": rng.integers(0, 256, (29, 31, 4), dtype=np.uint8),
        "d_bgr16.tif": rng.integers(0, 65536, (17, 23, 3), dtype=np.uint16),
    }
    for name, image in images.items():
        assert cv2.imwrite(str(tmp_path / name), image)
    source = open_source(parse_source(str(tmp_path)))
    frames = list(source)
    assert source.frame_count == 4
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert [f.time_s for f in frames] == [0.0, 1.0, 2.0, 3.0]  # no clock: the frame index
    for frame, name in zip(frames, sorted(images)):  # sorted by name
        np.testing.assert_array_equal(frame.image, images[name])
        assert frame.image.dtype == images[name].dtype


def test_undecodable_image_is_reported_not_dropped(tmp_path, make_frames):
    for k, image in enumerate(make_frames(3)):
        cv2.imwrite(str(tmp_path / f"{k:06d}.png"), image)
    (tmp_path / "000001.png").write_bytes(b"not a png at all")
    frames = list(open_source(parse_source(str(tmp_path))))
    assert [f.image is None for f in frames] == [False, True, False]
    assert "000001.png" in frames[1].problem and frames[1].index == 1


def test_glob_is_sorted_by_name_and_fps_sets_time(tmp_path, make_frames):
    for name, image in zip(["b.png", "a.png", "c.jpg"], make_frames(3)):
        cv2.imwrite(str(tmp_path / name), image)
    source = open_source(parse_source(str(tmp_path / "*.png")), fps=4.0)
    frames = list(source)
    assert [f.time_s for f in frames] == [0.0, 0.25]
    assert source.paths == [tmp_path / "a.png", tmp_path / "b.png"]


def test_timestamps_must_match_images(tmp_path):
    with pytest.raises(InputError, match="2 timestamps for 3 images"):
        ImageSequenceSource(
            paths=[tmp_path / f"{k}.png" for k in range(3)],
            kind="kitti",
            description="x",
            times_s=np.zeros(2),
        )


def test_kitti_clip_uses_times_and_the_models_camera(shared_data):
    seq = shared_data / KITTI_SEQ
    source = open_source(parse_source(str(seq)), camera=0)
    times = np.loadtxt(seq / "times.txt")
    assert source.kind == "kitti" and source.frame_count == 51
    frames = [f for _, f in zip(range(3), source)]
    assert [f.time_s for f in frames] == pytest.approx(times[:3].tolist())
    assert frames[0].image.shape == (370, 1226) and frames[0].image.dtype == np.uint8
    with pytest.raises(InputError, match="camera 2 and expects image_2/, got only image_0"):
        open_source(parse_source(str(seq)), camera=2)


def test_dash_video_all_frames_with_its_own_clock(shared_data):
    with open_source(parse_source(str(shared_data / DASH))) as source:
        assert isinstance(source, VideoSource) and source.frame_count == 221
        frames = list(source)
    assert len(frames) == 221 and all(f.image is not None for f in frames)
    assert frames[0].image.shape == (540, 960, 3)
    assert [f.time_s for f in frames[:3]] == pytest.approx([0.0, 0.04, 0.08])  # 25 fps
    assert np.all(np.diff([f.time_s for f in frames]) > 0)
    assert source.missing_at_end == 0


def test_corrupt_video_frames_are_skipped_and_counted(video_writer, tmp_path, make_frames):
    video = video_writer(tmp_path / "bad.avi", make_frames(12), fourcc="MJPG")
    corrupt_jpeg_frames(video, [0, 4, 5, 11])
    source = open_source(parse_source(str(video)), fps=5.0)
    frames = list(source)
    assert [f.index for f in frames] == list(range(11))
    assert [k for k, f in enumerate(frames) if f.image is None] == [0, 4, 5]
    # Skipped frames get times between their good neighbours' (a leading one, a period before the first).
    assert [frames[k].time_s for k in (0, 4, 5, 6)] == pytest.approx([0.0, 4 / 5.0, 5 / 5.0, 6 / 5.0])
    assert np.all(np.diff([f.time_s for f in frames]) >= 0)
    # The last frame failed too: that is the stream ending early, not a skip followed by more video.
    assert source.missing_at_end == 1


def test_not_a_video_and_empty_video(tmp_path):
    text = tmp_path / "notes.mp4"
    text.write_text("just text")
    with pytest.raises(InputError, match="not a video"):
        open_source(parse_source(str(text)))
    empty = tmp_path / "empty.avi"
    writer = cv2.VideoWriter(str(empty), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    writer.release()
    with pytest.raises(InputError, match="no frames"):
        open_source(parse_source(str(empty)))


def test_camera_that_cannot_be_opened():
    with pytest.raises(InputError, match="camera 97 cannot be opened"):
        CameraSource(device=97)


def test_fps_must_be_positive(tmp_path, make_frames):
    cv2.imwrite(str(tmp_path / "a.png"), make_frames(1)[0])
    with pytest.raises(InputError, match="--fps"):
        open_source(parse_source(str(tmp_path)), fps=0.0)


class FakeCapture:
    """Stands in for cv2.VideoCapture of a camera: reads follow a script of frames (arrays) and failures (None)."""

    def __init__(self, script: list) -> None:
        self.script = list(script)
        self.released = False

    def isOpened(self) -> bool:  # noqa: N802 (OpenCV's name)
        return True

    def read(self):
        image = self.script.pop(0) if self.script else None
        return image is not None, image

    def release(self) -> None:
        self.released = True


@pytest.mark.parametrize("fps", [None, 5.0])
def test_camera_source_reports_failed_reads_and_stops_after_too_many(fps, monkeypatch, make_frames):
    from deepvo.runtime.sources import live as sources

    images = make_frames(3)
    # A frame, one failed read, two frames; then the camera goes quiet (every read fails).
    capture = FakeCapture([images[0], None, images[1], images[2]])
    monkeypatch.setattr(sources.cv2, "VideoCapture", lambda device, *api: capture)
    source = open_source(parse_source("0"), fps=fps)
    assert isinstance(source, CameraSource) and source.description == "camera 0"
    with source:
        frames = list(source)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert [f.image is None for f in frames] == [False, True, False, False]
    assert frames[1].problem == "camera frame 1 could not be read"
    for got, image in zip([frames[0], frames[2], frames[3]], images):
        np.testing.assert_array_equal(got.image, image)
    times = [frames[0].time_s, frames[2].time_s, frames[3].time_s]
    if fps is None:  # arrival times since the first frame
        assert times[0] == 0.0 and times == sorted(times) and times[-1] < 5.0
    else:
        assert times == [0.0, 2 / fps, 3 / fps]
    assert source.stopped and capture.released
    assert not capture.script  # every scripted read was consumed before giving up


def numbered_frames(count: int, *, produced: list[int], fail_at: int | None = None, closed: list[bool]):
    """Frames 0..count-1 recording how far the producer got; raises InputError at ``fail_at``."""
    try:
        for index in range(count):
            if index == fail_at:
                raise InputError(f"frame {index} is broken")
            produced.append(index)
            yield Frame(index, float(index), np.full((2, 2), index, np.uint8))
    finally:
        closed.append(True)


def test_read_ahead_keeps_order_and_stays_within_its_depth():
    produced, closed = [], []
    ahead = ReadAhead(numbered_frames(50, produced=produced, closed=closed), depth=2, name="test-reader")
    seen = []
    for frame in ahead:
        time.sleep(0.002)  # a slow consumer: the producer must wait, not run away
        # The frame in hand, the two queued, and the one the producer holds waiting for a slot.
        assert len(produced) - len(seen) <= 4
        seen.append(frame.index)
    assert seen == list(range(50)) and closed == [True]


def test_read_ahead_raises_the_producers_error_after_the_frames_before_it():
    produced, closed = [], []
    seen = []
    with pytest.raises(InputError, match="frame 3 is broken"):
        for frame in ReadAhead(numbered_frames(10, produced=produced, fail_at=3, closed=closed), name="t"):
            seen.append(frame.index)
    assert seen == [0, 1, 2] and closed == [True]


def test_read_ahead_stopped_early_ends_its_thread_and_closes_the_generator():
    produced, closed = [], []
    ahead = ReadAhead(numbered_frames(1000, produced=produced, closed=closed), depth=2, name="t")
    frames = iter(ahead)
    assert next(frames).index == 0
    time.sleep(0.05)  # the producer fills the queue and blocks
    ahead.stop()
    assert not ahead._thread.is_alive() and closed == [True] and len(produced) <= 5


def test_video_source_closed_mid_stream_joins_its_reader_before_releasing(
    video_writer, tmp_path, make_frames
):
    video = video_writer(tmp_path / "v.avi", make_frames(30), fourcc="MJPG")
    source = VideoSource(path=video)
    frames = iter(source)
    first = [next(frames).index for _ in range(3)]
    reader = source._ahead._thread
    source.close()
    assert first == [0, 1, 2] and not reader.is_alive() and not source.capture.isOpened()
