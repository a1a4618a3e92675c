"""vo-run's optional views of a run: the map and the plot (drawn at the end), the flow preview and the debug video.

:class:`RunViews` checks them before any work, feeds them while the run streams and writes them at
the end; the trajectory files themselves are writers.TrajectoryWriters'.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

from ..errors import InputError
from ..poses.records import PoseRecord
from . import debug_video, flow_preview, maps, plots
from .recorder import TrackRecorder


class RunViews:
    """The views asked for (a None path: not wanted); the map defaults to ``PREFIX.html`` with an origin."""

    def __init__(
        self,
        *,
        map_path: Path | None,
        map_every: int | None,
        plot: Path | None,
        preview_path: Path | None,
        video_path: Path | None,
        georeferenced: bool,
    ) -> None:
        if map_every is not None and not (math.isfinite(map_every) and map_every > 0):
            raise InputError(f"--map-every must be a positive finite number, got {map_every}")
        if map_path is not None and not georeferenced:
            raise InputError("--map needs --origin LAT,LON: a map shows where the track is on the globe")
        if map_path is not None:
            maps.require_folium()
        if plot is not None:
            plots.plot_format(plot)
            plots.require_matplotlib()
        if video_path is not None:
            debug_video.check_video_path(video_path)
        self.map_path, self.map_every, self.plot = map_path, map_every, plot
        self.preview_path, self.video_path = preview_path, video_path
        self.georeferenced = georeferenced
        self.note: str | None = None  # why the default map is not drawn
        self.recorder = self.sampler = self.video = None

    def default_map(self, prefix: Path) -> None:
        """With an origin and no --map, the map is PREFIX.html where folium is installed."""
        if self.georeferenced and self.map_path is None:
            try:
                maps.require_folium()
                self.map_path = Path(f"{prefix}.html")
            except InputError as exc:
                self.note = f"map skipped: {exc}"

    def paths(self) -> dict[str, Path]:
        """Option -> path of each view to write, for the check that no output overwrites another or an input."""
        views = {
            "--map": self.map_path,
            "--plot": self.plot,
            "--flow-preview": self.preview_path,
            "--debug-video": self.video_path,
        }
        return {option: path for option, path in views.items() if path is not None}

    def observer(self) -> Callable | None:
        """What track() shows each frame, its pose and its flow: the preview and the video, once they exist."""
        if self.preview_path is None and self.video_path is None:
            return None
        return lambda *row: [view(*row) for view in (self.sampler, self.video) if view is not None]

    def start(self, *, estimator, fps: float | None) -> debug_video.DebugVideo | None:
        """Make the views once the source is open; returns the debug video (a context manager) if any."""
        if self.map_path is not None or self.plot is not None:
            self.recorder = TrackRecorder()
        if self.preview_path is not None:
            self.sampler = flow_preview.FlowSampler()
        if self.video_path is not None:
            self.video = debug_video.DebugVideo(path=self.video_path, estimator=estimator, fps=fps)
        return self.video

    def write(self, pose: PoseRecord) -> None:
        if self.recorder is not None:
            self.recorder.write(pose)

    def finish(
        self, stats, *, name: str, heading_deg: float | None, warn: Callable[[str], None]
    ) -> list[Path]:
        """Write the end-of-run views from the run's ``stats`` (RunStats); returns the paths written."""
        frames, distance_m, interrupted = stats.frames, stats.distance_m, stats.interrupted
        written = []
        if self.sampler is not None and self.sampler.kept:
            written.append(
                flow_preview.save_flow_preview(self.preview_path, self.sampler, title=f"deepvo: {name}")
            )
        elif self.sampler is not None:
            warn("no flow preview: the stream had fewer than two usable frames")
        if self.recorder is None or not self.recorder.poses:
            return written
        recorded = self.recorder.track()
        note = f"{frames} frames, {distance_m:.1f} m" + (", interrupted" if interrupted else "")
        if self.map_path is not None and recorded.lat_lon is not None:
            written.append(
                maps.save_run_map(
                    self.map_path,
                    lat_lon=recorded.lat_lon,
                    frames=recorded.frames,
                    times_s=recorded.times_s,
                    distance_m=recorded.distance_m,
                    popup_every=self.map_every,
                    title=f"deepvo: {name}",
                    note=note,
                )
            )
        if self.plot is not None:
            written.append(
                plots.save_run_plot(
                    self.plot,
                    positions_xyz=recorded.positions_xyz,
                    times_s=recorded.times_s,
                    distance_m=recorded.distance_m,
                    frames=frames,
                    heading_deg=heading_deg,
                    marks=recorded.marks,
                    title=name,
                )
            )
        return written
