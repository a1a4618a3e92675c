"""The model contract: graph file names, graph I/O names and shapes, metadata keys and manifest fields.

An exported model is a folder holding ``manifest.json``, ``head.onnx`` (with its external-data
file) and, for RAFT backends, ``encoder.onnx`` and ``update.onnx`` (the flow split so that each
frame is encoded once) or, as exports before the split wrote, ``flow.onnx``. DIS-backed models have
no flow graph: the runtime computes DIS with OpenCV using the settings recorded in the manifest.

Export writes what this module names; runtime/model/manifest.py parses and checks the manifest and
runtime/model/folder.py the folder's files against it.
"""

from __future__ import annotations

import json

from ..camera.intrinsics import KITTI_INTRINSICS, CameraIntrinsics
from .config import RAFT_MULTIPLE, ModelConfig

MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = "deepvo-onnx"
MANIFEST_VERSION = 1

FLOW_GRAPH_FILE = "flow.onnx"
ENCODER_GRAPH_FILE = "encoder.onnx"
UPDATE_GRAPH_FILE = "update.onnx"
HEAD_GRAPH_FILE = "head.onnx"

# Flow graph: two preprocessed frames (1, 3, H, W) in [-1, 1] -> flow (1, 2, H, W) in pixels.
FLOW_INPUTS = ("image1", "image2")
FLOW_OUTPUTS = ("flow",)
# RAFT's flow split in two, so that a stream encodes each frame once instead of twice.
# Encoder graph: one preprocessed frame (1, 3, H, W) -> its feature-encoder output ``features``
# and its context-encoder output ``context`` (before RAFT splits it into hidden state and
# context), both at 1/8 of the frame. Update graph: the previous frame's features and context and
# the current frame's features -> flow (1, 2, H, W) from the previous frame to the current one.
ENCODER_INPUTS = ("image",)
ENCODER_OUTPUTS = ("features", "context")
UPDATE_INPUTS = ("features1", "features2", "context1")
UPDATE_OUTPUTS = ("flow",)
# Channels of (features, context) per RAFT backend (torchvision's encoders), at 1/RAFT_MULTIPLE.
RAFT_ENCODER_CHANNELS = {"raft_small": (128, 160), "raft_large": (256, 256)}
# Head graph: one step with explicit LSTM state, each state tensor (layers, 1, hidden).
HEAD_INPUTS = ("flow", "h", "c")
HEAD_OUTPUTS = ("angles", "translations", "h_out", "c_out")

# Keys written into each graph's metadata_props so a graph describes itself.
META_FORMAT = "deepvo_format"
META_VERSION = "deepvo_format_version"
META_ROLE = "deepvo_role"
META_MODEL_CONFIG = "deepvo_model_config"
META_STATE_RESET = "deepvo_state_reset_period"
META_PRECISION = "deepvo_precision"

# Arithmetic of a graph's weights and activations. An int8 graph (vo-export --int8) has passed its
# own accuracy gate instead of the float32 parity tolerances; its manifest says so under
# "quantization", with the data it was calibrated on.
PRECISIONS = ("fp32", "int8")
# A graph may ship beside its alternative in the other precision ("alternatives": {role: {precision:
# entry}}), so the runtime picks per CPU (runtime/model/session.choose_precision) from one folder.

# The opsets the exporter writes and the runtime promises to run.
MIN_OPSET, MAX_OPSET = 17, 20
MAX_CAMERA = 3  # KITTI's image_0 .. image_3
GRAPH_ROLES = ("flow", "encoder", "update", "head")
GRAPH_FILES = {
    "flow": FLOW_GRAPH_FILE,
    "encoder": ENCODER_GRAPH_FILE,
    "update": UPDATE_GRAPH_FILE,
    "head": HEAD_GRAPH_FILE,
}
# The graphs that compute a RAFT model's flow: one flow graph, or the split encoder and update.
RAFT_FLOW_GRAPHS = (("flow",), ("encoder", "update"))
GRAPH_ENTRY_FIELDS = ("file", "sha256", "inputs", "outputs")


def state_reset_due(*, steps_since_reset: int, period: int) -> bool:
    """The manifest's reset rule: zero the LSTM state before a step once ``period`` steps ran since the last reset.

    ``period`` 0 means never (a stateful model). Every stepper (the runtime's session, the benches'
    PyTorch side) asks this, so they cannot disagree on when a reset happens.
    """
    return period > 0 and steps_since_reset >= period


PREPROCESSING = {
    "function": "deepvo.runtime.model.preprocess.preprocess_frame",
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
# Fields that older manifests lack, each with its documented fallback: every graph fp32 and
# nothing quantised, no alternative graphs; ``intrinsics`` (the training camera's K at the model's width x height)
# read as KITTI camera 0 resized; ``export`` (how the graphs were made) empty.
OPTIONAL_MANIFEST_FIELDS = ("precision", "quantization", "intrinsics", "export", "alternatives")


def fallback_intrinsics(config: ModelConfig) -> CameraIntrinsics:
    """The training camera of a manifest that does not record one: KITTI's camera 0 resized to the model.

    Every model exported before the field existed was trained on KITTI-format data (real KITTI or
    vo-synth, which renders with KITTI's camera), so this is the camera it saw.
    """
    return KITTI_INTRINSICS.scaled(width=config.width, height=config.height)


def flow_io_shapes(config: ModelConfig) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Expected (inputs, outputs) shapes of the flow graph."""
    image = [1, 3, config.height, config.width]
    return {"image1": image, "image2": image}, {"flow": [1, 2, config.height, config.width]}


def _raft_feature_shapes(config: ModelConfig) -> tuple[list[int], list[int]]:
    """(features, context) shapes of one frame's RAFT encoders."""
    features, context = RAFT_ENCODER_CHANNELS[config.flow.backend]
    grid = [config.height // RAFT_MULTIPLE, config.width // RAFT_MULTIPLE]
    return [1, features, *grid], [1, context, *grid]


def encoder_io_shapes(config: ModelConfig) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Expected (inputs, outputs) shapes of the split RAFT's encoder graph."""
    features, context = _raft_feature_shapes(config)
    return {"image": [1, 3, config.height, config.width]}, {"features": features, "context": context}


def update_io_shapes(config: ModelConfig) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Expected (inputs, outputs) shapes of the split RAFT's update graph."""
    features, context = _raft_feature_shapes(config)
    inputs = {"features1": features, "features2": features, "context1": context}
    return inputs, {"flow": [1, 2, config.height, config.width]}


def head_io_shapes(config: ModelConfig) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Expected (inputs, outputs) shapes of the head graph."""
    state = [config.num_layers, 1, config.hidden_size]
    inputs = {"flow": [1, 2, config.height, config.width], "h": state, "c": state}
    outputs = {"angles": [1, 3], "translations": [1, 3], "h_out": state, "c_out": state}
    return inputs, outputs


def io_shapes(role: str, config: ModelConfig) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Expected (inputs, outputs) shapes of the graph of ``role``."""
    shapes = {
        "flow": flow_io_shapes,
        "encoder": encoder_io_shapes,
        "update": update_io_shapes,
        "head": head_io_shapes,
    }
    return shapes[role](config)


def graph_metadata(
    role: str, config: ModelConfig, state_reset_period: int, *, precision: str = "fp32"
) -> dict[str, str]:
    """The metadata_props that let a graph file describe itself without its manifest (checked against it)."""
    return {
        META_FORMAT: MANIFEST_FORMAT,
        META_VERSION: str(MANIFEST_VERSION),
        META_ROLE: role,
        META_MODEL_CONFIG: json.dumps(config.to_dict(), sort_keys=True),
        META_STATE_RESET: str(state_reset_period),
        META_PRECISION: precision,
    }
