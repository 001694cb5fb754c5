"""Ways of executing a policy file's forward pass: TorchScript, or ONNX Runtime.

The TorchScript file is the artefact (:mod:`policies.export`); a runtime is a way of executing
its ``forward(obs, agent, peer_messages, peer_mask, state) -> (logits, message, symbol,
state)``, here on numpy arrays in and out:

* ``torchscript``: the file's module, unoptimised (:class:`~policies.forward.TorchScriptForward`);
* ``onnx``: an ONNX Runtime session (one intra-op thread, sequential execution) of an ONNX
  copy of the module (:class:`~policies.forward.OnnxForward`). The copy is made when a file is
  first run this way and checked against the file then (:mod:`policies.onnx_export`); it is
  cached beside the file as ``<file>.onnx`` (or under ``~/.cache/scalecomm/onnx`` when that
  folder is read-only) and records the SHA-256 of the ``.pt`` it came from and the ONNX Runtime
  version that checked it, so a copy of another file, or of an older version of the same file,
  is never run;
* ``numpy``: the same checked ONNX graph run by numpy alone (:class:`~policies.forward.
  NumpyForward`, :mod:`policies.numpy_graph`), made and checked with the ONNX copy and kept
  beside it as ``<copy>.npz``: the lightest agent process (no torch, no onnxruntime), at a
  slower forward pass;
* ``auto``: :data:`AUTO_RUNTIME`, the faster one as measured (BENCHMARKS.md "Inference
  runtimes").

A file the ONNX or numpy path cannot convert, or whose copy fails the check, runs on TorchScript
after one warning line that says why. This module imports neither torch nor onnxruntime until a
runtime needs it: with a checked copy in its cache, an agent on the ONNX or numpy path never
imports torch (one that has to convert makes the copy in a child process).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from policies.forward import (
    SOURCE_KEY,
    NumpyForward,
    OnnxForward,
    TorchScriptForward,
    numpy_cache_path,
    onnx_cache_path,
    ort_version,
)
from policies.numpy_graph import FORMAT as NUMPY_FORMAT
from policies.policy_file import PolicyFile, file_digest

RUNTIMES = ("torchscript", "onnx", "numpy", "auto")
"""The runtime names an agent accepts (``--runtime``, the ``runtime`` parameter)."""
AUTO_RUNTIME = "onnx"
"""What ``auto`` runs: ONNX Runtime's forward pass, called once per 100 ms as an agent calls
it, had a lower median and p99 than TorchScript's in every run, both shipped sizes (p99
0.28-0.39x in thread CPU; BENCHMARKS.md "Inference runtimes")."""
DEFAULT_RUNTIME = "auto"
"""The runtime of an agent and of the in-process twin when none is named."""


def check_runtime(name: str) -> str:
    """``name`` if it is a runtime (:data:`RUNTIMES`); ValueError in one line otherwise."""
    if name not in RUNTIMES:
        raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, got {name!r}")
    return name


def _current_copy(cache: Path, digest: str) -> OnnxForward | None:
    """The cached copy's session if it was made from this very file and checked by this
    onnxruntime; None otherwise (absent, stale, unreadable)."""
    if not cache.is_file():
        return None
    try:
        forward = OnnxForward(cache)
    except Exception:  # a truncated or foreign file: convert again
        return None
    meta = forward.metadata
    if meta.get(SOURCE_KEY) != digest or meta.get("onnxruntime") != ort_version():
        return None
    return forward


def convert_policy(policy_path: Path) -> dict:
    """Make and check the ONNX copy of ``policy_path`` (:func:`policies.onnx_export.convert`):
    in this process when torch is already imported, else in a child process, so that this one
    stays free of torch."""
    if "torch" in sys.modules:
        from policies.onnx_export import convert

        return convert(policy_path)
    run = subprocess.run(
        [sys.executable, "-m", "policies.onnx_export", str(policy_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    lines = run.stdout.strip().splitlines()
    try:
        return json.loads(lines[-1])
    except (IndexError, ValueError):
        last = (run.stderr.strip().splitlines() or ["no output"])[-1]
        return {"ok": False, "reason": f"the converter failed ({last})", "path": ""}


def onnx_forward(policy: PolicyFile) -> tuple[OnnxForward | None, str]:
    """(the checked ONNX Runtime session of ``policy``, '') or (None, why not)."""
    if not ort_version():
        return None, "onnxruntime is not installed"
    digest = file_digest(policy.path)
    cached = _current_copy(onnx_cache_path(policy.path, digest), digest)
    if cached is not None:
        return cached, ""
    result = convert_policy(policy.path)
    if not result.get("ok"):
        return None, f"its ONNX copy was refused: {result.get('reason')}"
    return OnnxForward(result["path"]), ""


def _current_numpy_copy(cache: Path, digest: str) -> NumpyForward | None:
    """The cached numpy form if it was made from this very file in this format; else None."""
    if not cache.is_file():
        return None
    try:
        forward = NumpyForward(cache)
    except Exception:  # truncated, foreign, another format: convert again
        return None
    meta = forward.metadata
    if meta.get(SOURCE_KEY) != digest or meta.get("numpy_graph_format") != str(NUMPY_FORMAT):
        return None
    return forward


def numpy_forward(policy: PolicyFile) -> tuple[NumpyForward | None, str]:
    """(the checked numpy form of ``policy``'s ONNX copy, '') or (None, why not)."""
    digest = file_digest(policy.path)
    cached = _current_numpy_copy(numpy_cache_path(policy.path, digest), digest)
    if cached is not None:
        return cached, ""
    result = convert_policy(policy.path).get("numpy") or {}
    if not result.get("ok"):
        return None, f"its numpy copy was refused: {result.get('reason', 'no reason given')}"
    return NumpyForward(result["path"]), ""


def _warn_on_stderr(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)


def open_forward(
    policy: PolicyFile, runtime: str = DEFAULT_RUNTIME, one_thread: bool = True, warn=None
) -> TorchScriptForward | OnnxForward | NumpyForward:
    """The forward pass of ``policy`` on ``runtime`` (:data:`RUNTIMES`); on the ONNX or numpy
    path a file that cannot be converted or checked runs on TorchScript after one ``warn`` line
    (default: ``warning: ...`` on stderr).

    Returns:
        A :class:`TorchScriptForward`, :class:`OnnxForward` or :class:`NumpyForward`.
    """
    check_runtime(runtime)
    chosen = AUTO_RUNTIME if runtime == "auto" else runtime
    if chosen in ("onnx", "numpy"):
        forward, why = onnx_forward(policy) if chosen == "onnx" else numpy_forward(policy)
        if forward is not None:
            return forward
        path = "ONNX Runtime" if chosen == "onnx" else "numpy"
        (warn or _warn_on_stderr)(f"{policy.path}: running on TorchScript, not {path}: {why}")
    from policies.export import with_module

    return TorchScriptForward(with_module(policy), one_thread)
