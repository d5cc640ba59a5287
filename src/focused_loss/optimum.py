r"""The confidence that minimises the focused L1 loss for a given error (section 3.4 of the paper).

For an absolute error :math:`e \ge 0` the per-element focused L1 loss as a function of confidence is

.. math::

    \ell(c) = \frac{e}{b(c)} + \log b(c) - \log \tilde p(c)
              + \frac{\lambda}{2} \operatorname{logit}(c)^2, \qquad c \in [0, 1].

A network trained to convergence sets each pixel's confidence to :math:`c^* = \arg\min \ell`, which
makes :math:`c^*(e)` the reference for reading learned confidence maps. The losses compute
:math:`\ell` from the logit :math:`z`, :math:`c = \sigma(z)`, exactly for every finite :math:`z`
(also where :math:`\sigma(z)` rounds to 0 or 1); the search here minimises it over :math:`z`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import cast

import torch
from torch import Tensor

from ._checks import real_parameter, tensor_parameter
from .functional import DEFAULT_LOGIT_PENALTY, _linear_power, focused_l1_loss
from .priors import PowerPrior, Prior
from .priors import resolve as resolve_prior
from .variance import LinearVariance, VarianceMap
from .variance import resolve as resolve_variance

__all__ = ["optimal_confidence"]

_CELLS = 128  # the grid holds the logits of c = i / 128 ...
_NEAR_RATIO = 2.0**0.25  # ... and, beyond c = 1 / 128 and 127 / 128, a geometric progression
_FAR_RATIO = 2.0**0.125  # the element-independent search beyond sigmoid's saturation
_REFINED = 2  # the grid's lowest local minima refined per element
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
    (:math:`\lambda = 0.003`) the optimal logit is finite for every error. For it, and for any
    other map or prior, a vectorised numeric search over the logit :math:`z` is used, of the loss
    exactly as the losses compute it from logits (``focused_l1_loss(..., logits=z)``): it is
    evaluated at the logits of :math:`c = i / 128`, :math:`0 < i < 128`, and, beyond them, at a
    geometric progression in :math:`|z|` (ratio :math:`2^{1/4}`) out to where both
    :math:`\sigma(z)` and :math:`1 - \sigma(z) = \sigma(-z)` round to 1 or 0, with a margin of 2
    (:math:`|z| \approx 106` in float32, 747 in float64). Each of the grid's two lowest local
    minima is refined between its neighbours: where the loss's slope (the losses' own gradient)
    changes sign there, by bisection on the slope to the dtype's resolution of :math:`z`;
    elsewhere (a plateau, the grid's end) by 40 golden-section steps on the value, and the grid
    point competes too. Beyond the grid neither :math:`c` nor :math:`1 - c` changes, so the loss
    of every error there is a constant plus the same function of :math:`z` (the prior's and the
    ridge's terms): one scalar search of each such tail, out to the dtype's largest number,
    serves every element. The candidate with the lowest loss wins. Without the ridge, where the
    loss falls (or stays level) out to the largest logit, its limit :math:`c^* = 1` or 0 (an
    infinite logit) is the answer.

    The result is a global minimiser over every logit of the dtype. The slope is accurate to the
    dtype's epsilon in its terms, while the loss's value cannot tell points apart within about
    :math:`\sqrt{\epsilon}` of a minimum, so :math:`c^*` is found to about :math:`10^{-6}` in
    float32 (:math:`10^{-7}` for the built-in maps and priors in the tests; float64 finer still)
    and its loss is the lowest to within the loss's rounding; where golden-section search stands
    in, to about :math:`\sqrt{\epsilon}`, :math:`3 \cdot 10^{-4}` in :math:`c` for float32. It can
    miss the global minimum only where the grid ranks a third local minimum below it, or where
    two minima share one grid cell. The search evaluates the loss at about 160 (float32) or 190
    (float64) logits per element at once.

    A Beta prior with :math:`\beta < 1` (or :math:`\alpha < 1`) pulls the optimal logit to about
    :math:`(1 - \beta) / \lambda` (or :math:`-(1 - \alpha) / \lambda`): 100 for
    :math:`\beta = 0.7` with the default ridge, where :math:`c^*` rounds to 1 in every floating
    dtype.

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
        >>> from focused_loss import BetaPrior
        >>> optimal_confidence(e, prior=BetaPrior(3.0, 0.7))  # logit (1 - beta) / lambda = 100
        tensor([1., 1.])
    """
    owner = "optimal_confidence"
    tensor_parameter(owner, "error", error)
    if bool(torch.isnan(error).any()):
        raise ValueError(f"{owner}: error has NaN values, which have no optimum")
    variance_map = resolve_variance(variance, owner=owner)
    prior_obj = resolve_prior(prior, owner=owner)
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
            # The loss is searched as the losses compute it from logits; an infinite error
            # (whose loss is not a number there) is set below.
            finite = torch.where(torch.isinf(e), 0.0, e)
            c = torch.sigmoid(_numeric(finite, variance_map, prior_obj, penalty))
        # Every candidate's loss is inf there, so the search alone would pick one arbitrarily.
        return torch.where(torch.isinf(e), 0.0, c)


def _loss_at_confidence(
    e: Tensor, c: Tensor, variance: VarianceMap, prior: Prior, penalty: float
) -> Tensor:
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
    values = _loss_at_confidence(e.unsqueeze(-1), candidates, variance, prior, penalty)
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


def _loss(e: Tensor, z: Tensor, variance: VarianceMap, prior: Prior, penalty: float) -> Tensor:
    """The library's own per-element focused L1 loss at the finite logits ``z`` (broadcast with
    ``e``), NaN replaced by inf so that it never wins."""
    e, z = torch.broadcast_tensors(e, z)
    value = focused_l1_loss(
        torch.zeros_like(e), e, logits=z, variance=variance, prior=prior, reduction="none",
        logit_penalty=penalty, validate_args=False,
    )
    return torch.where(torch.isnan(value), math.inf, value)


def _saturation(dtype: torch.dtype) -> float:
    """The logit beyond which, on either side, sigmoid rounds to exactly 1 and 0 in ``dtype``,
    with a margin of 2 for the rounding of exp: there ``c`` and ``1 - c`` no longer change."""
    info = torch.finfo(dtype)
    # sigmoid(-|z|) ~ exp(-|z|) is below half the smallest subnormal number. Where c merely
    # rounds to 1 (exp(-z) below eps / 4, z ~ 17 in float32) is not enough: the losses take
    # 1 - c as sigmoid(-z), and LinearVariance's b = b_min + k (1 - c) still changes with it
    # there where k / b_min is large (to z ~ 30 for b_min = 1e-6 k), and so with the error.
    return math.log(2.0) - math.log(info.tiny) - math.log(info.eps) + 2.0


def _geometric(start: float, stop: float, ratio: float) -> list[float]:
    """``start * ratio**j`` for j = 1, 2, ... while below ``stop``, then ``stop``."""
    count = max(math.ceil(math.log(stop / start) / math.log(ratio)), 1)
    return [start * ratio**j for j in range(1, count)] + [stop]


def _logit_grid(dtype: torch.dtype, device: torch.device) -> Tensor:
    """The search grid, ascending: the logits of c = i / 128 for 0 < i < 128, then a geometric
    progression in |z| out to where sigmoid saturates on either side."""
    middle = [math.log(i / (_CELLS - i)) for i in range(1, _CELLS)]
    right = _geometric(middle[-1], _saturation(dtype), _NEAR_RATIO)
    left = [-z for z in reversed(right)]
    return torch.tensor(left + middle + right, dtype=torch.float64).to(dtype=dtype, device=device)


def _slope(e: Tensor, z: Tensor, variance: VarianceMap, prior: Prior, penalty: float) -> Tensor:
    """The losses' own derivative of the per-element loss with respect to the logits ``z``."""
    with torch.enable_grad():
        z = z.detach().requires_grad_(True)
        target, logits = torch.broadcast_tensors(e, z)
        total = focused_l1_loss(
            torch.zeros_like(target), target, logits=logits, variance=variance, prior=prior,
            reduction="sum", logit_penalty=penalty, validate_args=False,
        )
        (slope,) = torch.autograd.grad(total, z)
    return slope


def _golden(f: Callable[[Tensor], Tensor], lo: Tensor, hi: Tensor) -> Tensor:
    """Golden-section search for a minimum of ``f`` in ``[lo, hi]``, elementwise."""
    x1 = hi - _INV_PHI * (hi - lo)
    x2 = lo + _INV_PHI * (hi - lo)
    f1, f2 = f(x1), f(x2)
    for _ in range(_GOLDEN_STEPS):
        left = f1 < f2  # the minimum lies in [lo, x2], else in [x1, hi]
        lo, hi = torch.where(left, lo, x1), torch.where(left, x2, hi)
        kept_x, kept_f = torch.where(left, x1, x2), torch.where(left, f1, f2)
        new_x = torch.where(left, hi - _INV_PHI * (hi - lo), lo + _INV_PHI * (hi - lo))
        new_f = f(new_x)
        x1, f1 = torch.where(left, new_x, kept_x), torch.where(left, new_f, kept_f)
        x2, f2 = torch.where(left, kept_x, new_x), torch.where(left, kept_f, new_f)
    return 0.5 * (lo + hi)


def _refine(
    e: Tensor, lo: Tensor, hi: Tensor, variance: VarianceMap, prior: Prior, penalty: float
) -> tuple[Tensor, Tensor]:
    """A local minimiser of the loss in ``[lo, hi]`` (``lo < hi``) and where it was bracketed.

    Where the slope is negative at ``lo`` and positive at ``hi``, it is the slope's zero found by
    bisection: the slope is accurate to the dtype's epsilon in its terms, while the loss's value
    is flat to within its rounding errors over about the square root of that around a minimum,
    so this is far more accurate than a search on the value. Elsewhere (a plateau, a noisy
    slope) golden-section search on the value stands in.
    """
    f = functools.partial(_loss, variance=variance, prior=prior, penalty=penalty)
    g = functools.partial(_slope, variance=variance, prior=prior, penalty=penalty)
    bracketed = (g(e, lo) < 0) & (g(e, hi) > 0)
    a, b = lo, hi
    # From a cell as wide as 0.4 |z| to the dtype's resolution of z.
    for _ in range(round(-math.log2(torch.finfo(e.dtype).eps)) + 4):
        mid = 0.5 * (a + b)
        right = g(e, mid) < 0  # the zero lies in [mid, b]
        a, b = torch.where(right, mid, a), torch.where(right, b, mid)
    root = 0.5 * (a + b)
    if bool(bracketed.all()):
        return root, bracketed
    return torch.where(bracketed, root, _golden(lambda x: f(e, x), lo, hi)), bracketed


def _far_tail(
    sign: float, e: Tensor, variance: VarianceMap, prior: Prior, penalty: float
) -> tuple[float, float]:
    """Where the loss is lowest beyond the saturation logit on the side ``sign``: the logit to
    report and the finite logit to evaluate it at.

    There ``c = sigmoid(z)`` is exactly 1 (or 0) and ``1 - c`` exactly 0 (or 1), so the loss of
    every error is a constant plus the same function of ``z`` (the prior's and the ridge's
    terms): one scalar search at e = 0 serves every element. It runs out to the dtype's largest
    logit; where the loss is lowest there without a ridge (it decreases towards, or stays at,
    its limit at c = 1 or 0) the infinite logit is reported.
    """
    dtype, device = e.dtype, e.device
    start = _saturation(dtype)
    largest = torch.finfo(dtype).max
    steps = _geometric(start, largest / _FAR_RATIO, _FAR_RATIO) + [largest]
    z = sign * torch.tensor([start] + steps, dtype=torch.float64).clamp(max=largest).to(dtype)
    z = z.to(device)
    zero = e.new_zeros(())
    values = _loss(zero, z, variance, prior, penalty)
    best = int(values.argmin())
    if penalty == 0.0 and bool(values[-1] <= values[best]):
        return sign * math.inf, float(z[-1])
    if best == 0:  # rising from the grid's end on: nothing lower here than there
        return float(z[0]), float(z[0])
    ends = z[max(best - 1, 0)], z[min(best + 1, len(z) - 1)]
    lo, hi = torch.minimum(*ends), torch.maximum(*ends)
    refined, bracketed = _refine(zero, lo, hi, variance, prior, penalty)
    pair = torch.stack((refined, z[best]))
    pair_values = _loss(zero, pair, variance, prior, penalty)
    # A bracketed zero of the slope is trusted over the grid point within rounding.
    chosen = float(refined if bool(bracketed) else pair[pair_values.argmin()])
    return chosen, chosen


def _numeric(e: Tensor, variance: VarianceMap, prior: Prior, penalty: float) -> Tensor:
    """The global minimiser of the loss over the logits (``±inf`` for the limits c = 1, 0)."""
    f = functools.partial(_loss, variance=variance, prior=prior, penalty=penalty)
    grid = _logit_grid(e.dtype, e.device)
    ex = e.unsqueeze(-1)
    values = f(ex, grid)
    # The grid's local minima (no higher than either neighbour), the lowest few refined each.
    padded = torch.nn.functional.pad(values, (1, 1), value=math.inf)
    local = (values <= padded[..., :-2]) & (values <= padded[..., 2:])
    ranked = torch.where(local, values, math.inf)
    lowest = ranked.topk(_REFINED, dim=-1, largest=False)
    # Where there are fewer local minima, the lowest is refined in their place.
    index = torch.where(lowest.values < math.inf, lowest.indices, lowest.indices[..., :1])
    last = grid.numel() - 1
    lo, hi = grid[(index - 1).clamp(min=0)], grid[(index + 1).clamp(max=last)]
    refined, bracketed = _refine(ex, lo, hi, variance, prior, penalty)
    # A grid point competes only where its refinement found no sign change of the slope: a
    # bracketed zero is the minimum of its cell, whatever the loss's rounding says.
    at_grid = grid[index]
    grid_values = torch.where(bracketed, math.inf, f(ex, at_grid))
    # The far tails first, so that a tie with a saturated grid point reports the limit.
    tails = [_far_tail(sign, e, variance, prior, penalty) for sign in (1.0, -1.0)]
    report_tail = torch.tensor([t[0] for t in tails], dtype=e.dtype, device=e.device)
    eval_tail = torch.tensor([t[1] for t in tails], dtype=e.dtype, device=e.device)
    shape = (*e.shape, 2)
    candidates = torch.cat(
        (f(ex, eval_tail.expand(shape)), f(ex, refined), grid_values), dim=-1
    )
    report = torch.cat((report_tail.expand(shape), refined, at_grid), dim=-1)
    choice = candidates.argmin(dim=-1, keepdim=True)
    return report.gather(-1, choice).squeeze(-1)
