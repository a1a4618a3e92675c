"""The map in a real browser: headless Chromium opens vo-run's HTML with no network and draws the track.

Chromium is driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: JSON messages
ending in NUL on file descriptors 3 and 4), so no websocket client or driver package is needed.
There is no network in two ways: every http(s) request is failed by the test (and recorded, so the
test knows the only ones the page made were map tiles), the page is told it is offline, and where
``unshare -n`` works the browser also runs in a network namespace of its own with no interfaces up.
The screenshot goes to the test's tmp folder (its path is printed with ``-s``).
"""

from __future__ import annotations

import base64
import json
import os
import select
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from deepvo.runtime.cli.eval import app as vo_eval
from deepvo.runtime.outputs.maps import (
    END_CLASS,
    GT_CLASS,
    POPUP_CLASS,
    START_CLASS,
    TRACK_CLASS,
    save_run_map,
)
from deepvo.runtime.poses.formats import read_kitti_poses, write_kitti_poses
from deepvo.runtime.poses.geodesy import CameraGeoreference, GeoOrigin, geodetic_to_ecef
from deepvo.runtime.poses.se3 import relative_to_absolute

pytest.importorskip("folium", reason="needs the map extra: pip install 'deepvo[map]'")
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)"
)

FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--remote-debugging-pipe",
)
TIMEOUT_S = 60.0
# What the page reports about itself once loaded: the track's SVG path and the Leaflet polyline behind it.
PROBE = f"""(() => {{
  const path = document.querySelector("path.{TRACK_CLASS}");
  const d = path ? path.getAttribute("d") : "";
  let latlngs = null;
  for (const key of Object.keys(window)) {{
    const map = window[key];
    if (map instanceof L.Map) {{
      map.eachLayer(layer => {{
        if (layer instanceof L.Polyline && layer.options.className === "{TRACK_CLASS}")
          latlngs = layer.getLatLngs().map(p => [p.lat, p.lng]);
      }});
    }}
  }}
  const box = path ? path.getBoundingClientRect() : null;
  return {{
    path_points: (d.match(/[ML]/g) || []).length,
    path_width: box ? box.width : 0,
    path_height: box ? box.height : 0,
    latlngs: latlngs,
    start: document.querySelectorAll("path.{START_CLASS}").length,
    end: document.querySelectorAll("path.{END_CLASS}").length,
    popups: document.querySelectorAll("path.{POPUP_CLASS}").length,
    scale: (document.querySelector(".leaflet-control-scale-line") || {{}}).textContent || "",
    tiles: document.querySelectorAll("img.leaflet-tile").length,
    online: navigator.onLine,
  }};
}})()"""


class DevToolsPipe:
    """A headless Chromium and one page, spoken to over the DevTools protocol on a pipe."""

    def __init__(self, *, executable: str, profile: Path, isolate_network: bool) -> None:
        to_browser_read, self._to_browser = os.pipe()
        self._from_browser, from_browser_write = os.pipe()

        def child_fds() -> None:
            os.dup2(to_browser_read, 3)
            os.dup2(from_browser_write, 4)

        command = [executable, *FLAGS, f"--user-data-dir={profile}", "about:blank"]
        if isolate_network:
            command = ["unshare", "--net", *command]
        self.process = subprocess.Popen(
            command,
            preexec_fn=child_fds,
            pass_fds=(3, 4),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(to_browser_read)
        os.close(from_browser_write)
        self._buffer = b""
        self._next_id = 0
        self.events: list[dict] = []
        self.session_id: str | None = None

    def _read_message(self, deadline: float) -> dict:
        while b"\0" not in self._buffer:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not select.select([self._from_browser], [], [], remaining)[0]:
                raise TimeoutError("chromium did not answer in time")
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise RuntimeError(f"chromium closed the pipe (exit code {self.process.poll()})")
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def send(self, method: str, **params) -> dict:
        """Run one command (on the page once attached) and return its result; events are kept in ``events``."""
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params}
        if self.session_id is not None:
            message["sessionId"] = self.session_id
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]
            self._handle_event(reply)

    def _handle_event(self, event: dict) -> None:
        if event.get("method") == "Fetch.requestPaused":
            # The network: every http(s) request fails as it would with no connection.
            request_id = event["params"]["requestId"]
            self.events.append(event)
            self._next_id += 1
            os.write(
                self._to_browser,
                json.dumps(
                    {
                        "id": self._next_id,
                        "method": "Fetch.failRequest",
                        "params": {"requestId": request_id, "errorReason": "InternetDisconnected"},
                        "sessionId": self.session_id,
                    }
                ).encode()
                + b"\0",
            )
            return
        if "method" in event:
            self.events.append(event)

    def wait_for(self, method: str) -> dict:
        deadline = time.monotonic() + TIMEOUT_S
        for event in self.events:
            if event["method"] == method:
                return event
        while True:
            event = self._read_message(deadline)
            self._handle_event(event)
            if event.get("method") == method:
                return event

    def open_page(self, *, width: int, height: int) -> None:
        target = self.send("Target.createTarget", url="about:blank")["targetId"]
        self.session_id = self.send("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.send(f"{domain}.enable")
        self.send("Fetch.enable", patterns=[{"urlPattern": "http*"}])
        self.send(
            "Network.emulateNetworkConditions",
            offline=True,
            latency=0,
            downloadThroughput=-1,
            uploadThroughput=-1,
        )
        self.send(
            "Emulation.setDeviceMetricsOverride",
            width=width,
            height=height,
            deviceScaleFactor=1,
            mobile=False,
        )

    def events_named(self, method: str) -> list[dict]:
        return [e["params"] for e in self.events if e["method"] == method]

    def close(self) -> None:
        try:
            self.session_id = None
            self.send("Browser.close")
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        os.close(self._to_browser)
        os.close(self._from_browser)


def _network_namespace_works() -> bool:
    if shutil.which("unshare") is None:
        return False
    return subprocess.run(["unshare", "--net", "true"], capture_output=True).returncode == 0


def drive_track(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A curving drive of ``n`` poses near KITTI's origin: (n, 2) lat/lon and (n,) cumulative metres."""
    georef = CameraGeoreference(origin=GeoOrigin(49.049526, 8.396598, heading_deg=350.0))
    angle = np.linspace(0.0, 1.5, n)
    positions = np.stack([40.0 * (1 - np.cos(angle)), np.zeros(n), 40.0 * np.sin(angle)], axis=1)
    lat_lon = np.array([georef.lat_lon(p) for p in positions])
    distance = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    return lat_lon, distance


def open_in_chromium(page: Path, tmp_path: Path, probe: str) -> tuple[DevToolsPipe, dict, bytes]:
    """Load ``page`` offline; the browser (closed, its events kept), what ``probe`` returned, a screenshot."""
    browser = DevToolsPipe(
        executable=CHROMIUM, profile=tmp_path / "profile", isolate_network=_network_namespace_works()
    )
    try:
        browser.open_page(width=1000, height=700)
        browser.send("Page.navigate", url=page.resolve().as_uri())
        browser.wait_for("Page.loadEventFired")
        result = browser.send("Runtime.evaluate", expression=probe, returnByValue=True)["result"]["value"]
        screenshot = base64.b64decode(browser.send("Page.captureScreenshot", format="png")["data"])
    finally:
        browser.close()
    shot = tmp_path / f"{page.stem}.png"
    shot.write_bytes(screenshot)
    print(f"screenshot: {shot}")
    return browser, result, screenshot


def assert_page_ran_cleanly(browser: DevToolsPipe) -> None:
    """No script error, and nothing but (failed) OpenStreetMap tile requests reached for the network."""
    exceptions = browser.events_named("Runtime.exceptionThrown")
    console_errors = [e for e in browser.events_named("Runtime.consoleAPICalled") if e["type"] == "error"]
    assert [e["exceptionDetails"].get("exception", {}).get("description") for e in exceptions] == []
    assert [e["args"] for e in console_errors] == []
    requested = [e["request"]["url"] for e in browser.events_named("Fetch.requestPaused")]
    assert requested and all(url.startswith("https://tile.openstreetmap.org/") for url in requested)


def test_map_draws_the_track_offline_in_chromium(tmp_path):
    n = 51
    lat_lon, distance = drive_track(n)
    page = save_run_map(
        tmp_path / "run.html",
        lat_lon=lat_lon,
        frames=np.arange(n),
        times_s=np.arange(n) / 10.0,
        distance_m=distance,
        popup_every=10,
        title="browser test",
    )
    browser, probe, screenshot = open_in_chromium(page, tmp_path, PROBE)
    assert_page_ran_cleanly(browser)
    assert probe["online"] is False

    # One SVG vertex per pose, at the GeoJSON's coordinates, spread across the view.
    assert probe["path_points"] == n
    np.testing.assert_array_equal(np.array(probe["latlngs"]), np.round(lat_lon, 9))
    assert probe["path_width"] > 100 and probe["path_height"] > 100
    assert probe["start"] == 1 and probe["end"] == 1 and probe["popups"] == 4  # frames 10, 20, 30, 40
    assert probe["scale"].strip().endswith((" m", " km"))
    assert screenshot[:8] == b"\x89PNG\r\n\x1a\n" and len(screenshot) > 5000


# vo-eval's page: each polyline's vertices, by class, and what the corner box says.
EVAL_PROBE = f"""(() => {{
  const lines = {{}};
  for (const key of Object.keys(window)) {{
    const map = window[key];
    if (map instanceof L.Map)
      map.eachLayer(layer => {{
        if (layer instanceof L.Polyline && !(layer instanceof L.Polygon) && layer.options.className)
          lines[layer.options.className] = layer.getLatLngs().map(p => [p.lat, p.lng]);
      }});
  }}
  return {{
    lines: lines,
    drawn: ["{GT_CLASS}", "{TRACK_CLASS}"].map(c => document.querySelectorAll("path." + c).length),
    stroke: ["{GT_CLASS}", "{TRACK_CLASS}"].map(c => document.querySelector("path." + c).getAttribute("stroke")),
    start: document.querySelectorAll("path.{START_CLASS}").length,
    end: document.querySelectorAll("path.{END_CLASS}").length,
    info: document.querySelector(".deepvo-info").textContent,
  }};
}})()"""


def ground_metres(a_lat_lon, b_lat_lon) -> float:
    """Straight-line metres between two WGS84 points on the ellipsoid."""
    return float(np.linalg.norm(geodetic_to_ecef(*a_lat_lon) - geodetic_to_ecef(*b_lat_lon)))


@pytest.mark.slow
def test_eval_map_draws_truth_and_prediction_of_the_kitti_clip(tmp_path, shared_data, torch_free):
    sequence, gt = shared_data / "kitti_clip/sequences/06", shared_data / "kitti_clip/poses/06.txt"
    ran = torch_free.run(sequence, "--out", tmp_path / "run", timeout=300)
    assert ran.returncode == 0, ran.stderr
    pred = tmp_path / "run.kitti.txt"
    page = tmp_path / "m.html"
    args = ["--gt", gt, "--pred", pred, "--origin", "49.049526,8.396598", "--heading", "350", "--map", page]
    result = CliRunner().invoke(vo_eval, [str(a) for a in args])
    assert result.exit_code == 0, result.output

    browser, probe, screenshot = open_in_chromium(page, tmp_path, EVAL_PROBE)
    assert_page_ran_cleanly(browser)
    gt_poses, pred_poses = read_kitti_poses(gt), read_kitti_poses(pred)
    truth, prediction = np.array(probe["lines"][GT_CLASS]), np.array(probe["lines"][TRACK_CLASS])
    # One vertex per pose on each line, each drawn as one SVG path in its own colour.
    assert len(truth) == len(gt_poses) == 51 and len(prediction) == len(pred_poses) == 51
    assert probe["drawn"] == [1, 1] and probe["stroke"][0] != probe["stroke"][1]
    # Unaligned, both start at the origin, and each ends as far from it as its last pose is from its first.
    origin = (49.049526, 8.396598)
    for line, poses in ((truth, gt_poses), (prediction, pred_poses)):
        assert ground_metres(line[0], origin) < 1e-3
        travelled = np.linalg.norm(poses[-1][:3, 3] - poses[0][:3, 3])
        assert ground_metres(line[-1], origin) == pytest.approx(travelled, rel=1e-3)
    # Heading 350: the ground truth (mostly straight ahead) goes north, a little west.
    north, east = truth[-1] - truth[0]
    assert north > 0 and -0.5 < east / north * np.cos(np.radians(origin[0])) < 0
    assert probe["start"] == 1 and probe["end"] == 2
    assert "ATE" in probe["info"] and "t_rel" in probe["info"] and "prediction" in probe["info"]
    assert screenshot[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_map_shows_the_prediction_as_scored(tmp_path):
    """With --align sim3, the prediction drawn is the aligned one: a half-scale copy lands on the truth."""
    motions = np.zeros((40, 6))
    motions[:, 0], motions[:, 5] = 0.02, 1.0
    gt_poses = relative_to_absolute(motions)
    motions[:, 5] = 0.5
    gt, pred = tmp_path / "gt.txt", tmp_path / "pred.txt"
    write_kitti_poses(gt, gt_poses)
    write_kitti_poses(pred, relative_to_absolute(motions))
    lines = {}
    for align in ("none", "sim3"):
        page = tmp_path / f"{align}.html"
        args = ["--gt", gt, "--pred", pred, "--origin", "10,20", "--align", align, "--map", page]
        result = CliRunner().invoke(vo_eval, [str(a) for a in args])
        assert result.exit_code == 0, result.output
        lines[align] = open_in_chromium(page, tmp_path / align, EVAL_PROBE)[1]["lines"]
    raw, aligned = lines["none"], lines["sim3"]
    np.testing.assert_allclose(aligned[TRACK_CLASS], aligned[GT_CLASS], atol=1e-8)  # ~1 mm
    assert ground_metres(raw[TRACK_CLASS][-1], raw[GT_CLASS][-1]) > 10.0
