"""An export's model folder as written: each graph with its external data, ``manifest.json``, and the
staged folder that replaces ``--out`` only once the export in it is complete and checked."""

from __future__ import annotations

import json
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import onnx

from deepvo.runtime.errors import ContractError, InputError
from deepvo.runtime.files import atomic_write_text, default_file_mode, umask
from deepvo.runtime.model.contract import GRAPH_FILES, MANIFEST_FILE, MANIFEST_FORMAT, io_shapes
from deepvo.runtime.model.folder import sha256_file
from deepvo.runtime.model.manifest import GraphEntry, Manifest

# Tensors above this many bytes go to the graph's external-data file: every weight matrix, while
# the small shape constants stay inline where onnx tools can read them.
EXTERNAL_DATA_THRESHOLD = 1024


def graph_io(model: onnx.ModelProto) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """(inputs, outputs) {name: shape} as the graph itself declares them."""

    def shapes(values) -> dict[str, list[int]]:
        return {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim] for v in values}

    return shapes(model.graph.input), shapes(model.graph.output)


def save_graph(
    graph: onnx.ModelProto, folder: Path, *, role: str, config, file: str | None = None
) -> tuple[GraphEntry, dict[str, int]]:
    """Write ``graph`` as ``file`` (default: ``role``'s) and its external data in ``folder``, checked; -> its entry and {file: bytes}."""
    file = file or GRAPH_FILES[role]
    data_file = f"{file}.data"
    for stale in (folder / file, folder / data_file):
        # onnx appends external data to an existing file; a re-save (the int8 head) starts afresh.
        stale.unlink(missing_ok=True)
    onnx.save_model(
        graph,
        str(folder / file),
        save_as_external_data=True,
        all_tensors_to_one_file=True,
        location=data_file,
        size_threshold=EXTERNAL_DATA_THRESHOLD,
    )
    # The path form: the checker then reads the external data and checks it too.
    onnx.checker.check_model(str(folder / file), full_check=True)
    inputs, outputs = graph_io(graph)
    expected = io_shapes(role, config)
    if (inputs, outputs) != expected:
        raise ContractError(f"exported {file} has I/O {inputs} -> {outputs}, the contract expects {expected}")
    files = [file] + ([data_file] if (folder / data_file).is_file() else [])
    for f in files:
        # onnx writes external data owner-only; the graph and its weights should be equally readable.
        (folder / f).chmod(default_file_mode())
    entry = GraphEntry(
        file=file, sha256={f: sha256_file(folder / f) for f in files}, inputs=inputs, outputs=outputs
    )
    return entry, {f: (folder / f).stat().st_size for f in files}


def write_manifest(folder: str | Path, manifest: Manifest) -> None:
    """Write ``manifest.json`` whole (a rename), so a reader never sees half of it."""
    atomic_write_text(Path(folder) / MANIFEST_FILE, json.dumps(manifest.to_dict(), indent=2) + "\n")


def foreign_entries(out: Path) -> list[str] | None:
    """What in folder ``out`` an export did not write: None if it is ours (or empty) to replace.

    Ours means a manifest whose ``format`` is deepvo's, beside nothing but the files it lists: a
    folder of someone else's files that happens to hold a ``manifest.json`` is never ours.
    """
    names = sorted(p.name for p in out.iterdir())
    if not names:
        return None
    try:
        data = json.loads((out / MANIFEST_FILE).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return names
    graphs = data.get("graphs") if isinstance(data, dict) else None
    if not isinstance(graphs, dict) or data.get("format") != MANIFEST_FORMAT:
        return names
    alternatives = data.get("alternatives") or {}
    if not isinstance(alternatives, dict) or not all(isinstance(v, dict) for v in alternatives.values()):
        return names
    entries = [
        *graphs.values(),
        *(entry for by_precision in alternatives.values() for entry in by_precision.values()),
    ]
    listed = {MANIFEST_FILE}
    for entry in entries:
        if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), dict):
            return names
        listed.update(str(name) for name in entry["sha256"])
        listed.add(str(entry.get("file")))
    foreign = [
        name
        for name in names
        if name not in listed or (out / name).is_symlink() or not (out / name).is_file()
    ]
    return foreign or None


def check_replaceable(out: Path) -> None:
    """Refuse an ``out`` that exists and is not an earlier export or an empty folder, touching nothing."""
    if not out.exists() and not out.is_symlink():
        return
    if out.is_symlink() or not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder; refusing to replace it")
    foreign = foreign_entries(out)
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise InputError(
            f"--out {out} exists and is not a deepvo export (it holds {shown}, which no deepvo manifest "
            "there lists); refusing to replace it"
        )


@contextmanager
def staged_folder(out: str | Path) -> Iterator[Path]:
    """A new folder beside ``out`` that replaces ``out`` only when the block completes.

    The export is written into ``.NAME.*.partial`` and renamed into place at the end, so a
    crash or a failed parity check never leaves a folder that looks like a complete export; an
    earlier export is moved aside first and removed after the swap.
    """
    out = Path(out)
    check_replaceable(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    except OSError as exc:
        raise InputError(f"cannot write an export at {out} ({exc.strerror or exc})") from None
    # mkdtemp makes a private folder; the export should get the permissions any new folder gets.
    staging.chmod(0o777 & ~umask())
    try:
        yield staging
        check_replaceable(out)  # again: the export took minutes, and someone may have written there since
        old = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.old") if out.exists() else None
        if old is not None:
            out.rename(old)
        try:
            staging.rename(out)
        except OSError:
            if old is not None:
                old.rename(out)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
