"""Trajectory files written while the stream runs: CSV, KITTI, TUM and GeoJSON.

Crash safety: the CSV, KITTI and TUM files (:mod:`.lines`) get one whole line per frame, written at
once and ``fsync``-ed every ``fsync_every`` frames. The GeoJSON file cannot be appended to, so it is
rewritten to a temporary file with a name unique to this run, in the target's folder, and renamed
over the old one (atomic) every ``geojson_every`` frames and at the end: at any moment it is the
last complete version. Its ``properties.complete`` is true only once the stream really ended.

A run's set of files is all or nothing: each regular output is written as ``NAME.part`` beside it
(beside a link's target), and only a run that ends (its stream's end, ``--max-frames``, or a stop
asked for by Ctrl-C/SIGTERM, whose GeoJSON says ``complete: false``) renames the parts over the
names, the GeoJSON last. Until then the previous set stays whole; a refused or failed run removes
its parts, except a write failure (a full disk, an I/O error), which keeps them, every line file cut
back to the end of the same frame, and says so. A killed run leaves its parts (whole rows, never a
finished name), and the next run on the prefix takes them over, but only a part that reads as one
(a regular file holding our header or rows): any other file at ``NAME.part`` is refused. Each part is
locked (``flock``) while it is written, so a second run writing the same files is refused instead of
interleaving. Pipes and devices (``/dev/stdout``, ``/dev/null``, a FIFO) have no part: they are written into.

The GeoJSON writer and its bounded polyline live in :mod:`.geojson`.
"""

from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import InputError, OutputError
from ..files import output_error
from ..poses.geodesy import CameraGeoreference
from ..poses.records import PoseRecord
from .geojson import MAX_GEOJSON_VERTICES, GeoJsonWriter
from .lines import CSV_COLUMNS, CSV_GEO_COLUMNS, CsvWriter, KittiWriter, LineWriter, TumWriter

OUTPUT_SUFFIXES = {"csv": ".csv", "geojson": ".geojson", "kitti": ".kitti.txt", "tum": ".tum.txt"}
# A run's files are written as NAME.part and renamed to NAME when the run ends.
PART_SUFFIX = ".part"
# A line file's part is judged by its first rows; a GeoJSON part is one whole document, read if no larger.
PART_HEAD_BYTES = 1 << 16
MAX_GEOJSON_PART_BYTES = 1 << 26
PART_FIELDS = {"kitti": 12, "tum": 8}


def part_path(path: Path) -> Path | None:
    """Where a run writes ``path`` until it ends: ``NAME.part`` beside the real file; None for a pipe or device."""
    path = Path(path)
    if path.exists() and not path.is_file():  # is_file follows links: a link to a file is a file
        return None
    real = Path(os.path.realpath(path))
    return real.with_name(real.name + PART_SUFFIX)


def _reads_as_our_part(key: str, data: bytes) -> bool:
    """Whether ``data`` (a part's start, or the whole GeoJSON) is what a run of ours writes as ``key``."""
    if not data:
        return True  # a run killed before its first row
    try:
        text = data.decode("utf-8")
        if key == "geojson":
            properties = json.loads(text)["features"][0]["properties"]
            return {"complete", "frames", "distance_m"} <= properties.keys()
    except (UnicodeDecodeError, ValueError, KeyError, IndexError, TypeError):
        return False
    lines = text.split("\n")[:-1]  # whole lines only: the last may be cut by the read
    if not lines:
        return False
    if key == "csv":
        return lines[0] in (",".join(CSV_COLUMNS), ",".join(CSV_COLUMNS + CSV_GEO_COLUMNS))
    try:
        return all(len([float(v) for v in line.split()]) == PART_FIELDS[key] for line in lines)
    except ValueError:
        return False


def check_part(key: str, part: Path) -> None:
    """Refuse to take over ``part`` unless it is a regular file that a (killed) run of ours wrote as ``key``."""
    try:
        info = os.lstat(part)
    except (FileNotFoundError, NotADirectoryError):
        return  # nothing to take over (opening it says why the folder is unusable)
    except OSError as exc:
        raise InputError(f"cannot check {part} ({exc.strerror or exc})") from None
    if stat.S_ISLNK(info.st_mode):
        what = "a symbolic link"
    elif not stat.S_ISREG(info.st_mode):
        what = "not a regular file"
    elif info.st_nlink != 1:  # our parts have one name; a second one is someone's file
        what = f"a file with {info.st_nlink} hard links"
    else:
        whole = key == "geojson" and info.st_size <= MAX_GEOJSON_PART_BYTES
        try:
            with open(part, "rb") as file:
                data = file.read() if whole else file.read(PART_HEAD_BYTES)
        except OSError as exc:
            raise InputError(f"cannot check {part} ({exc.strerror or exc})") from None
        if _reads_as_our_part(key, data):
            return
        what = f"not a {key} part that vo-run wrote"
    raise InputError(
        f"{part} exists and is {what}; a run takes over only the parts a killed run left, never a file it "
        "did not write: move it away or choose another --out"
    )


@dataclass(frozen=True)
class OutputPaths:
    """The four trajectory files; None skips one."""

    csv: Path | None = None
    geojson: Path | None = None
    kitti: Path | None = None
    tum: Path | None = None

    @classmethod
    def from_prefix(cls, prefix: Path, **overrides: Path | None) -> OutputPaths:
        """PREFIX.csv, PREFIX.geojson, PREFIX.kitti.txt, PREFIX.tum.txt, each replaced by an override given."""
        paths = {k: Path(f"{prefix}{suffix}") for k, suffix in OUTPUT_SUFFIXES.items()}
        paths.update({k: Path(v) for k, v in overrides.items() if v is not None})
        return cls(**paths)

    def items(self) -> list[tuple[str, Path]]:
        return [(k, p) for k in OUTPUT_SUFFIXES if (p := getattr(self, k)) is not None]


class TrajectoryWriters:
    """All requested outputs, written together per frame (all or nothing) and closed together.

    ``geo_properties`` None writes no GeoJSON. A ``placement`` is for records without lat_lon (no
    origin is known): it places the GeoJSON, and the CSV has no lat,lon columns.
    """

    def __init__(
        self,
        *,
        paths: OutputPaths,
        geo_properties: dict[str, Any] | None,
        fsync_every: int = 100,
        geojson_every: int = 25,
        max_vertices: int = MAX_GEOJSON_VERTICES,
        placement: CameraGeoreference | None = None,
    ) -> None:
        self.writers: list[LineWriter | GeoJsonWriter] = []
        self.rows = 0
        self._closed = False
        # Per writer, in order: (the real file its part is renamed over, or None for a pipe; the name given).
        self._finals: list[tuple[Path | None, Path]] = []
        named = dict(paths.items())
        # A leftover part is checked before any file is opened, so a refusal changes nothing.
        for key, path in named.items():
            if (part := part_path(path)) is not None and (key != "geojson" or geo_properties is not None):
                check_part(key, part)

        def open_part(key: str, make) -> None:
            part = part_path(named[key])
            self.writers.append(make(part if part is not None else named[key]))
            self._finals.append(
                (Path(os.path.realpath(named[key])) if part is not None else None, named[key])
            )

        try:
            if paths.csv is not None:
                with_geo = geo_properties is not None and placement is None
                open_part("csv", lambda p: CsvWriter(path=p, with_geo=with_geo, fsync_every=fsync_every))
            if paths.kitti is not None:
                open_part("kitti", lambda p: KittiWriter(path=p, fsync_every=fsync_every))
            if paths.tum is not None:
                open_part("tum", lambda p: TumWriter(path=p, fsync_every=fsync_every))
            if paths.geojson is not None and geo_properties is not None:
                open_part(
                    "geojson",
                    lambda p: GeoJsonWriter(
                        path=p,
                        properties=geo_properties,
                        every=geojson_every,
                        max_vertices=max_vertices,
                        placement=placement,
                    ),
                )
            # Every lock is held: only now are earlier runs' files cleared, so a refused run changes nothing.
            for writer in self.writers:
                if isinstance(writer, LineWriter):
                    writer.start()
        except BaseException:
            self.discard()
            raise
        self.paths = [named for _, named in self._finals]  # as the caller named them
        self.parts = [w.path for w in self.writers]  # where the rows are until the run ends

    def write(self, record: PoseRecord) -> None:
        """One row in every file, or (on a failed write or an interrupt part way) in none of them."""
        sizes = [w.size if isinstance(w, LineWriter) else 0 for w in self.writers]
        try:
            for writer in self.writers:
                writer.write(record)
        except BaseException as exc:
            for writer, size in zip(self.writers, sizes):
                if isinstance(writer, LineWriter):
                    try:
                        writer.truncate(size)
                    except OSError:
                        pass  # the error being raised already says this file is unusable
                else:
                    # Its last version on disk matches the rows kept (or is older, saying complete: false).
                    writer.abandon()
            if isinstance(exc, OutputError):
                kept = [str(w.path) for w, (final, _) in zip(self.writers, self._finals) if final is not None]
                raise OutputError(
                    f"{exc}; the first {self.rows} rows, all complete, are kept in {', '.join(kept) or 'none'}"
                    "; the previous outputs are unchanged"
                ) from None
            raise
        self.rows += 1

    def close(self, *, complete: bool = True) -> None:
        """End the run: close every part and rename it over its name (the GeoJSON, saying ``complete``, last).

        If a part cannot be closed, none is renamed: the parts stay and the first failure is raised.
        """
        if self._closed:
            return
        self._closed = True
        error: OutputError | None = None
        for writer in self.writers:
            try:
                writer.close(complete=complete)
            except OutputError as exc:
                error = error or exc
        if error is not None:
            raise error
        for writer, (final, _) in zip(self.writers, self._finals):
            if final is not None and writer.path.exists():  # a GeoJSON with no frame wrote nothing
                try:
                    os.replace(writer.path, final)
                except OSError as exc:
                    raise output_error(final, exc, "renaming the finished part over") from None

    def discard(self, *, keep_parts: bool = False) -> None:
        """End a refused or failed run: the names keep the previous set; the parts go (or stay, ``keep_parts``)."""
        if self._closed:
            return
        self._closed = True
        for writer, (final, _) in zip(self.writers, self._finals):
            try:
                if isinstance(writer, GeoJsonWriter) and not keep_parts:
                    writer.abandon()
                else:
                    writer.close(complete=False)
            except OutputError:
                pass  # the failure being raised is the news; the part goes or stays as it is
            if final is not None and not keep_parts:
                writer.path.unlink(missing_ok=True)  # ours: it was locked by this run

    def __enter__(self) -> TrajectoryWriters:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close(complete=True)
            return
        # Leaving by an exception: the run failed, and that exception is the news. A write failure
        # keeps the rows already whole in the parts; anything else leaves no trace.
        self.discard(keep_parts=issubclass(exc_type, OutputError) and self.rows > 0)
