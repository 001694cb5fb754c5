"""A policy's ONNX graph executed by numpy alone: the agent's forward pass without torch and
without ONNX Runtime.

A standalone agent on ONNX Runtime is about 105-111 MB resident, of which the library and its
session are about 27 MB (BENCHMARKS.md "In the running fleet, and a standalone agent's memory");
numpy is already loaded for the observations. This module runs the same checked ONNX copy's
graph node by node with numpy: no library beyond numpy, and no ``onnx`` either at run time.

* :func:`write_numpy_graph` (at conversion time, where ``onnx`` is importable) flattens an
  ONNX model into one ``.npz``: its nodes, attributes and sub-graphs as JSON, every tensor
  (initializers, constants) as an array.
* :class:`NumpyGraph` loads that file (``allow_pickle=False``: a file is data, never code) and
  runs it. An op outside :data:`OPS` makes :func:`write_numpy_graph` refuse the graph with a
  one-line reason; the converter then checks the copy against the TorchScript file as it checks
  the ONNX Runtime copy (:mod:`policies.onnx_export`).

The ops follow the ONNX operator specification at opset 18 (the converter's), for the forms
the exporter writes; float math stays in float32 as ONNX Runtime's does.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = 1
"""Version of the ``.npz`` layout (a file of another version is converted again)."""
GRAPH_KEY = "__graph__"
"""The ``.npz`` entry holding the JSON description (as UTF-8 bytes)."""

_DTYPES = {
    1: np.float32, 2: np.uint8, 3: np.int8, 5: np.int16, 6: np.int32, 7: np.int64, 9: np.bool_,
    10: np.float16, 11: np.float64, 12: np.uint32, 13: np.uint64,
}  # fmt: skip
"""ONNX ``TensorProto`` data types -> numpy."""


class NumpyGraphError(ValueError):
    """A graph this module cannot run (an unsupported op or attribute), or a malformed file."""


# --------------------------------------------------------------------------- the ops


def _axes(x: np.ndarray, axes: np.ndarray | None) -> tuple[int, ...] | None:
    return None if axes is None or axes.size == 0 else tuple(int(a) % x.ndim for a in axes)


def _reduce(fn: Callable) -> Callable:
    def op(node: dict, x: np.ndarray, axes: np.ndarray | None = None) -> np.ndarray:
        attr = node["attrs"]
        if axes is None and "axes" in attr:  # ReduceX before opset 18 kept axes as attribute
            axes = np.asarray(attr["axes"], np.int64)
        keep = bool(attr.get("keepdims", 1))
        if (axes is None or axes.size == 0) and attr.get("noop_with_empty_axes", 0):
            return x
        return np.asarray(fn(x, axis=_axes(x, axes), keepdims=keep), dtype=x.dtype)

    return op


def _extreme(fn: Callable, x: np.ndarray, axis, keepdims: bool, empty: float) -> np.ndarray:
    """ReduceMax / ReduceMin; over no elements, the lowest (highest) value of the type, as
    ONNX Runtime gives (a robot with no peers reduces over an empty axis)."""
    if x.size:
        return fn(x, axis=axis, keepdims=keepdims)
    if np.issubdtype(x.dtype, np.floating):
        initial = empty
    else:
        info = np.iinfo(x.dtype) if x.dtype != np.bool_ else None
        initial = (info.min if empty < 0 else info.max) if info else empty < 0
    return fn(x, axis=axis, keepdims=keepdims, initial=initial)


def _int_div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if np.issubdtype(a.dtype, np.integer):  # ONNX integer Div truncates toward zero
        return (np.abs(a) // np.abs(b) * np.sign(a) * np.sign(b)).astype(a.dtype)
    return np.divide(a, b).astype(a.dtype)


def _conv(node: dict, x: np.ndarray, w: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """1-D convolution (N, C, L) * (M, C, k), one group: the scan encoder's."""
    attr = node["attrs"]
    if x.ndim != 3 or attr.get("group", 1) != 1 or any(d != 1 for d in attr.get("dilations", [1])):
        raise NumpyGraphError("Conv: only 1-D, one group, no dilation")
    pads, stride = attr.get("pads", [0, 0]), attr.get("strides", [1])[0]
    x = np.pad(x, ((0, 0), (0, 0), (pads[0], pads[1])))
    (n, c, _), (m, _, k) = x.shape, w.shape
    windows = np.lib.stride_tricks.sliding_window_view(x, k, axis=2)[:, :, ::stride]  # N C L' k
    cols = windows.transpose(0, 2, 1, 3).reshape(n, -1, c * k)  # N L' (C k)
    out = cols @ w.reshape(m, c * k).T  # one matmul: einsum's path search cost more than it
    if b is not None:
        out += b
    return out.transpose(0, 2, 1)


def _gemm(node: dict, a: np.ndarray, b: np.ndarray, c: np.ndarray | None = None) -> np.ndarray:
    attr = node["attrs"]
    a = a.T if attr.get("transA", 0) else a
    b = b.T if attr.get("transB", 0) else b
    out = np.float32(attr.get("alpha", 1.0)) * (a @ b)
    if c is not None:
        out = out + np.float32(attr.get("beta", 1.0)) * c
    return out.astype(a.dtype)


def _layer_norm(node: dict, x: np.ndarray, scale: np.ndarray, bias=None) -> np.ndarray:
    attr = node["attrs"]
    axes = tuple(range(attr.get("axis", -1) % x.ndim, x.ndim))
    mean = x.mean(axis=axes, keepdims=True)
    var = np.square(x - mean).mean(axis=axes, keepdims=True)
    out = (x - mean) / np.sqrt(var + np.float32(attr.get("epsilon", 1e-5))) * scale
    return (out if bias is None else out + bias).astype(x.dtype)


def _reshape(node: dict, x: np.ndarray, shape: np.ndarray) -> np.ndarray:
    dims = [int(d) for d in shape]
    if not node["attrs"].get("allowzero", 0):
        dims = [x.shape[i] if d == 0 else d for i, d in enumerate(dims)]
    return x.reshape(dims)


def _scatter_elements(node: dict, data, indices, updates) -> np.ndarray:
    attr = node["attrs"]
    axis = attr.get("axis", 0) % data.ndim
    reduction = attr.get("reduction", "none")
    out = np.array(data, copy=True)
    indices = np.where(indices < 0, indices + data.shape[axis], indices)
    grid = list(np.indices(indices.shape, sparse=True))
    grid[axis] = indices
    where = tuple(grid)
    if reduction == "none":
        out[where] = updates
    elif reduction == "add":
        np.add.at(out, where, updates)
    elif reduction == "mul":
        np.multiply.at(out, where, updates)
    elif reduction == "max":
        np.maximum.at(out, where, updates)
    elif reduction == "min":
        np.minimum.at(out, where, updates)
    else:
        raise NumpyGraphError(f"ScatterElements: reduction {reduction!r}")
    return out


def _slice(node: dict, x, starts, ends, axes=None, steps=None) -> np.ndarray:
    index = [slice(None)] * x.ndim
    axes = range(len(starts)) if axes is None else axes
    steps = [1] * len(starts) if steps is None else steps
    for start, end, axis, step in zip(starts, ends, axes, steps, strict=True):
        index[int(axis) % x.ndim] = slice(int(start), int(end), int(step))
    return x[tuple(index)]


def _softmax(node: dict, x: np.ndarray) -> np.ndarray:
    axis = node["attrs"].get("axis", -1)
    if x.size == 0:  # no peers at all: nothing to normalise
        return x
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return (e / e.sum(axis=axis, keepdims=True)).astype(x.dtype)


def _unsqueeze(node: dict, x: np.ndarray, axes: np.ndarray | None = None) -> np.ndarray:
    axes = node["attrs"]["axes"] if axes is None else axes
    return np.expand_dims(x, tuple(int(a) for a in axes))


def _squeeze(node: dict, x: np.ndarray, axes: np.ndarray | None = None) -> np.ndarray:
    axes = node["attrs"].get("axes") if axes is None else axes
    return np.squeeze(x) if axes is None else np.squeeze(x, axis=_axes(x, np.asarray(axes)))


def _split(node: dict, x: np.ndarray, split: np.ndarray | None = None) -> tuple:
    attr = node["attrs"]
    axis = attr.get("axis", 0) % x.ndim
    if split is None:
        n = attr.get("num_outputs", len(node["outputs"]))
        size = -(-x.shape[axis] // n)
        split = [min(size, x.shape[axis] - i * size) for i in range(n)]
    return tuple(np.split(x, np.cumsum(split)[:-1], axis=axis))


def _argmax(node: dict, x: np.ndarray) -> np.ndarray:
    attr = node["attrs"]
    axis = attr.get("axis", 0) % x.ndim
    if attr.get("select_last_index", 0):
        out = x.shape[axis] - 1 - np.argmax(np.flip(x, axis), axis=axis)
    else:
        out = np.argmax(x, axis=axis)
    out = out.astype(np.int64)
    return np.expand_dims(out, axis) if attr.get("keepdims", 1) else out


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return (1.0 / (1.0 + np.exp(-x))).astype(x.dtype, copy=False)


def _lstm(node: dict, x, w, r, b=None, lengths=None, h0=None, c0=None, peep=None) -> tuple:
    """ONNX LSTM, forward, default activations, no peepholes or clipping (what torch's
    exporter writes for ``nn.LSTM`` / a cell): gates i, o, f, c."""
    attr = node["attrs"]
    if attr.get("direction", "forward") != "forward" or attr.get("layout", 0) or peep is not None \
            or "activations" in attr or "clip" in attr or attr.get("input_forget", 0):  # fmt: skip
        raise NumpyGraphError("LSTM: only forward, default activations, no peepholes or clip")
    if lengths is not None and np.any(lengths != x.shape[0]):
        raise NumpyGraphError("LSTM: sequences of different lengths")
    hidden = r.shape[-1]
    batch = x.shape[1]
    h = np.zeros((batch, hidden), x.dtype) if h0 is None else h0[0]
    c = np.zeros((batch, hidden), x.dtype) if c0 is None else c0[0]
    bias = np.zeros(8 * hidden, x.dtype) if b is None else b[0]
    bias = bias[: 4 * hidden] + bias[4 * hidden :]
    ys = []
    for t in range(x.shape[0]):
        gates = x[t] @ w[0].T + h @ r[0].T + bias
        i, o, f, g = np.split(gates, 4, axis=-1)
        c = _sigmoid(f) * c + _sigmoid(i) * np.tanh(g)
        h = _sigmoid(o) * np.tanh(c)
        ys.append(h)
    y = np.stack(ys)[:, None] if ys else np.zeros((0, 1, batch, hidden), x.dtype)
    return y, h[None], c[None]


def _nonzero(node: dict, x: np.ndarray) -> np.ndarray:
    return np.asarray(np.nonzero(x), dtype=np.int64).reshape(x.ndim, -1)


def _constant(node: dict) -> np.ndarray:
    attr = node["attrs"]
    for key, dtype in (("value", None), ("value_float", np.float32), ("value_int", np.int64),
                       ("value_floats", np.float32), ("value_ints", np.int64)):  # fmt: skip
        if key in attr:
            return np.asarray(attr[key], dtype)
    raise NumpyGraphError(f"Constant: unsupported form {sorted(attr)}")


def _constant_of_shape(node: dict, shape: np.ndarray) -> np.ndarray:
    value = node["attrs"].get("value", np.zeros(1, np.float32))
    return np.full([int(d) for d in shape], value.reshape(-1)[0], dtype=value.dtype)


def _shape(node: dict, x: np.ndarray) -> np.ndarray:
    attr = node["attrs"]
    dims = np.asarray(x.shape, np.int64)
    return dims[attr.get("start", 0) : attr.get("end", None)]


def _mod(node: dict, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (np.fmod(a, b) if node["attrs"].get("fmod", 0) else np.mod(a, b)).astype(a.dtype)


def _clip(node: dict, x, low=None, high=None) -> np.ndarray:
    if low is not None:
        x = np.maximum(x, low)
    if high is not None:
        x = np.minimum(x, high)
    return x


def _cast(node: dict, x: np.ndarray) -> np.ndarray:
    to = node["attrs"]["to"]
    if to not in _DTYPES:
        raise NumpyGraphError(f"Cast: data type {to}")
    return x.astype(_DTYPES[to])


def _elementwise(fn: Callable) -> Callable:
    return lambda node, *xs: np.asarray(fn(*xs))


def _same_type(fn: Callable) -> Callable:
    """A float op whose numpy form may widen (e.g. a float32 array and a float64 scalar)."""
    return lambda node, x, *rest: np.asarray(fn(x, *rest)).astype(x.dtype, copy=False)


def _flatten(node: dict, x: np.ndarray) -> np.ndarray:
    axis = node["attrs"].get("axis", 1) % max(x.ndim, 1)
    return x.reshape(int(np.prod(x.shape[:axis])), -1)


def _gather(node: dict, x: np.ndarray, indices: np.ndarray) -> np.ndarray:
    return np.take(x, indices, axis=node["attrs"].get("axis", 0))


def _expand(node: dict, x: np.ndarray, shape: np.ndarray) -> np.ndarray:
    target = np.broadcast_shapes(x.shape, tuple(int(d) for d in shape))
    return np.broadcast_to(x, target)


OPS: dict[str, Callable] = {
    "Abs": _elementwise(np.abs), "Add": _elementwise(np.add), "And": _elementwise(np.logical_and),
    "ArgMax": _argmax, "Cast": _cast, "Clip": _clip, "Concat": None, "Constant": _constant,
    "ConstantOfShape": _constant_of_shape, "Conv": _conv, "Div": lambda n, a, b: _int_div(a, b),
    "Einsum": None, "Equal": _elementwise(np.equal), "Exp": _same_type(np.exp),
    "Expand": _expand, "Flatten": _flatten, "Gather": _gather, "Gemm": _gemm,
    "Greater": _elementwise(np.greater), "GreaterOrEqual": _elementwise(np.greater_equal),
    "Identity": lambda n, x: x, "If": None, "LayerNormalization": _layer_norm, "LSTM": _lstm,
    "Less": _elementwise(np.less), "LessOrEqual": _elementwise(np.less_equal),
    "Log": _same_type(np.log), "MatMul": _elementwise(np.matmul), "Max": _elementwise(np.maximum),
    "Min": _elementwise(np.minimum), "Mod": _mod, "Mul": _elementwise(np.multiply),
    "Neg": _elementwise(np.negative), "NonZero": _nonzero, "Not": _elementwise(np.logical_not),
    "Or": _elementwise(np.logical_or), "Pow": _same_type(np.power),
    "Range": lambda n, a, b, c: np.arange(a, b, c, dtype=a.dtype),
    "ReduceL2": _reduce(lambda x, axis, keepdims: np.sqrt(np.sum(x * x, axis, keepdims=keepdims))),
    "ReduceMax": _reduce(lambda x, axis, keepdims: _extreme(np.max, x, axis, keepdims, -np.inf)),
    "ReduceMean": _reduce(np.mean),
    "ReduceMin": _reduce(lambda x, axis, keepdims: _extreme(np.min, x, axis, keepdims, np.inf)),
    "ReduceProd": _reduce(np.prod), "ReduceSum": _reduce(np.sum), "Relu": _same_type(
        lambda x: np.maximum(x, 0)),
    "Reshape": _reshape, "ScatterElements": _scatter_elements, "Shape": _shape,
    "Sigmoid": lambda n, x: _sigmoid(x), "Slice": _slice,
    "Softmax": _softmax, "Split": _split, "Sqrt": _same_type(np.sqrt), "Squeeze": _squeeze,
    "Sub": _elementwise(np.subtract), "Tanh": _same_type(np.tanh),
    "Transpose": lambda n, x: np.transpose(x, n["attrs"].get("perm")),
    "Unsqueeze": _unsqueeze, "Where": _elementwise(np.where),
}  # fmt: skip
"""What each supported op computes: ``fn(node, *inputs)`` (a missing optional input is None).
Concat, Einsum and If are run by :class:`NumpyGraph` itself (variadic or with sub-graphs)."""


DATA_SHAPED = frozenset({"NonZero"})
"""Ops whose output shape depends on their input's values (a per-agent policy routes each
agent's rows with NonZero): no Shape of what they give is a shape value."""


# --------------------------------------------------------------------------- the file


def write_numpy_graph(onnx_path: str | Path, out: str | Path, metadata: dict[str, str]) -> None:
    """Flatten the ONNX model at ``onnx_path`` into the ``.npz`` ``out``; NumpyGraphError (one
    line) when it uses an op this module does not run."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(onnx_path))
    tensors: dict[str, np.ndarray] = {}

    def tensor(t) -> dict:
        key = f"t{len(tensors)}"
        tensors[key] = numpy_helper.to_array(t)
        return {"tensor": key}

    def attribute(a) -> Any:
        kind = onnx.AttributeProto
        if a.type == kind.GRAPH:
            return {"graph": graph(a.g)}
        if a.type == kind.TENSOR:
            return tensor(a.t)
        if a.type == kind.STRING:
            return a.s.decode()
        if a.type in (kind.INT, kind.FLOAT, kind.INTS, kind.FLOATS):
            value = onnx.helper.get_attribute_value(a)
            return list(value) if isinstance(value, list | tuple) else value
        raise NumpyGraphError(f"attribute {a.name!r} of type {a.type} is not supported")

    def graph(g) -> dict:
        nodes = []
        for n in g.node:
            if n.op_type not in OPS:
                raise NumpyGraphError(f"op {n.op_type} is not supported by the numpy runtime")
            attrs = {a.name: attribute(a) for a in n.attribute}
            nodes.append({"op": n.op_type, "inputs": list(n.input), "outputs": list(n.output),
                          "attrs": attrs})  # fmt: skip
        return {
            "nodes": nodes,
            "initializers": {i.name: tensor(i)["tensor"] for i in g.initializer},
            "inputs": [i.name for i in g.input],
            "outputs": [o.name for o in g.output],
        }

    description = {"format": FORMAT, "graph": graph(model.graph), "metadata": metadata}
    blob = np.frombuffer(json.dumps(description).encode(), np.uint8)
    with open(out, "wb") as f:  # np.savez on a path would append ".npz"
        np.savez(f, **{GRAPH_KEY: blob}, **tensors)


class NumpyGraph:
    """A flattened graph (:func:`write_numpy_graph`), run node by node with numpy.

    About half of an exported policy's nodes compute shapes (Shape, Gather, Concat,
    ConstantOfShape, ...): values that depend on the inputs' shapes alone. They are computed
    once per set of input shapes and kept (:data:`SHAPE_CACHE` sets of shapes), so a call with
    a batch size seen before runs only the nodes that depend on the data."""

    SHAPE_CACHE = 16
    """Input-shape sets whose shape values are kept (a host's batch sizes: 1 .. its robots)."""

    def __init__(self, path: str | Path):
        try:
            with np.load(str(path), allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
            description = json.loads(arrays.pop(GRAPH_KEY).tobytes().decode())
        except (OSError, ValueError, KeyError) as err:
            raise NumpyGraphError(f"{path}: not a numpy graph ({err})") from err
        if description.get("format") != FORMAT:
            raise NumpyGraphError(f"{path}: numpy graph format {description.get('format')}")
        self.metadata: dict[str, str] = description["metadata"]
        self.constants: dict[str, np.ndarray] = {}  # every graph's: ONNX names are unique
        self.graph = self._resolve(description["graph"], arrays)
        self.inputs = [n for n in self.graph["inputs"] if n not in self.constants]
        self.static: set[str] = set()
        self._mark_static(self.graph, set(self.constants), set())
        self._shape_values: dict[tuple, dict[str, np.ndarray]] = {}

    def _resolve(self, graph: dict, arrays: dict[str, np.ndarray]) -> dict:
        """Tensors by value (attributes, initializers) and sub-graphs resolved once, at load."""

        def value(v: Any) -> Any:
            if isinstance(v, dict) and "tensor" in v:
                return arrays[v["tensor"]]
            if isinstance(v, dict) and "graph" in v:
                return self._resolve(v["graph"], arrays)
            return v

        self.constants.update({name: arrays[key] for name, key in graph["initializers"].items()})
        nodes = []
        for node in graph["nodes"]:
            attrs = {k: value(v) for k, v in node["attrs"].items()}
            if node["op"] == "Constant":  # folded now: a constant is a value, not a step
                self.constants[node["outputs"][0]] = _constant({"attrs": attrs})
                continue
            nodes.append({**node, "attrs": attrs, "fn": OPS[node["op"]], "static": False})
        return {**graph, "nodes": nodes}

    def _mark_static(self, graph: dict, known: set[str], shape_unknown: set[str]) -> None:
        """Mark the nodes whose outputs follow from the inputs' shapes alone. ``known``: values
        that do (constants, Shape outputs, what only they feed); ``shape_unknown``: values whose
        very shape may depend on the data (what an If on a data-dependent condition gives, and
        everything computed from it). Every other op here has output shapes set by its input
        shapes."""
        for node in graph["nodes"]:
            inputs = [i for i in node["inputs"] if i]
            if node["op"] == "If":
                for branch in ("then_branch", "else_branch"):
                    self._mark_static(node["attrs"][branch], known, shape_unknown)
                if inputs[0] not in known:
                    shape_unknown.update(node["outputs"])
                continue
            if node["op"] == "Shape":
                static = inputs[0] not in shape_unknown
            else:
                static = all(i in known for i in inputs)
                if node["op"] in DATA_SHAPED or any(i in shape_unknown for i in inputs):
                    shape_unknown.update(node["outputs"])
            if static:
                node["static"] = True
                known.update(node["outputs"])
                self.static.update(node["outputs"])

    def run(self, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        """The graph's outputs, in order, for the inputs ``feed`` (name -> array)."""
        key = tuple((name, array.shape) for name, array in feed.items())
        values = dict(self.constants)
        values.update(feed)
        cached = self._shape_values.get(key)
        if cached is not None:
            values.update(cached)
        out = self._run(self.graph, values, cached is not None)
        if cached is None:
            if len(self._shape_values) >= self.SHAPE_CACHE:
                self._shape_values.clear()
            self._shape_values[key] = {n: values[n] for n in self.static if n in values}
        return out

    def _run(self, graph: dict, values: dict[str, np.ndarray], cached: bool) -> list[np.ndarray]:
        for node in graph["nodes"]:
            # a shape value of this input shape already known (one of a branch not taken
            # before is not: computed then)
            if cached and node["static"] and node["outputs"][0] in values:
                continue
            args = [values[i] if i else None for i in node["inputs"]]
            op = node["op"]
            if op == "If":
                branch = (
                    "then_branch" if bool(np.asarray(args[0]).reshape(-1)[0]) else "else_branch"
                )
                out = self._run(node["attrs"][branch], values, cached)
            elif op == "Concat":
                out = np.concatenate([a for a in args if a is not None], node["attrs"]["axis"])
            elif op == "Einsum":
                eq = node["attrs"]["equation"]
                out = np.einsum(eq, *args).astype(args[0].dtype, copy=False)
            else:
                out = node["fn"](node, *args)
            if isinstance(out, tuple | list):
                for name, array in zip(node["outputs"], out, strict=False):
                    values[name] = array
            else:
                values[node["outputs"][0]] = out
        return [values[name] for name in graph["outputs"]]
