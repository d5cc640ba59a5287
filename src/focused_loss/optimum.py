r"""The confidence that minimises the focused L1 loss for a given error (section 3.4 of the paper).

For an absolute error :math:`e \ge 0` the per-element focused L1 loss as a function of confidence is

.. math::

    \ell(c) = \frac{e}{b(c)} + \log b(c) - \log \tilde p(c)
              + \frac{\lambda}{2} \operatorname{logit}(c)^2, \qquad c \in [0, 1].

A network trained to convergence sets each pixel's confidence to :math:`c^* = \arg\min \ell`, which
makes :math:`c^*(e)` the reference for reading learned confidence maps.
"""

from __future__ import annotations

import math
from typing import cast

import torch
from torch import Tensor

from ._checks import real_parameter, tensor_parameter
from .functional import DEFAULT_LOGIT_PENALTY, _linear_power
from .priors import PowerPrior, Prior
from .priors import resolve as resolve_prior
from .variance import LinearVariance, VarianceMap
from .variance import resolve as resolve_variance

__all__ = ["optimal_confidence"]

_GRID_POINTS = 129
_GOLDEN_STEPS = 40
_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0


def optimal_confidence(
    error: Tensor,
    *,
    variance: str | VarianceMap = "linear",
    prior: str | Prior = "power",
    logit_penalty: float = DEFAULT_LOGIT_PENALTY,
) -> Tensor:
    r"""Elementwise :math:`c^*(e) = \arg\min_{c \in [0,1]} \ell(c)`, the loss above.

    With ``logit_penalty=0`` (the paper's loss), for ``LinearVariance`` with ``PowerPrior`` or
    ``UniformPrior`` (these classes exactly: a subclass, which may change their values, gets the
    search below), setting
    :math:`d\ell/dc = 0` and multiplying by :math:`c\, b(c)^2` gives the quadratic

    .. math::

        k^2 (1 - \gamma)\, c^2 + k\,(e - a + 2 \gamma a)\, c - \gamma a^2 = 0,

    and :math:`c^*` is whichever of its roots in :math:`[0, 1]` and the endpoints :math:`0, 1` has
    the lowest loss; :math:`c^* = 1` (an infinite logit) for every
    :math:`e \le b_{\min} + \gamma\, b_{\min}^2 / k` (where the derivative at :math:`c = 1`,
    :math:`k (e - b_{\min}) / b_{\min}^2 - \gamma`, is not positive). With the default ridge
    (:math:`\lambda = 0.003`) the optimum is strictly inside :math:`(0, 1)` for every error. For
    it, and for any other map or prior, a vectorised numeric search is used: the loss is
    evaluated on a grid of 129 points spanning :math:`[0, 1]` (endpoints included), then the best
    grid interval is refined by 40 golden-section steps and the refined point is kept only if it
    beats the best grid point. The result is a global minimiser on :math:`[0, 1]` up to the
    resolution at which the dtype can still tell loss values apart near a smooth minimum (about
    :math:`\sqrt{\epsilon}`, i.e. :math:`3 \cdot 10^{-4}` in :math:`c` for float32), unless two
    separate minima lie within one grid cell of each other. The search holds
    129 values per element in memory.

    An infinite error gives :math:`c^* = 0`, the limit as :math:`e \to \infty`: the data term
    :math:`e / b(c)` then outweighs the rest and wants the largest scale, :math:`b(0) = b_{\max}`.

    Args:
        error: floating-point absolute errors :math:`e \ge 0` (negative values are treated as
            :math:`|e|`); :math:`\pm\infty` is allowed, NaN is not.
        variance: variance map or its name (default ``LinearVariance(k=4.0, a=5.0)``).
        prior: confidence prior or its name (default ``PowerPrior(gamma=1.0)``).
        logit_penalty: weight :math:`\lambda \ge 0` of the losses' ridge on the logit; the
            default is theirs, ``0`` the paper's loss.

    Returns:
        Tensor of the shape of ``error`` (at least float32), without gradient.

    Raises:
        TypeError: ``error`` is not a floating-point tensor.
        ValueError: ``error`` has a NaN, which has no optimum (the search would silently pick
            a candidate), or ``logit_penalty`` is negative or not finite.

    Example:
        >>> import torch
        >>> from focused_loss import LinearVariance, PowerPrior, optimal_confidence
        >>> e = torch.tensor([10.0, 0.1])
        >>> paper = dict(variance=LinearVariance(k=4.0, a=5.0), logit_penalty=0.0)
        >>> optimal_confidence(e, prior=PowerPrior(0.0), **paper)
        tensor([0., 1.])
        >>> optimal_confidence(e[:1], prior=PowerPrior(1.0), **paper)
        tensor([0.4167])
        >>> optimal_confidence(e, prior=PowerPrior(0.0))  # the default ridge: finite logits
        tensor([0.0153, 0.9954])
    """
    owner = "optimal_confidence"
    tensor_parameter(owner, "error", error)
    if bool(torch.isnan(error).any()):
        raise ValueError(f"{owner}: error has NaN values, which have no optimum")
    variance_map = resolve_variance(variance)
    prior_obj = resolve_prior(prior)
    penalty = real_parameter(owner, "logit_penalty", logit_penalty, at_least=0.0, float32=True)
    dtype = torch.promote_types(error.dtype, torch.float32)
    e = error.detach().to(dtype).abs()
    with torch.no_grad():
        # The closed form holds for the paper's map and prior exactly, as the loss's fused
        # kernel: a subclass may change their values.
        paper = _linear_power(variance_map, prior_obj)
        if penalty == 0.0 and paper is not None:
            c = _closed_form(e, cast(LinearVariance, variance_map), paper.gamma)
        else:
            c = _numeric(e, variance_map, prior_obj, penalty)
        # Every candidate's loss is inf there, so the search alone would pick one arbitrarily.
        return torch.where(torch.isinf(e), 0.0, c)


def _loss(e: Tensor, c: Tensor, variance: VarianceMap, prior: Prior, penalty: float) -> Tensor:
    """Per-element focused L1 loss at the exact confidence ``c`` (inf where the prior is 0, and
    at c = 0 and 1 when the logit is penalised)."""
    value = e / variance(c) + variance.log_b(c) + prior.neg_log_prob(c)
    if penalty != 0.0:  # not 0 * inf at the ends
        value = value + 0.5 * penalty * torch.logit(c).square()
    return value


def _best_of(
    e: Tensor, candidates: Tensor, variance: VarianceMap, prior: Prior, penalty: float
) -> Tensor:
    """Pick, along the last dim, the candidate with the lowest loss; NaN candidates never win."""
    values = _loss(e.unsqueeze(-1), candidates, variance, prior, penalty)
    values = torch.where(torch.isnan(values), torch.full_like(values, math.inf), values)
    index = values.argmin(dim=-1, keepdim=True)
    return candidates.expand_as(values).gather(-1, index).squeeze(-1)


def _closed_form(e: Tensor, variance: LinearVariance, gamma: float) -> Tensor:
    k, a = variance.k, variance.a
    # The quadratic of the docstring divided by k, so that qb cannot overflow for a finite e.
    qa = k * (1.0 - gamma)
    qb = e - a + 2.0 * gamma * a
    qc = -gamma * a * a / k
    # sqrt(qb^2 + d) with qb^2 scaled by the larger of qb^2 and |d|: unscaled, qb^2 overflows
    # for a huge error, the small root becomes 0, whose loss is inf, and c = 1 would win.
    d = -4.0 * qa * qc
    scale = qb.abs().clamp(min=max(math.sqrt(abs(d)), torch.finfo(e.dtype).tiny))
    sqrt_disc = scale * torch.sqrt((qb / scale).square() + d / scale.square())
    # Cancellation-free roots q / qa and qc / q, q = -(qb + sign(qb) sqrt(disc)) / 2: the naive
    # formula loses the small root entirely for tiny gamma. Complex roots give NaN, never chosen.
    # Halved term by term, so that the sum cannot overflow either.
    q = -0.5 * qb - 0.5 * torch.where(qb >= 0, sqrt_disc, -sqrt_disc)
    roots = torch.stack((q / qa if qa != 0.0 else torch.full_like(q, math.nan), qc / q), dim=-1)
    inside = (roots >= 0) & (roots <= 1)
    roots = torch.where(inside, roots, torch.full_like(roots, math.nan))
    # With gamma > 0 the loss is inf at c = 0; where the small root underflows to 0 (a huge error,
    # a tiny gamma) the smallest normal number stands in for it, else c = 1 would win. It comes
    # last, as ties go to the first candidate: the root, where the loss rounds alike.
    ends = torch.tensor([0.0, 1.0], dtype=e.dtype, device=e.device).expand(*e.shape, 2)
    tiny = torch.full_like(e, torch.finfo(e.dtype).tiny).unsqueeze(-1)
    candidates = torch.cat((ends, roots, tiny), dim=-1)
    return _best_of(e, candidates, variance, PowerPrior(gamma), 0.0)


def _numeric(e: Tensor, variance: VarianceMap, prior: Prior, penalty: float) -> Tensor:
    grid = torch.linspace(0.0, 1.0, _GRID_POINTS, dtype=e.dtype, device=e.device)
    values = _loss(e.unsqueeze(-1), grid, variance, prior, penalty)
    values = torch.where(torch.isnan(values), torch.full_like(values, math.inf), values)
    best = values.argmin(dim=-1)
    step = 1.0 / (_GRID_POINTS - 1)
    lo = (best.to(e.dtype) * step - step).clamp(0.0, 1.0)
    hi = (best.to(e.dtype) * step + step).clamp(0.0, 1.0)
    x1 = hi - _INV_PHI * (hi - lo)
    x2 = lo + _INV_PHI * (hi - lo)
    f1, f2 = _loss(e, x1, variance, prior, penalty), _loss(e, x2, variance, prior, penalty)
    for _ in range(_GOLDEN_STEPS):
        left = f1 < f2  # the minimum lies in [lo, x2], else in [x1, hi]
        lo, hi = torch.where(left, lo, x1), torch.where(left, x2, hi)
        kept_x, kept_f = torch.where(left, x1, x2), torch.where(left, f1, f2)
        new_x = torch.where(left, hi - _INV_PHI * (hi - lo), lo + _INV_PHI * (hi - lo))
        new_f = _loss(e, new_x, variance, prior, penalty)
        x1, f1 = torch.where(left, new_x, kept_x), torch.where(left, new_f, kept_f)
        x2, f2 = torch.where(left, kept_x, new_x), torch.where(left, kept_f, new_f)
    refined = 0.5 * (lo + hi)
    grid_best = grid[best]
    candidates = torch.stack((grid_best, refined), dim=-1)
    return _best_of(e, candidates, variance, prior, penalty)
