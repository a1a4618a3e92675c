"""An exported model folder, opened: its manifest read and every graph file checked against it.

Every file a graph references (its external data included, read from the graph itself) must carry a
sha256 in the manifest and lie inside the folder, and each graph's own metadata (format, role, model
config, state reset period, precision) must agree with the manifest. Any breach is a ContractError.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from ..errors import ContractError, InputError
from .config import ModelConfig
from .contract import (
    MANIFEST_FILE,
    MANIFEST_FORMAT,
    MANIFEST_VERSION,
    META_FORMAT,
    META_MODEL_CONFIG,
    META_PRECISION,
    META_ROLE,
    META_STATE_RESET,
    META_VERSION,
)
from .manifest import GraphEntry, Manifest, check_member_name
from .onnx_scan import GraphScan, scan_graph


def sha256_file(path: str | Path) -> str:
    """The file's sha256 in lowercase hex, read in 1 MiB blocks: a graph's weights need not fit in memory."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _check_graph_scan(
    manifest: Manifest, role: str, entry: GraphEntry, scan: GraphScan, where: str, *, precision: str
) -> None:
    """The graph's external files are hashed, and its metadata says what the manifest says."""
    for location in scan.external_files:
        check_member_name(where, location)
        if location not in entry.sha256:
            raise ContractError(
                f"{where}: the graph reads external data from {location}, which has no sha256 in the manifest"
            )
    meta = scan.metadata
    if META_FORMAT not in meta:
        raise ContractError(f"{where}: the graph carries no deepvo metadata; not a graph vo-export wrote")
    expected = {
        META_FORMAT: MANIFEST_FORMAT,
        META_VERSION: str(MANIFEST_VERSION),
        META_ROLE: role,
        META_STATE_RESET: str(manifest.state_reset_period),
    }
    for key, value in expected.items():
        if meta.get(key) != value:
            raise ContractError(
                f"{where}: graph metadata {key} is {meta.get(key)!r}, the manifest says {value!r}"
            )
    # Older graphs carry no precision; those are float32.
    if meta.get(META_PRECISION, "fp32") != precision:
        raise ContractError(
            f"{where}: graph metadata {META_PRECISION} is {meta.get(META_PRECISION, 'fp32')!r}, "
            f"the manifest says {precision!r}"
        )
    try:
        graph_config = ModelConfig.from_dict(json.loads(meta.get(META_MODEL_CONFIG, "")))
    except (ValueError, ContractError, InputError):
        raise ContractError(f"{where}: graph metadata {META_MODEL_CONFIG} is not a model config") from None
    if graph_config != manifest.model:
        raise ContractError(
            f"{where}: the graph was exported for {graph_config.flow.backend} {graph_config.width}x"
            f"{graph_config.height} hidden {graph_config.hidden_size}, the manifest says "
            f"{manifest.model.flow.backend} {manifest.model.width}x{manifest.model.height} hidden "
            f"{manifest.model.hidden_size}"
        )


def load_manifest(model_dir: str | Path, *, verify_hashes: bool = True) -> Manifest:
    """Read and check a model folder: manifest version, graph files present and unmodified, I/O shapes."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise InputError(
            f"model folder {model_dir} does not exist (export one with `vo-export RUN --out DIR`)"
        )
    path = model_dir / MANIFEST_FILE
    if not path.is_file():
        raise ContractError(f"{model_dir}: no {MANIFEST_FILE}; not an exported deepvo model")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ContractError(f"{path}: unreadable manifest ({exc})") from None
    manifest = Manifest.from_dict(data, source=str(path))
    root = model_dir.resolve()
    checked: set[str] = set()  # files two graphs share (an alternative's) are hashed once
    graphs = [(role, manifest.precision_of(role), entry) for role, entry in manifest.graphs.items()]
    graphs += [(role, p, e) for role, entries in manifest.alternatives.items() for p, e in entries.items()]
    for role, precision, entry in graphs:
        what = role if precision == manifest.precision_of(role) else f"{precision} {role}"
        expected_in, expected_out = manifest.expected_io(role)
        if entry.inputs != expected_in or entry.outputs != expected_out:
            raise ContractError(
                f"{path}: {what} graph I/O {entry.inputs} -> {entry.outputs} does not match the model config, "
                f"expected {expected_in} -> {expected_out}"
            )
        if entry.file not in entry.sha256:
            raise ContractError(f"{path}: {what} graph file {entry.file} has no sha256 in the manifest")
        for name, digest in entry.sha256.items():
            file = model_dir / name
            if not file.is_file():
                raise ContractError(f"{model_dir}: {what} graph file {name} is missing")
            if not file.resolve().is_relative_to(root):
                raise ContractError(f"{model_dir}: {what} graph file {name} leads outside the model folder")
            if verify_hashes and name not in checked and sha256_file(file) != digest:
                raise ContractError(
                    f"{model_dir}: {name} does not match its sha256 in the manifest (modified?)"
                )
            checked.add(name)
        where = f"{model_dir / entry.file}"
        _check_graph_scan(
            manifest, role, entry, scan_graph(model_dir / entry.file), where, precision=precision
        )
    return manifest
