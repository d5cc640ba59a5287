"""Focused L1 / L2 and masked L1: values, reductions, gradients, limits and bad input."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given
from hypothesis import strategies as st
from loss_reference import (
    ConstantVariance,
    SquarePrior,
    formula_prior,
    formula_scale,
    reference_loss,
)
from torch import nn

import focused_loss.functional as FF
from focused_loss import (
    BetaPrior,
    ExponentialVariance,
    FocusedL1,
    FocusedL2,
    LinearVariance,
    MaskedL1,
    MultiScaleLoss,
    PowerPrior,
    UniformPrior,
    optimal_confidence,
    priors,
    variance,
)
from focused_loss.metrics import ause
from focused_loss.multiscale import downsample_target

LOSSES = {"l1": (FF.focused_l1_loss, FocusedL1, False), "l2": (FF.focused_l2_loss, FocusedL2, True)}
PRIORS = [PowerPrior(1.0), PowerPrior(2.5), UniformPrior(), BetaPrior(2.0, 3.0), SquarePrior()]
MAPS = [LinearVariance(4.0, 5.0), LinearVariance(1.0, 3.0), ExponentialVariance(1.0, 5.0)]


def _inputs(shape=(2, 3, 5, 4), conf_shape=None, dtype=torch.float64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    pred = (3 * torch.randn(shape, generator=gen, dtype=dtype)).requires_grad_(True)
    target = 3 * torch.randn(shape, generator=gen, dtype=dtype)
    conf_shape = shape if conf_shape is None else conf_shape
    logits = (2 * torch.randn(conf_shape, generator=gen, dtype=dtype)).requires_grad_(True)
    mask = torch.rand(shape, generator=gen) > 0.3
    return pred, target, logits, mask


# --- known values --------------------------------------------------------------------------

@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_a_reduction_of_many_equal_terms_is_as_accurate_as_torchs_sum(reduction):
    # Each chunk was reduced with torch.dot, which adds in float32 lane by lane: 1e6 equal terms
    # came out 3.7e-5 relative low, where F.l1_loss is off by 2e-7.
    n, value = 10**6, 2.1250927448272705
    pred, target = torch.zeros(n), torch.full((n,), value)
    exact = value * (n if reduction == "sum" else 1)
    logits = torch.full((n,), 3.0)
    focused = FocusedL1(reduction=reduction)(pred, target, logits=logits)
    expected = FocusedL1(reduction=reduction)(pred[:1].double(), target[:1].double(),
                                              logits=logits[:1].double()).item()
    assert float(FF.masked_l1_loss(pred, target, reduction=reduction)) == pytest.approx(
        exact, rel=1e-6)
    assert float(focused) == pytest.approx(expected * (n if reduction == "sum" else 1), rel=1e-6)


def test_known_values_l1_by_hand():
    pred = torch.tensor([0.0, 0.0, 2.0])
    target = torch.tensor([10.0, 0.1, 2.0])
    conf = torch.tensor([0.0, 1.0, 0.5])
    out = FF.focused_l1_loss(pred, target, conf, prior=PowerPrior(1.0), reduction="none",
                             logit_penalty=0.0)
    # the paper's loss. b = 5, 1, 3;  -log c at c = 0 is evaluated at the clamped eps.
    eps = torch.finfo(torch.float32).eps
    expected = torch.tensor([10 / 5 + math.log(5) - math.log(eps), 0.1, math.log(3) + math.log(2)])
    torch.testing.assert_close(out, expected)


def test_known_values_l2_full_by_hand():
    out = FF.focused_l2_loss(
        torch.tensor([1.0]), torch.tensor([4.0]), torch.tensor([0.5]),
        prior=PowerPrior(2.0), full=True, logit_penalty=0.0,
    )
    b = 3.0  # 5 - 4 * 0.5
    expected = 9 / (2 * b * b) + math.log(b) - 2 * math.log(0.5) - math.log(3) + 0.5 * math.log(
        2 * math.pi
    )
    torch.testing.assert_close(out, torch.tensor(expected))


def test_logits_and_confidence_paths_agree():
    pred, target, logits, mask = _inputs()
    for fn, _, _ in LOSSES.values():
        a = fn(pred, target, logits=logits, mask=mask)
        b = fn(pred, target, torch.sigmoid(logits), mask=mask)
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("prior", PRIORS, ids=repr)
@pytest.mark.parametrize("vmap", MAPS, ids=repr)
@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_matches_reference_composition(name, prior, vmap, reduction):
    fn, _, squared = LOSSES[name]
    pred, target, logits, mask = _inputs(seed=3)
    target[0, 0, 0, 0] = float("nan")
    target[1, 2, 3, 1] = float("inf")
    for full in (False, True):
        got = fn(pred, target, logits=logits, mask=mask, variance=vmap, prior=prior,
                 reduction=reduction, full=full)
        want = reference_loss(pred, target, logits=logits, mask=mask, variance=vmap, prior=prior,
                              squared=squared, full=full, reduction=reduction)
        torch.testing.assert_close(got, want)
        g_got = torch.autograd.grad(got.sum(), (pred, logits))
        g_want = torch.autograd.grad(want.sum(), (pred, logits))
        for a, b in zip(g_got, g_want, strict=True):
            torch.testing.assert_close(a, b)


class _SubclassedPowerPrior(PowerPrior):
    """PowerPrior's math in a subclass, which the kernel sends through the generic interface."""


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("gamma", [0.0, 2.5])
@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_closed_form_kernel_matches_generic_kernel(name, gamma, reduction):
    # float32 over more than one CPU chunk (2^17 elements), with extreme logits (around the
    # closed form's cap of exp's argument, 87.3, too) and float weights.
    fn = LOSSES[name][0]
    pred, target, logits, _ = _inputs(shape=(1, 1, 363, 370), dtype=torch.float32, seed=11)
    with torch.no_grad():
        logits.view(-1)[:10] = torch.tensor(
            [-100.0, -89.0, -87.5, -40.0, -20.0, 20.0, 40.0, 87.5, 89.0, 100.0])
    target.view(-1)[::101] = float("nan")
    weight = torch.rand(pred.shape, generator=torch.Generator().manual_seed(4))
    closed = UniformPrior() if gamma == 0.0 else PowerPrior(gamma)
    results = [
        fn(pred, target, logits=logits, mask=weight, variance=LinearVariance(3.0, 4.5),
           prior=prior, reduction=reduction, full=True)
        for prior in (closed, _SubclassedPowerPrior(gamma))
    ]
    torch.testing.assert_close(results[0], results[1])
    grads = [torch.autograd.grad(r.sum(), (pred, logits)) for r in results]
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_logit_gradient_keeps_its_relative_accuracy_where_the_sigmoid_saturates(dtype):
    # d loss / d l = (1 - c) (k c (H - 1) / b - gamma) falls like exp(-l); without the ridge
    # nothing hides an error in 1 - c there (a cap of exp's argument at 20 gave 3e-8 for all).
    logits = torch.tensor([5.0, 25.0, 40.0, 60.0, 80.0], dtype=dtype, requires_grad=True)
    error = torch.full_like(logits, 5.0)
    loss = FF.focused_l1_loss(torch.zeros_like(logits), error, logits=logits, reduction="sum",
                              logit_penalty=0.0)
    (grad,) = torch.autograd.grad(loss, logits)
    l64 = logits.detach().double()
    c, q = torch.sigmoid(l64), torch.sigmoid(-l64)
    b = 1.0 + 4.0 * q  # a - k c with k = 4, a = 5
    exact = q * (4.0 * c * (5.0 / b - 1.0) / b - 1.0)
    torch.testing.assert_close(grad.double(), exact, rtol=1e-5, atol=0.0)


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("squared", [False, True])
def test_closed_form_keeps_its_accuracy_when_b_min_is_far_below_b_max(squared, compiled):
    # b = a - k c cancels where b << a: with a = 1.0001, k = 1 it was off by 7e-4 relative at
    # logit 17, in the loss and both gradients. (a - k) + k (1 - c) stays within 3e-6.
    a, k = 1.0001, 1.0
    logits = torch.tensor([8.0, 12.0, 17.0], requires_grad=True)
    pred = torch.zeros(3, requires_grad=True)
    target = torch.ones(3)
    fn = FF.focused_l2_loss if squared else FF.focused_l1_loss
    if compiled:
        fn = torch.compile(fn, fullgraph=True)
    loss = fn(pred, target, logits=logits, variance=LinearVariance(k=k, a=a),
              logit_penalty=0.0, reduction="none")
    grad_pred, grad_logits = torch.autograd.grad(loss.sum(), (pred, logits))
    l64 = logits.detach().double()
    c, q = torch.sigmoid(l64), torch.sigmoid(-l64)
    b = (a - k) + k * q
    scaled = 1.0 / b  # |d| / b with d = -1
    h = scaled.square() if squared else scaled
    exact_loss = (0.5 * h if squared else h) + torch.log(b) - torch.nn.functional.logsigmoid(l64)
    exact_pred = -scaled / b if squared else -1.0 / b
    exact_logits = q * (k * c * (h - 1.0) / b - 1.0)
    for got, want in ((loss, exact_loss), (grad_pred, exact_pred), (grad_logits, exact_logits)):
        torch.testing.assert_close(got.double(), want, rtol=3e-6, atol=0.0)


def test_chunked_path_matches_reference_across_chunk_boundaries():
    # More elements than one CPU chunk, and not a multiple of it.
    shape = (1, 1, 613, 701)
    pred, target, logits, mask = _inputs(shape=shape, dtype=torch.float32, seed=5)
    target.view(-1)[::997] = float("nan")
    vmap, prior = LinearVariance(), PowerPrior(1.0)
    got = FF.focused_l1_loss(pred, target, logits=logits, mask=mask)
    want = reference_loss(pred, target, logits=logits, mask=mask, variance=vmap, prior=prior)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    for a, b in zip(torch.autograd.grad(got, (pred, logits)),
                    torch.autograd.grad(want, (pred, logits)), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-9)


# --- module == functional, reductions -------------------------------------------------------

@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_module_equals_functional(name, reduction):
    fn, module, _ = LOSSES[name]
    pred, target, logits, mask = _inputs()
    kwargs = dict(variance=ExponentialVariance(1.0, 4.0), prior=BetaPrior(2.0, 2.0),
                  reduction=reduction, full=True)
    torch.testing.assert_close(
        module(**kwargs)(pred, target, logits=logits, mask=mask),
        fn(pred, target, logits=logits, mask=mask, **kwargs),
    )


@pytest.mark.parametrize("module", [FocusedL1, FocusedL2, MaskedL1])
def test_the_repr_tells_apart_modules_that_compute_differently(module):
    # validate_args=False was missing: a module that skips the checks printed as one that runs
    # them.
    assert repr(module(validate_args=False)) != repr(module())
    assert "validate_args=False" in repr(module(validate_args=False))


@pytest.mark.parametrize("module", [FocusedL1, FocusedL2])
def test_reduction_shapes_and_semantics(module):
    pred, target, logits, mask = _inputs()
    none = module(reduction="none")(pred, target, logits=logits, mask=mask)
    assert none.shape == pred.shape
    assert torch.all(none[~mask] == 0)
    assert torch.all(none[mask] != 0)
    total = module(reduction="sum")(pred, target, logits=logits, mask=mask)
    mean = module(reduction="mean")(pred, target, logits=logits, mask=mask)
    assert total.shape == mean.shape == ()
    torch.testing.assert_close(total, none.sum())
    torch.testing.assert_close(mean, none.sum() / mask.sum())


def test_float_weights_weigh_mean():
    pred, target, logits, _ = _inputs()
    weight = torch.rand(pred.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    none = FF.focused_l1_loss(pred, target, logits=logits, reduction="none")
    mean = FF.focused_l1_loss(pred, target, logits=logits, mask=weight)
    torch.testing.assert_close(mean, (none * weight).sum() / weight.sum())


MEAN_CASES = {
    "closed": lambda p, t, c, **kw: FF.focused_l1_loss(p, t, logits=c, **kw),
    "generic": lambda p, t, c, **kw: FF.focused_l2_loss(p, t, logits=c, prior=BetaPrior(2.0, 3.0),
                                                        **kw),
    "confidence": lambda p, t, c, **kw: FF.focused_l1_loss(p, t, torch.sigmoid(c), **kw),
    "masked_l1": lambda p, t, c, **kw: FF.masked_l1_loss(p, t, **kw) + 0.0 * c.sum(),
}


@pytest.mark.parametrize("create_graph", [False, True])
@pytest.mark.parametrize("scale", [1e-40, 1e-45, 1e37, 3e37])
@pytest.mark.parametrize("case", MEAN_CASES)
def test_a_weighted_mean_does_not_depend_on_the_weights_scale(case, scale, create_graph):
    # In float32, 1 / total weight overflowed for 17 weights of 1e-40 (subnormal), the weighted
    # sums for 1e37, and weights of 1e-45 rounded every weighted term and gradient.
    fn = MEAN_CASES[case]
    gen = torch.Generator().manual_seed(4)
    pred = (10 * torch.randn(3, 8, generator=gen)).requires_grad_(True)
    target = 10 * torch.randn(3, 8, generator=gen)
    logits = (2 * torch.randn(3, 8, generator=gen)).requires_grad_(True)
    pattern = torch.rand(3, 8, generator=gen) > 0.3

    def mean_and_grads(loss):
        return loss, *torch.autograd.grad(loss, (pred, logits), create_graph=create_graph)

    want = mean_and_grads(fn(pred, target, logits, mask=pattern))
    weights = pattern * torch.tensor(scale)
    got = mean_and_grads(fn(pred, target, logits, mask=weights))
    reduced = mean_and_grads(FF.reduce_loss(fn(pred, target, logits, reduction="none"), weights))
    for g, r, w in zip(got, reduced, want, strict=True):
        torch.testing.assert_close(g, w)
        torch.testing.assert_close(r, w)  # the shared reduction weighs alike


@pytest.mark.parametrize("create_graph", [False, True])
@pytest.mark.parametrize("case", MEAN_CASES)
def test_float16_weights_weigh_the_mean_with_their_own_values(case, create_graph):
    # Divided by their largest in float16, weights 1 and 3 became 1/3 rounded by 2.4e-4, which
    # moved the mean far past float32's rounding. The scaling runs in the computation's dtype.
    fn = MEAN_CASES[case]
    gen = torch.Generator().manual_seed(5)
    pred = (10 * torch.randn(3, 8, generator=gen)).requires_grad_(True)
    target = 10 * torch.randn(3, 8, generator=gen)
    logits = (2 * torch.randn(3, 8, generator=gen)).requires_grad_(True)
    weights = torch.tensor([1.0, 3.0], dtype=torch.float16).repeat(12).view(3, 8)
    got = fn(pred, target, logits, mask=weights)
    w = weights.double()
    want = (fn(pred, target, logits, reduction="none").double() * w).sum() / w.sum()
    torch.testing.assert_close(got.double(), want, rtol=2e-6, atol=0.0)
    for g, r in zip(torch.autograd.grad(got, (pred, logits), create_graph=create_graph),
                    torch.autograd.grad(want, (pred, logits)), strict=True):
        torch.testing.assert_close(g, r)


@pytest.mark.parametrize("scale", [1e37, 3e37])
def test_reduce_loss_of_a_weighted_map_stays_finite_for_large_weights(scale):
    # Each weighted term is finite, their sum over 16 elements was not.
    loss = torch.arange(1.0, 5.0).repeat(4).requires_grad_(True)
    weight = torch.full((16,), scale)
    mean = FF.reduce_loss(loss * weight, weight, weighted=True)
    torch.testing.assert_close(mean, torch.tensor(2.5))
    torch.testing.assert_close(torch.autograd.grad(mean, loss)[0], torch.full((16,), 1 / 16))


@pytest.mark.parametrize("weight", [None, "bool", "float16"])
def test_reduce_loss_of_a_float16_map_sums_in_float32(weight):
    # 100000 float16 ones summed to inf in float16 (their count too): mean inf or NaN, not 1.
    loss = torch.ones(100_000, dtype=torch.float16, requires_grad=True)
    mask = {None: None, "bool": torch.ones(100_000, dtype=torch.bool),
            "float16": torch.ones(100_000, dtype=torch.float16)}[weight]
    mean = FF.reduce_loss(loss, mask)
    assert mean.dtype == torch.float32 and mean.item() == 1.0
    assert FF.reduce_loss(loss, mask, "sum").item() == 100_000.0
    (grad,) = torch.autograd.grad(mean, loss)
    assert grad.dtype == torch.float16 and torch.all(grad == 1e-5)


def test_broadcast_confidence_for_multichannel_target():
    pred, target, logits, mask = _inputs(shape=(2, 2, 6, 5), conf_shape=(2, 1, 6, 5))
    mask = mask[:, :1]
    loss = FF.focused_l1_loss(pred, target, logits=logits, mask=mask)
    want = reference_loss(pred, target, logits=logits, mask=mask, variance=LinearVariance(),
                          prior=PowerPrior(1.0))
    torch.testing.assert_close(loss, want)
    (g,) = torch.autograd.grad(loss, logits)
    (g_want,) = torch.autograd.grad(want, logits)
    assert g.shape == logits.shape
    torch.testing.assert_close(g, g_want)


# --- gradients -----------------------------------------------------------------------------

# Every prior with the paper's map, every map with the paper's prior.
GRADCHECK_CASES = [(LinearVariance(), p) for p in PRIORS] + [
    (m, PowerPrior(1.0)) for m in [*MAPS[1:], ConstantVariance(2.0)]
]


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize(("vmap", "prior"), GRADCHECK_CASES, ids=repr)
def test_gradcheck_float64(name, vmap, prior):
    fn, _, _ = LOSSES[name]
    pred, target, logits, mask = _inputs(shape=(1, 2, 2, 3), conf_shape=(1, 1, 2, 3), seed=7)
    conf = torch.sigmoid(logits.detach()).requires_grad_(True)
    target.requires_grad_(True)
    for reduction in ("mean", "none"):
        assert torch.autograd.gradcheck(
            lambda p, t, lg, r=reduction: fn(p, t, logits=lg, mask=mask, variance=vmap,
                                              prior=prior, reduction=r, full=True),
            (pred, target, logits),
        )
        assert torch.autograd.gradcheck(
            lambda p, c, r=reduction: fn(p, target.detach(), c, mask=mask, variance=vmap,
                                         prior=prior, reduction=r),
            (pred, conf),
        )



@pytest.mark.parametrize("name", [*LOSSES, "masked"])
def test_a_target_that_alone_requires_grad_gets_minus_the_prediction_gradient(name):
    # The losses depend on f - y only: d loss / dy = -d loss / df, also when pred needs none.
    pred, target, logits, mask = _inputs()
    fn = FF.masked_l1_loss if name == "masked" else LOSSES[name][0]
    kwargs = {} if name == "masked" else {"logits": logits.detach()}
    (want,) = torch.autograd.grad(fn(pred, target, mask=mask, **kwargs), pred)
    target.requires_grad_(True)
    (got,) = torch.autograd.grad(fn(pred.detach(), target, mask=mask, **kwargs), target)
    torch.testing.assert_close(got, -want)

def test_masked_l1_gradcheck():
    pred, target, _, mask = _inputs(shape=(2, 1, 3, 3))
    assert torch.autograd.gradcheck(
        lambda p: FF.masked_l1_loss(p, target, mask=mask), (pred,)
    )


# Double backward (create_graph=True) is tested in test_double_backward.py.


# --- limits --------------------------------------------------------------------------------

@given(st.integers(0, 2**31 - 1))
def test_reduces_to_l1_and_half_mse(seed):
    pred, target, logits, _ = _inputs(shape=(3, 4), dtype=torch.float32, seed=seed)
    kwargs = dict(logits=logits, variance=ConstantVariance(1.0), prior=UniformPrior(),
                  logit_penalty=0.0)
    torch.testing.assert_close(FocusedL1(variance=kwargs["variance"], prior=kwargs["prior"],
                                         logit_penalty=0.0)(
        pred, target, logits=logits), F.l1_loss(pred, target))
    torch.testing.assert_close(FF.focused_l2_loss(pred, target, **kwargs),
                               0.5 * F.mse_loss(pred, target))


def _confidence_input(from_logits: bool, logits):
    """The loss's confidence keyword for ``logits`` given as logits or as probabilities."""
    return {"logits": logits} if from_logits else {"confidence": torch.sigmoid(logits)}


# b and the prior's density come from their formulas (formula_scale, formula_prior), not from the
# library's maps and priors, so that these tests check each part's math as well as the loss's.
@given(
    st.integers(0, 2**31 - 1),
    st.sampled_from([PowerPrior(0.0), PowerPrior(1.0), PowerPrior(3.0), BetaPrior(2.0, 5.0),
                     UniformPrior()]),
    st.sampled_from(MAPS),
    st.booleans(),
)
def test_full_l1_is_laplace_nll_plus_prior(seed, prior, vmap, from_logits):
    pred, target, logits, _ = _inputs(shape=(4, 3), seed=seed)
    c = torch.sigmoid(logits)
    got = FF.focused_l1_loss(pred, target, **_confidence_input(from_logits, logits), variance=vmap,
                             prior=prior, full=True, reduction="none", logit_penalty=0.0)
    b = formula_scale(vmap, c)
    want = -torch.distributions.Laplace(pred, b).log_prob(target) - formula_prior(prior).log_prob(c)
    torch.testing.assert_close(got, want)


@given(st.integers(0, 2**31 - 1), st.sampled_from(MAPS), st.booleans())
def test_full_l2_is_gaussian_nll_plus_prior(seed, vmap, from_logits):
    pred, target, logits, _ = _inputs(shape=(4, 3), seed=seed)
    c = torch.sigmoid(logits)
    prior = PowerPrior(2.0)
    got = FF.focused_l2_loss(pred, target, **_confidence_input(from_logits, logits), variance=vmap,
                             prior=prior, full=True, reduction="none", logit_penalty=0.0)
    gauss = nn.GaussianNLLLoss(full=True, eps=0.0, reduction="none")(
        pred, target, formula_scale(vmap, c) ** 2)
    want = gauss - torch.distributions.Beta(3.0, 1.0).log_prob(c)
    torch.testing.assert_close(got, want)


def test_the_maps_known_values():
    c = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    torch.testing.assert_close(ExponentialVariance(b_min=1.0, b_max=4.0)(c),
                               torch.tensor([4.0, 2.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(LinearVariance(k=4.0, a=5.0)(c),
                               torch.tensor([5.0, 3.0, 1.0], dtype=torch.float64))
    # the bounds are b(1) and b(0)
    assert (ExponentialVariance(b_min=1.0, b_max=4.0).b_min,
            ExponentialVariance(b_min=1.0, b_max=4.0).b_max) == (1.0, 4.0)
    assert (LinearVariance(k=4.0, a=5.0).b_min, LinearVariance(k=4.0, a=5.0).b_max) == (1.0, 5.0)


def test_the_priors_and_maps_reprs_name_each_parameter():
    # The reprs are the ids of parametrized tests, and test_optimum caches by them.
    assert [repr(x) for x in (PowerPrior(2.5), UniformPrior(), BetaPrior(2.0, 3.0),
                              LinearVariance(k=3.0, a=4.5), ExponentialVariance(0.5, 3.0))] == [
        "PowerPrior(gamma=2.5)", "UniformPrior()", "BetaPrior(alpha=2.0, beta=3.0)",
        "LinearVariance(k=3.0, a=4.5)", "ExponentialVariance(b_min=0.5, b_max=3.0)"]


@pytest.mark.parametrize("prior", [PowerPrior(0.0), PowerPrior(2.0), UniformPrior(),
                                   BetaPrior(1.0, 2.5), BetaPrior(2.5, 1.0), BetaPrior(2.0, 3.0)],
                         ids=repr)
def test_the_priors_neg_log_prob_is_minus_the_beta_log_density(prior):
    # Called directly, as the losses never do at c = 0 and 1 (they clamp c): a zero exponent
    # there gives 0 * log 0 = 0, not NaN.
    c = torch.tensor([0.0, 0.25, 0.5, 0.9, 1.0], dtype=torch.float64)
    torch.testing.assert_close(prior.neg_log_prob(c) + prior.log_normalizer,
                               -formula_prior(prior).log_prob(c))


@given(
    st.sampled_from([0.0, 1.0]),
    st.sampled_from(PRIORS),
    st.sampled_from(list(LOSSES)),
    st.floats(-1e3, 1e3),
)
def test_finite_at_confidence_zero_and_one(c_value, prior, name, error):
    fn = LOSSES[name][0]
    pred = torch.zeros(3, requires_grad=True)
    conf = torch.full((3,), c_value, requires_grad=True)
    loss = fn(pred, torch.full((3,), error), conf, prior=prior)
    g_pred, g_conf = torch.autograd.grad(loss, (pred, conf))
    assert torch.isfinite(loss) and torch.isfinite(g_pred).all() and torch.isfinite(g_conf).all()


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("prior", PRIORS, ids=repr)
def test_extreme_logits_are_finite(name, prior):
    fn = LOSSES[name][0]
    logits = torch.tensor([-100.0, -30.0, 0.0, 30.0, 100.0], requires_grad=True)
    pred = torch.zeros(5, requires_grad=True)
    loss = fn(pred, torch.full((5,), 7.0), logits=logits, prior=prior)
    grads = torch.autograd.grad(loss, (pred, logits))
    assert torch.isfinite(loss) and all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("create_graph", [False, True])
@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize(("beta", "power"), [(BetaPrior(1.0, 1.0), PowerPrior(0.0)),
                                             (BetaPrior(2.5, 1.0), PowerPrior(1.5))], ids=repr)
def test_beta_prior_with_a_unit_parameter_is_the_power_prior_at_infinite_logits(
        beta, power, name, create_graph):
    # Any logit is a confidence: 0 * logsigmoid(-inf) gave NaN for alpha or beta equal to 1.
    fn = LOSSES[name][0]
    inf = math.inf
    results = []
    for prior in (beta, power):
        logits = torch.tensor([inf, -inf, 30.0, -30.0, 0.0], requires_grad=True)
        pred = torch.zeros(5, requires_grad=True)
        loss = fn(pred, torch.full((5,), 0.5), logits=logits, prior=prior, reduction="none",
                  logit_penalty=0.0)
        grads = torch.autograd.grad(loss.sum(), (pred, logits), create_graph=create_graph)
        results.append((loss, *grads))
    for got, want in zip(*results, strict=True):
        assert not got.isnan().any()
        torch.testing.assert_close(got, want)
    # and the mirror image: Beta(1, beta) at l is Power(beta - 1) at -l
    logits = torch.tensor([inf, -inf, 3.0], requires_grad=True)
    got = BetaPrior(1.0, 2.5).neg_log_prob(torch.sigmoid(logits), logits=logits)
    want = PowerPrior(1.5).neg_log_prob(torch.sigmoid(-logits), logits=-logits)
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(*(torch.autograd.grad(v.sum(), logits) for v in (got, want)))


def test_invalid_targets_never_reach_gradients():
    pred, target, logits, mask = _inputs()
    bad = target.clone()
    bad[0, 0] = float("nan")
    bad[1, 1] = float("inf")
    bad[1, 2] = -float("inf")
    invalid = ~torch.isfinite(bad)
    for fn, _, _ in LOSSES.values():
        loss = fn(pred, bad, logits=logits, mask=mask)
        clean = fn(pred, target, logits=logits, mask=mask & ~invalid)
        torch.testing.assert_close(loss, clean)
        g_pred, g_logits = torch.autograd.grad(loss, (pred, logits))
        assert torch.isfinite(g_pred).all() and torch.isfinite(g_logits).all()
        assert torch.all(g_pred[invalid] == 0) and torch.all(g_logits[invalid] == 0)


def test_nan_prediction_is_not_hidden():
    pred, target, logits, _ = _inputs()
    pred = pred.detach().clone()
    pred[0, 0, 0, 0] = float("nan")
    assert torch.isnan(FF.focused_l1_loss(pred, target, logits=logits))


@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_empty_mask_gives_zero_with_zero_gradients(reduction):
    pred, target, logits, mask = _inputs()
    # Float weights that are all 0 too: "mean" divides them by their largest, which is then 0.
    for empty in (torch.zeros_like(mask), torch.zeros(mask.shape, dtype=torch.float64)):
        for fn, _, _ in [*LOSSES.values(), (FF.masked_l1_loss, None, None)]:
            kwargs = {} if fn is FF.masked_l1_loss else {"logits": logits}
            loss = fn(pred, target, mask=empty, reduction=reduction, **kwargs)
            assert torch.all(loss == 0)
            grads = torch.autograd.grad(loss.sum(), [pred, *kwargs.values()])
            assert all(torch.all(g == 0) for g in grads)


@pytest.mark.parametrize("name", ["l1", "l2", "masked_l1"])
def test_float16_inputs_are_computed_and_reduced_in_float32(name):
    # 1e5 elements whose loss exceeds 1: in float16 their sum (and the mean's count) is inf.
    n = 100_000
    pred = torch.zeros(n, dtype=torch.float16, requires_grad=True)
    target = torch.ones(n, dtype=torch.float16)
    logits = torch.zeros(n, dtype=torch.float16, requires_grad=True)  # c = 1/2, b = 3
    if name == "masked_l1":
        loss_of = lambda reduction: FF.masked_l1_loss(pred, target, reduction=reduction)  # noqa: E731
        each = 1.0
    else:
        loss_of = lambda reduction: LOSSES[name][0](  # noqa: E731
            pred, target, logits=logits, reduction=reduction, logit_penalty=0.0)
        # |d| / b or d^2 / (2 b^2), + log b - log c
        each = (1 / 18 if name == "l2" else 1 / 3) + math.log(3.0) + math.log(2.0)
    for reduction, want in (("sum", n * each), ("mean", each)):
        loss = loss_of(reduction)
        assert loss.dtype == torch.float32
        # float32's own rounding of a sum of 1e5 equal terms reaches some 1e-5 here
        torch.testing.assert_close(loss, torch.tensor(want), rtol=1e-4, atol=0.0)
    assert torch.autograd.grad(loss, pred)[0].dtype == torch.float16


def test_autocast_cpu_bfloat16():
    gen = torch.Generator().manual_seed(0)
    conv = nn.Conv2d(3, 2, 3, padding=1)
    image = torch.randn(2, 3, 8, 8, generator=gen)
    target = torch.randn(2, 1, 8, 8, generator=gen)
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        out = conv(image)
        assert out.dtype == torch.bfloat16
        loss = FocusedL1()(out[:, :1], target, logits=out[:, 1:], mask=target > -1)
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()
    assert torch.isfinite(conv.weight.grad).all() and conv.weight.grad.abs().sum() > 0


# --- masked L1 -----------------------------------------------------------------------------

def test_masked_l1_matches_l1_on_valid_pixels():
    pred, target, _, mask = _inputs()
    target = target.clone()
    target[0, 0, 0, 0] = float("nan")
    valid = mask & torch.isfinite(target)
    got = MaskedL1()(pred, target, mask=mask)
    torch.testing.assert_close(got, F.l1_loss(pred[valid], target[valid]))
    none = MaskedL1(reduction="none")(pred, target, mask=mask)
    assert none.shape == pred.shape and torch.all(none[~valid] == 0)
    (g,) = torch.autograd.grad(got, pred)
    assert torch.isfinite(g).all()


def test_masked_l1_rejects_confidence():
    pred, target, logits, _ = _inputs()
    with pytest.raises(ValueError, match="no confidence"):
        MaskedL1()(pred, target, torch.sigmoid(logits))
    with pytest.raises(ValueError, match="no confidence"):
        MaskedL1()(pred, target, logits=logits)


# --- bad input -----------------------------------------------------------------------------

def test_bad_inputs_raise_with_names_and_shapes():
    pred, target, logits, mask = _inputs(shape=(2, 1, 4, 4))
    loss = FocusedL1()
    with pytest.raises(ValueError, match=r"target of shape \(2, 1, 4, 3\).*\(2, 1, 4, 4\)"):
        loss(pred, target[..., :3], logits=logits)
    with pytest.raises(ValueError, match=r"logits of shape \(2, 1, 4, 3\)"):
        loss(pred, target, logits=logits[..., :3])
    with pytest.raises(ValueError, match=r"confidence of shape \(2, 2, 4, 4\)"):
        loss(pred, target, torch.rand(2, 2, 4, 4))
    with pytest.raises(ValueError, match=r"mask of shape \(3, 1, 4, 4\)"):
        loss(pred, target, logits=logits, mask=torch.ones(3, 1, 4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="both"):
        loss(pred, target, torch.sigmoid(logits), logits=logits)
    with pytest.raises(ValueError, match="neither"):
        loss(pred, target)
    with pytest.raises(TypeError, match="mask must be a bool or floating-point tensor, got "
                                        "torch.int64"):
        loss(pred, target, logits=logits, mask=torch.ones(2, 1, 4, 4, dtype=torch.int64))
    with pytest.raises(TypeError, match="pred must be a floating-point tensor, got torch.int64"):
        loss(pred.long(), target, logits=logits)
    with pytest.raises(TypeError, match=r"target must be a real \(floating-point or integer\) "
                                        "tensor, got torch.complex64"):
        loss(pred, target.to(torch.complex64), logits=logits)
    with pytest.raises(TypeError, match="logits must be a floating-point tensor, got torch.int64"):
        loss(pred, target, logits=logits.long())
    with pytest.raises(TypeError, match="target must be a tensor, got list"):
        loss(pred, target.tolist(), logits=logits)
    # An integer target is a number like any other (as for F.l1_loss).
    torch.testing.assert_close(loss(pred, target.round().long(), logits=logits),
                               loss(pred, target.round(), logits=logits))
    # Every owner names itself and the argument, the module at construction as the function.
    for build in (lambda r: FocusedL1(reduction=r), lambda r: MaskedL1(reduction=r),
                  lambda r: FF.focused_l2_loss(pred, target, logits=logits, reduction=r),
                  lambda r: FF.reduce_loss(target, reduction=r)):
        with pytest.raises(ValueError, match=r"^\w+: reduction must be one of .*reduction='avg'"):
            build("avg")
        with pytest.raises(TypeError, match=r"^\w+: reduction must be a string, got list"):
            build(["mean"])


_T = torch.ones(1, 1, 4, 4)
_FLAGS = {
    "FocusedL1(full=)": lambda v: FocusedL1(full=v),
    "FocusedL2(validate_args=)": lambda v: FocusedL2(validate_args=v),
    "MaskedL1(validate_args=)": lambda v: MaskedL1(validate_args=v),
    "focused_l1_loss(full=)": lambda v: FF.focused_l1_loss(_T, _T, logits=_T, full=v),
    "focused_l2_loss(validate_args=)": lambda v: FF.focused_l2_loss(_T, _T, logits=_T,
                                                                   validate_args=v),
    "masked_l1_loss(validate_args=)": lambda v: FF.masked_l1_loss(_T, _T, validate_args=v),
    "reduce_loss(weighted=)": lambda v: FF.reduce_loss(_T, _T > 0, weighted=v),
    "MultiScaleLoss(divide_by_scale=)": lambda v: MultiScaleLoss(FocusedL1(), [1.0],
                                                                 divide_by_scale=v),
    "downsample_target(divide_by_scale=)": lambda v: downsample_target(_T, None, (2, 2),
                                                                       divide_by_scale=v),
    "ause(normalize=)": lambda v: ause(_T.flatten(), _T.flatten(), normalize=v),
}


@pytest.mark.parametrize("call", _FLAGS.values(), ids=_FLAGS.keys())
@pytest.mark.parametrize("value", ["no", "False", 0, None])
def test_flags_must_be_bools(call, value):
    # By its truth value "no" would count as True and 0 or None as False, silently.
    with pytest.raises(TypeError, match=f"must be True or False, got {value!r}"):
        call(value)
    call(True)
    call(False)


def test_values_that_would_be_silently_wrong_are_refused_by_default():
    pred, target, logits, mask = _inputs(shape=(2, 1, 4, 4))
    conf = torch.sigmoid(logits.detach())
    out_of_range = r"must lie in \[0, 1\], found values in"
    for bad, problem in ((conf + 1.0, out_of_range), (conf - 1.0, out_of_range),
                         (torch.full_like(conf, float("nan")), "has NaN values")):
        message = r"confidence of shape \(2, 1, 4, 4\) " + problem
        with pytest.raises(ValueError, match=message):
            FocusedL1()(pred, target, bad)
        with pytest.raises(ValueError, match=message):
            FF.focused_l2_loss(pred, target, bad)
        FocusedL1(validate_args=False)(pred, target, bad)  # opted out: no check
    with pytest.raises(ValueError, match="mask of shape .* has negative weights"):
        FocusedL1()(pred, target, logits=logits, mask=-torch.ones(2, 1, 4, 4))
    nan_mask = torch.ones(2, 1, 4, 4)
    nan_mask[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="mask of shape .* has NaN weights"):
        MaskedL1()(pred, target, mask=nan_mask)
    with pytest.raises(ValueError, match="mask of shape .* has infinite weights"):
        MaskedL1()(pred, target, mask=nan_mask.nan_to_num(nan=math.inf))
    bad_logits = logits.detach().clone()
    bad_logits[0, 0, 0, 0] = float("nan")  # not silent: it shows in the loss
    assert torch.isnan(FocusedL1()(pred, target, logits=bad_logits))


def test_reduce_loss_refuses_a_weight_that_broadcasts_the_loss_up():
    with pytest.raises(ValueError, match=r"weight of shape \(2, 3\) is not broadcastable to loss"):
        FF.reduce_loss(torch.ones(3), torch.ones(2, 3))


def test_parameter_errors():
    with pytest.raises(ValueError, match="a > k"):
        LinearVariance(k=4.0, a=4.0)
    with pytest.raises(ValueError, match=r"a > k .*\(also in float32, with a - k at least"):
        LinearVariance(k=4.0, a=4.0000001)  # a - k rounds to 0 in float32: b(1) = 0
    with pytest.raises(ValueError, match="k > 0"):
        LinearVariance(k=0.0, a=1.0)
    with pytest.raises(ValueError, match="b_min < b_max"):
        ExponentialVariance(b_min=2.0, b_max=1.0)
    with pytest.raises(ValueError, match="b_min < b_max"):
        ExponentialVariance(b_min=2.0, b_max=2.0)  # a constant map
    with pytest.raises(ValueError, match="gamma >= 0"):
        PowerPrior(-1.0)
    with pytest.raises(ValueError, match="alpha > 0"):
        BetaPrior(0.0, 1.0)
    with pytest.raises(ValueError, match="too large for a finite log normaliser in float32"):
        BetaPrior(3e38, 3e38)  # log B = -4.2e38, past float32's largest number


@pytest.mark.parametrize(
    ("build", "message"),
    [
        # finite in float64 but not in float32: torch failed converting the scalar ("value
        # cannot be converted to type float without overflow") or the loss gave 0 or inf
        (lambda: PowerPrior(1e39), "gamma must be finite in float32"),
        (lambda: BetaPrior(1e39, 1.0), "alpha must be finite in float32"),
        (lambda: LinearVariance(k=1e39, a=2e39), "k must be finite in float32"),
        (lambda: FocusedL1(logit_penalty=1e39), "logit_penalty must be finite in float32"),
        (lambda: FF.focused_l1_loss(torch.zeros(3), torch.ones(3), logits=torch.zeros(3),
                                    logit_penalty=1e39), "logit_penalty must be finite in float32"),
        (lambda: optimal_confidence(torch.tensor([1.0, 10.0]), logit_penalty=1e39),
         "logit_penalty must be finite in float32"),
        (lambda: MultiScaleLoss(MaskedL1(), [1e39]), r"weights\[0\] must be finite in float32"),
        # a b_min below float32's smallest normal number: |d| / b overflowed, or gave NaN
        (lambda: LinearVariance(k=1e-40, a=2e-40), r"a - k at least 1.18e-38"),
        (lambda: ExponentialVariance(b_min=1e-40, b_max=1.0), "b_min >= 1.17549e-38"),
    ],
)
def test_parameters_beyond_float32_are_refused(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_registries_resolve_names():
    assert priors.available() == ["beta", "power", "uniform"]
    assert variance.available() == ["exponential", "linear"]
    loss = FocusedL1(variance="exponential", prior="uniform")
    assert isinstance(loss.variance, ExponentialVariance)
    assert isinstance(loss.prior, UniformPrior)
    default = FocusedL1()
    assert (default.variance.k, default.variance.a, default.prior.gamma) == (4.0, 5.0, 1.0)
    with pytest.raises(ValueError, match="unknown prior 'gauss'; available: beta, power"):
        FocusedL1(prior="gauss")
    with pytest.raises(TypeError, match="VarianceMap"):
        FocusedL1(variance=3.0)
    assert priors.resolve(SquarePrior()).__class__ is SquarePrior


@pytest.mark.parametrize("argument", ["target", "logits", "mask"])
@pytest.mark.parametrize("loss", [FF.focused_l1_loss, FF.focused_l2_loss])
def test_an_input_on_another_device_is_refused_by_name(argument, loss):
    inputs = {"target": torch.zeros(2, 3), "logits": torch.zeros(2, 3),
              "mask": torch.ones(2, 3, dtype=torch.bool)}
    inputs[argument] = inputs[argument].to("meta")  # the one other device every machine has
    with pytest.raises(ValueError, match=f"^{loss.__name__}: {argument} is on meta but pred on "
                                         "cpu$"):
        loss(torch.zeros(2, 3), **inputs)
    with pytest.raises(ValueError, match="masked_l1_loss: mask is on meta but pred on cpu"):
        FF.masked_l1_loss(torch.zeros(2), torch.zeros(2), mask=torch.ones(2, device="meta") > 0)
    with pytest.raises(ValueError, match="downsample_target: mask is on meta but target on cpu"):
        downsample_target(torch.zeros(1, 1, 4, 4), torch.ones(1, 1, 4, 4, device="meta") > 0,
                          (2, 2))


@pytest.mark.parametrize(
    ("owner", "call"),
    [
        ("FocusedL1", lambda **parts: FocusedL1(**parts)),
        ("FocusedL2", lambda **parts: FocusedL2(**parts)),
        ("focused_l1_loss", lambda **parts: FF.focused_l1_loss(
            torch.zeros(2), torch.zeros(2), logits=torch.zeros(2), **parts)),
        ("focused_l2_loss", lambda **parts: FF.focused_l2_loss(
            torch.zeros(2), torch.zeros(2), logits=torch.zeros(2), **parts)),
        ("optimal_confidence", lambda **parts: optimal_confidence(torch.zeros(2), **parts)),
    ],
)
def test_registry_errors_name_the_caller(owner, call):
    with pytest.raises(ValueError, match=f"^{owner}: unknown prior 'gauss'; available: beta"):
        call(prior="gauss")
    with pytest.raises(ValueError, match=f"^{owner}: unknown variance map 'cubic'"):
        call(variance="cubic")
    with pytest.raises(TypeError, match=f"^{owner}: expected a prior name or a Prior"):
        call(prior=1.0)
    with pytest.raises(TypeError, match=f"^{owner}: expected a variance map name or a Varian"):
        call(variance=3)
    # The class itself, not an instance: was "got ABCMeta".
    with pytest.raises(TypeError, match=r"got the class PowerPrior itself; pass an instance, "
                       r"PowerPrior\(\.\.\.\)$"):
        call(prior=PowerPrior)
    with pytest.raises(TypeError, match="got the class ExponentialVariance itself"):
        call(variance=ExponentialVariance)


def test_no_grad_mode_skips_gradient_work():
    class NoGradPrior(SquarePrior):
        def grad_neg_log_prob(self, confidence, *, logits=None):
            raise AssertionError("gradient computed in no-grad mode")

    pred, target, logits, mask = _inputs()
    loss_fn = FocusedL1(prior=NoGradPrior())
    with torch.no_grad():
        loss = loss_fn(pred, target, logits=logits, mask=mask)
    assert not loss.requires_grad
    torch.testing.assert_close(loss, FocusedL1(prior=SquarePrior())(pred, target, logits=logits,
                                                                    mask=mask))
    with pytest.raises(AssertionError, match="no-grad mode"):
        loss_fn(pred, target, logits=logits, mask=mask)


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_reduce_loss_is_the_losses_reduction(reduction):
    pred, target, logits, mask = _inputs()
    weight = torch.rand(mask.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    for m in (mask, weight):
        for fn, _, _ in LOSSES.values():
            none = fn(pred, target, logits=logits, mask=m, reduction="none")
            reduced = fn(pred, target, logits=logits, mask=m, reduction=reduction)
            torch.testing.assert_close(FF.reduce_loss(none, m, reduction, weighted=True), reduced)


def test_reduce_loss_weights_broadcast_and_empty():
    loss = torch.arange(12.0).view(2, 3, 2).requires_grad_(True)
    mask = torch.tensor([True, False]).view(2, 1, 1)
    torch.testing.assert_close(FF.reduce_loss(loss, mask), loss[0].mean())
    torch.testing.assert_close(FF.reduce_loss(loss, mask, "sum"), loss[0].sum())
    assert FF.reduce_loss(loss, mask, "none").shape == loss.shape
    for zeros in (torch.zeros_like(mask), torch.zeros(mask.shape)):
        empty = FF.reduce_loss(loss, zeros)
        (g,) = torch.autograd.grad(empty, loss)
        assert empty.item() == 0 and torch.all(g == 0)
    with pytest.raises(ValueError, match="reduction"):
        FF.reduce_loss(loss, reduction="max")



@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
@pytest.mark.parametrize("kind", ["bool", "float"])
def test_reduce_loss_drops_a_non_finite_loss_where_the_weight_is_zero(kind, reduction):
    # As its docstring says: 0 * NaN and 0 * inf would be NaN.
    loss = torch.tensor([1.0, math.nan, 3.0, math.inf], dtype=torch.float64, requires_grad=True)
    w = [0.5, 0.0, 2.0, 0.0]
    weight = torch.tensor(w, dtype=torch.float64) if kind == "float" else torch.tensor(w) > 0
    if kind == "bool":
        w = [1.0, 0.0, 1.0, 0.0]
    reduced = FF.reduce_loss(loss, weight, reduction)
    terms = [w[0] * 1.0, 0.0, w[2] * 3.0, 0.0]
    want = {"none": terms, "sum": sum(terms), "mean": sum(terms) / sum(w)}[reduction]
    torch.testing.assert_close(reduced, torch.tensor(want, dtype=torch.float64))
    (grad,) = torch.autograd.grad(reduced.sum(), loss)
    scale = sum(w) if reduction == "mean" else 1.0
    torch.testing.assert_close(grad, torch.tensor(w, dtype=torch.float64) / scale)

@pytest.mark.parametrize("loss_cls", [FocusedL1, FocusedL2])
@pytest.mark.parametrize("generic", [False, True])
@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_meta_tensors_give_shapes_without_computing(loss_cls, generic, reduction):
    # Shape inference on the meta device (no data, no autocast there) must not fail.
    kwargs = {"variance": ExponentialVariance()} if generic else {}
    loss_fn = loss_cls(reduction=reduction, **kwargs)
    pred = torch.zeros(2, 1, 4, 4, device="meta", requires_grad=True)
    logits = torch.zeros(2, 1, 4, 4, device="meta", requires_grad=True)
    mask = torch.ones(2, 1, 4, 4, dtype=torch.bool, device="meta")
    loss = loss_fn(pred, torch.zeros(2, 1, 4, 4, device="meta"), logits=logits, mask=mask)
    assert loss.device.type == "meta"
    assert loss.shape == (() if reduction == "mean" else (2, 1, 4, 4))
    (grad_pred,) = torch.autograd.grad(loss.sum(), pred, create_graph=True)
    assert grad_pred.shape == pred.shape and grad_pred.requires_grad


def test_reduce_loss_gives_float_weights_their_gradient():
    # As its docstring says, unlike the losses, whose mask is a constant.
    loss = torch.tensor([1.0, 3.0], dtype=torch.float64)
    weight = torch.tensor([1.0, 1.0], dtype=torch.float64, requires_grad=True)
    FF.reduce_loss(loss, weight, "mean").backward()
    # d/dw_i (sum w l / sum w) = (l_i - mean) / sum w
    assert weight.grad.tolist() == [-0.5, 0.5]
