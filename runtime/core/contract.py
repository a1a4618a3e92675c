"""The model contract: graph I/O names and the manifest that export writes and the runtime checks.

An exported model is a folder holding ``manifest.json``, ``head.onnx`` (with its external-data
file) and, for RAFT backends, ``flow.onnx``. DIS-backed models have no flow graph: the runtime
computes DIS with OpenCV using the settings recorded in the manifest.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import ModelConfig
from .errors import ContractError, InputError

MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = "deepvo-onnx"
MANIFEST_VERSION = 1

FLOW_GRAPH_FILE = "flow.onnx"
HEAD_GRAPH_FILE = "head.onnx"

# Flow graph: two preprocessed frames (1, 3, H, W) in [-1, 1] -> flow (1, 2, H, W) in pixels.
FLOW_INPUTS = ("image1", "image2")
FLOW_OUTPUTS = ("flow",)
# Head graph: one step with explicit LSTM state, each state tensor (layers, 1, hidden).
HEAD_INPUTS = ("flow", "h", "c")
HEAD_OUTPUTS = ("angles", "translations", "h_out", "c_out")

# Keys written into each graph's metadata_props so a graph describes itself.
META_FORMAT = "deepvo_format"
META_VERSION = "deepvo_format_version"
META_ROLE = "deepvo_role"
META_MODEL_CONFIG = "deepvo_model_config"
META_STATE_RESET = "deepvo_state_reset_period"


def state_reset_due(*, steps_since_reset: int, period: int) -> bool:
    """The manifest's reset rule: zero the LSTM state before a step once ``period`` steps ran since the last reset.

    ``period`` 0 means never (a stateful model). Every stepper (the runtime's session, the benches'
    PyTorch side) asks this, so they cannot disagree on when a reset happens.
    """
    return period > 0 and steps_since_reset >= period


PREPROCESSING = {
    "function": "deepvo.runtime.core.preprocess.preprocess_frame",
    "color": "RGB",
    "layout": "CHW",
    "range": [-1.0, 1.0],
}

MANIFEST_FIELDS = (
    "format",
    "format_version",
    "model",
    "camera",
    "state_reset_period",
    "preprocessing",
    "graphs",
    "opset",
    "versions",
    "parity",
    "created",
)


def flow_io_shapes(config: ModelConfig) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Expected (inputs, outputs) shapes of the flow graph."""
    image = [1, 3, config.height, config.width]
    return {"image1": image, "image2": image}, {"flow": [1, 2, config.height, config.width]}


def head_io_shapes(config: ModelConfig) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Expected (inputs, outputs) shapes of the head graph."""
    state = [config.num_layers, 1, config.hidden_size]
    inputs = {"flow": [1, 2, config.height, config.width], "h": state, "c": state}
    outputs = {"angles": [1, 3], "translations": [1, 3], "h_out": state, "c_out": state}
    return inputs, outputs


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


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

    @property
    def has_flow_graph(self) -> bool:
        return "flow" in self.graphs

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
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "manifest") -> Manifest:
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
        try:
            graphs = {k: GraphEntry(**v) for k, v in data["graphs"].items()}
        except TypeError as exc:
            raise ContractError(f"{source}: malformed graph entry ({exc})") from None
        model = ModelConfig.from_dict(data["model"])
        if "head" not in graphs:
            raise ContractError(f"{source}: expected a 'head' graph, got {sorted(graphs)}")
        if model.flow.is_raft != ("flow" in graphs):
            raise ContractError(
                f"{source}: backend {model.flow.backend} expects {'a' if model.flow.is_raft else 'no'} flow graph, "
                f"got graphs {sorted(graphs)}"
            )
        return cls(
            model=model,
            camera=int(data["camera"]),
            state_reset_period=int(data["state_reset_period"]),
            graphs=graphs,
            opset=int(data["opset"]),
            versions=dict(data["versions"]),
            parity=data["parity"],
            created=str(data["created"]),
            preprocessing=dict(data["preprocessing"]),
            export=dict(data.get("export") or {}),
        )

    def expected_io(self, role: str) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
        return flow_io_shapes(self.model) if role == "flow" else head_io_shapes(self.model)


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
    for role, entry in manifest.graphs.items():
        expected_in, expected_out = manifest.expected_io(role)
        if entry.inputs != expected_in or entry.outputs != expected_out:
            raise ContractError(
                f"{path}: {role} graph I/O {entry.inputs} -> {entry.outputs} does not match the model config, "
                f"expected {expected_in} -> {expected_out}"
            )
        if entry.file not in entry.sha256:
            raise ContractError(f"{path}: {role} graph file {entry.file} has no sha256 in the manifest")
        for name, digest in entry.sha256.items():
            file = model_dir / name
            if not file.is_file():
                raise ContractError(f"{model_dir}: {role} graph file {name} is missing")
            if verify_hashes and sha256_file(file) != digest:
                raise ContractError(
                    f"{model_dir}: {name} does not match its sha256 in the manifest (modified?)"
                )
    return manifest
