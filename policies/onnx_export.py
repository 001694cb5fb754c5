"""The ONNX Runtime copy of a TorchScript policy file, made and checked against the file.

The TorchScript file stays the artefact (its metadata, its layout check); this module converts
its module to an ONNX graph with torch's TorchScript-based exporter (``dynamo=False``: the file
is a ScriptModule, whose data-dependent branches, one per agent network, that exporter keeps as
ONNX ``If`` nodes) and checks the copy before anyone uses it: both runtimes on the same seeded
inputs (:func:`check_inputs`: random batches, a batch of one and of 32, no peers at all, every
peer masked, every task slot empty, and for a recurrent policy a few steps that carry each
runtime's own memory) must give the same greedy actions and symbols and the same logits,
messages and memory within :data:`TOLERANCE`. A copy that fails is not written.

Two ops of the files' graphs have no symbolic in the exporter of torch 2.13: ``aten::gru_cell``
(a GRU memory) and ``aten::__contains_`` on a constant-folded tuple (the ``input.dim() not in
(1, 2)`` guard of ``nn.GRUCell.forward``); both are given here, while exporting only.

``python -m policies.onnx_export POLICY.pt [--out FILE]`` converts one file and prints one JSON
line; an agent that has not imported torch converts this way, in a child process
(:func:`policies.inference.convert_policy`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from policies.export import LoadedPolicy, load_policy
from policies.forward import (
    ONNX_INPUTS,
    ONNX_OUTPUTS,
    SOURCE_KEY,
    NumpyForward,
    OnnxForward,
    TorchScriptForward,
    onnx_cache_path,
    ort_version,
)
from policies.numpy_graph import FORMAT as NUMPY_FORMAT
from policies.numpy_graph import write_numpy_graph
from policies.policy_file import PolicyFileError, file_digest

OPSET = 18
"""ONNX opset of the copy (Split with ``num_outputs`` needs 18)."""


@dataclass(frozen=True)
class Tolerance:
    """How far the ONNX copy may be from the TorchScript file on the same inputs."""

    logit_abs: float = 1e-4
    """Finite logits: |onnx - torchscript| <= logit_abs + logit_rel * |torchscript|."""
    logit_rel: float = 1e-4
    """Relative part of the logit bound."""
    message_abs: float = 1e-5
    """Sent messages (unit vectors, bits): largest absolute difference."""
    state_abs: float = 1e-4
    """Memory state out: largest absolute difference."""


TOLERANCE = Tolerance()
"""The bound every conversion is checked against (measured: 3e-6 to 8e-6 in the logits of the
shipped files, 5e-7 in the memory of a GRU policy)."""


@dataclass
class ConversionCheck:
    """What the check of a converted copy found."""

    ok: bool
    """Every case agreed within :data:`TOLERANCE`."""
    reason: str
    """'' when ok, else the first disagreement (case and quantity)."""
    worst_logit: float = 0.0
    """Largest finite-logit difference over all cases."""
    worst_message: float = 0.0
    """Largest message difference."""
    worst_state: float = 0.0
    """Largest memory-state difference."""
    cases: int = 0
    """How many cases (batches) were compared."""


def check_inputs(policy: LoadedPolicy, seed: int = 0) -> list[tuple[str, tuple]]:
    """The seeded cases both runtimes run: (name, (obs, robots, peers, peer_mask, state))."""
    lay, meta = policy.layout, policy.metadata
    d, state_dim = int(meta["message_dim"]), policy.state_dim
    agents = max(int(meta.get("num_agents", 1)), 1)
    peers = max(agents - 1, 1)
    rng = np.random.default_rng(seed)
    mask_slice = lay.slices()["mask"]

    def case(batch: int, count: int, peer_mask=None, tasks_empty=False):
        obs = rng.random((batch, lay.flat_size), dtype=np.float32)
        obs[:, mask_slice] = (rng.random((batch, lay.num_candidates)) < 0.6).astype(np.float32)
        if tasks_empty:
            obs[:, mask_slice] = 0.0
        robots = rng.integers(0, agents, batch).astype(np.int64)
        messages = rng.standard_normal((batch, count, d)).astype(np.float32)
        messages /= np.linalg.norm(messages, axis=-1, keepdims=True) + 1e-12
        if peer_mask is None:
            peer_mask = rng.random((batch, count)) < 0.7
        state = rng.standard_normal((batch, state_dim)).astype(np.float32)
        return obs, robots, messages, np.asarray(peer_mask, bool), state

    cases = [(f"random batch {i}", case(8, peers)) for i in range(4)]
    cases += [
        ("batch of one", case(1, peers)),
        ("batch of 32", case(32, peers)),
        ("no peers at all", case(4, 0)),
        ("no peers, batch of one", case(1, 0)),
        ("every peer masked", case(4, peers, np.zeros((4, peers), bool))),
        ("every task slot empty", case(4, peers, tasks_empty=True)),
    ]
    if state_dim:
        start = case(3, peers)
        cases.append(("memory from zeros", start[:4] + (np.zeros_like(start[4]),)))
    return cases


def _argmax_agrees(ref: np.ndarray, other: np.ndarray, tol: float) -> bool:
    """Same argmax per row, except where the reference's top two are within ``tol`` (a tie
    that either runtime may break either way)."""
    same = ref.argmax(-1) == other.argmax(-1)
    top2 = np.sort(np.where(np.isfinite(ref), ref, -np.inf), axis=-1)[:, -2:]
    tied = (top2[:, 1] - top2[:, 0]) <= tol if ref.shape[-1] > 1 else np.zeros(len(ref), bool)
    return bool(np.all(same | tied))


def _compare(name: str, ref: tuple, out: tuple, tol: Tolerance, found: ConversionCheck) -> str:
    """'' if ``out`` matches ``ref`` (logits, message, symbol, state), else why not."""
    ref_logits, out_logits = ref[0], out[0]
    finite = np.isfinite(ref_logits)
    if out_logits.shape != ref_logits.shape or not np.array_equal(finite, np.isfinite(out_logits)):
        return f"{name}: the valid action slots differ"
    gap = np.abs(ref_logits[finite] - out_logits[finite])
    bound = tol.logit_abs + tol.logit_rel * np.abs(ref_logits[finite])
    found.worst_logit = max(found.worst_logit, float(gap.max(initial=0.0)))
    message_gap = float(np.abs(ref[1] - out[1]).max(initial=0.0))
    state_gap = float(np.abs(ref[3] - out[3]).max(initial=0.0))
    found.worst_message = max(found.worst_message, message_gap)
    found.worst_state = max(found.worst_state, state_gap)
    if np.any(gap > bound):
        return f"{name}: logits differ by {gap.max():.2g}"
    if not _argmax_agrees(ref_logits, out_logits, 2 * tol.logit_abs):
        return f"{name}: greedy actions differ"
    if message_gap > tol.message_abs:
        return f"{name}: messages differ by {message_gap:.2g}"
    if not np.array_equal(ref[2], out[2]):
        return f"{name}: wire symbols differ"
    if state_gap > tol.state_abs:
        return f"{name}: memory states differ by {state_gap:.2g}"
    return ""


def check_conversion(
    policy: LoadedPolicy, onnx: OnnxForward, tol: Tolerance = TOLERANCE
) -> ConversionCheck:
    """Run both runtimes on :func:`check_inputs` (and, for a recurrent policy, five steps in
    which each carries its own memory) and compare every output."""
    script = TorchScriptForward(policy, one_thread=False)
    found = ConversionCheck(ok=True, reason="")
    cases = check_inputs(policy)
    for name, inputs in cases:
        found.cases += 1
        reason = _compare(name, script(*inputs), onnx(*inputs), tol, found)
        if reason:
            found.ok, found.reason = False, reason
            return found
    if policy.state_dim:
        obs, robots, messages, peer_mask, state = cases[0][1]
        own = [state, state]
        for step in range(5):
            ref = script(obs, robots, messages, peer_mask, own[0])
            out = onnx(obs, robots, messages, peer_mask, own[1])
            found.cases += 1
            reason = _compare(f"memory carried, step {step}", ref, out, tol, found)
            if reason:
                found.ok, found.reason = False, reason
                return found
            own = [ref[3], out[3]]
    return found


def _gru_cell(g, x, h, w_ih, w_hh, b_ih, b_hh):
    """``aten::gru_cell`` (torch's gate order r, z, n): h' = n + z * (h - n)."""
    gates_x = g.op("Gemm", x, w_ih, b_ih, transB_i=1)
    gates_h = g.op("Gemm", h, w_hh, b_hh, transB_i=1)
    x_r, x_z, x_n = g.op("Split", gates_x, axis_i=1, num_outputs_i=3, outputs=3)
    h_r, h_z, h_n = g.op("Split", gates_h, axis_i=1, num_outputs_i=3, outputs=3)
    r = g.op("Sigmoid", g.op("Add", x_r, h_r))
    z = g.op("Sigmoid", g.op("Add", x_z, h_z))
    n = g.op("Tanh", g.op("Add", x_n, g.op("Mul", r, h_n)))
    return g.op("Add", n, g.op("Mul", z, g.op("Sub", h, n)))


def _contains(g, items, element):
    """``element in items`` for a list the exporter has folded into one constant tensor."""
    node = items.node()
    if node.kind() == "prim::ListConstruct":
        one = g.op("Constant", value_t=torch.tensor([1]))
        items = g.op("Concat", *[g.op("Reshape", v, one) for v in node.inputs()], axis_i=0)
    hits = g.op("Cast", g.op("Equal", items, element), to_i=6)  # int32
    return g.op("Cast", g.op("ReduceMax", hits, keepdims_i=0), to_i=9)  # bool


@contextlib.contextmanager
def _symbolics():
    """The two symbolics the exporter lacks, registered for one export only."""
    added = (("aten::gru_cell", _gru_cell), ("aten::__contains_", _contains))
    for name, fn in added:
        torch.onnx.register_custom_op_symbolic(name, fn, OPSET)
    try:
        yield
    finally:
        for name, _ in added:
            torch.onnx.unregister_custom_op_symbolic(name, OPSET)


def export_onnx(policy: LoadedPolicy, out: Path, source_digest: str) -> None:
    """Write the ONNX graph of ``policy``'s module to ``out``, recording the source file's
    digest and the ONNX Runtime version in its metadata (what makes a cached copy current)."""
    import onnx

    lay, d = policy.layout, int(policy.metadata["message_dim"])
    agents = max(int(policy.metadata.get("num_agents", 1)), 1)
    example = (
        torch.zeros(3, lay.flat_size),
        torch.arange(3) % agents,
        torch.zeros(3, 2, d),
        torch.ones(3, 2, dtype=torch.bool),
        torch.zeros(3, policy.state_dim),
    )
    batch = {0: "batch"}
    axes = {name: batch for name in ONNX_INPUTS}
    axes.update({"peer_messages": {0: "batch", 1: "peers"}, "peer_mask": {0: "batch", 1: "peers"}})
    axes.update({name: batch for name in ONNX_OUTPUTS})
    with _symbolics(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's deprecation and tracer notes
        torch.onnx.export(
            policy.module, example, str(out), dynamo=False, opset_version=OPSET,
            input_names=list(ONNX_INPUTS), output_names=list(ONNX_OUTPUTS), dynamic_axes=axes,
        )  # fmt: skip
    model = onnx.load(str(out))
    for key, value in ((SOURCE_KEY, source_digest), ("onnxruntime", ort_version())):
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(out))


def convert(path: str | Path, out: str | Path | None = None) -> dict:
    """Convert the policy file ``path`` and check the copy; write it to ``out`` (default: its
    cache, :func:`policies.inference.onnx_cache_path`) only when the check passed.

    The numpy form of the same graph (:mod:`policies.numpy_graph`) is made and checked beside
    it (``<out>.npz``), on its own: it needs neither ONNX Runtime nor the ONNX copy's check.

    Returns:
        ``{"ok", "reason", "path", **worst differences, "numpy": the same for the numpy
        form}`` (JSON-able).
    """
    try:
        policy = load_policy(path)
    except PolicyFileError as err:
        return {
            "ok": False,
            "reason": str(err),
            "path": "",
            "numpy": {"ok": False, "reason": str(err)},
        }
    digest = file_digest(policy.path)
    out = Path(out) if out is not None else onnx_cache_path(policy.path, digest)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".onnx", dir=out.parent)
    except OSError as err:
        why = f"cannot write beside {out}: {err}"
        return {"ok": False, "reason": why, "path": "", "numpy": {"ok": False, "reason": why}}
    os.close(fd)
    numpy_found = ConversionCheck(False, "the ONNX export failed")
    numpy_out = out.with_name(out.name + ".npz")  # numpy_cache_path's rule, for any ``out``
    try:
        try:
            export_onnx(policy, Path(tmp), digest)
            numpy_found = _numpy_copy(policy, Path(tmp), numpy_out, digest)
            found = check_conversion(policy, OnnxForward(tmp))
            if found.ok:
                os.replace(tmp, out)  # atomic: agents starting together never read half a file
        except Exception as err:  # the exporter or ORT refusing the graph: say why, in a line
            found = ConversionCheck(False, _one_line(err))
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    numpy_result = {**asdict(numpy_found), "path": str(numpy_out) if numpy_found.ok else ""}
    return {**asdict(found), "path": str(out) if found.ok else "", "numpy": numpy_result}


def _one_line(err: Exception) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"


def _numpy_copy(policy: LoadedPolicy, onnx_path: Path, out: Path, digest: str) -> ConversionCheck:
    """Write the numpy form of the ONNX graph at ``onnx_path`` to ``out`` if it passes the same
    check against the TorchScript file (it does not need ONNX Runtime)."""
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=out.parent)
    os.close(fd)
    try:
        try:
            meta = {SOURCE_KEY: digest, "numpy_graph_format": str(NUMPY_FORMAT)}
            write_numpy_graph(onnx_path, tmp, meta)
            found = check_conversion(policy, NumpyForward(tmp))
            if found.ok:
                os.replace(tmp, out)
        except Exception as err:  # an op the numpy runtime does not run, say, in a line
            found = ConversionCheck(False, _one_line(err))
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return found


def main(argv: list[str] | None = None) -> int:
    """``python -m policies.onnx_export POLICY [--out FILE]``: one JSON line; exit 0 when the
    checked copy was written, 1 otherwise."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("policy", help="TorchScript policy file")
    parser.add_argument("--out", default=None, help="where to write (default: its cache)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    result = convert(args.policy, args.out)
    print(json.dumps(result))
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
