"""Fuzzing every public loss and metric: bad input is refused by name, or the result is finite.

Each case draws random shapes (empty and mismatched ones included), dtypes (float16/32/64, int64,
bool), NaN / inf, out-of-range values (confidence outside [0, 1], negative weights and errors)
and empty masks, and requires EITHER a ``ValueError`` / ``TypeError`` whose message names the
function or one of its arguments, OR a result whose every element is finite (for
``reduction="none"``: every valid element). Any other exception, a raw torch error included,
fails.

NaN / inf go into targets (which mark pixels invalid), confidences, masks and every metric input,
never into predictions or logits: a NaN prediction intentionally propagates to a NaN loss
(``focused_loss.functional``: "A NaN prediction is not hidden"), so that a diverging network is
visible rather than silently masked, and an infinite logit is a saturated sigmoid whose loss may
rightly be infinite.

The gaps this fuzzing found in ``functional.py`` (infinite weights, unchecked ``reduce_loss``
weights, a NaN behind a zero weight) are fixed and pinned by the small tests at the end.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import focused_loss.functional as FF
from focused_loss import FocusedL1, FocusedL2, MaskedL1, MultiScaleLoss, optimal_confidence
from focused_loss.metrics import (
    ConfidenceEvaluator,
    RegressionEvaluator,
    auc,
    auc_ratio,
    ause,
    optimal_auc,
    oracle_auc,
    oracle_roc_curve,
    regression_metrics,
    roc_curve,
    sparsification_curve,
)
from focused_loss.multiscale import downsample_target

NAN, INF = math.nan, math.inf
FLOATS = (torch.float32, torch.float64, torch.float16)
WRONG_DTYPES = (torch.int64, torch.bool)
# a hypothesis example is a tiny tensor: the whole file stays well under 30 s
FUZZ = settings(max_examples=60, deadline=None)

Draw = Callable[[st.SearchStrategy], object]


# ----------------------------------------------------------------------------------- strategies


def _bad(draw: Draw) -> bool:
    """True about one time in ten: whether to draw an argument (or one of its traits) bad.

    Most arguments of an example are then good, so that examples with every argument good, which
    reach the computation rather than a check, are common. (The bad value is a middle one, since
    hypothesis favours the bounds of a range.)
    """
    return draw(st.integers(0, 9)) == 4


def _pick(draw: Draw, good: Sequence[object], bad: Sequence[object] = ()) -> object:
    return draw(st.sampled_from(bad if bad and _bad(draw) else good))


def _shape(draw: Draw, max_dims: int = 4) -> tuple[int, ...]:
    """Up to ``max_dims`` dimensions of 1 to 3; now and then one of them 0 (an empty tensor)."""
    dims = draw(st.lists(st.integers(1, 3), max_size=max_dims))
    if dims and _bad(draw):
        dims[draw(st.integers(0, len(dims) - 1))] = 0
    return tuple(dims)


def _related(draw: Draw, base: tuple[int, ...], *, broadcast: bool) -> tuple[int, ...]:
    """``base`` (or, where ``broadcast``, a shape that broadcasts to it); now and then any shape,
    mostly a mismatch."""
    if _bad(draw):
        return _shape(draw)
    if broadcast and draw(st.booleans()):
        dims = [1 if draw(st.booleans()) else d for d in base]
        return tuple(dims[draw(st.integers(0, len(dims))):])
    return base


_PROFILES = {  # the values of a tensor, from u ~ U[0, 1)
    "unit": lambda u: u,  # valid confidences
    "outside": lambda u: 5 * u - 2,  # confidences outside [0, 1]
    "edges": lambda u: (u > 0.5).double(),  # exact 0 / 1, a saturated sigmoid
    "positive": lambda u: 10 * u,
    "signed": lambda u: 20 * u - 10,
    "zeros": torch.zeros_like,
    "huge": lambda u: u,  # scaled to the dtype below
}


def _tensor(
    draw: Draw,
    shape: Sequence[int],
    good: Sequence[str],
    bad: Sequence[str] = (),
    *,
    wrong_dtype: bool = True,
) -> torch.Tensor:
    """A float tensor of ``shape`` whose values are of a ``good`` kind, now and then of a ``bad``
    one; now and then, unless not ``wrong_dtype``, of an integer or bool dtype instead.

    A kind is a profile of :data:`_PROFILES`, optionally with ``:special``, a value that replaces
    about 40 % of the elements: ``nan``, ``inf``, ``-inf``, or ``mix`` (of the three).
    """
    dtype = draw(st.sampled_from(WRONG_DTYPES if wrong_dtype and _bad(draw) else FLOATS))
    profile, _, special = str(_pick(draw, good, bad)).partition(":")
    gen = torch.Generator().manual_seed(draw(st.integers(0, 2**32 - 1)))
    x = _PROFILES[profile](torch.rand(tuple(shape), generator=gen, dtype=torch.float64))
    if profile == "huge":  # up to a thousandth of the largest float: sums of a few stay finite
        x = x * (1e-3 * torch.finfo(dtype).max if dtype.is_floating_point else 1e3)
    if dtype == torch.bool:
        return x > 0.5
    if not dtype.is_floating_point:
        return x.round().to(dtype)
    if special:
        spots = torch.rand(tuple(shape), generator=gen) < 0.4
        pool = torch.tensor([NAN, INF, -INF] if special == "mix" else [float(special)],
                            dtype=torch.float64)
        x = torch.where(spots, pool[torch.randint(0, pool.numel(), tuple(shape), generator=gen)],
                        x)
    return x.to(dtype)


_WEIGHTS = ("positive", "edges", "zeros")
_BAD_WEIGHTS = ("signed", "positive:nan", "positive:-inf", "positive:inf")


def _mask(
    draw: Draw,
    shape: Sequence[int],
    *,
    weights: bool = True,
    bad_weights: Sequence[str] = _BAD_WEIGHTS,
) -> torch.Tensor | None:
    """None, a bool mask (random, full or empty) or, where ``weights``, float weights; now and
    then negative or non-finite weights, or a tensor of a wrong dtype: integer, or float where
    not ``weights`` (the metrics take bool masks only)."""
    if _bad(draw):
        wrong = _tensor(draw, shape, ("signed",), wrong_dtype=False)
        return wrong if not weights and draw(st.booleans()) else wrong.round().long()
    kind = draw(st.sampled_from(("none", "bool", "float") if weights else ("none", "bool")))
    if kind == "none":
        return None
    if kind == "bool":
        gen = torch.Generator().manual_seed(draw(st.integers(0, 2**32 - 1)))
        density = draw(st.sampled_from((0.5, 1.0, 0.0)))  # 0: an empty mask
        return torch.rand(tuple(shape), generator=gen) < density
    return _tensor(draw, shape, _WEIGHTS, bad_weights, wrong_dtype=False)


def _real(draw: Draw) -> object:
    """A threshold: mostly a good number; now and then a bad one, or no number at all."""
    return _pick(draw, (1.0, 0.0, 3, 2.5), (-1.0, NAN, INF, "1", None))


def _grid(draw: Draw, *, fractions: bool = False) -> object:
    """A density grid in (0, 1] or a fraction grid in [0, 1): the default or a good one; now and
    then a bad one."""
    good = (None, [0.25], torch.tensor([0.1, 0.9]), [0.0, 0.5] if fractions else [0.5, 1.0])
    bad = ([0.5, 0.2], [0.5, 1.5], [NAN], [], "x", [[0.5]], [0.5, 1.0] if fractions else [0.0])
    return _pick(draw, good, bad)


# ---------------------------------------------------------------------------------- the property


def _finite(value: object) -> bool:
    if isinstance(value, torch.Tensor):
        return bool(torch.isfinite(value).all())
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(_finite(v) for v in value)
    if isinstance(value, (int, float)):
        return math.isfinite(value)
    raise AssertionError(f"unexpected result type {type(value).__name__}")


def _check(
    call: Callable[[], object],
    names: Sequence[str],
    select: Callable[[object], object] | None = None,
    *,
    unit: bool = False,
) -> None:
    """``call`` refuses with a ValueError / TypeError naming one of ``names`` (the function and
    its arguments), or returns a finite result (``select`` picks the elements that must be; with
    ``unit`` they must also lie in [0, 1], as rates and confidences do)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # evaluators skipping empty images
            result = call()
    except (ValueError, TypeError) as exc:
        message = str(exc)
        assert any(name in message for name in names), (
            f"{type(exc).__name__} names none of {list(names)}: {message}"
        )
        return
    checked = result if select is None else select(result)
    assert _finite(checked), f"non-finite result: {checked}"
    if unit:
        assert isinstance(checked, torch.Tensor) and bool(((checked >= 0) & (checked <= 1)).all())


def _valid(target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Where a loss counts an element: a finite target and a true / positive mask."""
    valid = torch.isfinite(target)
    if mask is not None:
        valid = valid & (mask if mask.dtype == torch.bool else mask > 0)
    return valid


# ------------------------------------------------------------------------------------ the losses

LOSS_ARGS = ("pred", "target", "confidence", "logits", "mask", "reduction", "logit_penalty",
             "prior", "variance")
LOSSES = {
    "focused_l1": (FF.focused_l1_loss, FocusedL1),
    "focused_l2": (FF.focused_l2_loss, FocusedL2),
    "masked_l1": (FF.masked_l1_loss, MaskedL1),
}
CONFIGS = (  # (variance, prior): the hand-fused closed form and the generic path
    (None, None), ("linear", "uniform"), ("exponential", "beta"), ("linear", "beta"),
)
# NaN / inf in the target are good: they mark invalid elements
TARGETS = ("signed", "positive", "signed:nan", "positive:inf", "signed:mix")


def _reduction(draw: Draw) -> object:
    return _pick(draw, ("mean", "sum", "none"), ("avg", None))


@pytest.mark.parametrize("kind", LOSSES)
@pytest.mark.parametrize("module", [False, True], ids=["functional", "module"])
@FUZZ
@given(data=st.data())
def test_losses(kind, module, data):
    draw = data.draw
    base = _shape(draw)
    pred = _tensor(draw, base, ("signed", "zeros"))  # no NaN / inf: see the module docstring
    target = _tensor(draw, _related(draw, base, broadcast=False), TARGETS)
    mask = _mask(draw, _related(draw, base, broadcast=True),
                 bad_weights=("signed", "positive:nan", "positive:-inf", "positive:inf"))
    reduction = _reduction(draw)
    source: dict[str, torch.Tensor] = {}
    options: dict[str, object] = {}
    if kind != "masked_l1":
        shape = _related(draw, base, broadcast=True)
        if draw(st.booleans()):
            source["confidence"] = _tensor(draw, shape, ("unit", "edges"),
                                           ("outside", "unit:nan", "unit:inf"))
        else:
            source["logits"] = _tensor(draw, shape, ("signed", "zeros"))
        variance, prior = draw(st.sampled_from(CONFIGS))
        options = {"variance": variance, "prior": prior, "full": draw(st.booleans()),
                   "logit_penalty": _pick(draw, (0.01, 0.0), (-1.0, NAN))}
    function, cls = LOSSES[kind]

    def call():
        if module:
            built = cls(reduction=reduction, **{k: v for k, v in options.items() if v is not None})
            return built(pred, target, mask=mask, **source)
        return function(pred, target, mask=mask, reduction=reduction, **source, **options)

    def select(result):
        return result[_valid(target, mask).expand(result.shape)] if reduction == "none" else result

    _check(call, (function.__name__, cls.__name__, *LOSS_ARGS), select)


@FUZZ
@given(data=st.data())
def test_reduce_loss(data):
    draw = data.draw
    base = _shape(draw)
    # A finite loss: a NaN at a weighted element is the caller's NaN, and shows.
    loss = _tensor(draw, base, ("positive", "signed", "zeros"))
    weight = _mask(draw, _related(draw, base, broadcast=True),
                   bad_weights=("signed", "positive:nan", "positive:inf"))
    reduction, weighted = _reduction(draw), draw(st.booleans())
    _check(lambda: FF.reduce_loss(loss, weight, reduction, weighted=weighted),
           ("reduce_loss", "loss", "weight", "reduction"))


def _image_batch(draw: Draw) -> tuple[int, ...]:
    """A target's shape: mostly (B, C, H, W) with H, W in 1..6, now and then any shape."""
    if _bad(draw):
        return _shape(draw)
    return (draw(st.integers(1, 2)), draw(st.integers(1, 2)), draw(st.integers(1, 6)),
            draw(st.integers(1, 6)))


@FUZZ
@given(data=st.data())
def test_multiscale_loss(data):
    draw = data.draw
    shape = _image_batch(draw)
    target = _tensor(draw, shape, TARGETS)
    mask = _mask(draw, _related(draw, shape, broadcast=True))
    scales = draw(st.integers(1, 3))
    pred_shapes = [
        _shape(draw) if _bad(draw)
        else (*shape[:2], draw(st.integers(1, 6)), draw(st.integers(1, 6)))
        for _ in range(scales)
    ]
    preds = [_tensor(draw, s, ("signed",)) for s in pred_shapes]
    focused = draw(st.booleans())
    loss = MultiScaleLoss(FocusedL1() if focused else MaskedL1(), [1.0] * scales,
                          divide_by_scale=draw(st.booleans()))
    extra: dict[str, object] = {}
    if focused:
        logits = [_tensor(draw, s, ("signed",), wrong_dtype=False) for s in pred_shapes]
        extra["logits"] = logits[:-1] if _bad(draw) else logits  # one scale short
    names = ("MultiScaleLoss", "preds", "target", "confidences", "logits", "mask",
             "focused_l1_loss", "masked_l1_loss")
    _check(lambda: loss(preds, target, mask=mask, **extra), names)


@FUZZ
@given(data=st.data())
def test_downsample_target(data):
    draw = data.draw
    shape = _image_batch(draw)
    target = _tensor(draw, shape, TARGETS)
    mask = _mask(draw, _related(draw, shape, broadcast=True))
    size = _pick(draw, ((1, 1), (2, 3), (3, 2), (1, 5), (4, 4), (8, 8), torch.Size([2, 2])),
                 ((0, 0), (-1, 2), (2,), (1, 2, 3), (2.0, 2), "ab", None))
    divide = draw(st.booleans())
    _check(lambda: downsample_target(target, mask, size, divide_by_scale=divide),
           ("downsample_target", "target", "mask", "size"))


@FUZZ
@given(data=st.data())
def test_optimal_confidence(data):
    draw = data.draw
    error = _tensor(draw, _shape(draw, max_dims=2),
                    ("positive", "zeros", "signed", "huge", "positive:inf", "positive:-inf"),
                    ("positive:nan",))
    variance, prior = draw(st.sampled_from((("linear", "power"), ("exponential", "beta"))))
    penalty = _pick(draw, (0.01, 0.0), (-1.0, NAN))
    _check(lambda: optimal_confidence(error, variance=variance, prior=prior,
                                      logit_penalty=penalty),
           ("optimal_confidence", "error", "logit_penalty"), unit=True)


# ----------------------------------------------------------------------------------- the metrics

CURVE_ARGS = ("confidence", "error", "mask", "threshold", "densities", "fractions", "ties")
# any real confidence ranks (inf included); NaN at a valid pixel is refused
CONFIDENCES = ("unit", "edges", "outside", "signed", "huge", "unit:inf", "unit:-inf")
# NaN / inf errors are good (invalid pixels); a negative error is refused
ERRORS = ("positive", "zeros", "huge", "positive:nan", "positive:inf", "positive:mix")


def _metric_inputs(draw: Draw, confidences: Sequence[str] = CONFIDENCES):
    base = _shape(draw)
    confidence = _tensor(draw, base, confidences, ("unit:nan",))
    error = _tensor(draw, _related(draw, base, broadcast=False), ERRORS, ("signed",))
    mask = _mask(draw, _related(draw, base, broadcast=False), weights=False)
    return confidence, error, mask


@pytest.mark.parametrize("name", ["roc_curve", "sparsification_curve", "ause",
                                  "oracle_roc_curve"])
@FUZZ
@given(data=st.data())
def test_curves(name, data):
    draw = data.draw
    confidence, error, mask = _metric_inputs(draw)
    grid = _grid(draw, fractions=name in ("sparsification_curve", "ause"))
    threshold, normalize = _real(draw), draw(st.booleans())
    ties = _pick(draw, ("average", "include", "sort"), ("random",))
    calls = {
        "roc_curve": lambda: roc_curve(confidence, error, threshold=threshold,
                                       densities=grid, mask=mask, ties=ties),
        "sparsification_curve": lambda: sparsification_curve(confidence, error, fractions=grid,
                                                             mask=mask, ties=ties),
        "ause": lambda: ause(confidence, error, fractions=grid, mask=mask, normalize=normalize),
        "oracle_roc_curve": lambda: oracle_roc_curve(error, threshold=threshold,
                                                     densities=grid, mask=mask),
    }
    _check(calls[name], (name, *CURVE_ARGS), unit=name in ("roc_curve", "oracle_roc_curve"))


@FUZZ
@given(data=st.data())
def test_auc(data):
    draw = data.draw
    densities = _pick(draw, (None, [0.5, 1.0], [0.1, 0.2, 0.3]), ([1.0, 0.5],))
    points = 20 if densities is None else len(densities)
    if _bad(draw):
        points = draw(st.integers(1, 4))  # mostly a mismatch
    curve = _tensor(draw, (*_shape(draw, max_dims=2), points), ("unit", "positive", "huge"),
                    ("unit:nan", "unit:inf"))
    convention = _pick(draw, ("densities", "from_zero"), ("hu",))
    _check(lambda: auc(curve, densities, convention=convention),
           ("auc", "curve", "densities", "convention"))


def _error_rate(draw: Draw) -> object:
    """A float or a tensor; now and then outside [0, 1], NaN, or no number."""
    if draw(st.booleans()):
        return _pick(draw, (0.0, 0.25, 0.5, 1.0, 1), (-0.1, 1.5, NAN, INF, "0.5", None))
    return _tensor(draw, _shape(draw, max_dims=2), ("unit", "edges"), ("outside", "unit:nan"))


@FUZZ
@given(data=st.data())
def test_optimal_and_oracle_auc(data):
    draw = data.draw
    rate = _error_rate(draw)
    _check(lambda: optimal_auc(rate), ("optimal_auc", "error_rate"))
    grid, convention = _grid(draw), _pick(draw, ("densities", "from_zero"), ("hu",))
    _check(lambda: oracle_auc(rate, grid, convention=convention),
           ("oracle_auc", "error_rate", "densities", "convention"))


@FUZZ
@given(data=st.data())
def test_auc_ratio(data):
    draw = data.draw
    optimal, achieved = _error_rate(draw), _error_rate(draw)
    _check(lambda: auc_ratio(optimal, achieved), ("auc_ratio", "optimal", "achieved"))


REGRESSION_ARGS = ("pred", "target", "mask", "thresholds")


def _regression_inputs(draw: Draw):
    base = _shape(draw)
    # huge values are non-negative: the difference of two of opposite sign may overflow
    pred = _tensor(draw, base, ("signed", "zeros", "huge"), ("signed:nan", "signed:inf"))
    target = _tensor(draw, _related(draw, base, broadcast=False), (*TARGETS, "huge"))
    mask = _mask(draw, _related(draw, base, broadcast=False), weights=False)
    thresholds = _pick(draw, ((1.0, 3.0, 5.0), (0.5,), [2], torch.tensor([1.0, 2.0])),
                       ((), (-1.0,), (NAN,), "13", 3.0))
    return pred, target, mask, thresholds


@FUZZ
@given(data=st.data())
def test_regression_metrics(data):
    pred, target, mask, thresholds = _regression_inputs(data.draw)
    _check(lambda: regression_metrics(pred, target, mask, thresholds),
           ("regression_metrics", *REGRESSION_ARGS))


def _compute(evaluator):
    """``compute()``, or the documented RuntimeError when no image had a valid pixel: that is a
    state of the evaluator (every image skipped with a warning), not a bad argument."""
    if evaluator.state_dict()["num_images"] == 0:
        with pytest.raises(RuntimeError, match="no image"):
            evaluator.compute()
        return ()
    return evaluator.compute()


@FUZZ
@given(data=st.data())
def test_confidence_evaluator(data):
    draw = data.draw
    # [0, 1], which the histogram needs; anything else is refused
    confidence, error, mask = _metric_inputs(draw, ("unit", "edges", "unit:inf", "outside"))
    threshold = _pick(draw, (1.0, 0.0), (-1.0, NAN))
    num_bins = _pick(draw, (65536, 16), (0, 2.5))

    def call():
        evaluator = ConfidenceEvaluator(threshold, num_bins=num_bins)
        evaluator.update(confidence, error, mask)
        return _compute(evaluator)

    _check(call, ("ConfidenceEvaluator", "threshold", "num_bins", "confidence", "error", "mask"))


@FUZZ
@given(data=st.data())
def test_regression_evaluator(data):
    pred, target, mask, thresholds = _regression_inputs(data.draw)

    def call():
        evaluator = RegressionEvaluator(thresholds)
        evaluator.update(pred, target, mask)
        return _compute(evaluator)

    _check(call, ("RegressionEvaluator", *REGRESSION_ARGS))


def test_a_nan_prediction_is_visible():
    # Why the strategies feed no NaN predictions: it is meant to show in the loss, not be masked.
    pred, target = torch.tensor([NAN, 0.0]), torch.tensor([1.0, 1.0])
    assert FF.masked_l1_loss(pred, target).isnan()
    assert FF.focused_l1_loss(pred, target, logits=torch.zeros(2)).isnan()


# ------------------------------------------- gaps the fuzzing found in functional.py, now fixed


def test_infinite_mask_weight_is_refused():  # inf / inf would make the mean NaN
    with pytest.raises(ValueError, match="mask"):
        FF.masked_l1_loss(torch.zeros(3), torch.ones(3), mask=torch.tensor([INF, 1.0, 1.0]))


def test_reduce_loss_drops_a_nan_behind_a_zero_weight():  # 0 * NaN would poison the mean
    loss = torch.tensor([1.0, NAN])  # e.g. |pred - target| with an unknown (NaN) target
    assert FF.reduce_loss(loss, torch.tensor([True, False])).item() == 1.0


@pytest.mark.parametrize("bad", [-1.0, NAN, INF])
def test_reduce_loss_refuses_bad_weights(bad):
    with pytest.raises(ValueError, match="weight"):
        FF.reduce_loss(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([bad, 0.0, 1.0]))
