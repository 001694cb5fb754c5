"""``cacl`` (Lo, Sengupta, Foerster, Noukhovitch, ICLR 2024, arXiv 2307.01403), ``cacl-dial`` and
``cacl-shared``.

CACL treats the messages agents send as different views of the same state and aligns them with
a supervised-contrastive loss (SupCon, Khosla et al. 2020): in a window of trajectories, the
positives of an anchor message ``m_i^t`` are the messages of the same episode at most ``window``
steps away (sent by any agent: what i sent and what it received), every other message of the
window is a negative; messages are L2-normalised, temperature 0.1::

    L = mean_a -1/|P(a)| sum_{p in P(a)} log exp(m_a.m_p / tau) / sum_{k != a} exp(m_a.m_k / tau)

Decentralised as in its source ("no agents share parameters or gradients"): every agent has its
own network (``per_agent``), and an anchor's loss sees the other agents' messages detached, so
it trains only the anchor's own parameters. ``cacl-shared`` is the same method on one network
shared by all agents (named so, because sharing hands CACL the symmetry it sets out to learn).

CACL has no public code; the details below are our choices, the same for every variant: window 2
steps; the SupCon batch is 8 copies x 8 consecutive steps (all agents) drawn at random from the
auxiliary window of the rollout (``TrainConfig.aux_steps`` x ``aux_copies``), the former grid
trainer's batch; message = MLP ``z -> 32 -> d`` of the encoder's features (CACL: a communication
head on the encoded observation; the loss trains the message head, not the
encoder: the features are read detached); weight kappa = 0.5 (CACL); the message is sent as
the unit vector, detached from the RL loss. ``cacl-dial`` sends the same logits through the
DIAL channel instead (bits at execution) and keeps them attached.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from policies.methods.base import AuxBatch, CommConfig, CommMethod, mlp
from policies.methods.channel import dial_channel


@dataclass
class CACLConfig:
    """CACL's loss settings."""

    tau: float = 0.1
    """SupCon temperature (CACL: 0.1)."""
    window: int = 2
    """Messages of one episode at most this many steps apart are positives (our choice: the
    paper's window w is not given)."""
    coef: float = 0.5
    """kappa, weight of the CACL loss (CACL's workshop version, Table 1: 0.5)."""
    chunks: int = 8
    """Copies of the auxiliary window whose messages form the SupCon batch (distinct copies:
    no message appears twice). The loss is quadratic in its rows: the whole window of 32 steps
    x 16 copies x 10 agents made every minibatch's loss a 5,120 x 5,120 matrix, and CACL's
    update 10-40x the other methods'; 8 x 8 is the former grid trainer's batch."""
    chunk_steps: int = 8
    """Consecutive steps of each of those copies (all their agents)."""


def window_supcon(
    m: Tensor, step: Tensor, episode: Tensor, anchor: Tensor, window: int, tau: float
) -> Tensor:
    """SupCon of unit rows ``m`` (R, d) for the rows where ``anchor`` (R,) is True.

    Positives: same ``episode`` and ``|step_a - step_p| <= window``, other rows. The anchors'
    own rows are attached, every other row is detached (another agent's message: a decentralised
    agent's loss trains only its own parameters). Anchors without a positive are left out; 0
    when none is left.
    """
    keys = torch.where(anchor[:, None], m, m.detach())
    rows = torch.nonzero(anchor).squeeze(1)
    logits = (m[rows] @ keys.T) / tau  # (A, R)
    self_mask = torch.zeros_like(logits, dtype=torch.bool)
    self_mask[torch.arange(rows.numel()), rows] = True
    logits = logits.masked_fill(self_mask, float("-inf"))
    near = (step[rows, None] - step[None, :]).abs() <= window
    positive = near & (episode[rows, None] == episode[None, :]) & ~self_mask
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    count = positive.sum(dim=1)
    keep = count > 0
    if not keep.any():
        return m.new_zeros(())
    per_anchor = -(log_prob.masked_fill(~positive, 0.0)).sum(dim=1)[keep] / count[keep]
    return per_anchor.mean()


class CACL(CommMethod):
    name = "cacl"
    settings = "cacl"
    wire = "unit"
    per_agent = True

    def __init__(self, latent_dim: int, cfg: CommConfig, own: CACLConfig | None = None):
        super().__init__(latent_dim, cfg)
        self.own = own or CACLConfig()
        self.head = mlp([latent_dim, cfg.head_hidden, cfg.message_dim])

    def encode(self, z: Tensor) -> Tensor:
        return self.head(z if self.dial else z.detach())

    def transmit(self, u: Tensor, noise: Tensor | None, execute: bool) -> Tensor:
        return F.normalize(u, dim=-1)

    def supcon_rows(self, window: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """Indices (steps (l, 1), copies (1, c)) of the SupCon batch in a window of (L, C):
        ``chunk_steps`` consecutive steps of ``chunks`` distinct copies, at random."""
        L, C = window
        steps, copies = min(self.own.chunk_steps, L), min(self.own.chunks, C)
        start = int(torch.randint(0, L - steps + 1, ()))
        return (
            torch.arange(start, start + steps)[:, None],
            torch.randperm(C)[:copies][None, :],
        )

    def aux_loss(self, batch: AuxBatch) -> tuple[Tensor, dict[str, float]]:
        pick = self.supcon_rows(batch.present.shape[:2])
        present_all = batch.present[pick]
        L, C, N = present_all.shape
        present = present_all.reshape(-1)
        if int(present.sum()) < 2:
            return batch.z.new_zeros(()), {"cacl": 0.0}
        # The loss trains the message head alone (CACL): this agent's messages recomputed from
        # the features detached; the other agents' messages as they sent them, detached too.
        own = batch.own[None, None, :, None]
        sent_u = batch.u[pick]
        mine = self.head(batch.z[pick].detach()) if self.dial else sent_u  # u is that already
        u = torch.where(own, mine, sent_u.detach())
        m = F.normalize(u.reshape(L * C * N, -1)[present], dim=-1)
        step = batch.step[pick][:, :, None].expand(L, C, N).reshape(-1)[present]
        episode = batch.episode[pick][:, :, None].expand(L, C, N).reshape(-1)[present]
        anchor = batch.own[None, None, :].expand(L, C, N).reshape(-1)[present]
        if not anchor.any():
            return batch.z.new_zeros(()), {"cacl": 0.0}
        loss = window_supcon(m, step, episode, anchor, self.own.window, self.own.tau)
        return self.own.coef * loss, {"cacl": loss.item()}


class CACLDial(CACL):
    name = "cacl-dial"
    dial = True
    wire = "bits"
    needs_noise = True

    def transmit(self, u: Tensor, noise: Tensor | None, execute: bool) -> Tensor:
        return dial_channel(u, noise, execute)


class CACLShared(CACL):
    name = "cacl-shared"
    per_agent = False
