"""The state of a training run and its checkpoint file: build it, save it, load it back.

:func:`new_state` builds a run from its :class:`~policies.train_config.TrainConfig` (a fresh
policy, or one initialised from a warehouse Phase I checkpoint), :func:`run_phase1` runs the
run's own Phase I, :func:`save_checkpoint` / :func:`resume_state` persist and restore it (the
config, the policy, the optimiser, the RNG states, the history), :func:`load_trained` gives the
trained policy of a checkpoint, and :func:`export_run` writes it as a TorchScript policy file
(:mod:`policies.export`).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from policies.encoder import MessageHead
from policies.envs import EnvSpec
from policies.export import git_revision
from policies.policy import CommPolicy
from policies.train_config import TrainConfig, pretrain_seed, validate
from sim_world.config_io import config_from_dict, config_to_dict

CHECKPOINT_FORMAT = "scalecomm-train/1"


@dataclass
class TrainState:
    """Everything a run carries from one iteration to the next."""

    cfg: TrainConfig
    spec: EnvSpec
    policy: CommPolicy
    optimizer: torch.optim.Optimizer | None
    torch_gen: torch.Generator
    rng: np.random.Generator
    iteration: int = 0
    global_step: int = 0
    history: list[dict] = field(default_factory=list)
    command: str = ""
    init_info: dict = field(default_factory=dict)
    """How the encoder was initialised (objective, Phase I history or checkpoint)."""
    runner: object | None = None
    """The rollout runner (not saved: a resumed run starts fresh episodes)."""
    revisions: list[list] = field(default_factory=list)
    """[first iteration, git revision] of every stretch of the run, in order: a run resumed by
    other code says so (:func:`resume_state`) and its checkpoint keeps the record."""


def encoder_parameters(policy: CommPolicy) -> list[torch.nn.Parameter]:
    """f_theta and, where the method has one, its unit-message head W_m, of every net."""
    params = []
    for net in policy.nets:
        params += list(net.body.encoder.parameters())
        head = getattr(net.method, "head", None)
        if isinstance(head, MessageHead):
            params += list(head.parameters())
    return params


def freeze_encoder(policy: CommPolicy) -> None:
    """Stop gradients into f_theta and W_m: the message space stays the Phase I one."""
    for p in encoder_parameters(policy):
        p.requires_grad_(False)


def make_optimizer(policy: CommPolicy, cfg: TrainConfig) -> torch.optim.Optimizer:
    """Adam; f_theta and W_m at ``encoder_lr_scale`` times the learning rate."""
    enc = {id(p) for p in encoder_parameters(policy)}
    trainable = [p for p in policy.parameters() if p.requires_grad]
    groups = [
        {"params": [p for p in trainable if id(p) not in enc], "lr_scale": 1.0},
        {"params": [p for p in trainable if id(p) in enc], "lr_scale": cfg.encoder_lr_scale},
    ]
    groups = [g for g in groups if g["params"]]
    for g in groups:
        g["lr"] = cfg.lr * g["lr_scale"]
    return torch.optim.Adam(groups, lr=cfg.lr, eps=1e-5)


def build_policy(cfg: TrainConfig, spec: EnvSpec | None = None) -> CommPolicy:
    return CommPolicy(spec or cfg.spec(), cfg.method, cfg.methods, cfg.policy, cfg.wire_form())


def new_state(cfg: TrainConfig, command: str = "") -> TrainState:
    """A fresh run: the policy (initialised from ``init_ckpt`` when given), no optimiser yet
    (:func:`start_training` makes it, after Phase I and freezing)."""
    validate(cfg)
    info: dict = {"objective": cfg.pretrain_objective() or "scratch"}
    ssl_ckpt = None
    if cfg.init_ckpt:
        cfg, ssl_ckpt = _with_checkpoint_encoder(cfg)
        info["ckpt"] = cfg.init_ckpt
    torch.manual_seed(cfg.seed)
    spec = cfg.spec()
    policy = build_policy(cfg, spec)
    if ssl_ckpt is not None:
        _load_ssl_checkpoint(policy, ssl_ckpt)
    return TrainState(
        cfg, spec, policy, None, torch.Generator().manual_seed(cfg.seed),
        np.random.default_rng(cfg.seed), command=command, init_info=info,
        revisions=[[0, git_revision()]],
    )  # fmt: skip


def start_training(state: TrainState) -> None:
    """Freeze the encoder if asked, then build the optimiser."""
    if state.cfg.freeze_encoder:
        freeze_encoder(state.policy)
    state.optimizer = make_optimizer(state.policy, state.cfg)


def _with_checkpoint_encoder(cfg: TrainConfig) -> tuple[TrainConfig, dict]:
    """The config with the encoder sizes of ``cfg.init_ckpt`` (a ``scalecomm ssl`` checkpoint)."""
    from policies.ssl import SSLConfig, load_checkpoint

    ckpt = load_checkpoint(cfg.init_ckpt)
    wanted = cfg.pretrain_objective()
    if wanted and ckpt["method"] != wanted:
        raise ValueError(f"{cfg.init_ckpt} holds a {ckpt['method']!r} encoder, not {wanted!r}")
    diff = cfg.spec().layout.differences(ckpt["layout"])
    if diff:
        raise ValueError(f"{cfg.init_ckpt} was trained for another layout: " + "; ".join(diff))
    enc = config_from_dict(SSLConfig, ckpt["config"]).encoder
    warehouse = dataclasses.replace(cfg.policy.warehouse, encoder=enc)
    policy = dataclasses.replace(cfg.policy, warehouse=warehouse)
    return dataclasses.replace(cfg, policy=policy), ckpt


def _load_ssl_checkpoint(policy: CommPolicy, ckpt: dict) -> None:
    """f_theta, W_m, prototypes and the CPC predictor of a ``scalecomm ssl`` checkpoint."""
    state = ckpt["message_encoder"]
    enc = {k[len("encoder.") :]: v for k, v in state.items() if k.startswith("encoder.")}
    head = {k[len("head.") :]: v for k, v in state.items() if k.startswith("head.")}
    pred = {
        k[len("predictor.") :]: v
        for k, v in ckpt["method_state"].items()
        if k.startswith("predictor.")
    }
    for net in policy.nets:
        net.body.encoder.load_state_dict(enc)
        if isinstance(getattr(net.method, "head", None), MessageHead):
            net.method.head.load_state_dict(head)
    carry_phase1(policy, pred or None, ckpt.get("prototypes"))


def carry_phase1(policy: CommPolicy, predictor: dict | None, prototypes) -> None:
    """Phase I's CPC predictor and prototypes into every net's method (the codebook)."""
    import torch.nn.functional as F

    for method in policy.methods:
        if hasattr(method, "load_phase1"):
            method.load_phase1(predictor, prototypes)
        elif prototypes is not None and prototypes.shape == method.codebook.shape:
            method.codebook = F.normalize(prototypes.detach().float().clone(), dim=1)


def run_phase1(state: TrainState, logger) -> None:
    """The run's own Phase I on its env's data (:mod:`policies.pretrain`)."""
    from policies.pretrain import pretrain

    cfg = state.cfg
    objective = cfg.pretrain_objective()
    method, history = pretrain(
        state.policy, objective, cfg.pretrain, pretrain_seed(cfg.seed), cfg.progress
    )
    predictor = getattr(method, "predictor", None)
    carry_phase1(
        state.policy,
        predictor.state_dict() if predictor is not None else None,
        method.prototypes(),
    )
    state.init_info["phase1"] = history
    logger.write_phase1(history)


def save_checkpoint(state: TrainState, path: str | Path) -> None:
    """``torch.save`` of a dict: format, config, init_info, policy and optimiser state,
    iteration, global_step, history, command and the RNG states. Written beside and then
    renamed over the last one: a run stopped while saving (a session's end kills its runs)
    keeps its previous checkpoint instead of a truncated file that cannot resume."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "config": config_to_dict(state.cfg),
            "init_info": state.init_info,
            "policy_state": state.policy.state_dict(),
            "optimizer_state": state.optimizer.state_dict(),
            "iteration": state.iteration,
            "global_step": state.global_step,
            "history": state.history,
            "command": state.command,
            "revisions": state.revisions,
            "torch_rng": state.torch_gen.get_state(),
            "numpy_rng": state.rng.bit_generator.state,
        },
        partial,
    )
    os.replace(partial, path)


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no training checkpoint there")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    return ckpt


def config_of(ckpt: dict, overrides: dict | None = None) -> TrainConfig:
    data = ckpt["config"]
    if overrides:
        data = {**data, **overrides}
    return config_from_dict(TrainConfig, data)


def _restore_policy(cfg: TrainConfig, ckpt: dict) -> CommPolicy:
    policy = build_policy(cfg)
    sd = ckpt["policy_state"]
    for key in [k for k in sd if k.endswith(".codebook")]:  # codebooks are buffers of any value
        module = policy.get_submodule(key.rsplit(".", 1)[0])
        module.codebook = sd[key].clone()
    policy.load_state_dict(sd)
    return policy


def resume_state(
    path: str | Path, iterations: int, progress: bool, command: str, continuing: bool = True
) -> TrainState:
    """Restore a run to continue it up to ``iterations``. ``continuing`` False: only to read it
    (an export), so it neither says nor records that this code continues it."""
    ckpt = load_checkpoint(path)
    cfg = config_of(ckpt, {"iterations": iterations, "progress": progress})
    policy = _restore_policy(cfg, ckpt)
    state = TrainState(
        cfg, cfg.spec(), policy, None, torch.Generator(), np.random.default_rng(),
        ckpt["iteration"], ckpt["global_step"], list(ckpt["history"]), ckpt.get("command", ""),
        ckpt.get("init_info", {}),
    )  # fmt: skip
    start_training(state)
    state.optimizer.load_state_dict(ckpt["optimizer_state"])
    state.torch_gen.set_state(ckpt["torch_rng"])
    state.rng.bit_generator.state = ckpt["numpy_rng"]
    if command:
        state.command = f"{state.command} && {command}" if state.command else command
    state.revisions = [list(r) for r in ckpt.get("revisions", [[0, "unknown"]])]
    note = revision_note(state.revisions, ckpt["iteration"], git_revision())
    if note and continuing:
        print(f"resume: {Path(path).parent}: {note}", file=sys.stderr, flush=True)
        state.revisions.append([ckpt["iteration"], git_revision()])
    return state


def revision_note(revisions: list[list], iteration: int, current: str) -> str:
    """What a resume by ``current`` code should say of a run trained by ``revisions`` up to
    ``iteration`` ('' when the code is the same)."""
    last = revisions[-1][1] if revisions else "unknown"
    if last == current:
        return ""
    return (
        f"trained up to iteration {iteration} by code revision {last[:12]}, continued by "
        f"{current[:12]}: its curves mix two versions of the code"
    )


def resume_note(run_dir: str | Path) -> str:
    """:func:`revision_note` of the run in ``run_dir`` against this checkout ('' when it has no
    checkpoint, or was trained by this code): what a resumed grid says before it runs."""
    path = Path(run_dir) / "checkpoint.pt"
    if not path.is_file():
        return ""
    ckpt = load_checkpoint(path)
    return revision_note(ckpt.get("revisions", []), ckpt["iteration"], git_revision())


def load_trained(path: str | Path) -> tuple[CommPolicy, dict]:
    """The trained policy of a checkpoint (eval mode) and the checkpoint dict."""
    ckpt = load_checkpoint(path)
    return _restore_policy(config_of(ckpt), ckpt).eval(), ckpt


def export_run(state: TrainState, path: str | Path) -> Path:
    """TorchScript policy file of a run's current policy, with the run's metadata."""
    from policies.export import export_policy

    cfg = state.cfg
    return export_policy(
        state.policy,
        path,
        wire=cfg.wire_form(),
        command=state.command,
        extra={
            "init": state.init_info.get("objective", ""),
            "iterations": state.iteration,
            "global_step": state.global_step,
        },
    )
