"""What every communication method provides: the one interface of the warehouse and the grids.

A method turns an agent's observation features ``z`` (the output of the policy's shared encoder
f_theta) into what it sends, says what goes over the wire and how many bytes that is, how a
receiver reads a peer's message, and adds its own auxiliary loss. The policy network around it
(:mod:`policies.policy`) is the same for every method of one env; only these pieces differ:

* :meth:`CommMethod.encode`: ``z`` (..., d_z) -> ``u`` (..., d), the message before the channel;
* :meth:`CommMethod.transmit`: ``u`` -> what the receiver reads (a unit vector, bits, or DIAL's
  noisy sigmoid in training); ``execute=True`` gives exactly what the wire reconstructs;
* :meth:`CommMethod.read`: a received message -> the receiver's per-peer input (AEComm decodes
  it with its decoder; the others read it as it is);
* :meth:`CommMethod.aux_loss`: the method's own loss on a window of the rollout
  (:class:`AuxBatch`), added to the PPO loss;
* ``pretrain``: the Phase I self-supervised objective run on the env's own collected data before
  PPO (SCALE-COMM: every term of the paper), or "" for none.

**Timing.** A message computed from the observation at step t is read by the receivers at step
t + 1 (as in AEComm, DIAL and the ROS stack); nothing sent at t can reach a receiver's action
at t. ``CommConfig.delay = 0`` reads it within the step instead, as CommNet's and IC3Net's
communication passes do (grids only).

**Detached vs DIAL.** A method with ``dial = False`` is read detached: no gradient of a
receiver's loss reaches the sender (the paper's decoupling of message learning from policy
optimisation; AEComm's and CACL's detached messages). ``dial = True`` keeps the path from the
receivers' PPO loss into the sender's message head and encoder (DIAL, Foerster et al. 2016).

**Wire forms** (:data:`WIRE_FORMS`), what a robot publishes on ``/scalecomm/latent``:

* ``none``: nothing is sent;
* ``unit``: ``d`` float32, a unit vector (and its nearest prototype id, or -1);
* ``token``: only the id of the nearest prototype; the receiver looks the row up in the codebook
  that ships inside the policy file (any method with prototypes);
* ``bits``: ``d <= 15`` binary units sent as one integer (the symbol of the implicit codebook
  {0, 1}^d); the receiver unpacks it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from policies.policy_file import WIRE_FORMS  # noqa: F401 - read without torch by the agent

MAX_BITS = 15
"""A ``bits`` message travels as one int16 symbol (``LatentMessage.prototype_id``)."""


@dataclass
class CommConfig:
    """Message sizes and the settings every method shares."""

    message_dim: int = 0
    """d, the message width; 0: the env's default (warehouse 32, the paper's d_m; grids 10,
    AEComm's 10 bits), the same for every method of one env."""
    head_hidden: int = 32
    """Hidden width of a method's message MLP z -> u (AEComm, CACL) and of AEComm's decoder."""
    dial_sigma: float = 2.0
    """Std of the DIAL channel's training noise (DIAL's sigma = 2)."""
    aux_coef: float = 1.0
    """Weight of the method's auxiliary loss in the total loss (AEComm: MSE weight 1.0)."""
    num_prototypes: int = 16
    """P, codebook rows: the prototypes of methods that learn them (SCALE-COMM's Phase I), a
    fixed random unit codebook (seed 0) for the others (the warehouse's task bias reads it)."""
    delay: int = 1
    """Steps from a message's sending to its reading. 1: sent at t, read at t + 1 (the ROS
    stack's timing, and AEComm's and DIAL's). 0: read in the step it is sent (CommNet's and
    IC3Net's communication passes, inside one step's forward; the former grid trainer's). 0 is
    for the grids only: a robot does not wait for its peers' messages of the same step."""


@dataclass
class AuxBatch:
    """A window of the rollout seen by an auxiliary loss: arrays (L, C, N, ...) = steps x copies x
    agents, the copies' consecutive steps."""

    obs: Tensor
    """(L, C, N, D) observations."""
    present: Tensor
    """(L, C, N) the agent sent a message at that step."""
    episode: Tensor
    """(L, C) int64 episode id (distinct across copies)."""
    step: Tensor
    """(L, C) int64 rollout step of each row (windows of different copies may start apart)."""
    h: Tensor
    """(L, C, N, H) first hidden layer of the encoder."""
    z: Tensor
    """(L, C, N, d_z) encoder features (attached: each method detaches what its source does)."""
    u: Tensor
    """(L, C, N, d) messages before the channel."""
    sent: Tensor
    """(L, C, N, d) what went over the channel (training form)."""
    agent: Tensor
    """(N,) int64 agent index of the last axis."""
    own: Tensor
    """(N,) bool: the agents whose parameters this loss trains (all of them for a shared
    network; one agent's for a decentralised policy, whose loss must see the others' messages
    detached)."""
    progress: float = 0.0
    """Fraction of training done, in [0, 1]."""


class CommMethod(nn.Module):
    """Base class; also the no-communication baseline's behaviour (sends nothing)."""

    name = "base"
    sends = True
    """False: receivers get no message at all (every peer masked)."""
    dial = False
    """True: receivers' losses reach the sender (not detached)."""
    wire = "unit"
    """Wire form at execution (:data:`WIRE_FORMS`)."""
    pretrain = ""
    """Phase I objective run before PPO ("" none; see :mod:`policies.pretrain`)."""
    per_agent = False
    """True: every agent has its own parameters by default (CACL's decentralised agents)."""
    learns_prototypes = False
    """True: the codebook is learned (Phase I prototypes), so the ``token`` wire applies."""
    needs_noise = False
    """True: ``transmit`` takes Gaussian channel noise in training (DIAL)."""
    __jit_unused_properties__ = ["has_aux"]  # noqa: RUF012 - TorchScript reads this name
    settings = ""
    """Field of :class:`policies.methods.MethodsConfig` holding the method's own settings,
    passed to the constructor as its third argument ("" none)."""

    def __init__(self, latent_dim: int, cfg: CommConfig):
        super().__init__()
        if cfg.message_dim < 1:
            raise ValueError("message_dim must be resolved (>= 1) before building a method")
        self.cfg = cfg
        self.latent_dim = latent_dim
        self.message_dim = cfg.message_dim
        # instance copies of the class flags: TorchScript sees instance attributes only
        self.dial = bool(type(self).dial)
        self.sends = bool(type(self).sends)
        gen = torch.Generator().manual_seed(0)
        codebook = torch.randn(cfg.num_prototypes, cfg.message_dim, generator=gen)
        self.register_buffer("codebook", F.normalize(codebook, dim=1))

    @property
    def read_dim(self) -> int:
        """Width of the receiver's input per peer."""
        return self.message_dim

    def attach(self, encoder: nn.Module) -> None:
        """Called once with the policy's observation encoder (SCALE-COMM keeps an EMA copy)."""

    def encode(self, z: Tensor) -> Tensor:
        return z.new_zeros(list(z.shape[:-1]) + [self.message_dim])

    def transmit(self, u: Tensor, noise: Tensor | None, execute: bool) -> Tensor:
        return u

    def read(self, sent: Tensor) -> Tensor:
        return sent

    def nearest_prototype(self, sent: Tensor) -> Tensor:
        """(B,) int64 row of the codebook nearest each message (B, d): a token wire's symbol,
        and the prototype a token-trained policy's peers read in its place."""
        return torch.argmax(sent @ self.codebook.T, dim=-1)

    def aux_loss(self, batch: AuxBatch) -> tuple[Tensor, dict[str, float]]:
        return batch.z.new_zeros(()), {}

    def after_update(self) -> None:
        """Bookkeeping after an optimiser step (EMA, queue, prototype renormalisation)."""

    def message_parameters(self) -> list[nn.Parameter]:
        """The message pathway's parameters (clipped apart from the policy's own, see
        ``TrainConfig.clip_message_apart``)."""
        return [p for p in self.parameters() if p.requires_grad]

    @property
    def has_aux(self) -> bool:
        """The method adds an auxiliary loss (the trainer skips building its batch otherwise)."""
        return type(self).aux_loss is not CommMethod.aux_loss

    def wire_bytes(self) -> int:
        """Payload bytes of one message on the wire (the vector or the symbol)."""
        return wire_payload_bytes(self.wire, self.message_dim)


def wire_payload_bytes(wire: str, message_dim: int) -> int:
    """What one message's content costs in ``LatentMessage`` (float32 vector or int16 symbol)."""
    if wire == "none":
        return 0
    if wire == "unit":
        return 4 * message_dim + 2
    return 2  # token, bits: the int16 symbol


def mlp(sizes: list[int], out_act: nn.Module | None = None) -> nn.Sequential:
    """Linear + ReLU layers of the given widths, optional output activation."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``x`` over the True entries of ``mask`` (0 when there are none)."""
    mask = mask.to(x.dtype)
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def bits_to_symbol(bits: Tensor) -> Tensor:
    """(..., d) 0/1 -> (...,) int64 symbol sum_k bits_k 2^k."""
    weights = 2 ** torch.arange(bits.shape[-1], dtype=torch.int64)
    return ((bits > 0.5).to(torch.int64) * weights).sum(-1)


def symbol_to_bits(symbol: Tensor, d: int) -> Tensor:
    """Inverse of :func:`bits_to_symbol`: (...,) int64 -> (..., d) float 0/1."""
    weights = 2 ** torch.arange(d, dtype=torch.int64)
    return ((symbol[..., None] // weights) % 2).to(torch.float32)
