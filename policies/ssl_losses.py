"""The self-supervised objectives of SCALE-COMM and of the SimCLR / MoCo / SwAV baselines.

Pure functions of tensors; the methods in :mod:`policies.ssl_methods` decide which embeddings go
in. All similarities are cosines of unit vectors (``sim(u, v) = u . v`` for normalised inputs) and
``tau`` is the temperature. The equations are those of the paper (section "Self-Supervised
Auxiliary Objectives"):

* :func:`cross_agent_contrast`
  L_X-Contrast = -log exp(sim(m_i, z_j)/tau) / sum_k exp(sim(m_i, z_k)/tau) for every ordered
  pair (i, j) of distinct agents of one episode and step; k runs over the batch except i itself.
* :func:`queue_info_nce`
  L_KNN and L_CPC = -log exp(sim(q, z+)/tau) / sum_{z- in M} exp(sim(q, z-)/tau), the
  denominator over the FIFO queue M only, as the paper writes it (``include_positive=True``
  gives the MoCo form with z+ in the denominator).
* :func:`sinkhorn_knopp` and :func:`prototype_loss`
  L_Proto = -sum_p q_p log softmax_p(sim(m, c_p)/tau) with SwAV codes q;
  :func:`swapped_prototype_loss` predicts each view's codes from the other view.
* :func:`cosine_distance`, :func:`linear_cka`  the parts of L_inv.
* :func:`nt_xent`               the SimCLR objective.
* :class:`Curriculum`           lambda(t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


def cross_agent_contrast(
    m: Tensor,
    z: Tensor,
    anchor: Tensor,
    peer: Tensor,
    tau: float,
    exclude: tuple[Tensor, Tensor] | None = None,
) -> Tensor:
    """L_X-Contrast averaged over the (anchor, peer) pairs.

    Args:
        m: (B, d) unit messages m_i of the batch rows.
        z: (B, d) unit target embeddings z_k of the same rows (row k of ``z`` belongs to row k of
            ``m``); the diagonal (k = i) is left out of the denominator.
        anchor: (P,) int64 row indices i of the pairs (i, j): same episode and step, i != j.
        peer: (P,) int64 row indices j of the same pairs.
        tau: temperature.
        exclude: (rows, columns) pairs left out of the denominator as well, e.g. the same
            robot's adjacent steps, which the temporal terms pull towards the anchor.
    """
    if anchor.numel() == 0:
        return m.new_zeros(())
    logits = (m / tau) @ z.T
    logits.fill_diagonal_(float("-inf"))
    if exclude is not None and exclude[0].numel():
        logits = logits.index_put((exclude[0], exclude[1]), logits.new_tensor(float("-inf")))
    return -torch.log_softmax(logits, dim=1)[anchor, peer].mean()


def queue_info_nce(
    query: Tensor,
    positive: Tensor,
    queue: Tensor,
    tau: float,
    include_positive: bool = False,
    reduction: str = "mean",
) -> Tensor:
    """InfoNCE of ``query`` against its ``positive`` with the rows of ``queue`` as negatives.

    Args:
        query: (B, d) unit vectors (m for L_KNN, g(m_i^t) for L_CPC).
        positive: (B, d) unit vectors (z+ for L_KNN, z_i^{t+k} for L_CPC).
        queue: (Q, d) unit vectors, the memory M.
        tau: temperature.
        include_positive: add exp(sim(q, z+)/tau) to the denominator (MoCo); the paper's L_KNN
            and L_CPC sum over M only.
        reduction: "mean" or "none" (per-row losses).
    """
    scaled = query / tau
    pos = (scaled * positive).sum(dim=1)
    with torch.no_grad():  # one exp for value and gradient: d lse / d q = softmax @ queue / tau
        neg = scaled @ queue.T
        if include_positive:
            neg = torch.cat([pos.unsqueeze(1), neg], dim=1)
        top, arg = neg.max(dim=1, keepdim=True)
        weights = torch.softmax(neg, dim=1)
        lse = (top - torch.log(weights.gather(1, arg))).squeeze(1)  # w_top = exp(top - lse)
        if include_positive:
            pull = (weights[:, :1] * positive + weights[:, 1:] @ queue) / tau
        else:
            pull = (weights @ queue) / tau
    # value: lse - pos; gradient w.r.t. query: pull - positive / tau (queue carries no gradient)
    surrogate = (query * pull).sum(dim=1)
    if include_positive:  # the positive's share of the denominator: w_0 q / tau
        surrogate = surrogate + (positive * (weights[:, :1] * scaled).detach()).sum(dim=1)
    loss = lse + surrogate - surrogate.detach() - pos
    return loss.mean() if reduction == "mean" else loss


def nt_xent(a: Tensor, b: Tensor, tau: float) -> Tensor:
    """SimCLR's NT-Xent over 2B unit vectors: the positive is the other view, 2B - 2 negatives."""
    x = torch.cat([a, b], dim=0)
    n = a.shape[0]
    logits = (x / tau) @ x.T
    logits.fill_diagonal_(float("-inf"))
    target = torch.cat([torch.arange(n, 2 * n), torch.arange(0, n)]).to(x.device)
    return F.cross_entropy(logits, target)


@torch.no_grad()
def sinkhorn_knopp(scores: Tensor, eps: float = 0.05, iters: int = 3) -> Tensor:
    """SwAV codes: rows of exp(scores / eps) balanced so that prototypes are used equally.

    Args:
        scores: (..., B, P) similarities between B samples and P prototypes.
        eps: entropy temperature; smaller is closer to a hard assignment.
        iters: alternating row / column normalisations.

    Returns:
        (..., B, P) codes q; every row sums to 1 and, at convergence, every column to B / P.
    """
    logits = scores / eps
    logits = logits - logits.amax(dim=(-2, -1), keepdim=True)
    q = torch.exp(logits)
    n, p = q.shape[-2], q.shape[-1]
    q = q / q.sum(dim=(-2, -1), keepdim=True)
    for _ in range(iters):
        q = q / q.sum(dim=-2, keepdim=True) / p  # each prototype gets mass 1/P
        q = q / q.sum(dim=-1, keepdim=True) / n  # each sample gets mass 1/B
    return q * n


def prototype_loss(scores: Tensor, codes: Tensor, tau: float) -> Tensor:
    """L_Proto = -sum_p q_p log softmax_p(sim(m, c_p) / tau), averaged over rows."""
    return -(codes * torch.log_softmax(scores / tau, dim=-1)).sum(dim=-1).mean()


def swapped_prototype_loss(
    scores_a: Tensor, scores_b: Tensor, tau: float, eps: float = 0.05, iters: int = 3
) -> Tensor:
    """SwAV swapped prediction: codes of view B from view A's scores and vice versa."""
    codes = sinkhorn_knopp(torch.stack([scores_a.detach(), scores_b.detach()]), eps, iters)
    return 0.5 * (prototype_loss(scores_a, codes[1], tau) + prototype_loss(scores_b, codes[0], tau))


def cosine_distance(a: Tensor, b: Tensor) -> Tensor:
    """Mean of 1 - cos(a_i, b_i) over rows (0 for parallel rows, 2 for opposite)."""
    if a.shape[0] == 0:
        return a.new_zeros(())
    return 1.0 - (F.normalize(a, dim=1) * F.normalize(b, dim=1)).sum(dim=1).mean()


def linear_cka(x: Tensor, y: Tensor) -> Tensor:
    """Linear centred kernel alignment of two representations of the same n rows.

    CKA(X, Y) = ||Yc^T Xc||_F^2 / (||Xc^T Xc||_F ||Yc^T Yc||_F), Xc, Yc column-centred
    (Kornblith et al. 2019). In [0, 1]; invariant to orthogonal maps and isotropic scaling.
    """
    xc = x - x.mean(dim=0, keepdim=True)
    yc = y - y.mean(dim=0, keepdim=True)
    cross = (yc.T @ xc).pow(2).sum()
    norm_x = (xc.T @ xc).pow(2).sum().sqrt()
    norm_y = (yc.T @ yc).pow(2).sum().sqrt()
    return cross / (norm_x * norm_y).clamp(min=1e-12)


@dataclass
class CurriculumConfig:
    """lambda(t) over training progress p = step / total_steps in [0, 1]."""

    enabled: bool = True
    """False: lambda(t) = 1 throughout (the "w/o curriculum scheduling" ablation)."""
    schedule: str = "cosine"
    """"linear", "cosine" (half-cosine ramp) or "sigmoid" from ``start`` to ``end``."""
    start: float = 0.1
    """lambda at p = 0."""
    end: float = 1.0
    """lambda from p = ``ramp`` on."""
    ramp: float = 0.5
    """Fraction of training over which lambda rises."""


class Curriculum:
    """lambda(t): rises from ``start`` to ``end`` over the first ``ramp`` of training."""

    def __init__(self, cfg: CurriculumConfig):
        if cfg.schedule not in ("linear", "cosine", "sigmoid"):
            raise ValueError(f"unknown curriculum schedule {cfg.schedule!r}")
        self.cfg = cfg

    def __call__(self, progress: float) -> float:
        c = self.cfg
        if not c.enabled:
            return 1.0
        x = min(max(progress / c.ramp, 0.0), 1.0) if c.ramp > 0 else 1.0
        if c.schedule == "cosine":
            x = 0.5 - 0.5 * math.cos(math.pi * x)
        elif c.schedule == "sigmoid":  # logistic of slope 12, rescaled to pass through 0 and 1
            lo, hi = (1.0 / (1.0 + math.exp(-12.0 * (v - 0.5))) for v in (0.0, 1.0))
            x = (1.0 / (1.0 + math.exp(-12.0 * (x - 0.5))) - lo) / (hi - lo)
        return c.start + (c.end - c.start) * x
