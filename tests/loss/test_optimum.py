"""optimal_confidence: the paper's section 3.4 values and global optimality."""

from __future__ import annotations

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
from focused_loss.optimum import _numeric


def _loss_at(error: torch.Tensor, c: torch.Tensor, vmap, prior, penalty=0.0) -> torch.Tensor:
    """Per-element focused L1 at confidence c, through the public loss (float64)."""
    return FF.focused_l1_loss(
        torch.zeros_like(error), error, c, variance=vmap, prior=prior, reduction="none",
        logit_penalty=penalty,
    )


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
        _numeric(e, vmap, prior, 0.0),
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


@pytest.mark.parametrize("gamma", [0.0, 0.5, 1.0, 2.0])
def test_penalised_optimum_ranks_every_error(gamma):
    # The paper's optimum is 1 for every e <= 1 + gamma / 4, so it cannot order those errors;
    # with the ridge it strictly decreases, and optima in (0.3, 0.9) move by less than 0.03.
    e = torch.linspace(0.0, 20.0, 201, dtype=torch.float64)
    paper = optimal_confidence(e, prior=PowerPrior(gamma), logit_penalty=0.0)
    ridge = optimal_confidence(e, prior=PowerPrior(gamma))
    assert (paper[e <= 1.0 + gamma / 4.0] == 1.0).all()
    assert (ridge.diff() < 0).all()
    interior = (paper > 0.3) & (paper < 0.9)
    assert interior.sum() > 10
    assert (ridge[interior] - paper[interior]).abs().max() < 0.03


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
