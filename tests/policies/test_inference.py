"""The ONNX Runtime path of a policy file: the copy agrees with the file (edge cases, memory,
per-agent networks, every wire), the check catches a copy that does not, a stale copy is never
run, a file that cannot be converted runs on TorchScript after one warning, an unknown runtime
is refused, and the ONNX path imports no torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from policies import inference, onnx_export
from policies.export import load_policy
from policies.forward import SOURCE_KEY, OnnxForward
from policies.policy_file import file_digest, read_policy_file
from policies.runtime import PolicyRuntime, export_untrained_policy
from sim_world import Warehouse, WarehouseConfig

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
LAYOUT = Warehouse(WarehouseConfig()).obs_layout
EDGE_CASES = {
    "batch of one",
    "batch of 32",
    "no peers at all",
    "every peer masked",
    "every task slot empty",
}


def _untrained(tmp_path, method="scalecomm", memory="none", seed=0, name="p.pt"):
    return export_untrained_policy(tmp_path / name, LAYOUT, seed=seed, method=method, memory=memory)


@pytest.mark.parametrize(
    ("method", "memory"),
    [("scalecomm", "none"), ("scalecomm", "gru"), ("cacl", "gru"), ("aecomm", "none")],
    ids=["unit", "gru-memory", "per-agent-gru", "bits"],
)
def test_the_onnx_copy_agrees_with_the_file_in_every_edge_case(tmp_path, method, memory):
    path = _untrained(tmp_path, method, memory)
    policy = load_policy(path, LAYOUT)
    names = {name for name, _ in onnx_export.check_inputs(policy)}
    assert EDGE_CASES <= names
    result = onnx_export.convert(path)
    assert result["ok"], result["reason"]
    tol = onnx_export.TOLERANCE
    assert result["worst_logit"] <= tol.logit_abs + 10 * tol.logit_rel
    assert result["worst_state"] <= tol.state_abs
    if memory != "none":
        assert result["cases"] > len(names)  # the steps that carry each runtime's own memory
    # The runtime finds the checked copy and acts as the file does, memory in and out.
    onnx = PolicyRuntime.load(path, LAYOUT, runtime="onnx")
    script = PolicyRuntime.load(path, LAYOUT, runtime="torchscript")
    assert (onnx.runtime, script.runtime) == ("onnx", "torchscript")
    for _, inputs in onnx_export.check_inputs(policy, seed=7):
        obs = LAYOUT.unflatten(inputs[0])
        got, want = onnx.act_batch(obs, *inputs[1:]), script.act_batch(obs, *inputs[1:])
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[2], want[2])
        np.testing.assert_allclose(got[3], want[3], atol=tol.state_abs)


@pytest.mark.parametrize(
    ("method", "memory"), [("scalecomm", "none"), ("cacl", "gru")], ids=["shared", "per-agent-gru"]
)
def test_the_session_planned_for_a_fleets_sizes_runs_them_and_agrees(tmp_path, method, memory):
    """warm_up with a fleet's sizes plans a second session for them; calls of those sizes run
    on it and give the general session's outputs, other sizes still run on the general one."""
    path = _untrained(tmp_path, method, memory)
    onnx = PolicyRuntime.load(path, LAYOUT, runtime="onnx")
    onnx.warm_up(LAYOUT, peers=2, batch=3)
    forward = onnx.forward
    assert forward.fixed is not None and forward.fixed[0] == (3, 2)
    general = OnnxForward(forward.path)
    used = []
    for session in (forward.session, forward.fixed[1]):
        run = session.run
        session.run = lambda *a, _run=run, _s=session: used.append(_s) or _run(*a)
    rng = np.random.default_rng(3)
    for batch, peers in ((3, 2), (1, 2), (3, 5)):
        args = (
            rng.standard_normal((batch, LAYOUT.flat_size)).astype(np.float32),
            np.arange(batch, dtype=np.int64),
            rng.standard_normal((batch, peers, onnx.message_dim)).astype(np.float32),
            rng.random((batch, peers)) < 0.6,
            onnx.initial_state(batch),
        )
        for got, want in zip(forward(*args), general(*args), strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
        assert used[-1] is (forward.fixed[1] if (batch, peers) == (3, 2) else forward.session)


class _Skewed:
    """An ONNX session whose logits are off by 0.02 with no peers (as an export seen outside
    the project was), or whose memory drifts."""

    def __init__(self, forward, logits=0.0, state=0.0):
        self.forward, self.logits, self.state, self.name = forward, logits, state, "onnx"

    def __call__(self, obs, robots, peers, mask, states):
        logits, message, symbol, new_state = self.forward(obs, robots, peers, mask, states)
        if peers.shape[1] == 0:
            logits = logits + self.logits
        return logits, message, symbol, new_state + self.state


def test_the_check_refuses_a_copy_off_with_no_peers_or_in_its_memory(tmp_path):
    path = _untrained(tmp_path, memory="gru")
    policy = load_policy(path, LAYOUT)
    copy = tmp_path / "copy.onnx"
    onnx_export.export_onnx(policy, copy, file_digest(path))
    good = OnnxForward(copy)
    assert onnx_export.check_conversion(policy, good).ok
    found = onnx_export.check_conversion(policy, _Skewed(good, logits=0.02))
    assert not found.ok and found.reason.startswith("no peers at all: logits differ")
    found = onnx_export.check_conversion(policy, _Skewed(good, state=1e-3))
    assert not found.ok and "memory states differ" in found.reason


def test_a_copy_of_an_older_version_of_the_file_is_never_run(tmp_path):
    path = _untrained(tmp_path, seed=0)
    assert onnx_export.convert(path)["ok"]
    cache = inference.onnx_cache_path(path, file_digest(path))
    old_digest = OnnxForward(cache).metadata[SOURCE_KEY]
    _untrained(tmp_path, seed=1)  # the same path, another network
    assert file_digest(path) != old_digest
    forward, why = inference.onnx_forward(read_policy_file(path, LAYOUT))
    assert why == "" and forward.metadata[SOURCE_KEY] == file_digest(path)
    onnx = PolicyRuntime.load(path, LAYOUT, runtime="onnx")
    script = PolicyRuntime.load(path, LAYOUT, runtime="torchscript")
    inputs = onnx_export.check_inputs(load_policy(path), seed=3)[0][1]
    obs = LAYOUT.unflatten(inputs[0])
    assert np.array_equal(
        onnx.act_batch(obs, *inputs[1:])[0], script.act_batch(obs, *inputs[1:])[0]
    )


def test_a_file_that_cannot_be_converted_runs_on_torchscript_after_one_warning(
    tmp_path, monkeypatch
):
    def refuse(*_args):
        raise RuntimeError("Exporting the operator 'aten::new_op' to ONNX is not supported\nmore")

    monkeypatch.setattr(onnx_export, "export_onnx", refuse)
    path = _untrained(tmp_path)
    said: list[str] = []
    runtime = PolicyRuntime.load(path, LAYOUT, runtime="onnx", warn=said.append)
    assert runtime.runtime == "torchscript" and runtime.module is not None
    assert len(said) == 1 and "\n" not in said[0]
    assert "running on TorchScript" in said[0] and "aten::new_op" in said[0]
    assert not list(tmp_path.glob("*.onnx"))  # nothing half-made is left for the next start


def test_an_unknown_runtime_name_is_refused_in_one_line(tmp_path):
    with pytest.raises(ValueError, match="runtime must be one of torchscript, onnx, numpy, auto"):
        PolicyRuntime.load(_untrained(tmp_path), LAYOUT, runtime="tensorrt")


@pytest.mark.parametrize(("runtime", "onnxruntime"), [("onnx", "True"), ("numpy", "False")])
def test_the_onnx_and_numpy_paths_import_no_torch(tmp_path, runtime, onnxruntime):
    """An agent process on ONNX Runtime never imports torch; on numpy, not onnxruntime either."""
    path = _untrained(tmp_path)
    result = onnx_export.convert(path)
    assert result["ok"] and result["numpy"]["ok"]
    code = (
        "import sys\n"
        "import scalecomm_ros.agent_node\n"
        "from policies.runtime import PolicyRuntime\n"
        "from sim_world import Warehouse, WarehouseConfig\n"
        "layout = Warehouse(WarehouseConfig()).obs_layout\n"
        f"runtime = PolicyRuntime.load({str(path)!r}, layout, runtime={runtime!r})\n"
        "print(runtime.runtime, 'torch' in sys.modules, 'onnxruntime' in sys.modules)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.stdout.split() == [runtime, "False", onnxruntime], run.stderr


# ---------------------------------------------------------------- the numpy runtime


@pytest.mark.parametrize(
    ("method", "memory"),
    [("scalecomm", "gru"), ("cacl", "gru"), ("aecomm", "none"), ("aecomm-dial", "lstm")],
    ids=["gru-memory", "per-agent-gru", "bits", "lstm-memory"],
)
def test_the_numpy_copy_agrees_with_the_file_in_every_edge_case(tmp_path, method, memory):
    """The ONNX graph run by numpy alone passes the same check as ONNX Runtime's copy
    (per-agent routing is a NonZero, data-shaped: its shapes must not be cached), and a runtime
    on it acts as the file does, memory in and out, over calls of several batch sizes."""
    path = _untrained(tmp_path, method, memory)
    result = onnx_export.convert(path)
    assert result["numpy"]["ok"], result["numpy"]["reason"]
    assert result["numpy"]["worst_state"] <= onnx_export.TOLERANCE.state_abs
    numpy_rt = PolicyRuntime.load(path, LAYOUT, runtime="numpy")
    script = PolicyRuntime.load(path, LAYOUT, runtime="torchscript")
    assert numpy_rt.runtime == "numpy"
    policy = load_policy(path, LAYOUT)
    for seed in (7, 8):  # the second pass reuses the shape values cached in the first
        for _, inputs in onnx_export.check_inputs(policy, seed=seed):
            obs = LAYOUT.unflatten(inputs[0])
            got, want = numpy_rt.act_batch(obs, *inputs[1:]), script.act_batch(obs, *inputs[1:])
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[2], want[2])
            np.testing.assert_allclose(got[3], want[3], atol=onnx_export.TOLERANCE.state_abs)


def test_the_shipped_policy_on_numpy_gives_onnx_runtimes_logits(tmp_path):
    """A trained file (logits far from zero, unlike an untrained one's): numpy and ONNX Runtime
    on the same graph agree to float32 rounding in every check case."""
    import shutil

    from policies.export import DEFAULT_POLICY
    from policies.forward import NumpyForward

    path = Path(shutil.copy(DEFAULT_POLICY, tmp_path / "shipped.pt"))
    result = onnx_export.convert(path)
    assert result["ok"] and result["numpy"]["ok"], result
    onnx, numpy_fw = OnnxForward(result["path"]), NumpyForward(result["numpy"]["path"])
    for name, inputs in onnx_export.check_inputs(load_policy(path)):
        a, b = onnx(*inputs), numpy_fw(*inputs)
        finite = np.isfinite(a[0])
        assert np.array_equal(finite, np.isfinite(b[0])), name
        np.testing.assert_allclose(b[0][finite], a[0][finite], atol=2e-5, rtol=1e-5, err_msg=name)
        np.testing.assert_allclose(b[1], a[1], atol=1e-5, err_msg=name)
        assert np.array_equal(a[2], b[2]), name


def test_a_graph_the_numpy_runtime_cannot_run_falls_back_to_torchscript_in_one_line(
    tmp_path, monkeypatch
):
    from policies import numpy_graph

    monkeypatch.delitem(numpy_graph.OPS, "Gemm")
    path = _untrained(tmp_path)
    said: list[str] = []
    runtime = PolicyRuntime.load(path, LAYOUT, runtime="numpy", warn=said.append)
    assert runtime.runtime == "torchscript"
    assert len(said) == 1 and "\n" not in said[0]
    assert "not numpy" in said[0] and "op Gemm is not supported" in said[0]
    assert not list(tmp_path.glob("*.npz"))  # nothing half-made is left
    # ... while the ONNX Runtime copy of the same file was made and is used
    assert PolicyRuntime.load(path, LAYOUT, runtime="onnx").runtime == "onnx"


def test_a_numpy_copy_of_an_older_file_or_a_corrupt_one_is_never_run(tmp_path):
    from policies.forward import numpy_cache_path

    path = _untrained(tmp_path, seed=0)
    assert onnx_export.convert(path)["numpy"]["ok"]
    _untrained(tmp_path, seed=1)  # the same path, another network
    forward, why = inference.numpy_forward(read_policy_file(path, LAYOUT))
    assert why == "" and forward.metadata[SOURCE_KEY] == file_digest(path)
    cache = numpy_cache_path(path, file_digest(path))
    cache.write_bytes(b"not a zip")
    forward, why = inference.numpy_forward(read_policy_file(path, LAYOUT))
    assert why == "" and forward.metadata[SOURCE_KEY] == file_digest(path)  # converted again


_ELEMENTWISE = [
    ("Abs", "f", 1), ("Neg", "f", 1), ("Exp", "f", 1), ("Log", "p", 1), ("Sqrt", "p", 1),
    ("Tanh", "f", 1), ("Sigmoid", "f", 1), ("Relu", "f", 1), ("Not", "b", 1),
    ("Add", "f", 2), ("Sub", "f", 2), ("Mul", "f", 2), ("Div", "p", 2), ("Pow", "p", 2),
    ("Max", "f", 2), ("Min", "f", 2), ("And", "b", 2), ("Or", "b", 2), ("Equal", "i", 2),
    ("Greater", "f", 2), ("GreaterOrEqual", "f", 2), ("Less", "f", 2), ("LessOrEqual", "f", 2),
    ("ReduceMean", "f", 1), ("ReduceMin", "f", 1), ("ReduceMax", "f", 1), ("ReduceSum", "f", 1),
    ("ReduceProd", "f", 1), ("ReduceL2", "f", 1), ("Softmax", "f", 1), ("Transpose", "f", 1),
]  # fmt: skip


@pytest.mark.parametrize(("op", "kind", "arity"), _ELEMENTWISE, ids=[e[0] for e in _ELEMENTWISE])
def test_each_simple_op_of_the_numpy_runtime_matches_onnx_runtime(tmp_path, op, kind, arity):
    """One-node graphs, numpy against ONNX Runtime: the ops no shipped graph uses yet are held
    to the specification too (a reduction over axis 1, a broadcast second input)."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from policies.numpy_graph import NumpyGraph, write_numpy_graph

    rng = np.random.default_rng(0)
    dtype, elem = {"f": (np.float32, 1), "p": (np.float32, 1), "b": (bool, 9), "i": (np.int64, 7)}[
        kind
    ]  # fmt: skip
    shapes = [(3, 4), (1, 4)][:arity]
    arrays = []
    for shape in shapes:
        if kind == "b":
            arrays.append(rng.random(shape) < 0.5)
        elif kind == "i":
            arrays.append(rng.integers(0, 3, shape).astype(np.int64))
        else:
            x = rng.standard_normal(shape).astype(np.float32)
            arrays.append(np.abs(x) + 0.1 if kind == "p" else x)
    inputs = [helper.make_tensor_value_info(f"x{i}", elem, s) for i, s in enumerate(shapes)]
    names = [f"x{i}" for i in range(arity)]
    attrs, extra = {}, []
    if op.startswith("Reduce"):
        axes = helper.make_tensor("axes", TensorProto.INT64, [1], [1])
        extra, names = [axes], [*names, "axes"]
        attrs = {"keepdims": 0}
    elif op == "Transpose":
        attrs = {"perm": [1, 0]}
    node = helper.make_node(op, names, ["y"], **attrs)
    logical = {"Equal", "Greater", "GreaterOrEqual", "Less", "LessOrEqual", "And", "Or", "Not"}
    out = helper.make_tensor_value_info("y", TensorProto.BOOL if op in logical else elem, None)
    graph = helper.make_graph([node], "g", inputs, [out], initializer=extra)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.save(model, str(tmp_path / "g.onnx"))
    feed = dict(zip(names[:arity], arrays, strict=True))
    want = ort.InferenceSession(str(tmp_path / "g.onnx")).run(None, feed)[0]
    write_numpy_graph(tmp_path / "g.onnx", tmp_path / "g.npz", {})
    got = NumpyGraph(tmp_path / "g.npz").run(feed)[0]
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
