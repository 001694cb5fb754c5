"""The configuration of one training run: any env, any method, feed-forward or recurrent.

Defaults are the warehouse's (the paper: 6 epochs, 16,384 env steps per iteration = 32 worlds x
512 steps); :func:`env_defaults` gives the grids' (CleanRL-sized: 64 copies x 64 steps, 4 epochs
of 4 minibatches). :func:`make_config` applies env defaults, then a YAML file, then
``key=value`` overrides, and checks the result (:func:`validate`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from policies.augment import AugmentConfig
from policies.envs import ENVS, WAREHOUSE, EnvSpec, env_spec
from policies.methods import WIRE_FORMS, MethodsConfig, method_class
from policies.policy import PolicyConfig
from policies.ssl_methods import METHODS as SSL_OBJECTIVES
from policies.ssl_methods import LossConfig
from sim_world.config import WarehouseConfig

INITS = ("method", "scratch", *SSL_OBJECTIVES)
"""Encoder initialisations: "method" (the method's own Phase I, e.g. SCALE-COMM's; none for the
others), "scratch", or a Phase I objective run on the env's data before PPO."""
TRAIN_SEED_STRIDE = 10_000_000
"""Training copies of seed s draw their episodes from seed (s + 1) x stride on, away from the
evaluation seeds (warehouse 10,000 + e, grids 1,000,003) and from Phase I's
(:func:`pretrain_seed`)."""
PRETRAIN_SEED_BASE = 2_000_000
"""Phase I's data of seed s is collected from world seed ``PRETRAIN_SEED_BASE + s x
PRETRAIN_SEED_STRIDE`` on: above the table's held-out worlds (10,000 + e), the ship test's
(20,000 + e) and ``scalecomm ssl``'s data (e and 100,000 + e), below every training copy's.
(It was ``s x 1,000``: from seed 10 on a warehouse run's Phase I collected on the held-out
worlds.)"""
PRETRAIN_SEED_STRIDE = 1_000
"""World seeds each training seed's Phase I may use (a warehouse collection of ``copies``
worlds uses ``copies`` x its episodes per world of them)."""


def pretrain_seed(seed: int) -> int:
    """The first world seed of training seed ``seed``'s Phase I data (see PRETRAIN_SEED_BASE)."""
    return PRETRAIN_SEED_BASE + seed * PRETRAIN_SEED_STRIDE


@dataclass
class PretrainConfig:
    """Phase I on the env's own data: collect with a heuristic, then self-supervised epochs."""

    copies: int = 40
    """Env copies collected side by side (the paper: 40 warehouse episodes)."""
    steps: int = 200
    """Steps collected per copy (the paper: 200-step episodes)."""
    epochs: int = 30
    """Phase I epochs (the paper: 30); each is len(data) // batch_size optimiser steps."""
    batch_size: int = 384
    """Rows per batch (whole frames: all agents of a step, and the same frames k steps on)."""
    lr: float = 1e-3
    """Adam learning rate of Phase I."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Phase I objective hyper-parameters (every SCALE-COMM term, the baselines' settings)."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """The asymmetric views on the warehouse (scan masking, slot drop, task noise, dropout)."""
    grid_feature_drop: tuple[float, float] = (0.1, 0.0)
    """Grids: probability of zeroing a feature in the strong and the weak view."""
    grid_noise: tuple[float, float] = (0.05, 0.01)
    """Grids: std of Gaussian noise on the features of the strong and the weak view."""


@dataclass
class TrainConfig:
    """One training run (CleanRL-style: every knob one field; derived values are computed)."""

    env: str = WAREHOUSE
    """Env name: warehouse or a grid level (policies.envs.ENVS)."""
    method: str = "scalecomm"
    """Communication method (policies.methods.METHODS)."""
    init: str = "method"
    """Encoder initialisation (INITS): "method" runs the method's own Phase I (SCALE-COMM's)."""
    init_ckpt: str = ""
    """A Phase I checkpoint (scalecomm ssl's checkpoint.pt, warehouse) used instead of running
    Phase I; its objective must be ``init`` (or the method's)."""
    wire: str = "method"
    """What goes over the wire: "method" (its own), or unit / token / bits / none."""
    freeze_encoder: bool = False
    """True: f_theta (and the method's W_m) stay as Phase I left them."""
    encoder_lr_scale: float = 1.0
    """Learning rate of f_theta and the message head relative to ``lr``."""
    seed: int = 0
    """Seed of initialisation, sampling, Phase I data and the training copies."""
    world: WarehouseConfig = field(default_factory=WarehouseConfig)
    """Warehouse: the world (layout, scenario, episode length: the paper's 300)."""
    grid: dict[str, Any] = field(default_factory=dict)
    """Grids: fields of the level's config replaced (e.g. {"vision": 1, "add_rate": 0.1})."""
    num_envs: int = 32
    """Copies stepped together."""
    rollout_steps: int = 512
    """Steps of every copy per iteration (env steps per iteration = num_envs x this)."""
    iterations: int = 40
    """PPO iterations."""
    epochs: int = 6
    """Passes over each rollout (the paper: 6)."""
    minibatch_size: int = 512
    """Decisions per gradient step: decision samples (feed-forward), or as many whole sequence
    chunks as hold about this many decisions (recurrent, or minibatch_by "sequences")."""
    num_minibatches: int = 0
    """If > 0: split each epoch into this many minibatches instead (minibatch_size derived)."""
    minibatch_by: str = "samples"
    """Feed-forward minibatches of "samples" (decision steps, each with its peers' observations:
    cheap where decisions are sparse, the warehouse's 6 % of agent steps) or of "sequences"
    (chunks of copies, every row sensed once: where most steps are decisions, the grids). With
    memory always sequences."""
    seq_len: int = 32
    """Steps per sequence chunk (the memory is replayed from the rollout's stored state at the
    chunk's start; rollout_steps must be a multiple). A memory that steps at decisions only (the
    warehouse's) replays chunks of this many of one robot's decisions instead."""
    lr: float = 1e-3
    """Adam learning rate."""
    anneal_lr: bool = True
    """Linear learning-rate decay to 0 over the run."""
    gamma: float = 0.99
    """Discount per env step."""
    gae_lambda: float = 0.95
    """GAE lambda per decision."""
    clip_coef: float = 0.2
    """PPO ratio clip."""
    clip_vloss: bool = True
    """Clip the value update like the policy's (CleanRL)."""
    ent_coef: float = 0.01
    """Entropy bonus."""
    vf_coef: float = 0.5
    """Value-loss weight."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip (of all parameters, or of each group, see clip_message_apart)."""
    clip_message_apart: bool = False
    """Clip the message pathway's gradient (method head, decoder, predictor) apart from the
    policy's, so that a large auxiliary gradient cannot shrink the RL step."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    target_kl: float = 0.0
    """Stop the epochs early once approx KL exceeds this (0: never)."""
    team_reward: float = 0.0
    """w in r_i <- (1 - w) r_i + w mean_j r_j (0: each agent's own reward)."""
    aux_steps: int = 16
    """Steps of the rollout window an auxiliary loss sees per minibatch."""
    aux_copies: int = 8
    """Copies of that window (all their agents); in sequence minibatches, at most this many of
    the minibatch's chunks, each its whole length."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    """The policy network: memory (none / gru / lstm), sizes, shared or per-agent."""
    methods: MethodsConfig = field(default_factory=MethodsConfig)
    """Settings of the communication methods."""
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    """Phase I (when ``init`` asks for it)."""
    eval_every: int = 0
    """Evaluate on held-out episodes every this many iterations (0: only after the last, if
    eval_episodes > 0)."""
    eval_episodes: int = 0
    """Held-out episodes per evaluation (0: none)."""
    eval_greedy: bool = True
    """Evaluate with the argmax action (as the ROS agent acts); False: sample (fixed seed)."""
    add_rate_start: float | None = None
    """Traffic-Junction: the arrival rate training starts at, ramped linearly to the level's
    rate over ``curriculum`` (IC3Net's curriculum); None: the level's rate throughout.
    Evaluation always uses the level's rate."""
    curriculum: tuple[float, float] = (0.1, 0.6)
    """Fractions of the run where the arrival-rate ramp starts and where it reaches the level's
    rate."""
    rollout_workers: int = 0
    """0: collect rollouts in this process; N > 0: on N Ray actors of num_envs / N copies each
    (policies.rollout_workers; a local Ray, or the cluster ray.init connected to)."""
    threads: int = 1
    """torch CPU threads (1 is fastest for these small matrices on a shared 2-core machine)."""
    progress: bool = True
    """tqdm progress bar."""
    tensorboard: bool = True
    """Write TensorBoard scalars (CleanRL's names) under the run's ``tb/``."""

    @property
    def recurrent(self) -> bool:
        return self.policy.memory != "none"

    def spec(self) -> EnvSpec:
        return env_spec(self.env, self.world, self.grid)

    def pretrain_objective(self) -> str:
        """The Phase I objective this run uses ("" for none)."""
        if self.init == "method":
            return method_class(self.method).pretrain
        return "" if self.init == "scratch" else self.init

    def wire_form(self) -> str:
        """The wire form of the exported policy."""
        return method_class(self.method).wire if self.wire == "method" else self.wire


GRID_DEFAULTS: dict[str, Any] = {
    "num_envs": 64,
    "rollout_steps": 64,
    "iterations": 200,
    "epochs": 4,
    "num_minibatches": 4,
    "lr": 5e-4,
    "clip_vloss": False,
    "clip_message_apart": True,
    "aux_steps": 32,
    "aux_copies": 16,
    "seq_len": 16,
    "minibatch_by": "sequences",
    "eval_every": 10,
    "eval_episodes": 1000,
    "eval_greedy": False,
    "pretrain": {"copies": 64, "steps": 128, "epochs": 10},
}
"""The grids' defaults (the former grid trainer's: CleanRL-sized PPO, sampled evaluation)."""


def env_defaults(env: str) -> dict[str, Any]:
    """Config fields that differ from the warehouse defaults on ``env``."""
    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; choose from {', '.join(ENVS)}")
    return {} if env == WAREHOUSE else dict(GRID_DEFAULTS)


def validate(cfg: TrainConfig) -> None:
    """ValueError (one line, naming the field) for a config that cannot run."""
    spec = cfg.spec()
    if cfg.init not in INITS:
        raise ValueError(f"init must be one of {', '.join(INITS)}, got {cfg.init!r}")
    _validate_wire(cfg)
    for name in ("num_envs", "rollout_steps", "iterations", "epochs", "seq_len", "aux_steps",
                 "aux_copies"):  # fmt: skip
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.rollout_steps < 2:
        raise ValueError("rollout_steps must be >= 2")
    _validate_minibatches(cfg)
    if cfg.num_minibatches < 0 or cfg.minibatch_size < 1:
        raise ValueError("minibatch_size must be >= 1 and num_minibatches >= 0")
    if cfg.init_ckpt and spec.kind != "warehouse":
        raise ValueError("init_ckpt is a warehouse Phase I checkpoint; grids run Phase I in place")
    if cfg.add_rate_start is not None:
        _validate_curriculum(cfg)
    delay = cfg.methods.comm.delay
    if delay not in (0, 1):
        raise ValueError(f"methods.comm.delay must be 0 or 1, got {delay!r}")
    if delay == 0 and spec.kind == "warehouse":
        raise ValueError(
            "methods.comm.delay 0 (messages read in the step they are sent) is for the grids: "
            "the ROS agents read their peers' messages of the previous step"
        )


def _validate_minibatches(cfg: TrainConfig) -> None:
    if cfg.recurrent and cfg.policy.memory_dim < 1:
        raise ValueError(f"policy.memory_dim (the hidden-state size) must be >= 1, got "
                         f"{cfg.policy.memory_dim}")  # fmt: skip
    if cfg.minibatch_by not in ("samples", "sequences"):
        raise ValueError(f"minibatch_by must be samples or sequences, got {cfg.minibatch_by!r}")
    if cfg.recurrent and cfg.rollout_steps % cfg.seq_len:
        raise ValueError(
            f"rollout_steps ({cfg.rollout_steps}) must be a multiple of seq_len ({cfg.seq_len})"
        )


def _validate_wire(cfg: TrainConfig) -> None:
    cls = method_class(cfg.method)
    if cfg.wire not in ("method", *WIRE_FORMS):
        raise ValueError(f"wire must be method or one of {', '.join(WIRE_FORMS)}, got {cfg.wire!r}")
    wire = cfg.wire_form()
    has_prototypes = cls.learns_prototypes or cfg.pretrain_objective() in ("scalecomm", "swav")
    if wire == "token" and not has_prototypes:
        raise ValueError(
            f"the token wire needs prototypes; {cfg.method} has none (init {cfg.init}): use a "
            "method or init that learns them (scalecomm, swav)"
        )
    if wire != "none" and not cls.sends:
        raise ValueError(f"{cfg.method} sends nothing; its wire can only be none")
    if wire == "none" and cls.sends and cfg.wire != "method":
        raise ValueError(f"{cfg.method} sends messages; wire none would drop them (use none)")


def _validate_curriculum(cfg: TrainConfig) -> None:
    if "add_rate" not in _grid_fields(cfg.env):
        raise ValueError(f"add_rate_start is a Traffic-Junction setting; {cfg.env} has none")
    if not 0.0 <= cfg.add_rate_start <= 1.0:
        raise ValueError(f"add_rate_start must be in [0, 1], got {cfg.add_rate_start}")
    if not 0.0 <= cfg.curriculum[0] <= cfg.curriculum[1] <= 1.0:
        raise ValueError(f"curriculum must be 0 <= start <= end <= 1, got {cfg.curriculum}")


def _grid_fields(env: str) -> set[str]:
    if env == WAREHOUSE:
        return set()
    from sim_world.marl import benchmark

    return set(benchmark(env).config.__dataclass_fields__)


def make_config(
    env: str,
    method: str,
    path: str | None = None,
    overrides: list[str] = (),
    base: dict[str, Any] | None = None,
) -> TrainConfig:
    """Warehouse defaults <- the env's <- ``base`` <- YAML ``path`` <- ``key=value`` overrides."""
    from sim_world.config_io import _merge, load_config

    data = env_defaults(env)
    if base:
        _merge(data, base)
    data["env"], data["method"] = env, method
    cfg = load_config(TrainConfig, path, list(overrides), base=data)
    validate(cfg)
    return cfg
