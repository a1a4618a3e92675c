"""The one atomic-write helper: whole files, unique temporaries, usual modes, and never replacing what isn't ours."""

from __future__ import annotations

import json
import os
import stat
import threading

import numpy as np
import pytest

from deepvo.runtime import files as io
from deepvo.runtime.errors import InputError, OutputError
from deepvo.runtime.outputs.geojson import geojson_document, split_at_antimeridian


def test_atomic_write_replaces_whole_with_the_usual_mode(tmp_path):
    path = tmp_path / "a.json"
    path.write_text("old")
    io.atomic_write_text(path, "new")
    assert path.read_text() == "new"
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~io.umask()  # not mkstemp's 0600
    assert os.listdir(tmp_path) == ["a.json"]


def test_concurrent_writers_never_share_a_temporary_file(tmp_path):
    path = tmp_path / "shared.txt"
    payloads = [bytes([65 + k]) * 200_000 for k in range(8)]
    threads = [threading.Thread(target=io.atomic_write_bytes, args=(path, p)) for p in payloads]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert path.read_bytes() in payloads  # one writer's whole file, never a mixture
    assert os.listdir(tmp_path) == ["shared.txt"]


def test_a_pipe_is_written_into_not_renamed_over(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    received = []
    reader = threading.Thread(target=lambda: received.append(fifo.read_bytes()))
    reader.start()
    io.atomic_write_bytes(fifo, b"through the pipe\n")
    reader.join(timeout=10)
    assert received == [b"through the pipe\n"]
    assert stat.S_ISFIFO(fifo.stat().st_mode)  # still the FIFO: nothing was renamed over it
    io.atomic_write_bytes(os.devnull, b"discarded")
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)


def test_a_directory_is_refused(tmp_path):
    (tmp_path / "d").mkdir()
    with pytest.raises(InputError, match="expected a file name, got an existing directory"):
        io.atomic_write_bytes(tmp_path / "d", b"x")


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "keep.txt"
    path.write_text("old")

    def full_disk(fd, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(io, "write_all", full_disk)
    with pytest.raises(OutputError, match="No space left on device"):
        io.atomic_write_text(path, "new")
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["keep.txt"]


def test_the_antimeridian_splits_a_line_into_pieces_that_meet_at_180():
    lon_lat = np.array([[179.8, 10.0], [179.9, 10.1], [-179.9, 10.3], [-179.8, 10.4], [179.95, 10.5]])
    pieces = split_at_antimeridian(lon_lat)
    assert len(pieces) == 3
    np.testing.assert_allclose(pieces[0][-1], [180.0, 10.2])  # halfway from 179.9 to 180.1: lat 10.2
    np.testing.assert_allclose(pieces[1][0], [-180.0, 10.2])
    np.testing.assert_allclose(pieces[1][-1][0], -180.0)  # and back west again
    assert all(np.all(np.abs(np.diff(p[:, 0])) <= 180) for p in pieces)
    doc = geojson_document(lon_lat, properties={}, complete=True)
    geometry = doc["features"][0]["geometry"]
    assert geometry["type"] == "MultiLineString" and len(geometry["coordinates"]) == 3
    plain = geojson_document(lon_lat[:2], properties={}, complete=True)["features"][0]["geometry"]
    assert plain["type"] == "LineString"


def test_a_geojson_link_is_written_through(tmp_path):
    from deepvo.runtime.outputs.geojson import GeoJsonWriter
    from deepvo.runtime.poses.records import PoseRecord

    target = tmp_path / "real.geojson"
    target.write_text("{}")
    (tmp_path / "link.geojson").symlink_to(target)
    writer = GeoJsonWriter(path=tmp_path / "link.geojson", properties={}, every=1)
    writer.write(PoseRecord(0, 0.0, np.eye(4), 0.0, "start", (49.0, 8.0)))
    writer.close()
    assert (tmp_path / "link.geojson").is_symlink()  # the link stays a link
    assert json.loads(target.read_text())["features"][0]["properties"]["complete"] is True
    assert sorted(os.listdir(tmp_path)) == ["link.geojson", "real.geojson"]
