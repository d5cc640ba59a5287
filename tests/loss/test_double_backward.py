"""Double backward (``create_graph=True``): second-order gradients of the fused losses against
autograd of the plain composition in ``loss_reference``, and ``gradgradcheck``."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from loss_reference import reference_loss

import focused_loss.functional as FF
from focused_loss import BetaPrior, ExponentialVariance, LinearVariance, PowerPrior

LOSSES = {"l1": (FF.focused_l1_loss, False), "l2": (FF.focused_l2_loss, True)}
# The closed-form kernel (paper's map and prior, from logits) and the generic one.
CONFIGS = {
    "closed": (LinearVariance(4.0, 5.0), PowerPrior(1.0)),
    "generic": (ExponentialVariance(1.0, 5.0), BetaPrior(2.0, 3.0)),
}
REDUCTIONS = ["mean", "sum", "none"]


def _inputs(shape=(2, 3, 4), seed=0):
    """float64 leaves with a mask and a NaN and an inf target; confidence is sigmoid(logits)."""
    gen = torch.Generator().manual_seed(seed)
    pred = (3 * torch.randn(shape, generator=gen, dtype=torch.float64)).requires_grad_(True)
    target = 3 * torch.randn(shape, generator=gen, dtype=torch.float64)
    target.view(-1)[1] = float("nan")
    target.view(-1)[4] = float("inf")
    logits = (2 * torch.randn(shape, generator=gen, dtype=torch.float64)).requires_grad_(True)
    confidence = torch.sigmoid(logits.detach()).requires_grad_(True)
    mask = torch.rand(shape, generator=gen) > 0.25
    mask.view(-1)[:6] = True  # the invalid targets are not hidden by the mask
    return pred, target, logits, confidence, mask


def _grad(out, inputs, grad_out=None):
    return torch.autograd.grad(out, inputs, grad_out, create_graph=True)


def _grad_out(reduction, like):
    """A non-trivial incoming gradient, so that its factor in the backward is exercised."""
    if reduction == "none":
        gen = torch.Generator().manual_seed(3)
        return torch.rand(like.shape, generator=gen, dtype=like.dtype) + 0.5
    return torch.tensor(0.7, dtype=like.dtype)


@pytest.mark.parametrize("reduction", REDUCTIONS)
@pytest.mark.parametrize("source", ["logits", "confidence"])
@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("name", LOSSES)
def test_second_order_matches_reference(name, config, source, reduction):
    fn, squared = LOSSES[name]
    vmap, prior = CONFIGS[config]
    pred, target, logits, confidence, mask = _inputs()
    conf = logits if source == "logits" else confidence
    kwargs = dict(mask=mask, variance=vmap, prior=prior, reduction=reduction, full=True)
    kwargs[source] = conf
    got = fn(pred, target, **kwargs)
    want = reference_loss(pred, target, squared=squared, **kwargs)
    grad_out = _grad_out(reduction, got)

    got_pred, got_conf = _grad(got, (pred, conf), grad_out)
    want_pred, want_conf = _grad(want, (pred, conf), grad_out)
    assert got_pred.requires_grad and got_conf.requires_grad
    torch.testing.assert_close(got_pred, want_pred)
    torch.testing.assert_close(got_conf, want_conf)

    # A gradient penalty on the prediction's gradient, the mixed terms, and the confidence's own.
    second = {
        "(grad_pred**2).sum()": (got_pred.square().sum(), want_pred.square().sum()),
        "grad_pred.sum()": (got_pred.sum(), want_pred.sum()),
        "grad_conf.sum()": (got_conf.sum(), want_conf.sum()),
        "(grad_conf**2).sum()": (got_conf.square().sum(), want_conf.square().sum()),
    }
    for what, (got_out, want_out) in second.items():
        got_2 = torch.autograd.grad(got_out, (pred, conf), retain_graph=True)
        want_2 = torch.autograd.grad(want_out, (pred, conf), retain_graph=True)
        for g, w, wrt in zip(got_2, want_2, ("pred", source), strict=True):
            torch.testing.assert_close(
                g, w, msg=lambda m, what=what, wrt=wrt: f"d/d{wrt} {what}: {m}")
            assert torch.isfinite(g).all()
            # The NaN and the inf target carry no weight, so nothing of theirs reaches a gradient.
            assert (g.reshape(-1)[[1, 4]] == 0).all()


@pytest.mark.parametrize("reduction", ["mean", "none"])
@pytest.mark.parametrize("source", ["logits", "confidence"])
@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("name", LOSSES)
def test_gradgradcheck(name, config, source, reduction):
    fn, _ = LOSSES[name]
    vmap, prior = CONFIGS[config]
    gen = torch.Generator().manual_seed(5)
    pred = torch.randn(2, 3, generator=gen, dtype=torch.float64).requires_grad_(True)
    target = torch.randn(2, 3, generator=gen, dtype=torch.float64).requires_grad_(True)
    # Confidences well inside (0, 1), so the finite differences stay in the valid range.
    conf = (0.8 * torch.rand(2, 3, generator=gen, dtype=torch.float64) + 0.1)
    conf = (torch.logit(conf) if source == "logits" else conf).requires_grad_(True)
    mask = torch.tensor([[True, False, True], [True, True, True]])
    assert torch.autograd.gradgradcheck(
        lambda p, t, c: fn(p, t, mask=mask, variance=vmap, prior=prior, reduction=reduction,
                           **{source: c}),
        (pred, target, conf),
    )


def test_gradient_penalty_reaches_upstream_parameters():
    """The second-order graph joins the inputs' own graph: a penalty on d loss / d pred trains
    the parameters that produced pred and the logits."""
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(3, 4, generator=gen, dtype=torch.float64)
    target = torch.randn(3, 4, generator=gen, dtype=torch.float64)
    target[0, 0] = float("nan")
    weight = torch.randn(4, 4, generator=gen, dtype=torch.float64).requires_grad_(True)
    head = torch.randn(4, 4, generator=gen, dtype=torch.float64).requires_grad_(True)

    def penalty(loss_fn):
        pred, logits = x @ weight, x @ head
        (g,) = torch.autograd.grad(loss_fn(pred, logits), pred, create_graph=True)
        return torch.autograd.grad(g.square().sum(), (weight, head))

    got = penalty(lambda p, lg: FF.focused_l2_loss(p, target, logits=lg))
    want = penalty(lambda p, lg: reference_loss(
        p, target, logits=lg, variance=LinearVariance(), prior=PowerPrior(), squared=True))
    for g, w in zip(got, want, strict=True):
        assert g.abs().sum() > 0
        torch.testing.assert_close(g, w)


@pytest.mark.parametrize("reduction", REDUCTIONS)
def test_masked_l1_second_derivative_is_zero(reduction):
    pred, target, _, _, mask = _inputs()
    loss = FF.masked_l1_loss(pred, target, mask=mask, reduction=reduction)
    (g,) = _grad(loss, pred, _grad_out(reduction, loss))
    assert g.requires_grad
    valid = mask & torch.isfinite(target)
    count = 1.0 if reduction != "mean" else valid.sum()
    scale = _grad_out(reduction, loss) / count
    sign = torch.sign(pred - target.nan_to_num(0.0, 0.0, 0.0))
    torch.testing.assert_close(g, sign * valid * scale)
    (h,) = torch.autograd.grad(g.square().sum(), pred)
    torch.testing.assert_close(h, torch.zeros_like(h))
    assert torch.autograd.gradgradcheck(
        lambda p: FF.masked_l1_loss(p, target, mask=mask, reduction=reduction), (pred,)
    )


def test_empty_mask_gives_zero_second_order_gradients():
    pred, target, logits, _, mask = _inputs()
    loss = FF.focused_l1_loss(pred, target, logits=logits, mask=torch.zeros_like(mask))
    g_pred, g_logits = _grad(loss, (pred, logits))
    h = torch.autograd.grad((g_pred.square().sum() + g_logits.square().sum()), (pred, logits))
    for t in (g_pred, g_logits, *h):
        torch.testing.assert_close(t, torch.zeros_like(t))


@pytest.mark.parametrize("reduction", REDUCTIONS)
@pytest.mark.parametrize("full", [False, True])
@pytest.mark.parametrize("source", ["logits", "confidence"])
@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("name", LOSSES)
def test_recomputed_loss_equals_fused_value(monkeypatch, name, config, source, full, reduction):
    """The loss recomputed for double backward is the fused forward's value, constant (``full``)
    and logit penalty included, so the two can never drift apart unseen."""
    fn, _ = LOSSES[name]
    vmap, prior = CONFIGS[config]
    pred, target, logits, confidence, mask = _inputs()
    recomputed = []
    original = FF._differentiable_loss

    def recording(*args):
        recomputed.append(original(*args))
        return recomputed[-1]

    monkeypatch.setattr(FF, "_differentiable_loss", recording)
    kwargs = dict(mask=mask, variance=vmap, prior=prior, reduction=reduction, full=full,
                  logit_penalty=0.3)
    kwargs[source] = logits if source == "logits" else confidence
    loss = fn(pred, target, **kwargs)
    (g,) = _grad(loss.sum(), pred)
    assert len(recomputed) == 1 and g.requires_grad
    torch.testing.assert_close(recomputed[0], loss)


def test_backward_without_create_graph_does_not_recompute(monkeypatch):
    def refuse(*args):
        raise AssertionError("recomputed without create_graph")

    monkeypatch.setattr(FF, "_differentiable_loss", refuse)
    pred, target, logits, _, mask = _inputs()
    FF.focused_l1_loss(pred, target, logits=logits, mask=mask).backward()
    assert pred.grad is not None and logits.grad is not None


def test_saved_inputs_are_the_callers_tensors():
    """What double backward needs costs no new full-size tensor: the inputs are saved as given
    (bfloat16 here, before the cast to float32), next to the two fused gradient maps."""
    pred, target, logits, _, mask = _inputs()
    pred, logits = (t.detach().bfloat16().requires_grad_(True) for t in (pred, logits))
    target = target.bfloat16()
    saved = []

    def pack(tensor):
        saved.append(tensor)
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        loss = FF.focused_l1_loss(pred, target, logits=logits, mask=mask)
    inputs = {t.data_ptr() for t in (pred, target, logits, mask)}
    new = [t for t in saved if t.data_ptr() not in inputs]
    assert len(saved) == len(new) + 4
    assert sorted(t.numel() for t in new) == [1, pred.numel(), pred.numel()]  # 1 / count, 2 maps
    (g,) = _grad(loss, pred)
    assert g.dtype == torch.bfloat16 and g.requires_grad


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("name", LOSSES)
def test_first_order_gradient_with_graph_is_accurate_at_saturated_logits(name, config):
    """In float32, the gradient that a create_graph backward returns equals the fused one where
    the sigmoid saturates. Autograd of torch.sigmoid takes dc/dl = c (1 - c) from the rounded c,
    which is 0 once c rounds to 1 (logits above 16.6): the data term and log b then dropped out,
    and at l = 17 the gradient came out with the wrong sign. Below -88 the other sign's exp
    overflows, which must not reach the gradient (inf times a zero is NaN)."""
    fn, _ = LOSSES[name]
    vmap, prior = CONFIGS[config]
    logits = torch.tensor([-1000.0, -100.0, -30.0, -10.0, 0.0, 10.0, 12.0, 17.0, 30.0],
                          requires_grad=True)
    pred = torch.zeros(9)
    target = torch.full((9,), 1000.0)
    kwargs = dict(logits=logits, variance=vmap, prior=prior, logit_penalty=0.0, reduction="sum")
    (with_graph,) = torch.autograd.grad(fn(pred, target, **kwargs), logits, create_graph=True)
    (fused,) = torch.autograd.grad(fn(pred, target, **kwargs), logits)
    assert with_graph.requires_grad
    torch.testing.assert_close(with_graph, fused, rtol=1e-5, atol=0.0)


def _loss_and_derivatives(fn, pred, logits, second_order):
    """The per-element loss, its gradients, and (second_order) those of each gradient's sum."""
    loss = fn(pred, logits)
    g_pred, g_logits = torch.autograd.grad(loss.sum(), (pred, logits), create_graph=second_order)
    out = [loss, g_pred, g_logits]
    if second_order:
        for g in (g_pred, g_logits):
            out += torch.autograd.grad(g.sum(), (pred, logits), retain_graph=True,
                                       allow_unused=True, materialize_grads=True)
    return out


@pytest.mark.parametrize("above_k", [1e-4, 1e-6])
@pytest.mark.parametrize(("prior", "create_graph"), [
    (BetaPrior(2.0, 1.0), False),  # the generic kernel
    (BetaPrior(2.0, 1.0), True),
    (PowerPrior(1.0), True),  # the closed form's configuration, recomputed for double backward
], ids=repr)
@pytest.mark.parametrize("name", LOSSES)
def test_every_path_keeps_its_accuracy_when_b_min_is_far_below_b_max(
        name, prior, create_graph, above_k):
    """b = (a - k) + k (1 - c) from the exact 1 - c = sigmoid(-l), as in the closed-form kernel.
    From 1 - sigmoid(l) instead, the rounding of c near 1 (logit 17 in float32) was 4e-3 relative
    at a = k + 1e-4, and up to 94 % at a = k + 1e-6, in the loss and every derivative."""
    fn, squared = LOSSES[name]
    k = 1.0 if squared else 4.0
    a = k + above_k
    target = torch.ones(6)

    def loss32(pred, logits):
        return fn(pred, target, logits=logits, variance=LinearVariance(k=k, a=a), prior=prior,
                  reduction="none", logit_penalty=0.0)

    def exact64(pred, logits):  # BetaPrior(2, 1) is PowerPrior(1): -log c
        b = (a - k) + k * torch.sigmoid(-logits)
        d = pred - target.double()
        data = d.square() / (2.0 * b.square()) if squared else d.abs() / b
        return data + torch.log(b) - F.logsigmoid(logits)

    logits = torch.tensor([10.0, 12.0, 14.0, 15.0, 16.0, 17.0], requires_grad=True)
    pred = torch.zeros(6, requires_grad=True)
    got = _loss_and_derivatives(loss32, pred, logits, create_graph)
    want = _loss_and_derivatives(
        exact64, pred.detach().double().requires_grad_(True),
        logits.detach().double().requires_grad_(True), create_graph)
    for g, w in zip(got, want, strict=True):  # want has the second order too
        torch.testing.assert_close(g.double(), w, rtol=1e-5, atol=0.0)


@pytest.mark.parametrize("reduction", REDUCTIONS)
@pytest.mark.parametrize("name", LOSSES)
def test_float_weights_stay_a_constant_in_double_backward(name, reduction):
    """The losses treat their mask as a constant: weights that require grad get none, from the
    recomputed graph of a create_graph backward either."""
    fn, _ = LOSSES[name]
    pred, target, logits, _, _ = _inputs()
    weights = torch.rand(pred.shape, dtype=torch.float64).requires_grad_(True)
    loss = fn(pred, target, logits=logits, mask=weights, reduction=reduction)
    grads = _grad(loss, (pred, logits), _grad_out(reduction, loss))
    sum(g.square().sum() for g in grads).backward()
    assert weights.grad is None
    assert logits.grad.abs().sum() > 0
