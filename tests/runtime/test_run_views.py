"""vo-run --map and --plot: the end-of-run map (offline HTML) and plot, and the map page itself."""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.outputs.maps import (
    POPUP_CLASS,
    leaflet_assets,
    popup_rows,
    popup_spacing,
    render_run_map,
)

MAP_EXTRA = "needs the map extra: pip install 'deepvo[map]'"
PLOT_EXTRA = "needs the plot extra: pip install 'deepvo[plot]'"

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)

KITTI_SEQ = Path("kitti_clip") / "sequences" / "06"
ORIGIN = ["--origin", "49.049526,8.396598", "--heading", "350"]
# Runs vo-run with folium unimportable, as on an install without the map extra.
NO_FOLIUM_MAIN = """
import sys


class NoFolium:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "folium":
            raise ImportError("folium is not installed here")


sys.meta_path.insert(0, NoFolium())
from deepvo.runtime.cli.run import main

main()
"""


def vo_run(*args, cwd: Path, main: str | None = None) -> subprocess.CompletedProcess:
    command = [sys.executable, "-c", main] if main else [str(Path(sys.executable).with_name("vo-run"))]
    return subprocess.run([*command, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=180)


def map_coordinates(page: str) -> np.ndarray:
    """The track polyline's [lat, lon] vertices as the page hands them to Leaflet."""
    match = re.search(r"L\.polyline\(\s*(\[\[.*?\]\])", page, re.S)
    return np.array(json.loads(match.group(1)))


def test_kitti_clip_map_and_plot(shared_data, tiny_model, tmp_path):
    pytest.importorskip("folium", reason=MAP_EXTRA)
    matplotlib_image = pytest.importorskip("matplotlib.image", reason=PLOT_EXTRA)
    result = vo_run(
        shared_data / KITTI_SEQ,
        "--model",
        tiny_model,
        "--out",
        tmp_path / "06",
        *ORIGIN,
        "--map",
        "m.html",
        "--plot",
        "p.png",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip().splitlines()[-1].endswith(", m.html, p.png")
    page = (tmp_path / "m.html").read_text()
    geojson = json.loads((tmp_path / "06.geojson").read_text())
    lon_lat = np.array(geojson["features"][0]["geometry"]["coordinates"])
    # The map's vertices are the GeoJSON's, exactly: one per frame, [lat, lon] for Leaflet.
    np.testing.assert_array_equal(map_coordinates(page), lon_lat[:, ::-1])
    assert len(lon_lat) == 51
    # 51 frames: a popup every 10 frames between the start and end markers.
    assert page.count(f'"className": "{POPUP_CLASS}"') == 4
    assert "frame 20\\u003cbr\\u003etime 2.08 s" in page  # KITTI's times.txt, not index / fps
    image = matplotlib_image.imread(tmp_path / "p.png")
    assert image.shape == (700, 800, 4)
    assert not (tmp_path / "06.html").exists()  # --map named the map's path


def test_the_map_is_a_default_output_with_an_origin(tiny_model, tmp_path, make_frames):
    pytest.importorskip("folium", reason=MAP_EXTRA)
    import cv2

    folder = tmp_path / "frames"
    folder.mkdir()
    for k, image in enumerate(make_frames(6)):
        cv2.imwrite(str(folder / f"{k:03d}.png"), image)
    result = vo_run(folder, "--model", tiny_model, "--out", tmp_path / "run", *ORIGIN, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert len(map_coordinates((tmp_path / "run.html").read_text())) == 6
    no_origin = vo_run(folder, "--model", tiny_model, "--out", tmp_path / "plain", cwd=tmp_path)
    assert no_origin.returncode == 0 and not (tmp_path / "plain.html").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--map", "m.html"], "--map needs --origin LAT,LON"),
        (["--plot", "p.jpg"], "--plot p.jpg: expected a file ending in .png, .pdf, .svg, got .jpg"),
        ([*ORIGIN, "--map-every", "0"], "--map-every must be a positive finite number"),
    ],
)
def test_bad_view_options_are_one_line_before_any_work(tiny_model, tmp_path, make_frames, args, message):
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), make_frames(1)[0])
    result = vo_run(tmp_path / "a.png", "--model", tiny_model, "--out", tmp_path / "run", *args, cwd=tmp_path)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(lines) == 1 and message in lines[0], result.stderr
    assert not (tmp_path / "run.csv").exists()


def test_without_folium_the_map_is_refused_or_skipped(tiny_model, tmp_path, make_frames):
    import cv2

    folder = tmp_path / "frames"
    folder.mkdir()
    for k, image in enumerate(make_frames(3)):
        cv2.imwrite(str(folder / f"{k:03d}.png"), image)
    asked = vo_run(
        folder, "--model", tiny_model, *ORIGIN, "--map", "m.html", cwd=tmp_path, main=NO_FOLIUM_MAIN
    )
    assert asked.returncode == 1 and "pip install 'deepvo[map]'" in asked.stderr
    default = vo_run(
        folder, "--model", tiny_model, "--out", tmp_path / "r", *ORIGIN, cwd=tmp_path, main=NO_FOLIUM_MAIN
    )
    assert default.returncode == 0, default.stderr
    assert "map skipped" in default.stderr and not (tmp_path / "r.html").exists()
    assert (tmp_path / "r.geojson").exists()


def track(n: int) -> dict:
    lat = 49.0 + 1e-5 * np.arange(n)
    return {
        "lat_lon": np.stack([lat, np.full(n, 8.4)], axis=1),
        "frames": np.arange(n),
        "times_s": np.arange(n) / 10.0,
        "distance_m": 1.1 * np.arange(n),
    }


def test_the_page_links_no_cdn_asset_and_carries_leaflet_unmodified():
    pytest.importorskip("folium", reason=MAP_EXTRA)
    page = render_run_map(**track(5), title="<b>x</b> & y")
    assert re.findall(r"<script[^>]*\ssrc=", page) == [] and "<link" not in page
    # The only network addresses left are the tile template and the attribution links.
    addresses = set(re.findall(r"https?://[a-z0-9.-]+", page))
    leaflet_js, leaflet_css = leaflet_assets()
    in_leaflet = set(re.findall(r"https?://[a-z0-9.-]+", leaflet_js + leaflet_css))
    assert addresses - in_leaflet == {"https://tile.openstreetmap.org", "https://www.openstreetmap.org"}
    assert leaflet_js in page and leaflet_css in page
    # The vendored files are the npm package's, as recorded beside them.
    readme = (files("deepvo.runtime.outputs.leaflet") / "README.md").read_text()
    for name, text in (("leaflet.js", leaflet_js), ("leaflet.css", leaflet_css)):
        digest = hashlib.sha256(text.encode()).hexdigest()
        assert f"| {name} | {digest} |" in readme
    assert "&lt;b&gt;x&lt;/b&gt; &amp; y" in page  # the title is escaped


def test_popup_spacing_and_rows():
    assert [popup_spacing(n) for n in (1, 51, 251, 300, 1000, 5000, 100_000)] == [
        10,
        10,
        20,
        20,
        50,
        200,
        5000,
    ]
    np.testing.assert_array_equal(popup_rows(np.arange(25), 10), [0, 10, 20])
    # Gaps (skipped or thinned frames): the first row at or after each multiple stands in for it.
    np.testing.assert_array_equal(popup_rows(np.array([0, 4, 8, 12, 16, 20, 24]), 10), [0, 3, 5])
    with pytest.raises(InputError, match="positive"):
        popup_rows(np.arange(3), 0)


def test_bad_tracks_are_input_errors():
    pytest.importorskip("folium", reason=MAP_EXTRA)
    with pytest.raises(InputError, match=r"\(N, 2\)"):
        render_run_map(**{**track(3), "lat_lon": np.zeros((0, 2))})
    with pytest.raises(InputError, match="one frame, time and distance per position"):
        render_run_map(**{**track(3), "frames": np.arange(2)})
    with pytest.raises(InputError, match="finite"):
        render_run_map(**{**track(3), "lat_lon": np.full((3, 2), np.nan)})


def test_the_recorder_keeps_the_track_bounded_and_the_held_frames():
    from deepvo.runtime.outputs.recorder import TrackRecorder
    from deepvo.runtime.poses.records import PoseRecord

    recorder = TrackRecorder(max_rows=16)
    for k in range(100):
        T = np.eye(4)
        T[2, 3] = float(k)
        motion = "start" if k == 0 else ("held" if k in (40, 41) else "skipped" if k == 70 else "head")
        recorder.write(PoseRecord(k, 0.1 * k, T, float(k), motion, (49.0 + 1e-6 * k, 8.0)))
    recorded = recorder.track()
    assert recorded.poses == 100 and len(recorded.frames) <= 17 and recorded.frames[-1] == 99
    np.testing.assert_array_equal(recorded.positions_xyz[:, 2], recorded.frames)
    np.testing.assert_array_equal(recorded.distance_m, recorded.frames)
    assert recorded.lat_lon.shape == (len(recorded.frames), 2)
    assert list(recorded.marks) == ["held", "skipped"]
    np.testing.assert_array_equal(recorded.marks["held"][:, 2], [40, 41])
    np.testing.assert_array_equal(recorded.marks["skipped"][:, 2], [70])


def test_held_frames_are_marked_on_the_run_plot(make_model, tmp_path, make_frames, monkeypatch):
    pytest.importorskip("matplotlib", reason=PLOT_EXTRA)
    import cv2
    from typer.testing import CliRunner

    from deepvo.runtime.cli import run as run_cli
    from deepvo.runtime.outputs import plots

    folder = tmp_path / "frames"
    folder.mkdir()
    for k, image in enumerate(make_frames(8)):
        cv2.imwrite(str(folder / f"{k:03d}.png"), image)
    model = make_model(motion=(0, 0, 0, 0, 0, 1), state_gain=1.0, nan_at=2)  # steps 3 and 6 are held
    drawn = {}
    save_run_plot = plots.save_run_plot

    def spy(path, **run):
        drawn.update(run)
        return save_run_plot(path, **run)

    monkeypatch.setattr(plots, "save_run_plot", spy)
    # --motion deepvo: the head's 1 m steps, so the held poses sit at known places.
    args = [
        folder,
        "--model",
        model,
        "--motion",
        "deepvo",
        "--out",
        tmp_path / "r",
        "--plot",
        tmp_path / "p.png",
    ]
    result = CliRunner().invoke(run_cli.app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    np.testing.assert_allclose(drawn["marks"]["held"][:, 2], [2.0, 4.0])  # held at z = 2 and 4 m
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_unwritable_map_is_one_error(tmp_path):
    pytest.importorskip("folium", reason=MAP_EXTRA)
    from deepvo.runtime.errors import DeepVOError
    from deepvo.runtime.outputs.maps import save_run_map

    (tmp_path / "file").write_text("x")
    with pytest.raises(DeepVOError, match="cannot write"):
        save_run_map(tmp_path / "file" / "m.html", **track(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]
