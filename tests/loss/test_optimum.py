"""optimal_confidence: the paper's section 3.4 values and global optimality."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import example, given
from hypothesis import strategies as st

import focused_loss.functional as FF
from focused_loss import (
    BetaPrior,
    ExponentialVariance,
    LinearVariance,
    PowerPrior,
    UniformPrior,
    optimal_confidence,
)
from focused_loss.functional import _linear_power
from focused_loss.optimum import _golden, _numeric, _saturation
from focused_loss.priors import resolve as resolve_prior
from focused_loss.variance import resolve as resolve_variance


def _loss_at(error: torch.Tensor, c: torch.Tensor, vmap, prior, penalty=0.0) -> torch.Tensor:
    """Per-element focused L1 at confidence c, through the public loss (float64)."""
    return FF.focused_l1_loss(
        torch.zeros_like(error), error, c, variance=vmap, prior=prior, reduction="none",
        logit_penalty=penalty,
    )


def _loss_from_logits(error, z, vmap, prior, penalty) -> torch.Tensor:
    """Per-element focused L1 at logit z, as the library computes it from logits (float64)."""
    error, z = torch.broadcast_tensors(error.double(), z.double())
    value = FF.focused_l1_loss(torch.zeros_like(error), error, logits=z, variance=vmap,
                               prior=prior, reduction="none", logit_penalty=penalty)
    return torch.where(torch.isnan(value), math.inf, value)


def _optimal_logit(error, variance="linear", prior="power", logit_penalty=0.003):
    """The logit whose sigmoid optimal_confidence returns."""
    vmap, prior = resolve_variance(variance), resolve_prior(prior)
    if logit_penalty == 0.0 and _linear_power(vmap, prior) is not None:  # the closed form
        return torch.logit(optimal_confidence(error, variance=vmap, prior=prior,
                                              logit_penalty=0.0))
    return _numeric(error.abs(), vmap, prior, logit_penalty)


_BRUTE_FORCE: dict[tuple[str, str, float], torch.Tensor] = {}


def _brute_force_at_errors(vmap, prior, penalty) -> torch.Tensor:
    """_brute_force at _ERRORS, once per case for the two tests that use it."""
    key = (repr(vmap), repr(prior), penalty)
    if key not in _BRUTE_FORCE:
        _BRUTE_FORCE[key] = _brute_force(_ERRORS, vmap, prior, penalty)
    return _BRUTE_FORCE[key]


def _brute_force(error, vmap, prior, penalty, reach=1e7):
    """The minimising logit by brute force in float64: a dense grid of 40001 logits in
    [-reach, reach] (sinh-spaced), then four zooms of 1001 points around the best. +-inf where
    the grid's end is as low as the best (the loss falls, or stays level, towards c = 1 or 0)."""
    error = error.double()
    u = math.asinh(reach)
    grid = torch.sinh(torch.linspace(-u, u, 40001, dtype=torch.float64))
    values = _loss_from_logits(error[:, None], grid, vmap, prior, penalty)
    i = values.argmin(dim=1)
    lowest = values.min(dim=1).values
    at_top, at_bottom = values[:, -1] <= lowest, values[:, 0] <= lowest
    i = torch.where(at_top, grid.numel() - 1, torch.where(at_bottom, 0, i))
    at_end = at_top | at_bottom
    lo, hi = grid[(i - 1).clamp(min=0)], grid[(i + 1).clamp(max=grid.numel() - 1)]
    t = torch.linspace(0.0, 1.0, 1001, dtype=torch.float64)
    for _ in range(4):
        points = lo[:, None] + (hi - lo)[:, None] * t
        j = _loss_from_logits(error[:, None], points, vmap, prior, penalty).argmin(dim=1)
        best = points.gather(1, j[:, None]).squeeze(1)
        lo, hi = best - (hi - lo) / 1000, best + (hi - lo) / 1000
    return torch.where(at_end, torch.sign(grid[i]) * math.inf, best)


_ERRORS = torch.tensor([0, 0.1, 0.5, 1, 1.5, 2, 3, 4, 5, 7, 10, 20, 50, 1e3, 1e6]).double()
_MAPS = [LinearVariance(4.0, 5.0), ExponentialVariance(1.0, 5.0)]
_PRIORS = [
    BetaPrior(3.0, 0.7), BetaPrior(0.5, 2.0), BetaPrior(0.7, 0.7), BetaPrior(1.0, 0.5),
    BetaPrior(0.5, 1.0), BetaPrior(2.0, 2.0), BetaPrior(1.0, 3.0), BetaPrior(1.0, 1.0),
    BetaPrior(2.0, 1.0), PowerPrior(1.0), UniformPrior(),
]
# Every map, prior and penalty but a Beta prior with both parameters below 1 and no ridge, whose
# loss falls to -inf at both ends: it has no minimum.
_CASES = [
    pytest.param(vmap, prior, penalty, id=f"{vmap!r}-{prior!r}-{penalty}")
    for vmap in _MAPS for prior in _PRIORS for penalty in (0.0, 0.003, 0.05)
    if not (penalty == 0.0 and isinstance(prior, BetaPrior) and prior.alpha < 1 and prior.beta < 1)
]


@pytest.mark.parametrize(("vmap", "prior", "penalty"), _CASES)
def test_optimum_is_the_brute_force_minimum_over_logits(vmap, prior, penalty):
    # A Beta prior with alpha or beta < 1 pulls the optimal logit far beyond where c rounds to 1
    # (logit 100 for beta = 0.7 at the default ridge): a search over c in [0, 1] stopped at the
    # grid point 127 / 128 there, and for e = 10 took a local minimum inside.
    z_ref = _brute_force_at_errors(vmap, prior, penalty)
    c_ref = torch.sigmoid(z_ref)
    for dtype in (torch.float64, torch.float32):
        e = _ERRORS.to(dtype)
        c = optimal_confidence(e, variance=vmap, prior=prior, logit_penalty=penalty)
        assert c.dtype == dtype
        torch.testing.assert_close(c.double(), c_ref, atol=1e-6, rtol=0.0)
    # A tiny c* is told apart by its loss: e.g. BetaPrior(0.5, 2) at e = 1 had c = 3.4e-11 and
    # loss -9.37, where c = 1e-72 (logit -166.7) gives -39.86.
    inside = (c_ref > 0) & (c_ref < 1)
    c = optimal_confidence(_ERRORS.double(), variance=vmap, prior=prior, logit_penalty=penalty)
    inside &= (c > 0) & (c < 1)
    at_c = _loss_from_logits(_ERRORS[inside], torch.logit(c[inside]), vmap, prior, penalty)
    at_ref = _loss_from_logits(_ERRORS[inside], z_ref[inside], vmap, prior, penalty)
    assert torch.all(at_c <= at_ref + 1e-9 * (1.0 + at_ref.abs()))


@pytest.mark.parametrize(("vmap", "prior", "penalty"), _CASES)
def test_optimal_logit_has_the_brute_force_minimum_loss(vmap, prior, penalty):
    reach = 1e7  # the limits c = 1 and 0 are valued at these logits, the brute force's reach
    z_ref = _brute_force_at_errors(vmap, prior, penalty)
    at_ref = _loss_from_logits(_ERRORS, z_ref.clamp(-reach, reach), vmap, prior, penalty)
    for dtype, gap in ((torch.float64, 1e-12), (torch.float32, 1e-9)):
        options = dict(variance=vmap, prior=prior, logit_penalty=penalty)
        z = _optimal_logit(_ERRORS.to(dtype), **options)
        c = optimal_confidence(_ERRORS.to(dtype), **options)
        torch.testing.assert_close(torch.sigmoid(z), c)
        # The limit c = 1 or 0 exactly where the brute force runs off to the grid's end.
        assert torch.equal(z[z_ref.isinf()].double(), z_ref[z_ref.isinf()])
        at_z = _loss_from_logits(_ERRORS, z.double().clamp(-reach, reach), vmap, prior, penalty)
        excess = (at_z - at_ref) / (1.0 + at_ref.abs())
        assert torch.all(excess <= gap)
        both = z_ref.isfinite() & z.isfinite()  # else a plateau out to the limit
        torch.testing.assert_close(z[both].double(), z_ref[both], atol=1e-3, rtol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_beta_prior_below_one_pulls_the_logit_beyond_where_c_rounds(dtype):
    # The audit's cases: the old search returned 0.9921875 (losses -1.37, 0.57, 5.55), beaten
    # even at c = 1 - 2**-24 (-4.58, -2.58, 5.42); the minimum is at logit (1 - beta) / lambda.
    prior, e = BetaPrior(3.0, 0.7), torch.tensor([0.0, 2.0, 10.0], dtype=dtype)
    z = _optimal_logit(e, prior=prior)
    torch.testing.assert_close(z, torch.full_like(e, 100.0), atol=1e-4, rtol=0.0)
    assert optimal_confidence(e, prior=prior).tolist() == [1.0, 1.0, 1.0]
    near_one = torch.full_like(e, math.log(2.0**24 - 1.0))
    assert torch.all(_loss_from_logits(e, z, "linear", prior, 0.003)
                     < _loss_from_logits(e, near_one, "linear", prior, 0.003) - 0.1)
    # alpha < 1 on the other side: -(1 - alpha) / lambda
    z = _optimal_logit(torch.tensor([1.0], dtype=dtype), prior=BetaPrior(0.5, 2.0))
    torch.testing.assert_close(z, torch.tensor([-0.5 / 0.003], dtype=dtype), atol=1e-3, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_beyond_the_grid_neither_c_nor_its_complement_changes(dtype):
    # What the far tails' one search at e = 0 relies on: LinearVariance takes b from 1 - c =
    # sigmoid(-z), so c alone rounding to 1 is not enough.
    z = _saturation(dtype) * torch.tensor([1.0, 2.0, 1e3], dtype=dtype)
    for logit in (z, -z):
        assert torch.equal(torch.sigmoid(logit), (logit > 0).to(dtype))
        assert torch.equal(torch.sigmoid(-logit), (logit < 0).to(dtype))


def test_the_optimum_beyond_where_only_c_rounds_to_1():
    # b = b_min + k (1 - c) with k / b_min = 2**20 still changes with z = 22 in float32, where c
    # is 1. The search stopped at z = 19.3 and took the tail's optimum for e = 0 (z = 22.27) for
    # every error below b_min, 4e-5 (40 ulps) above the minimum at e = b_min / 2 (z = 21.61).
    vmap, penalty = LinearVariance(1.0, 1.0 + 2.0**-20), 1e-5
    e = torch.tensor([0.25, 0.5, 0.9]) * vmap.b_min
    z_ref = _brute_force(e, vmap, UniformPrior(), penalty)
    z = _numeric(e, vmap, UniformPrior(), penalty)
    excess = (_loss_from_logits(e, z, vmap, UniformPrior(), penalty)
              - _loss_from_logits(e, z_ref, vmap, UniformPrior(), penalty))
    assert torch.all(excess < 2e-6), excess
    torch.testing.assert_close(z.double(), z_ref, atol=1e-2, rtol=0.0)
    # With a second minimum at c = 0 of a loss between the two, c* came out 0, not 1: the
    # prior's pull to c = 0 is tuned to a loss 2.4e-5 above the minimum at z = 21.61.
    prior = BetaPrior(1.0 - 0.01634648, 1.0)
    e = e[1:2]
    right = _loss_from_logits(e, torch.tensor([21.61]), vmap, prior, penalty)
    left = _loss_from_logits(e, torch.tensor([-0.01634648 / penalty]), vmap, prior, penalty)
    assert 1e-5 < (left - right).item() < 3e-5
    assert optimal_confidence(e, variance=vmap, prior=prior, logit_penalty=penalty).item() == 1.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_golden_section_finds_c_to_the_square_root_of_eps(dtype):
    # The documented accuracy where golden-section search stands in for the slope's bisection,
    # from the widest bracket it gets, two grid cells (2 / 128 in c). The built-in maps and
    # priors reach it only on plateaus of the dtype's loss, where any point does; a map or
    # prior whose slope cannot bracket a minimum gets this. About 28 steps guarantee it in
    # float64 (0.618**28 / 128 < 1.5e-8), 8 in float32; fewer than 26 miss it here.
    c0 = torch.tensor([0.3, 0.50390625, 0.7, 0.98, 0.9920875], dtype=dtype)
    cell = torch.floor(c0 * 128)
    lo, hi = torch.logit((cell - 1) / 128), torch.logit((cell + 1) / 128)
    z = _golden(lambda x: (torch.sigmoid(x) - c0).square(), lo, hi)
    assert (torch.sigmoid(z) - c0).abs().max() <= torch.finfo(dtype).eps ** 0.5


def test_without_the_ridge_a_prior_below_one_gives_the_end():
    e = torch.tensor([0.0, 3.0, 30.0], dtype=torch.float64)
    for prior, end in ((BetaPrior(3.0, 0.7), 1.0), (BetaPrior(0.5, 2.0), 0.0)):
        c = optimal_confidence(e, prior=prior, logit_penalty=0.0)
        z = _optimal_logit(e, prior=prior, logit_penalty=0.0)
        assert c.tolist() == [end] * 3
        assert z.tolist() == [math.inf if end else -math.inf] * 3


def test_power_and_uniform_priors_give_what_they_gave():
    # float64 results of the search in c (before the search moved to logits), e = 0.3, 2, 5, 20
    e = torch.tensor([0.3, 2.0, 5.0, 20.0], dtype=torch.float64)
    before = {
        ("linear", 0.003, "uniform"): [0.99435537, 0.74567207, 0.09876487, 0.00629305],
        ("linear", 0.003, 1.0): [0.99566298, 0.88868075, 0.62436464, 0.25070039],
        ("linear", 0.003, 2.0): [0.99645231, 0.94014625, 0.73138223, 0.37328555],
        ("exponential", 0.003, "uniform"): [0.98817065, 0.56802966, 0.05730771, 0.00349785],
        ("exponential", 0.003, 1.0): [0.99300164, 0.88566893, 0.50108021, 0.15211236],
        ("exponential", 0.003, 2.0): [0.99493127, 0.97848807, 0.65794974, 0.25000697],
        ("exponential", 0.0, "uniform"): [1.0, 0.56932346, 0.0, 0.0],
        ("exponential", 0.0, 1.0): [1.0, 0.89648625, 0.5010855, 0.15140687],
        ("exponential", 0.0, 2.0): [1.0, 1.0, 0.65867116, 0.2496372],
    }
    for (vmap, penalty, gamma), expected in before.items():
        prior = UniformPrior() if gamma == "uniform" else PowerPrior(gamma)
        c = optimal_confidence(e, variance=vmap, prior=prior, logit_penalty=penalty)
        torch.testing.assert_close(c, torch.tensor(expected, dtype=torch.float64),
                                   atol=1e-7, rtol=0.0)


def test_paper_section_3_4_values():
    vmap = LinearVariance(k=4.0, a=5.0)
    e = torch.tensor([10.0, 0.1])
    paper = dict(variance=vmap, logit_penalty=0.0)
    assert optimal_confidence(e, prior=PowerPrior(0.0), **paper).tolist() == [0.0, 1.0]
    c = optimal_confidence(torch.tensor([10.0]), prior=PowerPrior(1.0), **paper)
    torch.testing.assert_close(c, torch.tensor([25.0 / 60.0]))
    assert abs(c.item() - 0.42) < 0.005


def test_uniform_prior_interior_optimum():
    # gamma = 0: stationary point c = (a - e) / k, i.e. b(c*) = e, when it lies inside [0, 1].
    e = torch.tensor([2.0, 3.0, 4.5], dtype=torch.float64)
    c = optimal_confidence(e, variance=LinearVariance(4.0, 5.0), prior=UniformPrior(),
                           logit_penalty=0.0)
    torch.testing.assert_close(c, (5.0 - e) / 4.0)


@pytest.mark.parametrize("vmap", [LinearVariance(4.0, 5.0), ExponentialVariance(0.5, 4.0)])
def test_the_map_range_sets_the_scale_of_the_optimum(vmap):
    # The docs' "Variance maps": with gamma = 0 and no ridge b(c*) is the error clipped to
    # [b_min, b_max], for any map; a positive gamma moves b(c*) below that and keeps ordering
    # the errors above b_max; the ridge keeps ordering those below b_min.
    e = torch.tensor([0.05, 0.2, 0.4, 1.0, 2.0, 3.0, 4.5, 6.0, 10.0, 20.0], dtype=torch.float64)
    clipped = e.clamp(vmap.b_min, vmap.b_max)
    b = vmap(optimal_confidence(e, variance=vmap, prior=UniformPrior(), logit_penalty=0.0))
    torch.testing.assert_close(b, clipped, atol=1e-5, rtol=0.0)
    c = optimal_confidence(e, variance=vmap, prior=PowerPrior(1.0), logit_penalty=0.0)
    assert torch.all(vmap(c) <= clipped + 1e-6)
    above = e > vmap.b_max
    assert (c[above].diff() < 0).all() and (c[above] > 0.05).all()
    below = e < vmap.b_min
    assert (c[below] == 1.0).all()
    ridge = optimal_confidence(e, variance=vmap, prior=UniformPrior())
    assert (ridge[below].diff() < 0).all() and (ridge[below] > 0.95).all()


@given(
    st.floats(0.0, 50.0) | st.floats(0.0, 1e300),  # huge errors: (k e)^2 would overflow
    st.floats(0.0, 6.0),
    st.floats(0.5, 6.0),
    st.floats(1.01, 4.0),
    st.lists(st.floats(0.0, 1.0), min_size=1, max_size=16),
)
@example(error=5.021400809844321e88, gamma=3.1e-236, k=1.0, a_over_k=2.0, others=[0.0])
def test_closed_form_is_never_beaten(error, gamma, k, a_over_k, others):
    vmap, prior = LinearVariance(k=k, a=k * a_over_k), PowerPrior(gamma)
    e = torch.tensor([error], dtype=torch.float64)
    c_star = optimal_confidence(e, variance=vmap, prior=prior, logit_penalty=0.0)
    assert 0.0 <= c_star.item() <= 1.0
    best = _loss_at(e, c_star, vmap, prior)
    trial = torch.tensor(others + [0.0, 1.0], dtype=torch.float64)
    values = _loss_at(e.expand_as(trial), trial, vmap, prior)
    assert torch.all(best <= values + 1e-9 * (1 + values.abs()))


@given(
    st.floats(0.0, 30.0),
    st.sampled_from([
        (ExponentialVariance(1.0, 5.0), PowerPrior(1.0)),
        (ExponentialVariance(0.5, 8.0), BetaPrior(0.5, 0.5)),
        (LinearVariance(4.0, 5.0), BetaPrior(3.0, 2.0)),
        (LinearVariance(2.0, 2.5), BetaPrior(1.0, 1.0)),
    ]),
)
def test_numeric_solver_is_never_beaten_on_a_fine_grid(error, case):
    vmap, prior = case
    e = torch.tensor([error], dtype=torch.float64)
    c_star = optimal_confidence(e, variance=vmap, prior=prior, logit_penalty=0.0)
    grid = torch.linspace(0.0, 1.0, 4001, dtype=torch.float64)
    # the solver uses the exact (unclamped) prior, so compare with the exact loss on the grid
    exact = e / vmap(grid) + vmap.log_b(grid) + prior.neg_log_prob(grid)
    at_star = e / vmap(c_star) + vmap.log_b(c_star) + prior.neg_log_prob(c_star)
    assert at_star.item() <= exact.min().item() + 1e-9


@pytest.mark.parametrize("gamma", [0.0, 0.5, 1.0, 2.0, 5.0])
def test_numeric_solver_agrees_with_closed_form(gamma):
    vmap, prior = LinearVariance(4.0, 5.0), PowerPrior(gamma)
    e = torch.linspace(0.0, 20.0, 41, dtype=torch.float64)
    torch.testing.assert_close(
        torch.sigmoid(_numeric(e, vmap, prior, 0.0)),
        optimal_confidence(e, variance=vmap, prior=prior, logit_penalty=0.0),
        atol=1e-6, rtol=0,
    )


def test_shape_dtype_and_strings():
    e = torch.rand(2, 1, 3, 4)
    c = optimal_confidence(e, variance="exponential", prior="beta")
    assert c.shape == e.shape and c.dtype == torch.float32 and not c.requires_grad
    assert torch.all((c >= 0) & (c <= 1))


@given(st.floats(0.0, 30.0), st.sampled_from([0.0, 0.5, 1.0, 2.0]), st.sampled_from([1e-3, 1e-2]))
def test_penalised_optimum_is_interior_and_never_beaten_on_a_logit_grid(error, gamma, penalty):
    vmap, prior = LinearVariance(4.0, 5.0), PowerPrior(gamma)
    e = torch.tensor([error], dtype=torch.float64)
    c_star = optimal_confidence(e, variance=vmap, prior=prior, logit_penalty=penalty)
    assert 0.0 < c_star.item() < 1.0
    grid = torch.sigmoid(torch.linspace(-40.0, 40.0, 8001, dtype=torch.float64))
    values = _loss_at(e.expand_as(grid), grid, vmap, prior, penalty)
    assert _loss_at(e, c_star, vmap, prior, penalty).item() <= values.min().item() + 1e-7


@pytest.mark.parametrize("gamma", [0.0, 0.5, 1.0, 2.0, 5.0])
def test_penalised_optimum_ranks_every_error(gamma):
    # The paper's optimum is 1 for every e <= 1 + gamma / 4 (and only there), so it cannot order
    # those errors; with the ridge it strictly decreases, and, as the docs say, where the paper's
    # optimum lies in [0.3, 0.9] it moves by less than 0.01 (0.0099 at gamma = 0, c = 0.3).
    e = torch.linspace(0.0, 20.0, 2001, dtype=torch.float64)
    paper = optimal_confidence(e, prior=PowerPrior(gamma), logit_penalty=0.0)
    ridge = optimal_confidence(e, prior=PowerPrior(gamma))
    assert torch.equal(paper == 1.0, e <= 1.0 + gamma / 4.0)
    assert (ridge.diff() < 0).all()
    interior = (paper >= 0.3) & (paper <= 0.9)
    assert interior.sum() > 100
    assert (ridge[interior] - paper[interior]).abs().max() < 0.01


def test_nan_error_is_refused_and_inf_is_the_limit():
    with pytest.raises(ValueError, match="optimal_confidence: error has NaN"):
        optimal_confidence(torch.tensor(float("nan")))  # used to return 0
    with pytest.raises(TypeError, match="optimal_confidence: error must be a floating-point"):
        optimal_confidence(torch.tensor([1, 2]))
    inf = torch.tensor([float("inf"), -float("inf")])
    # c* -> 0 as e -> inf (the data term wants the largest scale), on both solvers
    for options in ({}, {"logit_penalty": 0.0}, {"variance": "exponential", "prior": "beta"}):
        assert optimal_confidence(inf, **options).tolist() == [0.0, 0.0]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("gamma", [0.5, 1.0, 2.0])
def test_closed_form_survives_huge_errors(gamma, dtype):
    # The small root gamma a^2 / (k e) used to underflow to 0 once (k e)^2 overflowed, and the
    # endpoint c = 1 won (loss e) over c = 0 (loss inf): c* jumped from ~0 to 1.
    e = torch.tensor([1e6, 1e30, 3e38], dtype=dtype)
    c = optimal_confidence(e, prior=PowerPrior(gamma), logit_penalty=0.0)
    torch.testing.assert_close(c, gamma * 25.0 / 4.0 / e, rtol=1e-4, atol=0.0)


def test_a_subclass_of_the_paper_prior_gets_the_search():
    """The closed form is the paper's prior's; a subclass that changes its value must not get it."""

    class ConfidenceAverse(PowerPrior):
        def neg_log_prob(self, confidence, *, logits=None):
            return -3.0 * torch.log1p(-confidence.clamp(max=1.0 - 1e-12))

    vmap, prior = LinearVariance(4.0, 5.0), ConfidenceAverse(1.0)
    e = torch.tensor([0.1, 0.5, 1.0, 3.0], dtype=torch.float64)
    c_star = optimal_confidence(e, variance=vmap, prior=prior, logit_penalty=0.0)
    grid = torch.linspace(0.0, 1.0, 4001, dtype=torch.float64)
    exact = e[:, None] / vmap(grid) + vmap.log_b(grid) + prior.neg_log_prob(grid)
    at_star = e / vmap(c_star) + vmap.log_b(c_star) + prior.neg_log_prob(c_star)
    assert torch.all(at_star <= exact.min(dim=1).values + 1e-9)
    assert torch.all(c_star < 0.01)  # the parent's closed form gives 1 for the small errors


@pytest.mark.parametrize("penalty", [0.0, 0.003])
def test_a_negative_error_counts_as_its_magnitude(penalty):
    e = torch.tensor([0.5, 2.0, 7.0])
    torch.testing.assert_close(optimal_confidence(-e, logit_penalty=penalty),
                               optimal_confidence(e, logit_penalty=penalty))
