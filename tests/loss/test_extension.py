"""Subclasses of the built-in priors and maps, and probabilities at the clamp: the fused
gradients are those of the formula of record (autograd of the plain composition, which double
backward differentiates)."""

from __future__ import annotations

import pytest
import torch

import focused_loss.functional as FF
from focused_loss import (
    BetaPrior,
    ExponentialVariance,
    LinearVariance,
    PowerPrior,
    Prior,
    UniformPrior,
    VarianceMap,
    optimal_confidence,
)


class _DoubledPower(PowerPrior):
    """Changes only the value: twice the power prior's -log p."""

    def neg_log_prob(self, confidence, *, logits=None):
        return 2.0 * super().neg_log_prob(confidence, logits=logits)


class _TiltedUniform(UniformPrior):
    def neg_log_prob(self, confidence, *, logits=None):
        return 0.5 * (confidence if logits is None else torch.sigmoid(logits))


class _SquaredBeta(BetaPrior):
    def neg_log_prob(self, confidence, *, logits=None):
        return super().neg_log_prob(confidence, logits=logits).square()


class _QuadraticLinear(LinearVariance):
    """b = a - k c^2: changes only the map."""

    def __call__(self, confidence):
        return self.a - self.k * confidence.square()


class _ShiftedExponential(ExponentialVariance):
    def log_b(self, confidence):
        return super().log_b(confidence) + 0.25 * confidence.square()


class _LinearExponential(ExponentialVariance):
    """Changes the map through __call__, as a VarianceMap is written: b_max - (b_max - b_min) c."""

    def __call__(self, confidence):
        return self.b_max - (self.b_max - self.b_min) * confidence


class _DoubledExponential(ExponentialVariance):
    def __call__(self, confidence):
        return 2.0 * super().__call__(confidence)


def _gradients(loss_fn, pred, target, confidence_input, from_logits, create_graph, **kwargs):
    key = "logits" if from_logits else "confidence"
    loss = loss_fn(pred, target, **{key: confidence_input}, reduction="sum", **kwargs)
    return torch.autograd.grad(loss, (pred, confidence_input), create_graph=create_graph)


CASES = [
    {"prior": _DoubledPower(1.5)},
    {"prior": _TiltedUniform()},
    {"prior": _SquaredBeta(2.0, 3.0)},
    {"variance": _QuadraticLinear(k=2.0, a=3.0)},
    {"variance": _ShiftedExponential(b_min=1.0, b_max=4.0)},
    {"variance": _LinearExponential(b_min=1.0, b_max=4.0)},
    {"variance": _DoubledExponential(b_min=1.0, b_max=4.0)},
]


@pytest.mark.parametrize("parts", CASES,
                         ids=lambda parts: type(next(iter(parts.values()))).__name__)
@pytest.mark.parametrize("from_logits", [True, False])
@pytest.mark.parametrize("loss_fn", [FF.focused_l1_loss, FF.focused_l2_loss])
def test_a_subclass_that_changes_the_value_gets_its_own_gradients(parts, from_logits, loss_fn):
    generator = torch.Generator().manual_seed(0)
    pred = torch.randn(3, 7, dtype=torch.float64, generator=generator, requires_grad=True)
    target = torch.randn(3, 7, dtype=torch.float64, generator=generator)
    logits = torch.randn(3, 7, dtype=torch.float64, generator=generator)
    confidence_input = (logits if from_logits else torch.sigmoid(logits)).requires_grad_(True)
    fused = _gradients(loss_fn, pred, target, confidence_input, from_logits, False, **parts)
    of_record = _gradients(loss_fn, pred, target, confidence_input, from_logits, True, **parts)
    for a, b in zip(fused, of_record, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("from_logits", [True, False])
def test_an_exponential_maps_subclass_that_changes_call_gets_its_own_value(from_logits):
    # The fused loss took log b, and 1 / b from it, from the parent's closed form: the value
    # and the first-order gradient were the exponential map's.
    logits = torch.tensor([-3.0, 0.0, 2.0], dtype=torch.float64)
    confidence_input = logits if from_logits else torch.sigmoid(logits)
    b = 4.0 - 3.0 * torch.sigmoid(logits)
    for variance, expected in ((_LinearExponential(b_min=1.0, b_max=4.0), b),
                               (_DoubledExponential(b_min=1.0, b_max=4.0),
                                2.0 * 4.0 * 0.25 ** torch.sigmoid(logits))):
        key = "logits" if from_logits else "confidence"
        loss = FF.focused_l1_loss(torch.zeros(3, dtype=torch.float64),
                                  torch.full((3,), 2.0, dtype=torch.float64),
                                  **{key: confidence_input}, variance=variance, prior="uniform",
                                  reduction="none", logit_penalty=0.0)
        torch.testing.assert_close(loss, 2.0 / expected + expected.log())


@pytest.mark.parametrize("penalty", [0.0, FF.DEFAULT_LOGIT_PENALTY])
def test_probabilities_outside_the_clamp_get_the_gradient_of_the_clamped_formula(penalty):
    eps = torch.finfo(torch.float32).eps
    confidence = torch.tensor([0.0, 1e-9, eps, 0.5, 1.0 - eps, 1.0], requires_grad=True)
    pred, target = torch.zeros(6, requires_grad=True), torch.full((6,), 2.0)
    fused = _gradients(FF.focused_l1_loss, pred, target, confidence, False, False,
                       logit_penalty=penalty)
    of_record = _gradients(FF.focused_l1_loss, pred, target, confidence, False, True,
                           logit_penalty=penalty)
    torch.testing.assert_close(fused[1], of_record[1])
    # outside [eps, 1 - eps] only the map's term remains: -k (1 - e / b) / b with b = 5 - 4 c
    b = 5.0 - 4.0 * confidence.detach()[[0, 1, 5]]
    torch.testing.assert_close(fused[1][[0, 1, 5]], -4.0 * (1.0 - 2.0 / b) / b)


def test_a_logit_past_the_exp_cap_keeps_the_scale_at_or_above_its_minimum():
    # above about 87.3 (float32) 1 - c would be subnormal and c = e (1 - c) could exceed 1
    logits = torch.linspace(80.0, 100.0, 2001)
    pred = torch.ones(2001, requires_grad=True)
    FF.focused_l1_loss(pred, torch.zeros(2001), logits=logits, reduction="sum",
                       prior="uniform", logit_penalty=0.0).backward()
    # 1 / b with b at most a rounding above b_min = 1, never below it
    assert float(pred.grad.max()) <= 1.0
    torch.testing.assert_close(pred.grad, torch.ones(2001), rtol=3e-7, atol=0)


class _OwnTerms(VarianceMap):
    """b = 2 - c with its own loss_terms, which ignores ``complement``."""

    b_min, b_max = 1.0, 2.0

    def __call__(self, confidence):
        return 2.0 - confidence

    def loss_terms(self, confidence, *, complement=None):
        b = self(confidence)
        return b.log(), b.reciprocal(), -b.reciprocal()


@pytest.mark.parametrize("from_logits", [True, False])
def test_a_map_with_its_own_loss_terms_matches_the_formula_of_record(from_logits):
    # From logits the losses pass the exact 1 - c, which this map's loss_terms ignores.
    logits = torch.tensor([-3.0, 0.0, 2.0, 20.0])
    terms = _OwnTerms().loss_terms(torch.sigmoid(logits), complement=torch.sigmoid(-logits))
    torch.testing.assert_close(terms[1], 1.0 / (2.0 - torch.sigmoid(logits)))
    pred = torch.zeros(4, dtype=torch.float64, requires_grad=True)
    confidence_input = (logits.double() if from_logits else torch.sigmoid(logits.double()))
    confidence_input.requires_grad_(True)
    fused = _gradients(FF.focused_l1_loss, pred, torch.ones(4, dtype=torch.float64),
                       confidence_input, from_logits, False, variance=_OwnTerms())
    of_record = _gradients(FF.focused_l1_loss, pred, torch.ones(4, dtype=torch.float64),
                           confidence_input, from_logits, True, variance=_OwnTerms())
    for a, b in zip(fused, of_record, strict=True):
        torch.testing.assert_close(a, b)


class _FlatPrior(Prior):
    """A user's uniform prior: a value with no graph to the confidence."""

    log_normalizer = 0.0

    def neg_log_prob(self, confidence, *, logits=None):
        return torch.zeros_like(confidence)


class _ConstantMap(VarianceMap):
    b_min = b_max = 2.0

    def __call__(self, confidence):
        return torch.full_like(confidence, 2.0)


@pytest.mark.parametrize("from_logits", [True, False])
@pytest.mark.parametrize("loss_fn", [FF.focused_l1_loss, FF.focused_l2_loss])
def test_a_prior_or_map_that_ignores_the_confidence_has_a_zero_derivative(from_logits, loss_fn):
    # The generic derivative raised autograd's "element 0 of tensors does not require grad".
    logits = torch.tensor([-3.0, 0.0, 2.0, 20.0], dtype=torch.float64)
    confidence_input = (logits if from_logits else torch.sigmoid(logits)).requires_grad_(True)
    pred = torch.zeros(4, dtype=torch.float64, requires_grad=True)
    target = torch.tensor([0.5, 1.0, 2.0, 8.0], dtype=torch.float64)
    for parts in ({"prior": _FlatPrior()}, {"variance": _ConstantMap(), "prior": _FlatPrior()}):
        fused = _gradients(loss_fn, pred, target, confidence_input, from_logits, False,
                           **parts)
        of_record = _gradients(loss_fn, pred, target, confidence_input, from_logits, True,
                               **parts)
        for a, b in zip(fused, of_record, strict=True):
            torch.testing.assert_close(a, b)
    # Only the ridge depends on the confidence: its optimum is c = 1/2 for every error.
    torch.testing.assert_close(
        optimal_confidence(target, variance=_ConstantMap(), prior=_FlatPrior()),
        torch.full((4,), 0.5, dtype=torch.float64))


@pytest.mark.parametrize("variance", [LinearVariance(k=4.0, a=5.0), ExponentialVariance()],
                         ids=repr)
def test_a_built_in_maps_closed_form_grad_log_b_is_the_derivative_of_log_b(variance):
    # Public methods: the fused kernels use loss_terms instead, so only a direct call sees them.
    confidence = torch.tensor([0.0, 0.1, 0.5, 0.9, 1.0], dtype=torch.float64, requires_grad=True)
    (expected,) = torch.autograd.grad(variance.log_b(confidence).sum(), confidence)
    torch.testing.assert_close(variance.grad_log_b(confidence.detach()), expected)


@pytest.mark.parametrize("prior", [PowerPrior(gamma=2.0), UniformPrior(), BetaPrior(2.5, 1.5)],
                         ids=repr)
@pytest.mark.parametrize("from_logits", [True, False])
def test_a_built_in_priors_closed_form_gradient_is_the_derivative_of_neg_log_prob(
    prior, from_logits
):
    logits = torch.tensor([-4.0, -0.5, 0.0, 1.5, 6.0], dtype=torch.float64)
    confidence = torch.sigmoid(logits)
    leaf = (logits if from_logits else confidence).clone().requires_grad_(True)
    value = (prior.neg_log_prob(torch.sigmoid(leaf), logits=leaf) if from_logits
             else prior.neg_log_prob(leaf))
    # + 0 * leaf: the uniform prior's value is a constant without a graph.
    (expected,) = torch.autograd.grad((value + 0.0 * leaf).sum(), leaf)
    found = (prior.grad_neg_log_prob(confidence, logits=logits) if from_logits
             else prior.grad_neg_log_prob(confidence))
    torch.testing.assert_close(found, expected)


@pytest.fixture
def registered():
    """Names the test registers, removed afterwards: the registries are global to the process."""
    added: list[tuple[object, str]] = []
    yield lambda module, name, factory: (module.register(name, factory),
                                         added.append((module, name)))
    for module, name in added:
        if name in module.available():
            module.unregister(name)


def test_a_registered_prior_and_map_are_found_by_name(registered):
    from focused_loss import FocusedL1, optimal_confidence, priors, variance

    registered(priors, "doubled", _DoubledPower)
    registered(variance, "narrow", lambda: LinearVariance(k=1.0, a=2.0))
    assert "doubled" in priors.available() and "narrow" in variance.available()
    by_name = FocusedL1(prior="doubled", variance="narrow")
    assert type(by_name.prior) is _DoubledPower and by_name.variance.a == 2.0
    pred, target, logits = torch.zeros(4), torch.tensor([0.1, 0.5, 1.0, 3.0]), torch.zeros(4)
    direct = FocusedL1(prior=_DoubledPower(), variance=LinearVariance(k=1.0, a=2.0))
    assert by_name(pred, target, logits=logits) == direct(pred, target, logits=logits)
    torch.testing.assert_close(
        optimal_confidence(target, variance="narrow", prior="doubled"),
        optimal_confidence(target, variance=LinearVariance(k=1.0, a=2.0), prior=_DoubledPower()))


@pytest.mark.parametrize("module_name, builtin", [("priors", "power"), ("variance", "linear")])
def test_a_registered_name_can_be_unregistered_and_registered_again(
    registered, module_name, builtin
):
    import focused_loss

    module = getattr(focused_loss, module_name)
    first, second = (PowerPrior(gamma=2.0), PowerPrior(gamma=3.0)) if module_name == "priors" \
        else (LinearVariance(k=1.0, a=2.0), LinearVariance(k=2.0, a=3.0))
    registered(module, "mine", lambda: first)
    module.unregister("mine")  # a notebook cell run again with other parameters
    assert "mine" not in module.available()
    registered(module, "mine", lambda: second)
    assert module.get("mine") is second
    with pytest.raises(ValueError, match=f"'{builtin}' is built in and cannot be unregistered"):
        module.unregister(builtin)
    assert builtin in module.available()
    with pytest.raises(ValueError, match="'other' is not registered; registered: .*mine"):
        module.unregister("other")


def test_registering_refuses_what_a_lookup_could_not_use(registered):
    from focused_loss import priors

    registered(priors, "doubled", _DoubledPower)
    with pytest.raises(ValueError, match="prior 'doubled' is already registered"):
        priors.register("doubled", PowerPrior)
    with pytest.raises(ValueError, match="prior 'power' is already registered"):
        priors.register("power", PowerPrior)
    with pytest.raises(TypeError, match="prior name must be a non-empty str"):
        priors.register("", PowerPrior)
    with pytest.raises(TypeError, match="prior 'p2': the factory must be callable"):
        priors.register("p2", PowerPrior())
    with pytest.raises(TypeError, match="prior name must be a str, got list"):
        priors.get(["power"])  # was a bare "unhashable type"
    # A factory that makes something else is caught at the lookup, not inside a kernel.
    registered(priors, "not-a-prior", lambda: LinearVariance())
    with pytest.raises(TypeError, match="prior registered as 'not-a-prior' made a "
                       "LinearVariance, not a Prior"):
        priors.get("not-a-prior")


class _OwnPriorTerms(Prior):
    """p(c) ~ exp(2 c), whose loss_terms gives its constant derivative in c as a float."""

    log_normalizer = 0.0

    def neg_log_prob(self, confidence, *, logits=None):
        return -2.0 * (confidence if logits is None else torch.sigmoid(logits))

    def loss_terms(self, confidence, *, logits=None, complement=None, need_grad=True):
        if logits is not None:
            return super().loss_terms(confidence, logits=logits, need_grad=need_grad)
        return self.neg_log_prob(confidence), (-2.0 if need_grad else None)


def test_a_prior_whose_loss_terms_give_a_float_gradient_matches_the_formula_of_record():
    # As a map's constant d log b / dc may be a float, so may a prior's gradient; at c = 1,
    # outside the clamp, it adds nothing.
    pred = torch.zeros(4, dtype=torch.float64, requires_grad=True)
    confidence = torch.tensor([0.1, 0.5, 0.9, 1.0], dtype=torch.float64, requires_grad=True)
    fused, of_record = (
        _gradients(FF.focused_l1_loss, pred, torch.ones(4, dtype=torch.float64), confidence,
                   False, create_graph, prior=_OwnPriorTerms())
        for create_graph in (False, True))
    for a, b in zip(fused, of_record, strict=True):
        torch.testing.assert_close(a, b)


class _FlatPriorTerms(Prior):
    """An improper flat prior, -log p~ = 0.7, whose loss_terms give the value as a float."""

    log_normalizer = 0.0

    def neg_log_prob(self, confidence, *, logits=None):
        return torch.full_like(confidence if logits is None else logits, 0.7)

    def loss_terms(self, confidence, *, logits=None, complement=None, need_grad=True):
        return 0.7, (0.0 if need_grad else None)


@pytest.mark.parametrize("from_logits", [True, False])
def test_a_prior_whose_loss_terms_give_a_float_value_adds_it(from_logits):
    # Known values, b = 5 - 4 c: |d| / b + log b + 0.7, and d/dc = -4 (1 - |d| / b) / b.
    c = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)
    d = torch.tensor([2.0, -1.0, 0.5], dtype=torch.float64)
    confidence_input = (torch.logit(c) if from_logits else c).requires_grad_(True)
    pred = d.clone().requires_grad_(True)
    key = "logits" if from_logits else "confidence"
    loss = FF.focused_l1_loss(pred, torch.zeros(3, dtype=torch.float64),
                              **{key: confidence_input}, prior=_FlatPriorTerms(),
                              reduction="none", logit_penalty=0.0)
    b = 5.0 - 4.0 * c
    torch.testing.assert_close(loss, d.abs() / b + b.log() + 0.7)
    g_pred, g_conf = torch.autograd.grad(loss.sum(), (pred, confidence_input))
    g_c = -4.0 * (1.0 - d.abs() / b) / b
    torch.testing.assert_close(g_pred, d.sign() / b)
    torch.testing.assert_close(g_conf, g_c * c * (1.0 - c) if from_logits else g_c)
