"""Trajectory files: columns and units, readability (ours and evo's), GeoJSON validity, flushing, bounds."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.outputs import writers as writers_module
from deepvo.runtime.outputs.geojson import DecimatedPath, GeoJsonWriter, geojson_document
from deepvo.runtime.outputs.lines import CSV_COLUMNS, KittiWriter
from deepvo.runtime.outputs.writers import OutputPaths, TrajectoryWriters
from deepvo.runtime.poses.formats import read_kitti_poses, read_tum_trajectory
from deepvo.runtime.poses.geodesy import NULL_ISLAND_LAT_LON, WGS84_A, WGS84_E2, CameraGeoreference, GeoOrigin
from deepvo.runtime.poses.records import PoseRecord
from deepvo.runtime.poses.se3 import matrix_to_euler, matrix_to_quaternion_wxyz, relative_to_absolute

ORIGIN = (49.049526, 8.396598)


def trajectory(n: int = 6) -> np.ndarray:
    motions = np.tile([0.05, -0.02, 0.01, 0.1, 0.02, 1.0], (n - 1, 1))
    return relative_to_absolute(motions)  # (n, 4, 4)


def records(poses: np.ndarray, *, geo: bool) -> list[PoseRecord]:
    out, distance = [], 0.0
    for k, T in enumerate(poses):
        if k:
            distance += float(np.linalg.norm(T[:3, 3] - poses[k - 1][:3, 3]))
        # Latitude and longitude differ by far more than a frame's motion, so their order is checkable.
        lat_lon = (ORIGIN[0] + 1e-5 * k, ORIGIN[1] - 2e-5 * k) if geo else None
        out.append(
            PoseRecord(
                frame=2 * k,
                time_s=0.1 * k,
                T_world_cam=T,
                distance_m=distance,
                motion="start" if k == 0 else "head",
                lat_lon=lat_lon,
            )
        )
    return out


def write_all(tmp_path, poses, *, geo: bool, **options) -> OutputPaths:
    paths = OutputPaths.from_prefix(tmp_path / "out" / "run")
    properties = {
        "source": "clip.mp4",
        "model": "m",
        "origin": {"lat": ORIGIN[0], "lon": ORIGIN[1]},
        "heading": 350.0,
    }
    with TrajectoryWriters(paths=paths, geo_properties=properties if geo else None, **options) as writers:
        for record in records(poses, geo=geo):
            writers.write(record)
    return paths


def test_output_paths_from_prefix_and_overrides(tmp_path):
    paths = OutputPaths.from_prefix(tmp_path / "a", kitti=tmp_path / "k.txt", csv=None)
    assert paths.csv == tmp_path / "a.csv" and paths.geojson == tmp_path / "a.geojson"
    assert paths.kitti == tmp_path / "k.txt" and paths.tum == tmp_path / "a.tum.txt"
    assert [k for k, _ in OutputPaths(csv=tmp_path / "x.csv").items()] == ["csv"]


def test_csv_columns_units_and_values(tmp_path):
    poses = trajectory()
    paths = write_all(tmp_path, poses, geo=True)
    with open(paths.csv) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(CSV_COLUMNS) + ["lat", "lon"]
    assert len(rows) == len(poses)
    for k, (row, T) in enumerate(zip(rows, poses)):
        assert int(row["frame"]) == 2 * k and float(row["time_s"]) == pytest.approx(0.1 * k)
        np.testing.assert_allclose([float(row[c]) for c in "xyz"], T[:3, 3], atol=1e-6)
        q = [float(row[c]) for c in ("qw", "qx", "qy", "qz")]
        np.testing.assert_allclose(q, matrix_to_quaternion_wxyz(T[:3, :3]), atol=1e-9)
        angles_deg = [float(row[c]) for c in ("yaw", "pitch", "roll")]
        np.testing.assert_allclose(angles_deg, np.degrees(matrix_to_euler(T[:3, :3])), atol=1e-6)
        assert (float(row["lat"]), float(row["lon"])) == pytest.approx(
            (ORIGIN[0] + 1e-5 * k, ORIGIN[1] - 2e-5 * k)
        )
    assert float(rows[-1]["yaw"]) == pytest.approx(np.degrees(0.05 * 5), abs=0.5)  # degrees, not radians


def test_csv_without_origin_has_no_geo_columns_and_no_geojson(tmp_path):
    paths = write_all(tmp_path, trajectory(3), geo=False)
    assert paths.csv.read_text().splitlines()[0] == ",".join(CSV_COLUMNS)
    assert not paths.geojson.exists()


def test_geojson_without_origin_is_placed_on_null_island_true_to_size(tmp_path):
    # Heading 90: the camera looks east, so forward (z) is east and right (x) is south.
    poses = trajectory(40)
    paths = OutputPaths.from_prefix(tmp_path / "run")
    placement = CameraGeoreference(origin=GeoOrigin(*NULL_ISLAND_LAT_LON, heading_deg=90.0))
    with TrajectoryWriters(paths=paths, geo_properties={"georeferenced": False}, placement=placement) as w:
        for record in records(poses, geo=False):
            w.write(record)
    assert paths.csv.read_text().splitlines()[0] == ",".join(CSV_COLUMNS)  # no lat,lon to read as real
    feature = json.loads(paths.geojson.read_text())["features"][0]
    assert feature["properties"]["georeferenced"] is False and feature["properties"]["frames"] == 40
    lon_lat = np.array(feature["geometry"]["coordinates"])  # (40, 2)
    assert lon_lat[0].tolist() == [0.0, 0.0]
    # At the equator a degree of longitude is the equatorial radius's, one of latitude the meridian's.
    meridian_radius_m = WGS84_A * (1 - WGS84_E2)
    east_m, north_m = poses[:, 2, 3], -poses[:, 0, 3]
    np.testing.assert_allclose(np.radians(lon_lat[:, 0]) * WGS84_A, east_m, atol=1e-3)
    np.testing.assert_allclose(np.radians(lon_lat[:, 1]) * meridian_radius_m, north_m, atol=1e-3)


def test_kitti_and_tum_read_back_exactly(tmp_path):
    poses = trajectory()
    paths = write_all(tmp_path, poses, geo=False)
    np.testing.assert_allclose(read_kitti_poses(paths.kitti), poses, atol=1e-8)
    stamps, tum_poses = read_tum_trajectory(paths.tum)
    np.testing.assert_allclose(stamps, 0.1 * np.arange(len(poses)))
    np.testing.assert_allclose(tum_poses, poses, atol=1e-8)


def test_evo_reads_kitti_and_tum(tmp_path):
    file_interface = pytest.importorskip(
        "evo.tools.file_interface", reason="compares with evo, from the dev extra: pip install 'deepvo[dev]'"
    )
    poses = trajectory()
    paths = write_all(tmp_path, poses, geo=False)
    kitti = file_interface.read_kitti_poses_file(str(paths.kitti))
    np.testing.assert_allclose(np.array(kitti.poses_se3), poses, atol=1e-8)
    tum = file_interface.read_tum_trajectory_file(str(paths.tum))
    np.testing.assert_allclose(tum.timestamps, 0.1 * np.arange(len(poses)))
    np.testing.assert_allclose(np.array(tum.poses_se3), poses, atol=1e-8)


def test_geojson_is_rfc7946_with_lon_lat_order(tmp_path):
    poses = trajectory()
    paths = write_all(tmp_path, poses, geo=True)
    doc = json.loads(paths.geojson.read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 1
    feature = doc["features"][0]
    assert feature["type"] == "Feature" and feature["geometry"]["type"] == "LineString"
    coords = feature["geometry"]["coordinates"]
    assert len(coords) == len(poses)
    for k, (lon, lat) in enumerate(coords):
        assert (lon, lat) == pytest.approx((ORIGIN[1] - 2e-5 * k, ORIGIN[0] + 1e-5 * k))
    props = feature["properties"]
    assert props["frames"] == len(poses) and props["complete"] is True
    assert props["distance_m"] == pytest.approx(records(poses, geo=True)[-1].distance_m, abs=1e-3)
    assert props["source"] == "clip.mp4" and props["heading"] == 350.0
    assert props["origin"] == {"lat": ORIGIN[0], "lon": ORIGIN[1]}
    assert not list(paths.geojson.parent.glob(".*.tmp"))


def test_single_frame_geojson_is_still_a_valid_linestring():
    doc = geojson_document(np.array([[8.0, 49.0]]), properties={}, complete=True)
    assert doc["features"][0]["geometry"]["coordinates"] == [[8.0, 49.0], [8.0, 49.0]]


def test_geojson_exists_from_the_first_frame_and_is_rewritten_every_n(tmp_path):
    path = tmp_path / "t.geojson"
    writer = GeoJsonWriter(path=path, properties={}, every=3)
    frames_on_disk = []
    for record in records(trajectory(7), geo=True):
        writer.write(record)
        frames_on_disk.append(json.loads(path.read_text())["features"][0]["properties"]["frames"])
    assert frames_on_disk == [1, 1, 1, 4, 4, 4, 7]
    writer.close()
    props = json.loads(path.read_text())["features"][0]["properties"]
    assert props["frames"] == 7 and props["complete"] is True


def test_rows_are_on_disk_before_close(tmp_path):
    writer = KittiWriter(path=tmp_path / "k.txt")
    for record in records(trajectory(3), geo=False):
        writer.write(record)
        # Another reader (or a crash now) sees every row written so far.
        assert len((tmp_path / "k.txt").read_text().splitlines()) == writer.rows
    writer.close()


def test_fsync_every_n_rows(tmp_path, monkeypatch):
    synced = []
    monkeypatch.setattr(writers_module.os, "fsync", lambda fd: synced.append(fd))
    writer = KittiWriter(path=tmp_path / "k.txt", fsync_every=2)
    for record in records(trajectory(5), geo=False):
        writer.write(record)
    assert len(synced) == 2  # after rows 2 and 4
    writer.close()
    assert len(synced) == 3


def test_decimated_path_is_bounded_and_keeps_both_ends():
    path = DecimatedPath(max_vertices=8)
    for k in range(1000):
        path.append(float(k), -float(k))
        vertices = path.vertices()
        assert len(vertices) <= 9
        assert vertices[0, 0] == 0.0 and vertices[-1, 0] == float(k)
        np.testing.assert_array_equal(vertices[:, 1], -vertices[:, 0])
    # Interior vertices are evenly spaced by the final stride.
    assert np.all(np.diff(vertices[:-1, 0]) == path.stride)
    # 8 vertices at stride 128 reach frame 896, the last multiple before frame 999 (kept as the latest).
    assert path.stride == 128 and path.points_seen == 1000
    np.testing.assert_array_equal(vertices[:, 0], [0, 128, 256, 384, 512, 640, 768, 896, 999])


def test_geojson_memory_is_bounded(tmp_path):
    writer = GeoJsonWriter(path=tmp_path / "t.geojson", properties={}, every=1000, max_vertices=16)
    T = np.eye(4)
    for k in range(500):
        writer.write(PoseRecord(k, 0.1 * k, T, 0.0, "head", (ORIGIN[0] + 1e-6 * k, ORIGIN[1])))
    writer.close()
    props = json.loads((tmp_path / "t.geojson").read_text())["features"][0]["properties"]
    assert props["frames"] == 500 and props["vertices"] <= 17 and props["decimation"] > 1


def test_unwritable_output_is_an_input_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(InputError, match="cannot write"):
        TrajectoryWriters(paths=OutputPaths(csv=blocker / "run.csv"), geo_properties=None)
    with pytest.raises(InputError, match="cannot write"):
        TrajectoryWriters(paths=OutputPaths(geojson=blocker / "run.geojson"), geo_properties={})


def test_a_failed_open_closes_the_writers_already_open_and_changes_nothing(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    new, old = tmp_path / "new.csv", tmp_path / "old.kitti.txt"
    old.write_text("an earlier run's rows\n")
    with pytest.raises(InputError):
        TrajectoryWriters(paths=OutputPaths(csv=new, kitti=old, tum=blocker / "t.txt"), geo_properties=None)
    # Nothing is cleared or created until every output is open and locked.
    assert not new.exists() and old.read_text() == "an earlier run's rows\n"


def test_rows_after_a_truncation_follow_the_kept_rows(tmp_path):
    writer = KittiWriter(path=tmp_path / "k.txt")
    rows = records(trajectory(4), geo=False)
    writer.write(rows[0])
    kept = writer.size
    writer.write(rows[1])
    writer.truncate(kept)  # as after a frame that failed part way
    writer.write(rows[2])
    writer.close()
    poses = read_kitti_poses(tmp_path / "k.txt")  # no hole of NUL bytes before the new row
    np.testing.assert_allclose(poses, [rows[0].T_world_cam, rows[2].T_world_cam], atol=1e-8)
