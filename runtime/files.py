"""File I/O every deepvo package shares: atomic whole-file writes, and image decoding.

The rules of every file deepvo writes:

* a whole file is written to a temporary file in the target's own folder (a name unique to this
  call, so concurrent writers never share one) and renamed over the target: a reader sees the old
  file or the new one, never half of one;
* only regular files are ``fsync``-ed: pipes, ``/dev/null`` and terminals cannot be, and need not be;
* a target that is not a regular file is never replaced: a directory is refused, and a pipe or
  device (``/dev/stdout``, ``/dev/null``) is written into, not renamed over;
* new files get the usual ``0666 & ~umask`` mode, not ``mkstemp``'s private 0600.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError, OutputError


def umask() -> int:
    """The process's umask (reading it means setting it, so it is set straight back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def default_file_mode() -> int:
    return 0o666 & ~umask()


def is_regular_fd(fd: int) -> bool:
    return stat.S_ISREG(os.fstat(fd).st_mode)


def sync_fd(fd: int) -> None:
    """``fsync`` a regular file; pipes, terminals and devices are left alone (fsync fails on them)."""
    if is_regular_fd(fd):
        os.fsync(fd)


def check_file_target(path: str | Path, *, what: str = "output") -> None:
    """Refuse a target that exists as a directory (before any work, not at the first write)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} {path}: expected a file name, got an existing directory")


def _identity(path: Path) -> tuple[str, tuple[int, int] | None]:
    """What a path really names: its resolved spelling, and (device, inode) when it exists."""
    try:
        st = path.stat()
        inode = (st.st_dev, st.st_ino)
    except OSError:
        inode = None
    return os.path.realpath(path), inode


def check_output_paths(
    outputs: list[tuple[str, Path]],
    *,
    protected_files: list[Path] = (),
    protected_dirs: list[Path] = (),
) -> None:
    """Refuse, before any work, outputs that are directories, name one file twice, or name an input.

    ``outputs`` are (option, path) pairs. ``protected_files`` must not be written (a source video,
    a pose file being scored); nothing may be written inside ``protected_dirs`` (an image folder,
    a KITTI sequence, the model). Links and hard links count as the file they name. ``/dev/null``
    may be named more than once.
    """
    seen: dict[object, str] = {}
    protected = [(p, _identity(Path(p))) for p in protected_files]
    dirs = [os.path.realpath(d) for d in protected_dirs]
    for option, path in outputs:
        path = Path(path)
        check_file_target(path, what=option)
        real, inode = _identity(path)
        if real != os.devnull:
            for ident in (real, inode):
                if ident is not None and ident in seen:
                    raise InputError(
                        f"{option} {path} is the same file as {seen[ident]}; expected distinct outputs"
                    )
            seen[real] = f"{option} {path}"
            if inode is not None:
                seen[inode] = f"{option} {path}"
        for source, (source_real, source_inode) in protected:
            if real == source_real or (inode is not None and inode == source_inode):
                raise InputError(f"{option} {path} would overwrite the input {source}; choose another output")
        for folder in dirs:
            if os.path.commonpath([real, folder]) == folder:
                raise InputError(
                    f"{option} {path} is inside the input folder {folder}; choose another output"
                )


def _describe(exc: OSError) -> str:
    return exc.strerror or str(exc)


def write_all(fd: int, payload: bytes) -> None:
    """``os.write`` until every byte is out (a pipe or a signal may take a part at a time)."""
    view = memoryview(payload)
    while view:
        view = view[os.write(fd, view) :]


def atomic_write_bytes(path: str | Path, payload: bytes, *, sync: bool = True) -> Path:
    """Write ``payload`` as the whole of ``path``: a unique temporary file beside it, synced, then renamed.

    A pipe or device at ``path`` is written into directly; a directory is refused. Any failure
    removes the temporary file and leaves ``path`` as it was; disk errors are an :class:`OutputError`.
    ``sync=False`` skips the fsync, for files that are checked when read and rebuilt when lost
    (flow-cache entries): the rename still makes them whole or absent.
    """
    path = Path(path)
    check_file_target(path)
    if path.exists() and not path.is_file():
        # /dev/stdout, a FIFO, /dev/null: not ours to replace, only to write into.
        try:
            fd = os.open(path, os.O_WRONLY)
            try:
                write_all(fd, payload)
            finally:
                os.close(fd)
        except OSError as exc:
            raise OutputError(f"cannot write {path} ({_describe(exc)})") from None
        return path
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise OutputError(f"cannot write {path} ({_describe(exc)})") from None
    try:
        try:
            os.fchmod(fd, default_file_mode())
            write_all(fd, payload)
            if sync:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"cannot write {path} ({_describe(exc)})") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str, *, sync: bool = True) -> Path:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"), sync=sync)


def read_image(path: str | Path) -> np.ndarray | None:
    """Decode an image file as stored (gray and 16-bit survive); None if it cannot be decoded."""
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def output_error(path: Path, exc: OSError, doing: str) -> OutputError:
    """The one-line error for an output that could not be written (``doing`` is e.g. "writing")."""
    return OutputError(f"{doing} {path} failed ({exc.strerror or exc})")
