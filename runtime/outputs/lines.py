"""The line files: CSV, KITTI and TUM, one whole line per frame, each locked against a second writer.

Crash safety: each file gets one whole line per frame, written at once (one ``write`` system call, so
a ``kill -9`` leaves whole lines only) and ``fsync``-ed every ``fsync_every`` frames against power loss
(regular files only: pipes, ``/dev/null`` and ``/dev/stdout`` are written and never synced).

CSV columns: ``frame,time_s,x,y,z,qw,qx,qy,qz,yaw,pitch,roll,motion,scale`` and, with a known origin,
``lat,lon``. ``frame`` is the source's frame index: there is one row per source frame, so the CSV,
KITTI and TUM files line up with the source's numbering (and a KITTI ground truth) even where a
frame could not be used. ``time_s`` is seconds, ``x y z`` the camera position in metres in the
frame-0 camera frame (x right, y down, z forward), ``qw..qz`` the rotation of T_world_cam as a
unit quaternion, ``yaw pitch roll`` the same rotation as intrinsic YXZ Euler angles in
**degrees** (the project's convention, radians inside), ``motion`` how the row's pose was
obtained (``records.MOTIONS``), ``scale`` where its step's length came from (``records.SCALES``:
ground, carried, head, none) and ``lat lon`` WGS84 degrees.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

import numpy as np

from ..errors import InputError, OutputError
from ..files import default_file_mode, is_regular_fd, output_error, sync_fd, write_all
from ..poses.formats import format_kitti_row, format_tum_row
from ..poses.records import PoseRecord
from ..poses.se3 import matrix_to_euler, matrix_to_quaternion_wxyz

CSV_COLUMNS = (
    "frame", "time_s", "x", "y", "z", "qw", "qx", "qy", "qz", "yaw", "pitch", "roll", "motion", "scale"
)  # fmt: skip
CSV_GEO_COLUMNS = ("lat", "lon")


class LineWriter:
    """A text file written one whole line per frame, locked against a second writer, truncatable to a row."""

    def __init__(self, *, path: Path, fsync_every: int = 0) -> None:
        """Open and lock ``path``; nothing in it changes until :meth:`start` (or the first row)."""
        self.path = Path(path)
        self.fsync_every = fsync_every
        self.rows = 0
        self.size = 0  # bytes of complete rows on disk
        self.started = False
        self._fd: int | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.created = not self.path.exists()
            # No O_TRUNC: the lock must be ours before an earlier run's rows are cleared.
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC, default_file_mode())
        except OSError as exc:
            raise InputError(f"cannot write {self.path} ({exc.strerror or exc})") from None
        self.regular = is_regular_fd(fd)
        if self.regular:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise OutputError(
                    f"{self.path} is being written by another run; refusing to write it at the same time"
                ) from None
        self._fd = fd

    def header(self) -> str | None:
        """The file's first line, if it has one."""
        return None

    def start(self) -> None:
        """Clear an earlier run's rows (the lock is ours now) and write the header."""
        self.started = True
        if self.regular:
            try:
                os.ftruncate(self._fd, 0)
            except OSError as exc:
                raise output_error(self.path, exc, "truncating") from None
        header = self.header()
        if header is not None:
            self._write_line(header)

    def _write_line(self, line: str) -> None:
        data = (line + "\n").encode("utf-8")
        try:
            write_all(self._fd, data)
        except OSError as exc:
            self.truncate(self.size)
            raise output_error(self.path, exc, "writing") from None
        self.size += len(data)

    def truncate(self, size: int) -> None:
        """Cut the file back to ``size`` bytes (the end of a complete row); pipes cannot be, and are not."""
        if self.regular and self._fd is not None:
            os.ftruncate(self._fd, size)
            os.lseek(self._fd, size, os.SEEK_SET)  # a later row goes right after, not past a hole
            self.size = size

    def write(self, record: PoseRecord) -> None:
        if not self.started:
            self.start()
        self._write_line(self.format(record))
        self.rows += 1
        if self.fsync_every and self.rows % self.fsync_every == 0:
            self.sync()

    def sync(self) -> None:
        try:
            sync_fd(self._fd)
        except OSError as exc:
            raise output_error(self.path, exc, "syncing") from None

    def format(self, record: PoseRecord) -> str:
        raise TypeError(f"{type(self).__name__} does not format rows")

    def close(self, *, complete: bool = True) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        if not self.started:
            # Opened (and locked) but never begun: a file this run created goes again, untouched ones stay.
            if self.created:
                self.path.unlink(missing_ok=True)
            os.close(fd)
            return
        try:
            sync_fd(fd)
        except OSError as exc:
            raise output_error(self.path, exc, "syncing") from None
        finally:
            os.close(fd)


class CsvWriter(LineWriter):
    """The human-readable trajectory: position, quaternion, YXZ angles in degrees, motion and lat/lon."""

    def __init__(self, *, path: Path, with_geo: bool, fsync_every: int = 0) -> None:
        super().__init__(path=path, fsync_every=fsync_every)
        self.with_geo = with_geo

    def header(self) -> str:
        return ",".join(CSV_COLUMNS + (CSV_GEO_COLUMNS if self.with_geo else ()))

    def format(self, record: PoseRecord) -> str:
        T = record.T_world_cam
        x, y, z = T[:3, 3]
        qw, qx, qy, qz = matrix_to_quaternion_wxyz(T[:3, :3])
        yaw, pitch, roll = np.degrees(matrix_to_euler(T[:3, :3]))
        fields = [str(record.frame), f"{record.time_s:.6f}"]
        fields += [f"{v:.6f}" for v in (x, y, z)] + [f"{v:.9f}" for v in (qw, qx, qy, qz)]
        fields += [f"{v:.6f}" for v in (yaw, pitch, roll)] + [record.motion, record.scale]
        if self.with_geo:
            if record.lat_lon is None:
                raise ValueError("a CSV with lat,lon columns needs lat_lon in every record")
            fields += [f"{v:.9f}" for v in record.lat_lon]
        return ",".join(fields)


class KittiWriter(LineWriter):
    """KITTI pose file: 12 floats (T_world_cam's top 3x4, row-major) per line, one line per frame."""

    def format(self, record: PoseRecord) -> str:
        return format_kitti_row(record.T_world_cam)


class TumWriter(LineWriter):
    """TUM trajectory: ``t tx ty tz qx qy qz qw`` per line."""

    def format(self, record: PoseRecord) -> str:
        return format_tum_row(record.time_s, record.T_world_cam)
