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
        self.path = Path(path)
        self.session = self._session()
        # The exporter drops inputs a graph does not read (robot ids of a shared network).
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self.fixed: tuple[tuple[int, int], object] | None = None
        """((batch, peers), a session planned for exactly those sizes), see :meth:`fix_shape`."""

    def _session(self, sizes: dict[str, int] | None = None):
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3  # errors only: its notes on pruned inputs are noise
        for name, size in (sizes or {}).items():
            options.add_free_dimension_override_by_name(name, size)
        return ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])

    def fix_shape(self, batch: int, peers: int, sample: tuple) -> bool:
        """Plan a second session for exactly ``batch`` robots and ``peers`` peers (the sizes a
        host or a standalone agent always calls with), used for calls of those sizes.

        With the sizes known, ONNX Runtime folds the graph's shape arithmetic and inlines its
        ``If`` (the exporter's empty-batch guard, around the whole network): about 15 % less
        CPU a call once per 100 ms, median and p99 (BENCHMARKS.md "Inference runtimes"). Kept
        only if it gives the general session's outputs on ``sample`` (inputs of those sizes);
        True when it is in use."""
        names = self._dim_names()
        if names is None or batch < 1:
            return False
        fixed = self._session({names[0]: batch, names[1]: peers})
        feed = graph_feed(self.inputs, *sample)
        same = all(
            np.allclose(a, b, rtol=1e-5, atol=1e-5, equal_nan=True)
            for a, b in zip(self.session.run(None, feed), fixed.run(None, feed), strict=True)
        )
        self.fixed = ((batch, peers), fixed) if same else None
        return same

    def _dim_names(self) -> tuple[str, str] | None:
        """The symbolic names of the batch and peer sizes (``peer_messages``: batch, peers,
        d); None when the graph has no such input or fixed sizes already."""
        found = {i.name: i.shape for i in self.session.get_inputs()}
        shape = found.get("peer_messages")
        if not shape or len(shape) != 3 or not all(isinstance(d, str) for d in shape[:2]):
            return None
        return shape[0], shape[1]

    def __call__(self, obs, robots, peer_messages, peer_mask, states) -> tuple[np.ndarray, ...]:
        """(logits, message, symbol, state) of B robots."""
        feed = graph_feed(self.inputs, obs, robots, peer_messages, peer_mask, states)
        session = self.session
        if self.fixed is not None and self.fixed[0] == peer_messages.shape[:2]:
            session = self.fixed[1]
        return tuple(session.run(None, feed))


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
