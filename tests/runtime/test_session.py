"""onnxruntime sessions against the contract, provider choice, and the odometer's rolling state.

The graphs are built with the onnx helper API (no torch): a flow graph whose flow is
``image2[:, :2] - image1[:, :2]``, a split RAFT whose flow is the difference of the two frames'
means, and a head whose outputs expose its state, so every expected value is known in closed form.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)
from onnx import TensorProto, helper  # noqa: E402

from deepvo.runtime.errors import ContractError, InputError  # noqa: E402
from deepvo.runtime.model import session as session_module  # noqa: E402
from deepvo.runtime.model.config import FlowConfig, ModelConfig  # noqa: E402
from deepvo.runtime.model.contract import (  # noqa: E402
    ENCODER_GRAPH_FILE,
    FLOW_GRAPH_FILE,
    HEAD_GRAPH_FILE,
    UPDATE_GRAPH_FILE,
    flow_io_shapes,
    graph_metadata,
    head_io_shapes,
    io_shapes,
)
from deepvo.runtime.model.flow_dis import DisFlow  # noqa: E402
from deepvo.runtime.model.session import (  # noqa: E402
    GraphSession,
    NonFiniteOutput,
    VisualOdometer,
    resolve_providers,
)

RAFT = ModelConfig(width=128, height=128, flow=FlowConfig(backend="raft_small", iters=2), hidden_size=4)
DIS = ModelConfig(width=64, height=64, flow=FlowConfig(backend="dis", dis_preset="fast"), hidden_size=4)
CPU_ONLY = ["CPUExecutionProvider"]
WITH_CUDA = ["CUDAExecutionProvider", "CPUExecutionProvider"]


def value_info(name: str, shape: list[int]):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def checked(graph, metadata: dict[str, str] | None = None) -> bytes:
    """A graph (with the given metadata_props) as a checked opset-17 model file's bytes."""
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    helper.set_model_props(model, metadata or {})
    onnx.checker.check_model(model)
    return model.SerializeToString()


def ints(name: str, values: list[int]):
    return helper.make_tensor(name, TensorProto.INT64, [len(values)], values)


def graph(name: str, nodes: list, inputs: dict, outputs: dict, constants: list):
    """A float graph with the given {name: shape} inputs and outputs."""
    inputs_info = [value_info(n, s) for n, s in inputs.items()]
    outputs_info = [value_info(n, s) for n, s in outputs.items()]
    return helper.make_graph(nodes, name, inputs_info, outputs_info, constants)


def flow_graph(config: ModelConfig):
    """flow = image2[:, :2] - image1[:, :2]."""
    inputs, outputs = flow_io_shapes(config)
    nodes = [
        helper.make_node("Slice", ["image1", "zero", "two", "one"], ["a"]),
        helper.make_node("Slice", ["image2", "zero", "two", "one"], ["b"]),
        helper.make_node("Sub", ["b", "a"], ["flow"]),
    ]
    constants = [ints("zero", [0]), ints("two", [2]), ints("one", [1])]
    return graph("flow", nodes, inputs, outputs, constants)


def encoder_graph(config: ModelConfig):
    """features = mean(image) and context = 2 mean(image), each filled into its contract shape."""
    inputs, outputs = io_shapes("encoder", config)
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["mean"], keepdims=0),
        helper.make_node("Expand", ["mean", "features_shape"], ["features"]),
        helper.make_node("Mul", ["mean", "two_f"], ["double"]),
        helper.make_node("Expand", ["double", "context_shape"], ["context"]),
    ]
    constants = [
        helper.make_tensor("two_f", TensorProto.FLOAT, [], [2.0]),
        ints("features_shape", outputs["features"]),
        ints("context_shape", outputs["context"]),
    ]
    return graph("encoder", nodes, inputs, outputs, constants)


def update_graph(config: ModelConfig):
    """flow = mean(features2) - mean(context1) / 2: the current frame's mean less the previous frame's."""
    inputs, outputs = io_shapes("update", config)
    nodes = [
        helper.make_node("ReduceMean", ["features2"], ["current"], keepdims=0),
        helper.make_node("ReduceMean", ["context1"], ["previous2"], keepdims=0),
        helper.make_node("Mul", ["previous2", "half_f"], ["previous"]),
        helper.make_node("Sub", ["current", "previous"], ["difference"]),
        # features1 is an input the graph must read; it contributes 0 * its mean.
        helper.make_node("ReduceMean", ["features1"], ["features1_mean"], keepdims=0),
        helper.make_node("Mul", ["features1_mean", "zero_f"], ["features1_zero"]),
        helper.make_node("Add", ["difference", "features1_zero"], ["with_features1"]),
        helper.make_node("Expand", ["with_features1", "flow_shape"], ["flow"]),
    ]
    constants = [
        helper.make_tensor("half_f", TensorProto.FLOAT, [], [0.5]),
        helper.make_tensor("zero_f", TensorProto.FLOAT, [], [0.0]),
        ints("flow_shape", outputs["flow"]),
    ]
    return graph("update", nodes, inputs, outputs, constants)


def head_graph(config: ModelConfig):
    """h_out = h + 1 (steps since the last reset), c_out = c + mean(flow); angles and translations
    are the first three entries of layer 0 of h_out and c_out."""
    inputs, outputs = head_io_shapes(config)
    state = [config.num_layers, config.hidden_size]
    nodes = [
        helper.make_node("Add", ["h", "one_f"], ["h_out"]),
        helper.make_node("ReduceMean", ["flow"], ["flow_mean"], keepdims=0),
        helper.make_node("Add", ["c", "flow_mean"], ["c_out"]),
        helper.make_node("Reshape", ["h_out", "state_2d"], ["h_2d"]),
        helper.make_node("Reshape", ["c_out", "state_2d"], ["c_2d"]),
        helper.make_node("Slice", ["h_2d", "starts", "ends"], ["angles"]),
        helper.make_node("Slice", ["c_2d", "starts", "ends"], ["translations"]),
    ]
    constants = [
        helper.make_tensor("one_f", TensorProto.FLOAT, [], [1.0]),
        ints("state_2d", state),
        ints("starts", [0, 0]),
        ints("ends", [1, 3]),
    ]
    return graph("head", nodes, inputs, outputs, constants)


@pytest.fixture
def write_model(model_folder_writer):
    """``write_model(folder, config, *, state_reset_period=0)``: the closed-form head, and flow graph for RAFT."""

    def write(folder: Path, config: ModelConfig, *, state_reset_period: int = 0, split: bool = False) -> Path:
        files = {
            "head": {
                HEAD_GRAPH_FILE: checked(
                    head_graph(config), graph_metadata("head", config, state_reset_period)
                )
            }
        }
        if config.flow.is_raft and split:
            for role, file, graph in (
                ("encoder", ENCODER_GRAPH_FILE, encoder_graph),
                ("update", UPDATE_GRAPH_FILE, update_graph),
            ):
                files[role] = {file: checked(graph(config), graph_metadata(role, config, state_reset_period))}
        elif config.flow.is_raft:
            metadata = graph_metadata("flow", config, state_reset_period)
            files["flow"] = {FLOW_GRAPH_FILE: checked(flow_graph(config), metadata)}
        model_folder_writer(folder, config=config, files=files, state_reset_period=state_reset_period)
        return folder

    return write


def frames(config: ModelConfig, count: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, (3, config.height, config.width)).astype(np.float32) for _ in range(count)]


@pytest.fixture
def cpu_only(monkeypatch):
    monkeypatch.setattr(session_module.ort, "get_available_providers", lambda: CPU_ONLY)


def test_unknown_provider():
    with pytest.raises(InputError, match="unknown provider 'tpu'; expected one of auto, cpu, cuda"):
        resolve_providers("tpu")


def test_cuda_unavailable_is_an_input_error(cpu_only):
    with pytest.raises(InputError, match="provider cuda is not available .* install onnxruntime-gpu"):
        resolve_providers("cuda")


def test_auto_falls_back_to_cpu(cpu_only):
    assert resolve_providers("auto") == CPU_ONLY
    assert resolve_providers("cpu") == CPU_ONLY


def test_cuda_keeps_cpu_as_the_fallback(monkeypatch):
    monkeypatch.setattr(session_module.ort, "get_available_providers", lambda: WITH_CUDA)
    assert resolve_providers("auto") == WITH_CUDA
    assert resolve_providers("cuda") == WITH_CUDA
    assert resolve_providers("cpu") == CPU_ONLY


def test_graph_session_checks_names_and_shapes(tmp_path):
    (tmp_path / "head.onnx").write_bytes(checked(head_graph(RAFT)))
    inputs, outputs = head_io_shapes(RAFT)
    session = GraphSession(
        path=tmp_path / "head.onnx", expected_inputs=inputs, expected_outputs=outputs, provider="cpu"
    )
    assert session.providers == CPU_ONLY
    wrong_hidden = {**inputs, "h": [2, 1, 8]}
    with pytest.raises(ContractError, match="head.onnx: expected inputs .* got"):
        GraphSession(
            path=tmp_path / "head.onnx",
            expected_inputs=wrong_hidden,
            expected_outputs=outputs,
            provider="cpu",
        )
    renamed = {("hidden" if k == "h_out" else k): v for k, v in outputs.items()}
    with pytest.raises(ContractError, match="expected outputs"):
        GraphSession(
            path=tmp_path / "head.onnx", expected_inputs=inputs, expected_outputs=renamed, provider="cpu"
        )


def test_graph_session_rejects_an_unloadable_graph(tmp_path):
    (tmp_path / "head.onnx").write_bytes(b"not a graph")
    inputs, outputs = head_io_shapes(RAFT)
    with pytest.raises(ContractError, match="onnxruntime cannot load the graph"):
        GraphSession(path=tmp_path / "head.onnx", expected_inputs=inputs, expected_outputs=outputs)


def test_odometer_with_an_unavailable_provider(write_model, tmp_path, cpu_only):
    with pytest.raises(InputError, match="provider cuda is not available"):
        VisualOdometer(model_dir=write_model(tmp_path, RAFT), provider="cuda")


def test_odometer_runs_the_flow_graph_and_feeds_the_state_back(write_model, tmp_path):
    odometer = VisualOdometer(model_dir=write_model(tmp_path, RAFT), provider="cpu")
    assert odometer.flow_session is not None and odometer.dis is None
    sequence = frames(RAFT, 4)
    odometer.prime(sequence[0])
    expected_c = 0.0
    for step, (prev, curr) in enumerate(zip(sequence, sequence[1:]), start=1):
        motion, flow = odometer.step(curr)
        np.testing.assert_allclose(flow[0], curr[:2] - prev[:2], atol=1e-6)
        expected_c += float(np.mean(curr[:2] - prev[:2], dtype=np.float64))
        np.testing.assert_allclose(motion[:3], step)
        np.testing.assert_allclose(motion[3:], expected_c, atol=1e-5)
    assert odometer.steps_since_reset == 3
    # Each step records where its time went, for vo-run's latency report.
    assert set(odometer.last_step_s) == {"flow", "head"} and all(v > 0 for v in odometer.last_step_s.values())


def test_split_raft_encodes_each_frame_once_and_pairs_it_with_the_previous(write_model, tmp_path):
    odometer = VisualOdometer(model_dir=write_model(tmp_path, RAFT, split=True), provider="cpu")
    assert odometer.flow_session is None and odometer.dis is None
    encoded = []
    run = odometer.encoder_session.run
    odometer.encoder_session.run = lambda feeds: encoded.append(feeds["image"]) or run(feeds)
    sequence = frames(RAFT, 4, seed=3)
    odometer.prime(sequence[0])
    for prev, curr in zip(sequence, sequence[1:]):
        motion, flow = odometer.step(curr)
        # The previous frame's context and the current frame's features: flow = mean(curr) - mean(prev).
        expected = float(np.mean(curr, dtype=np.float64) - np.mean(prev, dtype=np.float64))
        assert flow.shape == (1, 2, RAFT.height, RAFT.width)
        np.testing.assert_allclose(flow, expected, atol=1e-6)
        assert abs(expected) > 1e-4  # the frames differ, so a swapped pair would show
    assert len(encoded) == len(sequence)  # once per frame, not twice per pair
    for frame, fed in zip(sequence, encoded):
        np.testing.assert_array_equal(fed[0], frame)


def test_step_needs_a_primed_frame(write_model, tmp_path):
    odometer = VisualOdometer(model_dir=write_model(tmp_path, RAFT), provider="cpu")
    with pytest.raises(InputError, match="call prime\\(\\) with the first frame"):
        odometer.step(frames(RAFT, 1)[0])


def test_dis_model_computes_flow_with_opencv(write_model, tmp_path):
    odometer = VisualOdometer(model_dir=write_model(tmp_path, DIS), provider="cpu")
    assert odometer.flow_session is None and odometer.dis.preset == "fast"
    first, second = frames(DIS, 2)
    odometer.prime(first)
    _, flow = odometer.step(second)
    np.testing.assert_array_equal(flow[0], DisFlow(preset="fast")(first, second))


def test_state_resets_every_period_steps(write_model, tmp_path):
    odometer = VisualOdometer(model_dir=write_model(tmp_path, DIS, state_reset_period=3), provider="cpu")
    flow = np.ones((1, 2, DIS.height, DIS.width), np.float32)
    yaws = [odometer.head_step(flow)[0] for _ in range(8)]
    # The reset comes before the step that would exceed the period, so each run of steps is exactly 3.
    assert yaws == [1, 2, 3, 1, 2, 3, 1, 2]


def test_no_reset_without_a_period(write_model, tmp_path):
    odometer = VisualOdometer(model_dir=write_model(tmp_path, DIS, state_reset_period=0), provider="cpu")
    flow = np.zeros((1, 2, DIS.height, DIS.width), np.float32)
    assert [odometer.head_step(flow)[0] for _ in range(5)] == [1, 2, 3, 4, 5]


def test_a_callers_head_state_is_its_own(write_model, tmp_path):
    odometer = VisualOdometer(model_dir=write_model(tmp_path, DIS, state_reset_period=3), provider="cpu")
    flow = np.ones((1, 2, DIS.height, DIS.width), np.float32)
    a, b = odometer.new_head_state(), odometer.new_head_state()
    assert [odometer.head_step(flow, a)[0] for _ in range(2)] == [1, 2]
    # Another state and the odometer's own start from zero; a goes on, reset after its period.
    assert odometer.head_step(flow, b)[0] == 1 and odometer.head_step(flow)[0] == 1
    assert [odometer.head_step(flow, a)[0] for _ in range(2)] == [3, 1]
    assert (a.steps_since_reset, b.steps_since_reset, odometer.steps_since_reset) == (1, 1, 1)
    a.clear()
    assert a.steps_since_reset == 0 and not a.h.any() and not a.c.any()


def test_reset_keeps_the_previous_frame_only_when_asked(write_model, tmp_path):
    odometer = VisualOdometer(model_dir=write_model(tmp_path, RAFT), provider="cpu")
    sequence = frames(RAFT, 3)
    odometer.prime(sequence[0])
    odometer.step(sequence[1])
    odometer.state.clear()
    motion, _ = odometer.step(sequence[2])
    assert motion[0] == 1
    odometer.reset()
    with pytest.raises(InputError, match="needs a previous frame"):
        odometer.step(sequence[0])


def test_non_finite_output_resets_the_state_and_is_reported(write_model, tmp_path):
    odometer = VisualOdometer(model_dir=write_model(tmp_path, DIS), provider="cpu")
    flow = np.ones((1, 2, DIS.height, DIS.width), np.float32)
    odometer.head_step(flow)
    odometer.head_step(flow)
    poisoned = flow.copy()
    poisoned[0, 0, 3, 5] = np.nan
    with pytest.raises(NonFiniteOutput, match="non-finite output after 2 steps"):
        odometer.head_step(poisoned)
    assert odometer.steps_since_reset == 0
    assert np.all(odometer.h == 0) and np.all(odometer.c == 0)
    motion = odometer.head_step(flow)
    np.testing.assert_allclose(motion, [1, 1, 1, 1, 1, 1])


def fake_topology(root: Path, cores: dict[int, tuple[int, int]]) -> Path:
    """A sysfs cpu folder: {cpu: (package, core)}."""
    for cpu, (package, core) in cores.items():
        topology = root / f"cpu{cpu}" / "topology"
        topology.mkdir(parents=True)
        (topology / "physical_package_id").write_text(f"{package}\n")
        (topology / "core_id").write_text(f"{core}\n")
    return root


def test_physical_cores_count_smt_siblings_once(tmp_path):
    # Two packages of two cores, each core with two hardware threads.
    sysfs = fake_topology(tmp_path, {cpu: (cpu // 4, (cpu // 2) % 2) for cpu in range(8)})
    assert session_module.physical_cores(set(range(8)), sysfs=sysfs) == 4
    assert session_module.physical_cores({0, 1}, sysfs=sysfs) == 1  # siblings of one core
    assert session_module.physical_cores({0, 2, 4}, sysfs=sysfs) == 3


def test_physical_cores_without_topology_counts_cpus(tmp_path):
    assert session_module.physical_cores({0, 1, 2}, sysfs=tmp_path) == 3


def test_default_threads_are_the_physical_cores_capped(monkeypatch):
    monkeypatch.setattr(session_module, "physical_cores", lambda: 2)
    assert session_module.default_threads() == 2
    monkeypatch.setattr(session_module, "physical_cores", lambda: 64)
    assert session_module.default_threads() == session_module.MAX_DEFAULT_THREADS


BOTH = ("fp32", "int8")


@pytest.mark.parametrize(
    ("requested", "available", "provider", "flags", "expected"),
    [
        ("auto", BOTH, "CPUExecutionProvider", {"avx2", "fma"}, ("int8", "auto: this CPU has avx2")),
        (
            "auto",
            BOTH,
            "CPUExecutionProvider",
            {"avx2", "avx512_vnni"},
            ("int8", "auto: this CPU has avx512_vnni"),
        ),
        (
            "auto",
            BOTH,
            "CPUExecutionProvider",
            {"sse4_2"},
            ("fp32", "auto: this CPU has no int8 dot-product"),
        ),
        (
            "auto",
            BOTH,
            "CUDAExecutionProvider",
            {"avx2"},
            ("fp32", "auto: CUDAExecutionProvider runs the float32"),
        ),
        ("auto", ("fp32",), "CPUExecutionProvider", {"avx2"}, ("fp32", "the model's only head")),
        ("auto", ("int8",), "CPUExecutionProvider", set(), ("int8", "the model's only head")),
        ("fp32", BOTH, "CPUExecutionProvider", {"avx2"}, ("fp32", "as asked")),
        ("int8", BOTH, "CPUExecutionProvider", set(), ("int8", "as asked")),
    ],
)
def test_choose_precision(requested, available, provider, flags, expected):
    precision, why = session_module.choose_precision(
        requested, available, provider=provider, flags=frozenset(flags)
    )
    assert (precision, why[: len(expected[1])]) == expected


def test_choose_precision_refuses_what_the_model_lacks():
    with pytest.raises(InputError, match="head in fp32 only, not int8"):
        session_module.choose_precision("int8", ("fp32",), provider="CPUExecutionProvider", flags=frozenset())
    with pytest.raises(InputError, match="precision must be one of auto, fp32, int8, got 'fp16'"):
        session_module.choose_precision("fp16", BOTH, provider="CPUExecutionProvider", flags=frozenset())


def test_cpu_flags_reads_the_flags_line(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 fma\n\nprocessor\t: 1\n")
    assert session_module.cpu_flags(cpuinfo) == {"fpu", "avx2", "fma"}
    assert session_module.cpu_flags(tmp_path / "missing") == frozenset()


def test_the_shipped_model_runs_either_head_and_they_agree(tmp_path):
    from deepvo.runtime.model.locate import shipped_model_dirs

    model = shipped_model_dirs()[0]
    rng = np.random.default_rng(0)
    # A smooth forward-motion flow (expansion from the centre) of a few pixels, as DIS gives on a road.
    rows, cols = np.mgrid[0:128, 0:384].astype(np.float32)
    flow = np.stack([(cols - 192) * 0.02, (rows - 64) * 0.02])[None] + rng.normal(0, 0.05, (1, 2, 128, 384))
    motions = {}
    for precision in ("fp32", "int8"):
        odometer = VisualOdometer(model_dir=model, provider="cpu", precision=precision)
        assert odometer.head_precision == precision
        assert Path(odometer.head_session.path).name == (
            "head.onnx" if precision == "fp32" else "head_int8.onnx"
        )
        motions[precision] = np.stack([odometer.head_step(flow.astype(np.float32)) for _ in range(6)])
    # The int8 gate's per-step angle bound, and a few per cent of the translation.
    assert np.max(np.abs(motions["int8"][:, :3] - motions["fp32"][:, :3])) < 5e-3
    assert np.max(np.abs(motions["int8"][:, 3:] - motions["fp32"][:, 3:])) < 0.05 * np.max(
        np.abs(motions["fp32"][:, 3:])
    )
    assert not np.allclose(motions["int8"], motions["fp32"])  # two different graphs ran
