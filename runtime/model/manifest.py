"""The manifest of an exported model, parsed: every field checked by type and range.

The runtime trusts nothing in ``manifest.json``: a field of the wrong type, out of range, or naming
a file outside the model folder is a ContractError, as is a graph set the model's backend cannot run.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import PurePosixPath
from typing import Any

from ..camera.intrinsics import CameraIntrinsics
from ..errors import ContractError, InputError
from .config import ModelConfig
from .contract import (
    GRAPH_ENTRY_FIELDS,
    GRAPH_ROLES,
    MANIFEST_FIELDS,
    MANIFEST_FORMAT,
    MANIFEST_VERSION,
    MAX_CAMERA,
    MAX_OPSET,
    MIN_OPSET,
    PRECISIONS,
    PREPROCESSING,
    RAFT_FLOW_GRAPHS,
    fallback_intrinsics,
    io_shapes,
)

_SHA256 = re.compile(r"[0-9a-f]{64}")


@dataclass(frozen=True)
class GraphEntry:
    """One graph file of an exported model, with the files it needs and their hashes."""

    file: str
    sha256: dict[str, str]
    inputs: dict[str, list[int]]
    outputs: dict[str, list[int]]


@dataclass(frozen=True)
class Manifest:
    """The parsed ``manifest.json`` of an exported model folder."""

    model: ModelConfig
    camera: int
    state_reset_period: int
    graphs: dict[str, GraphEntry]
    opset: int
    versions: dict[str, str] = field(default_factory=dict)
    parity: dict[str, Any] | None = None
    created: str = ""
    preprocessing: dict[str, Any] = field(default_factory=lambda: dict(PREPROCESSING))
    # How the graphs were made (exporter, seconds, bytes per file): informative, never checked.
    export: dict[str, Any] = field(default_factory=dict)
    # {role: "int8"} for the graphs that are not float32 (manifest.json lists every graph).
    precision: dict[str, str] = field(default_factory=dict)
    # {role: {"method", "calibration": {"source", "flow_fields"}, "gate": report}} for each int8 graph.
    quantization: dict[str, Any] | None = None
    # The training camera at the model's resolution; None (older manifests) reads as the fallback.
    intrinsics: CameraIntrinsics | None = None
    # {role: {precision: entry}}: the same graph in another precision, e.g. the int8 head beside the fp32 one.
    alternatives: dict[str, dict[str, GraphEntry]] = field(default_factory=dict)

    @property
    def training_camera(self) -> CameraIntrinsics:
        """K of the camera the model was trained on, at the model's width x height."""
        return self.intrinsics if self.intrinsics is not None else fallback_intrinsics(self.model)

    @property
    def has_flow_graph(self) -> bool:
        """The flow comes from ONNX graphs (RAFT, whole or split), not from OpenCV's DIS."""
        return any(role in self.graphs for role in ("flow", "encoder", "update"))

    @property
    def split_flow(self) -> bool:
        """RAFT as an encoder graph run once per frame and an update graph run once per pair."""
        return "encoder" in self.graphs

    def precision_of(self, role: str) -> str:
        return self.precision.get(role, "fp32")

    def precisions_of(self, role: str) -> tuple[str, ...]:
        """Every precision the folder holds a ``role`` graph in, the main graph's first."""
        return (self.precision_of(role), *self.alternatives.get(role, {}))

    def graph(self, role: str, precision: str | None = None) -> GraphEntry:
        """The ``role`` graph in ``precision`` (None: the main one); a precision the folder lacks is an InputError."""
        if precision is None or precision == self.precision_of(role):
            return self.graphs[role]
        if precision not in self.alternatives.get(role, {}):
            raise InputError(
                f"this model has its {role} graph in {' and '.join(self.precisions_of(role))} only, not {precision}"
            )
        return self.alternatives[role][precision]

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": MANIFEST_FORMAT,
            "format_version": MANIFEST_VERSION,
            "model": self.model.to_dict(),
            "camera": self.camera,
            "state_reset_period": self.state_reset_period,
            "preprocessing": self.preprocessing,
            "graphs": {k: vars(v) for k, v in self.graphs.items()},
            "opset": self.opset,
            "versions": self.versions,
            "parity": self.parity,
            "created": self.created,
            "export": self.export,
            "precision": {role: self.precision_of(role) for role in self.graphs},
            "quantization": self.quantization,
            "intrinsics": None if self.intrinsics is None else self.intrinsics.to_dict(),
            "alternatives": {
                role: {precision: vars(entry) for precision, entry in entries.items()}
                for role, entries in self.alternatives.items()
            },
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "manifest") -> Manifest:
        """Parse a manifest, checking every field's type and range; any breach is a ContractError."""
        if not isinstance(data, dict):
            raise ContractError(f"{source}: expected a JSON object, got {type(data).__name__}")
        if data.get("format") != MANIFEST_FORMAT:
            raise ContractError(f"{source}: expected format {MANIFEST_FORMAT!r}, got {data.get('format')!r}")
        if data.get("format_version") != MANIFEST_VERSION:
            raise ContractError(
                f"{source}: expected manifest version {MANIFEST_VERSION}, got {data.get('format_version')!r}"
            )
        missing = [k for k in MANIFEST_FIELDS if k not in data]
        if missing:
            raise ContractError(f"{source}: missing manifest fields {', '.join(missing)}")
        camera = _integer(source, "camera", data["camera"], low=0, high=MAX_CAMERA)
        period = _integer(source, "state_reset_period", data["state_reset_period"], low=0)
        opset = _integer(source, "opset", data["opset"], low=MIN_OPSET, high=MAX_OPSET)
        _require(source, "model", data["model"], dict, "an object")
        model = ModelConfig.from_dict(data["model"])
        graphs = _graph_entries(source, data["graphs"])
        versions = _require(source, "versions", data["versions"], dict, "an object of strings")
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in versions.items()):
            raise ContractError(
                f"{source}: versions must map names to version strings, got {versions!r:.100}"
            )
        if data["parity"] is not None:
            _require(source, "parity", data["parity"], dict, "an object or null")
        created = _require(source, "created", data["created"], str, "a string")
        preprocessing = _require(source, "preprocessing", data["preprocessing"], dict, "an object")
        if preprocessing != PREPROCESSING:
            raise ContractError(
                f"{source}: preprocessing {preprocessing!r} is not the one this runtime implements, {PREPROCESSING!r}"
            )
        export = data.get("export") or {}
        _require(source, "export", export, dict, "an object")
        if "head" not in graphs:
            raise ContractError(f"{source}: expected a 'head' graph, got {sorted(graphs)}")
        flow_graphs = tuple(role for role in GRAPH_ROLES if role in graphs and role != "head")
        if model.flow.is_raft and flow_graphs not in RAFT_FLOW_GRAPHS:
            expected = " or ".join(" + ".join(g) for g in RAFT_FLOW_GRAPHS)
            raise ContractError(
                f"{source}: backend {model.flow.backend} expects the flow graphs {expected} beside the head, "
                f"got graphs {sorted(graphs)}"
            )
        if not model.flow.is_raft and flow_graphs:
            raise ContractError(
                f"{source}: backend {model.flow.backend} expects no flow graph (the runtime runs OpenCV), "
                f"got graphs {sorted(graphs)}"
            )
        precision, quantization = _check_precision(data, graphs, source=source)
        alternatives = _alternative_entries(data, graphs, precision, quantization, source=source)
        intrinsics = None
        if data.get("intrinsics") is not None:
            _require(source, "intrinsics", data["intrinsics"], dict, "an object")
            for key, value in data["intrinsics"].items():
                _require(source, f"intrinsics.{key}", value, (int, float), "a number")
            try:
                intrinsics = CameraIntrinsics.from_dict(data["intrinsics"])
            except InputError as exc:
                raise ContractError(f"{source}: bad intrinsics ({exc})") from None
            if (intrinsics.width, intrinsics.height) != (model.width, model.height):
                raise ContractError(
                    f"{source}: intrinsics are for {intrinsics.width}x{intrinsics.height}, expected the model's "
                    f"{model.width}x{model.height}"
                )
        return cls(
            model=model,
            camera=camera,
            state_reset_period=period,
            graphs=graphs,
            opset=opset,
            versions=dict(versions),
            parity=data["parity"],
            created=created,
            preprocessing=dict(preprocessing),
            export=dict(export),
            precision=precision,
            quantization=quantization,
            intrinsics=intrinsics,
            alternatives=alternatives,
        )

    def expected_io(self, role: str) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
        return io_shapes(role, self.model)


def _check_precision(
    data: dict[str, Any], graphs: dict[str, GraphEntry], *, source: str
) -> tuple[dict[str, str], dict[str, Any] | None]:
    """The manifest's precision per graph, and for every int8 graph the data it was calibrated on."""
    precision = data.get("precision") or {}
    if not isinstance(precision, dict) or set(precision) - set(graphs):
        raise ContractError(
            f"{source}: expected precision {{role: precision}} for graphs {sorted(graphs)}, got {precision!r}"
        )
    for role, value in precision.items():
        if value not in PRECISIONS:
            raise ContractError(
                f"{source}: {role} graph precision must be one of {', '.join(PRECISIONS)}, got {value!r}"
            )
    quantization = data.get("quantization")
    if quantization is not None and not isinstance(quantization, dict):
        raise ContractError(
            f"{source}: expected quantization to be an object or null, got {type(quantization).__name__}"
        )
    for role in (r for r, value in precision.items() if value == "int8"):
        _check_calibration(quantization, role, what=f"int8 {role} graph", source=source)
    return {role: value for role, value in precision.items() if value != "fp32"}, quantization


def _check_calibration(quantization: dict[str, Any] | None, role: str, *, what: str, source: str) -> None:
    """An int8 graph's quantization.ROLE.calibration names its source and a positive count of flow fields."""
    entry = (quantization or {}).get(role)
    calibration = entry.get("calibration") if isinstance(entry, dict) else None
    if not (
        isinstance(calibration, dict)
        and isinstance(calibration.get("source"), str)
        and calibration["source"]
        and type(calibration.get("flow_fields")) is int
        and calibration["flow_fields"] > 0
    ):
        raise ContractError(
            f"{source}: {what} needs quantization.{role}.calibration with a source and a positive "
            f"flow_fields count, got {calibration!r}"
        )


def _alternative_entries(
    data: dict[str, Any],
    graphs: dict[str, GraphEntry],
    precision: dict[str, str],
    quantization: dict[str, Any] | None,
    *,
    source: str,
) -> dict[str, dict[str, GraphEntry]]:
    """The ``alternatives`` field: per role of ``graphs``, entries in precisions other than the main graph's.

    The runtime may pick an int8 alternative on its own, so each must come with its calibration and
    a gate report that passed.
    """
    value = data.get("alternatives")
    if value is None:
        return {}
    _require(source, "alternatives", value, dict, "an object {role: {precision: graph entry}}")
    alternatives: dict[str, dict[str, GraphEntry]] = {}
    for role, entries in value.items():
        if role not in graphs:
            raise ContractError(
                f"{source}: alternatives for {role!r}, which is not one of the graphs {sorted(graphs)}"
            )
        where = f"alternatives.{role}"
        _require(source, where, entries, dict, "an object {precision: graph entry}")
        main = precision.get(role, "fp32")
        for name in entries:
            if name not in PRECISIONS or name == main:
                raise ContractError(
                    f"{source}: {where} must name precisions of {', '.join(PRECISIONS)} other than the main "
                    f"graph's {main}, got {name!r}"
                )
        parsed = {
            name: _graph_entries(f"{source}: {where}", {role: entry})[role] for name, entry in entries.items()
        }
        for name, entry in parsed.items():
            if entry.file == graphs[role].file:
                raise ContractError(f"{source}: {where}.{name} names the main graph's file {entry.file}")
            if name == "int8":
                _check_calibration(quantization, role, what=f"int8 {role} alternative", source=source)
                gate = ((quantization or {}).get(role) or {}).get("gate")
                if not (isinstance(gate, dict) and gate.get("passed") is True):
                    raise ContractError(
                        f"{source}: int8 {role} alternative needs quantization.{role}.gate with passed: true "
                        f"(its accuracy gate's report), got {gate!r:.100}"
                    )
        if parsed:
            alternatives[role] = parsed
    return alternatives


def _require(source: str, name: str, value: Any, kind: type, expected: str) -> Any:
    if not isinstance(value, kind) or isinstance(value, bool):
        raise ContractError(f"{source}: {name} must be {expected}, got {type(value).__name__} {value!r:.60}")
    return value


def _integer(source: str, name: str, value: Any, *, low: int, high: int | None = None) -> int:
    """A JSON integer (not a bool, not 4.0) within [low, high]."""
    span = f"from {low} to {high}" if high is not None else f">= {low}"
    _require(source, name, value, int, f"an integer {span}")
    if value < low or (high is not None and value > high):
        raise ContractError(f"{source}: {name} must be an integer {span}, got {value}")
    return value


def check_member_name(source: str, name: Any) -> str:
    """A file name a manifest may list: relative, inside the model folder (no absolute path, no ``..``)."""
    _require(source, "a graph file name", name, str, "a string")
    path = PurePosixPath(name)
    if not name or path.is_absolute() or "\\" in name or any(part in ("", "..") for part in path.parts):
        raise ContractError(f"{source}: file name {name!r} must be a relative path inside the model folder")
    return name


def _shapes(source: str, what: str, value: Any) -> dict[str, list[int]]:
    _require(source, what, value, dict, "an object of shapes")
    for name, shape in value.items():
        if not (
            isinstance(shape, list) and all(isinstance(d, int) and not isinstance(d, bool) for d in shape)
        ):
            raise ContractError(f"{source}: {what} {name!r} must be a list of integers, got {shape!r:.60}")
    return value


def _graph_entries(source: str, value: Any) -> dict[str, GraphEntry]:
    _require(source, "graphs", value, dict, f"an object with graphs {' and '.join(GRAPH_ROLES)}")
    graphs = {}
    for role, entry in value.items():
        where = f"{source}: graph {role!r}"
        if role not in GRAPH_ROLES:
            raise ContractError(f"{where} is not one of {', '.join(GRAPH_ROLES)}")
        if not isinstance(entry, dict) or sorted(entry) != sorted(GRAPH_ENTRY_FIELDS):
            got = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
            raise ContractError(
                f"{where}: malformed graph entry, expected fields {GRAPH_ENTRY_FIELDS}, got {got}"
            )
        file = check_member_name(where, entry["file"])
        hashes = _require(where, "sha256", entry["sha256"], dict, "an object of file name -> sha256")
        for name, digest in hashes.items():
            check_member_name(where, name)
            if not (isinstance(digest, str) and _SHA256.fullmatch(digest)):
                raise ContractError(
                    f"{where}: sha256 of {name} must be 64 lowercase hex digits, got {digest!r:.80}"
                )
        graphs[role] = GraphEntry(
            file=file,
            sha256=dict(hashes),
            inputs=_shapes(where, "inputs", entry["inputs"]),
            outputs=_shapes(where, "outputs", entry["outputs"]),
        )
    return graphs
