"""TorchScript export of a trained warehouse policy (any method, with or without memory), with
its metadata, and the checked loader.

A policy file is one ``torch.jit.save`` archive of :class:`ExportedPolicy`:

* ``forward(obs, agent, peer_messages, peer_mask, state)`` for B robots at once: flat
  observations (B, D) (:meth:`sim_world.obs_layout.ObservationLayout.flatten` of self, tasks,
  mask, scan), each row's robot id (B,) int64 (a per-agent policy runs that robot's network),
  the peers' messages of the previous step as vectors (B, P, d) with their mask (B, P) (True =
  present and fresh; P may be 0), and each robot's memory state (B, S) (S = 0 without memory;
  zeros when the robot starts: a new episode, a (re)join) -> (action logits (B, K + 1), the
  message each robot sends as the receivers will read it (B, d), its wire symbol (B,) int64,
  the new memory state (B, S); a robot's memory steps at its decisions only and is handed back
  unchanged at the other steps, ``metadata["memory_steps"]``). Invalid slots have logit -inf;
  the greedy action is the argmax, K = skip.
* The wire (``metadata["wire"]``, :mod:`policies.methods.base`): ``unit`` sends the vector
  (and its nearest prototype id as the symbol), ``token`` only the symbol (a prototype id; the
  receiver looks up the row of ``metadata["codebook"]``), ``bits`` only the symbol (the bits as
  one integer; the receiver unpacks them), ``none`` nothing (symbol -1).

Metadata in ``_extra_files``:

* ``layout.json``: :meth:`sim_world.obs_layout.ObservationLayout.to_dict` of the training world,
  the one record of the observation layout (K, sizes, field names, normalisers, version);
* ``metadata.json``: format, method, wire, message_dim, memory, state_dim, memory_steps
  ("decisions", or "every step" without memory; files exported before it existed have no such
  key, and their memory stepped every step), per_agent,
  num_agents, num_prototypes, the codebook (P x d list), training_command, git_revision,
  torch_version, created (UTC ISO time) and whatever ``extra`` the exporter passed.

:func:`load_policy` refuses a missing or corrupt file (:class:`PolicyFileError`) and a file
whose layout differs from the world's (:class:`PolicyLayoutError`, naming what differs).
"""

from __future__ import annotations

import contextlib
import copy
import datetime as _dt
import json
import subprocess
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Tuple  # noqa: UP035 - TorchScript needs typing generics

import torch
from torch import Tensor, nn

from policies.methods.base import bits_to_symbol
from policies.policy import CommPolicy
from policies.policy_file import (  # noqa: F401 - the names this module always offered
    DEFAULT_POLICY,
    DEFAULT_POLICY_DIR,
    EXTRA_FILES,
    POLICY_FORMAT,
    WIRE_FORMS,
    PolicyFile,
    PolicyFileError,
    PolicyLayoutError,
    check_layout,
    checked_policy_file,
    find_policy_file,
)
from sim_world.obs_layout import ObservationLayout

WIRE_CODES = {name: code for code, name in enumerate(WIRE_FORMS)}


class ExportedPolicy(nn.Module):
    """The deployable policy: observations + peers' messages + memory -> logits, message,
    symbol, memory (see the module docstring)."""

    def __init__(self, policy: CommPolicy, wire: str):
        super().__init__()
        self.nets = nn.ModuleList(list(policy.nets))
        self.num_actions = policy.spec.num_actions
        self.message_dim = policy.message_dim
        self.state_dim = policy.state_dim
        self.shared = len(policy.nets) == 1
        self.wire_code = WIRE_CODES[wire]

    def forward(
        self,
        obs: Tensor,
        agent: Tensor,
        peer_messages: Tensor,
        peer_mask: Tensor,
        state: Tensor,
    ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:  # noqa: UP006
        obs = obs.float()
        peers = peer_messages.float()
        mask = peer_mask > 0
        B = obs.shape[0]
        logits = torch.zeros(B, self.num_actions)
        message = torch.zeros(B, self.message_dim)
        symbol = torch.full((B,), -1, dtype=torch.int64)
        new_state = torch.zeros(B, self.state_dim)
        start = torch.zeros(B, dtype=torch.bool)
        for k, net in enumerate(self.nets):
            rows = torch.arange(B) if self.shared else torch.nonzero(agent == k).squeeze(1)
            if rows.numel() > 0:
                o = obs.index_select(0, rows)
                _, z, u = net.sense(o)
                sent = net.transmit(u, None, True)
                read = net.read(peers.index_select(0, rows))
                lg, _, st = net.decide(
                    o, z, u, read, mask.index_select(0, rows), agent.index_select(0, rows),
                    state.index_select(0, rows).float(), start.index_select(0, rows),
                )  # fmt: skip
                logits.index_copy_(0, rows, lg)
                message.index_copy_(0, rows, sent)
                new_state.index_copy_(0, rows, st)
                if self.wire_code == 3:  # bits
                    symbol.index_copy_(0, rows, bits_to_symbol(sent))
                elif self.wire_code != 0:  # unit, token: the nearest prototype
                    symbol.index_copy_(0, rows, net.method.nearest_prototype(sent))
        return logits, message, symbol, new_state


def git_revision(cwd: str | Path | None = None) -> str:
    """``git rev-parse HEAD`` (+ "-dirty" when tracked files changed), or "unknown"."""
    cwd = cwd or Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def policy_metadata(
    policy: CommPolicy, wire: str, command: str = "", extra: dict | None = None
) -> dict:
    codebook = policy.nets[0].method.codebook.detach().cpu()
    return {
        "format": POLICY_FORMAT,
        "method": policy.method_name,
        "wire": wire,
        "message_dim": policy.message_dim,
        "memory": policy.cfg.memory,
        "state_dim": policy.state_dim,
        "memory_steps": "decisions" if policy.memory_at_decisions else "every step",
        "per_agent": len(policy.nets) > 1,
        "num_agents": policy.num_agents,
        "num_prototypes": int(codebook.shape[0]),
        "codebook": codebook.tolist(),
        "training_command": command,
        "git_revision": git_revision(),
        "torch_version": torch.__version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        **(extra or {}),
    }


def export_policy(
    policy: CommPolicy,
    path: str | Path,
    wire: str | None = None,
    command: str = "",
    extra: dict | None = None,
) -> Path:
    """Script ``policy`` (a CPU copy in eval mode) and save it with its metadata to ``path``.

    ``wire``: the wire form (default: the method's own)."""
    if policy.spec.kind != "warehouse":
        raise ValueError("only warehouse policies are exported (the ROS agent runs them)")
    wire = wire or policy.wire
    if wire not in WIRE_FORMS:
        raise ValueError(f"wire must be one of {', '.join(WIRE_FORMS)}, got {wire!r}")
    eager = copy.deepcopy(policy).cpu().eval()
    for p in eager.parameters():
        p.requires_grad_(False)
    with _quiet_jit():
        scripted = torch.jit.script(ExportedPolicy(eager, wire))
    meta = policy_metadata(eager, wire, command, extra)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    layout = policy.spec.layout
    files = {"layout.json": json.dumps(layout.to_dict()), "metadata.json": json.dumps(meta)}
    with _quiet_jit():
        torch.jit.save(scripted, str(path), _extra_files=files)
    return path


@contextlib.contextmanager
def _quiet_jit():
    """TorchScript is deprecated in favour of torch.export, but it is what a node can load without
    Python source or a compiler; silence the per-call DeprecationWarning."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit")
        yield


@dataclass
class LoadedPolicy(PolicyFile):
    """A checked policy file with its TorchScript module."""

    module: torch.jit.ScriptModule | None = None
    """The loaded TorchScript archive (eval mode, CPU)."""

    @property
    def codebook(self) -> Tensor:
        """The codebook (P, d) as a tensor."""
        return torch.from_numpy(self.codebook_array)


def load_policy(
    path: str | Path | None = None, expected_layout: ObservationLayout | dict | None = None
) -> LoadedPolicy:
    """Load a policy file (default: the shipped one) and check it against the world's layout.

    Raises:
        PolicyFileError: the file is missing, unreadable, corrupt or lacks its metadata.
        PolicyLayoutError: its layout differs from ``expected_layout`` (message lists what).
    """
    path = Path(path) if path is not None else DEFAULT_POLICY
    if not path.is_file():
        raise PolicyFileError(f"{path}: no such policy file")
    files = {name: "" for name in EXTRA_FILES}
    try:
        with _quiet_jit():
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=files)
    except Exception as err:  # torch raises RuntimeError / ValueError / zipfile errors
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise PolicyFileError(f"{path}: not a readable TorchScript policy file ({first})") from err
    checked = checked_policy_file(path, files)
    loaded = LoadedPolicy(checked.layout, checked.metadata, path, module.eval())
    if expected_layout is not None:
        check_layout(loaded, expected_layout)
    return loaded


def with_module(policy: PolicyFile) -> LoadedPolicy:
    """``policy`` with its TorchScript module loaded (itself if it has one)."""
    if isinstance(policy, LoadedPolicy) and policy.module is not None:
        return policy
    return load_policy(policy.path, policy.layout)


def find_default_policy(
    layout: ObservationLayout | dict,
    layout_name: str = "",
    folder: str | Path = DEFAULT_POLICY_DIR,
) -> LoadedPolicy:
    """:func:`policies.policy_file.find_policy_file`, loaded: the shipped policy file whose
    stored observation layout equals the world's.

    Raises:
        PolicyLayoutError: no file fits; the message lists what is there and what to do next.
    """
    return with_module(find_policy_file(layout, layout_name, folder))
