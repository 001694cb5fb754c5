"""The ONNX Runtime path of a policy file: the copy agrees with the file (edge cases, memory,
per-agent networks, every wire), the check catches a copy that does not, a stale copy is never
run, a file that cannot be converted runs on TorchScript after one warning, an unknown runtime
is refused, and the ONNX path imports no torch."""

from __future__ import annotations

import subprocess
import sys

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
    with pytest.raises(ValueError, match="runtime must be one of torchscript, onnx, auto"):
        PolicyRuntime.load(_untrained(tmp_path), LAYOUT, runtime="tensorrt")


def test_the_onnx_path_imports_no_torch(tmp_path):
    path = _untrained(tmp_path)
    assert onnx_export.convert(path)["ok"]
    code = (
        "import sys\n"
        "import scalecomm_ros.agent_node\n"
        "from policies.runtime import PolicyRuntime\n"
        "from sim_world import Warehouse, WarehouseConfig\n"
        "layout = Warehouse(WarehouseConfig()).obs_layout\n"
        f"runtime = PolicyRuntime.load({str(path)!r}, layout, runtime='onnx')\n"
        "print(runtime.runtime, 'torch' in sys.modules)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.stdout.split() == ["onnx", "False"], run.stderr
