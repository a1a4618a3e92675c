"""A run on a map: one self-contained HTML page (folium + Leaflet) that opens offline.

folium is an optional extra (``deepvo[map]``), imported only when a map is drawn. By default a
folium page links Leaflet, jQuery, Bootstrap, Font Awesome and two marker stylesheets from CDNs.
This page needs none of them but Leaflet, and carries Leaflet's JS and CSS inline, from the copy
vendored beside this module (``leaflet/``, npm ``leaflet`` 1.9.4 with its BSD-2-Clause license). So
the file works from disk with no network: the track, its markers, popups and the scale bar draw on
a plain background, and OpenStreetMap tiles appear behind them whenever the browser is online.

The track is drawn from the same WGS84 positions, rounded the same way, as the GeoJSON output,
with Leaflet's line simplification and clipping off, so every vertex given is a vertex drawn.
:func:`render_eval_map` draws vo-eval's ground truth and prediction the same way, on one page.
"""

from __future__ import annotations

import functools
import html
import math
from importlib.resources import files
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..files import atomic_write_text

LEAFLET_VERSION = "1.9.4"
# Class names on the SVG paths, for styling and for the browser test to find them.
TRACK_CLASS = "deepvo-track"
START_CLASS = "deepvo-start"
END_CLASS = "deepvo-end"
POPUP_CLASS = "deepvo-popup"
TRACK_COLOUR = "#d62728"
GT_CLASS = "deepvo-gt"
GT_COLOUR = "#1f77b4"
# With no tiles (offline) the map shows a plain light background instead of Leaflet's grey.
PAGE_CSS = (
    ".leaflet-container { background: #f4f3ef; }"
    ".deepvo-info { position: absolute; top: 10px; right: 10px; z-index: 1000; padding: 6px 10px;"
    " background: rgba(255, 255, 255, 0.9); border-radius: 4px; font: 13px/1.4 sans-serif;"
    " box-shadow: 0 1px 4px rgba(0, 0, 0, 0.3); }"
    ".deepvo-swatch { display: inline-block; width: 18px; height: 4px; margin: 0 6px 3px 0;"
    " vertical-align: middle; }"
)
# The automatic popup spacing aims at about this many popups along a track.
POPUPS_PER_TRACK = 25
COORDINATE_DIGITS = 9  # as in the GeoJSON: ~0.1 mm


def require_folium():
    """The folium module, or an InputError naming the extra to install."""
    try:
        import folium
    except ImportError:
        raise InputError("the map needs folium, which is not installed: pip install 'deepvo[map]'") from None
    return folium


def leaflet_assets() -> tuple[str, str]:
    """The vendored Leaflet (JavaScript, CSS) as text."""
    folder = files("deepvo.runtime.outputs.leaflet")
    # Bytes, decoded: read_text would turn the CSS's CRLF line ends into LF, and the copy would differ.
    return (folder / "leaflet.js").read_bytes().decode("utf-8"), (folder / "leaflet.css").read_bytes().decode(
        "utf-8"
    )


def popup_spacing(frames: int) -> int:
    """Frames between popups for a track of ``frames`` poses: 10, 20, 50, 100, ... for about 25 popups."""
    target = max(1.0, frames / POPUPS_PER_TRACK)
    decade = 10 ** math.floor(math.log10(target))
    step = next(m * decade for m in (1, 2, 5, 10) if m * decade >= target)
    return max(10, int(step))


def popup_rows(frames: np.ndarray, every: int) -> np.ndarray:
    """Indices of the rows that get a popup: the first row at or after each multiple of ``every`` frames.

    Frame numbers may have gaps (skipped frames, a decimated track), so a multiple that has no
    row of its own is represented by the next row.
    """
    if every < 1:
        raise InputError(f"the popup spacing must be a positive number of frames, got {every}")
    bucket = np.asarray(frames, dtype=np.int64) // every
    return np.flatnonzero(np.diff(bucket, prepend=-1) > 0)


def _popup_html(title: str, frame: int, time_s: float, distance_m: float, lat: float, lon: float) -> str:
    return (
        f"<b>{html.escape(title)}</b><br>frame {frame}<br>time {time_s:.2f} s<br>distance {distance_m:.1f} m"
        f"<br>{lat:.6f}, {lon:.6f}"
    )


def render_run_map(
    *,
    lat_lon: np.ndarray,
    frames: np.ndarray,
    times_s: np.ndarray,
    distance_m: np.ndarray,
    popup_every: int | None = None,
    title: str = "deepvo",
    note: str = "",
) -> str:
    """The HTML page of a track: (N, 2) WGS84 degrees and per-row frame number, time and distance.

    Start and end get markers with a popup each; every ``popup_every`` frames (default
    :func:`popup_spacing`) a small marker has a popup with the frame, time, distance and position.
    ``title`` and ``note`` (escaped) go into a box in the corner.
    """
    folium = require_folium()
    _, LayerCall = _folium_classes()
    lat_lon = np.round(np.asarray(lat_lon, dtype=np.float64), COORDINATE_DIGITS)
    n = len(lat_lon)
    if n == 0 or lat_lon.shape != (n, 2):
        raise InputError(f"a map needs (N, 2) latitude/longitude rows, N >= 1; got shape {lat_lon.shape}")
    if not (len(frames) == len(times_s) == len(distance_m) == n):
        raise InputError(
            f"a map needs one frame, time and distance per position; got {len(frames)}, {len(times_s)} and "
            f"{len(distance_m)} for {n} positions"
        )
    if not np.all(np.isfinite(lat_lon)):
        raise InputError("a map needs finite latitudes and longitudes")
    every = popup_every if popup_every is not None else popup_spacing(int(frames[-1]) + 1)
    rows = popup_rows(frames, every)  # checks ``every`` before any work

    info = html.escape(title) + (f"<br>{html.escape(note)}" if note else "")
    figure = _offline_page(folium, lat_lon, info)
    points = lat_lon.tolist()
    _polyline(folium, points, colour=TRACK_COLOUR, class_name=TRACK_CLASS).add_to(figure)

    def marker(k: int, name: str, **style) -> None:
        text = _popup_html(name, int(frames[k]), float(times_s[k]), float(distance_m[k]), *points[k])
        circle = folium.CircleMarker(points[k], fill_opacity=1.0, **style).add_to(figure)
        # folium's own Popup builds its content with jQuery, which this page leaves out.
        circle.add_child(LayerCall("bindPopup", text))

    for k in rows[(rows != 0) & (rows != n - 1)]:  # the start and end markers have popups of their own
        marker(k, "pose", radius=4, color="#333333", weight=1, fill_color="#ffffff", class_name=POPUP_CLASS)
    marker(0, "start", radius=8, color="#ffffff", weight=2, fill_color="#2ca02c", class_name=START_CLASS)
    marker(n - 1, "end", radius=8, color="#ffffff", weight=2, fill_color="#111111", class_name=END_CLASS)
    _fit(figure, lat_lon)
    return figure.get_root().render()


def save_run_map(path: str | Path, **track) -> Path:
    """Write :func:`render_run_map`'s page to ``path``, atomically (a reader sees the old page or the new one)."""
    return atomic_write_text(path, render_run_map(**track))


def render_eval_map(
    *, gt_lat_lon: np.ndarray, pred_lat_lon: np.ndarray, title: str = "deepvo", lines: tuple[str, ...] = ()
) -> str:
    """The HTML page of a scored trajectory: the ground truth and the prediction, (N, 2) WGS84 degrees each.

    One polyline each (ground truth blue, prediction red) with an end marker each, one start
    marker at the ground truth's first pose, and a box with ``title``, the legend and ``lines``
    (the metrics; escaped).
    """
    folium = require_folium()
    _, LayerCall = _folium_classes()
    tracks = {}
    for name, rows in (("ground truth", gt_lat_lon), ("prediction", pred_lat_lon)):
        rows = np.round(np.asarray(rows, dtype=np.float64), COORDINATE_DIGITS)
        if len(rows) == 0 or rows.shape != (len(rows), 2) or not np.all(np.isfinite(rows)):
            raise InputError(
                f"the {name} needs (N, 2) finite latitude/longitude rows, N >= 1; got {rows.shape}"
            )
        tracks[name] = rows
    legend = "".join(
        f'<br><span class="deepvo-swatch" style="background: {colour}"></span>{name}'
        for name, colour in (("ground truth", GT_COLOUR), ("prediction", TRACK_COLOUR))
    )
    info = html.escape(title) + legend + "".join(f"<br>{html.escape(line)}" for line in lines)
    everything = np.concatenate(list(tracks.values()))
    figure = _offline_page(folium, everything, info)
    # The truth drawn wider, under the prediction, so that it shows where the two coincide.
    for rows, colour, class_name, weight in (
        (tracks["ground truth"], GT_COLOUR, GT_CLASS, 7),
        (tracks["prediction"], TRACK_COLOUR, TRACK_CLASS, 3),
    ):
        _polyline(folium, rows.tolist(), colour=colour, class_name=class_name, weight=weight).add_to(figure)
    ends = [
        (tracks["ground truth"][0], "start", "#2ca02c", START_CLASS),
        (tracks["ground truth"][-1], "ground truth end", GT_COLOUR, END_CLASS),
        (tracks["prediction"][-1], "prediction end", TRACK_COLOUR, END_CLASS),
    ]
    for point, text, fill, class_name in ends:
        circle = folium.CircleMarker(
            point.tolist(),
            radius=8,
            color="#ffffff",
            weight=2,
            fill_color=fill,
            fill_opacity=1.0,
            class_name=class_name,
        ).add_to(figure)
        circle.add_child(LayerCall("bindPopup", f"<b>{text}</b><br>{point[0]:.6f}, {point[1]:.6f}"))
    _fit(figure, everything)
    return figure.get_root().render()


def save_eval_map(path: str | Path, **tracks) -> Path:
    """Write :func:`render_eval_map`'s page to ``path``, atomically."""
    return atomic_write_text(path, render_eval_map(**tracks))


def _offline_page(folium, lat_lon: np.ndarray, info_html: str):
    """A map centred on ``lat_lon`` with Leaflet inline, the page's style and the corner box."""
    OfflineMap, _ = _folium_classes()
    figure = OfflineMap(
        location=lat_lon.mean(axis=0).tolist(), tiles="OpenStreetMap", control_scale=True, max_zoom=19
    )
    root = figure.get_root()
    leaflet_js, leaflet_css = leaflet_assets()
    root.header.add_child(_verbatim(folium, "<style>", leaflet_css, "</style>"), name="leaflet_css")
    root.header.add_child(_verbatim(folium, "<script>", leaflet_js, "</script>"), name="leaflet")
    root.header.add_child(_verbatim(folium, "<style>", PAGE_CSS, "</style>"), name="deepvo_css")
    root.html.add_child(
        _verbatim(folium, '<div class="deepvo-info">', info_html, "</div>"), name="deepvo_info"
    )
    return figure


def _polyline(folium, points: list, *, colour: str, class_name: str, weight: int = 4):
    # smoothFactor 0 and noClip: Leaflet would otherwise drop vertices closer than a pixel or off screen.
    return folium.PolyLine(
        points, color=colour, weight=weight, opacity=0.9, smooth_factor=0, no_clip=True, class_name=class_name
    )


def _fit(figure, lat_lon: np.ndarray) -> None:
    """Open on the whole of ``lat_lon``; not animated, so the page opens on it, not on a zoom towards it."""
    _, LayerCall = _folium_classes()
    bounds = [lat_lon.min(axis=0).tolist(), lat_lon.max(axis=0).tolist()]
    figure.add_child(LayerCall("fitBounds", bounds, {"padding": [30, 30], "maxZoom": 19, "animate": False}))


def _verbatim(folium, opening: str, text: str, closing: str):
    """An element that writes ``text`` as it is: an Element's own string would be parsed as a Jinja template."""
    element = folium.Element(opening + "{{ this.text }}" + closing)
    element.text = text
    return element


@functools.cache
def _folium_classes():
    """(OfflineMap, LayerCall): folium's Map without CDN links, and one Leaflet method call on a parent."""
    folium = require_folium()
    from branca.element import MacroElement
    from jinja2 import Template

    class OfflineMap(folium.Map):
        """A folium Map that links no CDN asset: Leaflet comes inline (see the module docstring)."""

        default_js: list = []
        default_css: list = []
        glyphicons_css = ""  # folium >= 0.20 inlines Bootstrap 3's glyph font, which loads from a CDN

    class LayerCall(MacroElement):
        """``parent.method(*args)`` in the page's script, the arguments as JSON."""

        _template = Template(
            "{% macro script(this, kwargs) %}"
            "{{ this._parent.get_name() }}.{{ this.method }}({{ this.args|map('tojson')|join(', ') }});"
            "{% endmacro %}"
        )

        def __init__(self, method: str, *args) -> None:
            super().__init__()
            self._name = "LayerCall"
            self.method = method
            self.args = args

    return OfflineMap, LayerCall
