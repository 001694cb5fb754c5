"""The forward pass of a policy file on numpy arrays, by runtime: TorchScript, ONNX Runtime, or
the ONNX copy's graph run by numpy alone (:mod:`policies.numpy_graph`).

All take and give what the file's ``forward`` does (:mod:`policies.export`): flat observations
(B, D), robot ids (B,), peer messages (B, P, d) and mask (B, P), memory (B, S) -> logits
(B, K + 1), messages (B, d), symbols (B,), memory (B, S). Neither imports its library before it
is built, so importing this module costs neither torch nor onnxruntime. Which one an agent runs,
and how an ONNX copy is made and kept, is :mod:`policies.inference`'s.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

# ONNX Runtime keeps a telemetry session file (.ses) in the temp folder unless told not to; a
# robot's agent leaves nothing behind (a launch's temp folder is checked empty by the tests).
os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")

ONNX_INPUTS = ("obs", "agent", "peer_messages", "peer_mask", "state")
ONNX_OUTPUTS = ("logits", "message", "symbol", "new_state")
SOURCE_KEY = "scalecomm_source_sha256"
"""Metadata key of an ONNX copy: the SHA-256 of the policy file it was converted from."""


def ort_version() -> str:
    """The installed onnxruntime's version ('' when it is not installed)."""
    try:
        import onnxruntime
    except ImportError:
        return ""
    return onnxruntime.__version__


class TorchScriptForward:
    """The policy file's TorchScript module on numpy arrays."""

    name = "torchscript"

    def __init__(self, loaded, one_thread: bool = True):
        import torch

        if one_thread:  # an agent: several share the machine
            torch.set_num_threads(1)
        self.torch = torch
        self.module = loaded.module

    def __call__(self, obs, robots, peer_messages, peer_mask, states) -> tuple[np.ndarray, ...]:
        """(logits, message, symbol, state) of B robots.

        The graph runs unoptimised: the profiling executor would re-specialise and fuse it
        after its first calls, which costs ~100 ms at the first decisions (a lockstep stall)
        and lets two processes that made different numbers of calls round differently."""
        torch = self.torch
        with torch.no_grad(), torch.jit.optimized_execution(False):
            out = self.module(
                torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)),
                torch.from_numpy(np.ascontiguousarray(robots, dtype=np.int64)),
                torch.from_numpy(np.ascontiguousarray(peer_messages, dtype=np.float32)),
                torch.from_numpy(np.ascontiguousarray(peer_mask, dtype=bool)),
                torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32)),
            )
        return tuple(t.numpy() for t in out)


def graph_feed(inputs, obs, robots, peer_messages, peer_mask, states) -> dict[str, np.ndarray]:
    """The ONNX graph's inputs by name, in its types: only those in ``inputs`` (the exporter
    drops what a graph does not read, e.g. the robot ids of a shared network)."""
    feed = {
        "obs": lambda: np.ascontiguousarray(obs, dtype=np.float32),
        "agent": lambda: np.ascontiguousarray(robots, dtype=np.int64),
        "peer_messages": lambda: np.ascontiguousarray(peer_messages, dtype=np.float32),
        "peer_mask": lambda: np.ascontiguousarray(peer_mask, dtype=bool),
        "state": lambda: np.ascontiguousarray(states, dtype=np.float32),
    }
    return {name: feed[name]() for name in inputs}


class OnnxForward:
    """An ONNX Runtime session of a policy's ONNX copy on numpy arrays."""

    name = "onnx"

    def __init__(self, path: str | Path):
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3  # errors only: its notes on pruned inputs are noise
        self.path = Path(path)
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        # The exporter drops inputs a graph does not read (robot ids of a shared network).
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)

    def __call__(self, obs, robots, peer_messages, peer_mask, states) -> tuple[np.ndarray, ...]:
        """(logits, message, symbol, state) of B robots."""
        feed = graph_feed(self.inputs, obs, robots, peer_messages, peer_mask, states)
        return tuple(self.session.run(None, feed))


class NumpyForward:
    """The ONNX copy's graph run by numpy (:class:`~policies.numpy_graph.NumpyGraph`): no
    library beyond numpy, the lightest agent; its forward pass costs more Python per call than
    ONNX Runtime's (BENCHMARKS.md "Inference runtimes")."""

    name = "numpy"

    def __init__(self, path: str | Path):
        from policies.numpy_graph import NumpyGraph

        self.path = Path(path)
        self.graph = NumpyGraph(path)
        self.inputs = self.graph.inputs
        self.metadata = dict(self.graph.metadata)

    def __call__(self, obs, robots, peer_messages, peer_mask, states) -> tuple[np.ndarray, ...]:
        """(logits, message, symbol, state) of B robots."""
        feed = graph_feed(self.inputs, obs, robots, peer_messages, peer_mask, states)
        return tuple(self.graph.run(feed))


def numpy_cache_path(policy_path: str | Path, digest: str) -> Path:
    """Where the numpy form of the ONNX copy is kept: beside the ONNX copy, ``.npz`` added."""
    onnx = onnx_cache_path(policy_path, digest)
    return onnx.with_name(onnx.name + ".npz")


def onnx_cache_path(policy_path: str | Path, digest: str) -> Path:
    """Where the ONNX copy of ``policy_path`` is kept: ``<file>.onnx`` beside it, or, when its
    folder is read-only, ``~/.cache/scalecomm/onnx/<stem>-<digest>.onnx``."""
    policy_path = Path(policy_path)
    if os.access(policy_path.parent, os.W_OK):
        return policy_path.with_name(policy_path.name + ".onnx")
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return root / "scalecomm" / "onnx" / f"{policy_path.stem}-{digest[:16]}.onnx"
