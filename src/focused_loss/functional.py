r"""Functional form of the focused losses and the shared reduction.

For a prediction :math:`f_i`, a target :math:`y_i` and a confidence :math:`c_i \in [0, 1]`, with a
variance map :math:`b(c)` (:mod:`focused_loss.variance`) and a confidence prior :math:`p(c)`
(:mod:`focused_loss.priors`), the per-element losses are

.. math::

    \ell^{L_1}_i = \frac{|y_i - f_i|}{b(c_i)} + \log b(c_i) - \log \tilde p(c_i), \qquad
    \ell^{L_2}_i = \frac{(y_i - f_i)^2}{2\, b(c_i)^2} + \log b(c_i) - \log \tilde p(c_i).

The focused losses add a ridge :math:`\tfrac{\lambda}{2} z_i^2` on the confidence logit
:math:`z_i = \operatorname{logit}(c_i)` (``logit_penalty``, :data:`DEFAULT_LOGIT_PENALTY` by
default; ``0`` gives the formulas above exactly). With ``full=True`` the constants
:math:`\log 2` (Laplace) or :math:`\tfrac12 \log 2\pi` (Gauss) and the prior's :math:`\log Z`
are added, so that, without the ridge, :math:`\ell_i` is the exact negative log-likelihood
:math:`-\log p(y_i \mid f_i, c_i) - \log p(c_i)`.

Implementation notes, shared by every loss here:

* Elements whose target is NaN or :math:`\pm\infty`, or whose ``mask`` is false / zero, are invalid.
  Non-finite targets are replaced by zero before any further arithmetic and every invalid element
  gets weight zero, so it contributes exactly zero to the loss and to every gradient. A NaN
  *prediction*, and a prediction or logit of NaN or :math:`\pm\infty` at a masked element, is not
  hidden: weights multiply (a zero weight times an infinite term is NaN), so it shows as a NaN
  loss and a NaN confidence gradient. The L1 losses' prediction gradient there is
  :math:`\operatorname{sign}(\text{NaN}) = 0`, as in torch's own ``l1_loss``, so
  :func:`masked_l1_loss` shows it in its loss only. Only the target marks data as missing.
* The elementwise math and its derivatives are fused into one :class:`torch.autograd.Function`
  that computes the gradients during the forward pass. The only full-size tensors it creates
  and saves for backward are these gradients: one map per input that needs a gradient
  (prediction and confidence, so two for training). It also saves its inputs as they were passed
  (before any dtype cast), for double backward: references, not copies, but they stay alive until
  backward, an in-place change to one before backward makes backward raise (as with most torch
  ops), and saved-tensor hooks such as :class:`torch.autograd.graph.save_on_cpu` pack them too.
  Its backward is a single multiplication, done in place on the saved maps (which then become
  the gradients) unless the graph is kept for another backward (``retain_graph=True``). In eager
  CPU execution the chain runs over chunks of :math:`2^{17}` elements in a few reused scratch
  buffers that stay in cache; on other devices, and under :func:`torch.compile` (which traces it
  once, as one graph), in one piece. The paper's configuration (``LinearVariance`` with
  ``PowerPrior`` or ``UniformPrior``, from logits) has a hand-fused closed form. Under
  ``torch.no_grad()`` no gradient work is done, but for the derivative that a variance map's
  ``loss_terms`` returns with its values (a multiplication for the built-in maps, an autograd
  pass of ``log_b`` for the generic default).
* Under :func:`torch.compile` the function runs inside selective activation checkpointing
  (``torch.utils.checkpoint.create_selective_checkpoint_contexts``) with a policy that saves
  everything: nothing is recomputed, and it stops the partitioner from moving the gradient math
  into a second, slower loop in the backward. PyTorch logs once per process that a
  ``context_fn`` was passed to ``torch.utils.checkpoint`` under ``torch.compile``; that is
  this directive.
* Double backward (``create_graph=True``, e.g. for a gradient penalty or a meta-learning step)
  works in eager mode: a backward that runs in grad mode recomputes the loss from the saved
  inputs as a plain composition of torch ops, built on the variance map's ``scale_and_log``
  (``__call__`` and ``log_b`` by default) and the prior's ``neg_log_prob`` (for the closed-form
  configuration too; from logits both get the exact :math:`1 - c`), and returns
  its autograd gradient, whose graph joins the inputs' own. That one backward costs what the
  unfused composition costs, a forward and a backward with all their full-size intermediates; a
  backward without ``create_graph`` uses the fused gradients only. Its first-order gradient is as
  accurate as the fused one for every logit. Its second derivative keeps the error of torch's
  ``logsigmoid`` double backward in the prior's term, up to about :math:`\gamma` times the dtype's
  eps in absolute terms where the logit saturates (in float32 at logit 17, 14 % of a second
  derivative of 3e-7). Under :func:`torch.compile` torch itself refuses double backward
  (AOTAutograd does not support it).
* The transforms of ``torch.func`` (``grad``, ``vmap``, ``jvp``, ``jacrev``, ``jacfwd``,
  ``hessian``, ...) and forward-mode AD (``torch.autograd.forward_ad``) cannot run the fused
  function: its forward computes the gradients from ``ctx``, which they do not allow. Under them
  the loss is computed as the plain composition that double backward differentiates (the same
  values up to rounding, at its time and memory cost); the value checks see every sample of a
  ``vmap``.
  Autograd's own tools use the fused function: ``torch.autograd.grad``, also with
  ``is_grads_batched=True`` or inside ``torch.func.vmap`` for batched vector-Jacobian products.
* Computation runs in at least float32, also under :class:`torch.autocast`; gradients flow back in
  the inputs' dtypes.
* Repeated calls on the same inputs give bit-identical results. A reduced value may differ in
  its last bits with the number of intra-op threads (torch's sums split the work by thread); the
  per-element values and the gradients do not. Eager sums are torch's pairwise ``sum``, as
  accurate as ``torch.nn.functional.l1_loss``'s; compiled ones are inductor's, which adds
  4096 terms at a time in float32 (1e6 equal terms: 4e-5 relative).
* Nothing here synchronises with the device. The value checks of ``validate_args=True`` (the
  default, as in :mod:`torch.distributions`) raise a ``ValueError`` on the CPU and run as an
  asynchronous device-side assert elsewhere; they are skipped inside :func:`torch.compile`.
"""

from __future__ import annotations

import contextlib
import functools
import math
from typing import Literal, NamedTuple, cast

import torch
from torch import Tensor
from torch.autograd import forward_ad
from torch.utils.checkpoint import (
    CheckpointPolicy,
    checkpoint,
    create_selective_checkpoint_contexts,
)

from ._checks import (
    bool_parameter,
    broadcastable,
    choice_parameter,
    real_parameter,
    same_device,
    tensor_parameter,
    tensor_values,
    unwrapped,
)
from .priors import PowerPrior, Prior, UniformPrior
from .priors import resolve as resolve_prior
from .variance import LinearVariance, VarianceMap
from .variance import resolve as resolve_variance

__all__ = [
    "DEFAULT_LOGIT_PENALTY",
    "focused_l1_loss",
    "focused_l2_loss",
    "masked_l1_loss",
    "reduce_loss",
]

Reduction = Literal["mean", "sum", "none"]
_REDUCTIONS = ("mean", "sum", "none")
_LOG_2 = math.log(2.0)
#: Default weight of the ridge on the confidence logit. It bounds the optimal logit at about 5.7
#: (c = 0.997, gamma = 1) and moves the paper's optima in (0.3, 0.9) by less than 0.01 in c.
DEFAULT_LOGIT_PENALTY = 0.003
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def reduce_loss(
    loss: Tensor,
    weight: Tensor | None = None,
    reduction: Reduction = "mean",
    *,
    weighted: bool = False,
) -> Tensor:
    r"""Reduce a per-element loss, counting only the elements that carry weight.

    .. math::

        \text{mean} = \frac{\sum_i w_i \ell_i}{\sum_i w_i}, \qquad
        \text{sum} = \sum_i w_i \ell_i, \qquad \text{none} = (w_i \ell_i)_i.

    When every weight is zero (an empty mask) "mean" returns 0 with zero, finite gradients rather
    than :math:`0/0`. For "mean", float weights are first divided by their largest, which leaves
    the mean unchanged and keeps it finite for any finite weights, however tiny or large. "mean"
    and "sum" are computed and returned in at least float32, as the losses are. No host
    synchronisation happens. The focused losses apply exactly this reduction inside their fused
    kernel (so that the per-element map need not be stored);
    ``reduce_loss(loss(..., reduction="none"), weight, "mean", weighted=True)`` equals
    ``loss(..., reduction="mean")`` when ``weight`` is the loss's own weight: its mask (1 if none)
    where the target is finite, 0 where it is NaN or infinite.

    Args:
        loss: per-element loss.
        weight: bool mask or non-negative float weights broadcastable to ``loss``;
            ``None`` weighs every element 1. In the denominator of "mean" a weight counts once per
            element of ``loss`` it broadcasts to. Float weights that require grad get their
            gradient (the losses, by contrast, treat their mask as a constant).
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.
        weighted: ``True`` if ``loss`` already includes the factor ``weight`` (the fused losses
            multiply it in), so that ``weight`` is used only to normalise the mean.

    Shape:
        - loss: :math:`(*)`; weight: broadcastable to :math:`(*)`.
        - output: scalar for "mean" and "sum", :math:`(*)` for "none".

    Example:
        >>> import torch
        >>> from focused_loss.functional import reduce_loss
        >>> loss = torch.tensor([1.0, 2.0, 3.0, 4.0])
        >>> reduce_loss(loss, torch.tensor([True, True, False, False]))
        tensor(1.5000)
        >>> reduce_loss(loss, torch.zeros(4, dtype=torch.bool))
        tensor(0.)
    """
    choice_parameter("reduce_loss", "reduction", reduction, _REDUCTIONS)
    tensor_parameter("reduce_loss", "loss", loss)
    bool_parameter("reduce_loss", "weighted", weighted)
    if weight is not None:
        tensor_parameter("reduce_loss", "weight", weight, kind="bool or floating-point")
        # A weight that broadcasts the loss *up* would count each element several times.
        broadcastable("reduce_loss", "weight", weight, loss.shape, to="loss")
        if not torch.compiler.is_compiling():
            _validate_values("reduce_loss", None, weight, arg="weight")
    if weight is not None and weight.is_floating_point() and reduction == "mean":
        # The mean does not depend on the weights' scale: divided by the largest, its sums and
        # 1 / count stay finite and normal for any finite weights (see _weight_scale).
        scale = _weight_scale(weight)
        weight = weight.to(torch.promote_types(weight.dtype, loss.dtype)) / scale
        if weighted:
            loss = loss / scale
    if weight is not None and not weighted:
        # A zero weight drops its element even where the loss is NaN (0 * NaN would be NaN).
        loss = torch.where(weight != 0, loss * weight, 0.0)
    if reduction == "none":
        return loss
    # In at least float32, as the losses compute: a float16 sum (and count) overflows at 65504.
    total = loss.sum(dtype=torch.promote_types(loss.dtype, torch.float32))
    if reduction == "sum":
        return total
    if weight is None:
        return total / max(loss.numel(), 1)
    count = weight.sum(dtype=total.dtype) * (loss.numel() // max(weight.numel(), 1))
    # An empty mask gives 0 / 1 = 0 instead of 0 / 0, without a data-dependent branch.
    return total / torch.where(count > 0, count, torch.ones_like(count))


def _weight_scale(weight: Tensor) -> Tensor:
    """The largest of non-negative float weights (1 if all are 0), detached: a weighted mean does
    not depend on the weights' scale, and divided by it its weighted sums and 1 / total weight
    stay finite and normal for any finite weights (in float32, weights of 1e-40 made 1 / total
    overflow, and of 3e37 the weighted sums; subnormal weights also round the weighted terms).
    Its gradient is unchanged as well, so the scale is a constant. No host synchronisation."""
    if weight.numel() == 0:
        return weight.new_ones(())
    top = weight.detach().amax()
    return torch.where(top > 0, top, 1.0)


def focused_l1_loss(
    pred: Tensor,
    target: Tensor,
    confidence: Tensor | None = None,
    *,
    logits: Tensor | None = None,
    mask: Tensor | None = None,
    variance: str | VarianceMap | None = None,
    prior: str | Prior | None = None,
    reduction: Reduction = "mean",
    full: bool = False,
    logit_penalty: float = DEFAULT_LOGIT_PENALTY,
    validate_args: bool = True,
) -> Tensor:
    r"""Focused L1 (Laplacian) loss, eqs. (17)-(19) of Xiao, Sun & Yang.

    .. math::

        \ell_i = \frac{|y_i - f_i|}{b(c_i)} + \log b(c_i) - \log \tilde p(c_i)
                 + \frac{\lambda}{2} \operatorname{logit}(c_i)^2
                 \;\big[+ \log 2 + \log Z\big]_{\text{full}}

    reduced over the valid elements by :func:`reduce_loss`. The last term, a weak ridge on the
    confidence logit, is not in the paper: with the paper's :math:`b` and prior the optimal
    confidence is exactly 1 for every small error (:math:`e \le 1 + \gamma / k`), so the logit
    that minimises the paper's loss is :math:`+\infty`. Trained logits then run off to values
    where the sigmoid saturates, its gradient :math:`c (1 - c)` vanishes, and a pixel that turns
    out to be wrong can no longer be pulled back; on shared weights the confidence can come out
    inverted. The ridge makes the optimum finite for every error and strictly decreasing in it,
    and moves it little where the paper's optimum is interior (by less than 0.01 where that
    optimum lies in [0.3, 0.9], at the default :math:`\lambda`; see :doc:`/concepts`).
    ``logit_penalty=0`` is the paper's loss exactly.

    The loss is differentiable twice and more (eager mode): with ``create_graph=True`` the
    gradient carries a graph, which that backward builds by recomputing the loss unfused, at the
    time and memory cost of the plain composition (see the module notes).

    Args:
        pred: prediction :math:`f`.
        target: target :math:`y`; NaN and :math:`\pm\infty` entries are treated as invalid.
        confidence: :math:`c \in [0, 1]`, broadcastable to ``pred`` (one confidence per pixel of
            a multi-channel target works). Inside the prior's logarithms it is clamped to
            :math:`[\epsilon, 1 - \epsilon]` (:math:`\epsilon` the dtype's machine epsilon), so
            :math:`c = 0` and :math:`c = 1` give finite values and gradients; pass ``logits`` for
            the exact value.
        logits: :math:`\ell` with :math:`c = \sigma(\ell)`, the numerically preferred input; give
            exactly one of ``confidence`` and ``logits``.
        mask: bool validity mask or non-negative float weights, broadcastable to ``pred``; treated
            as a constant (no gradient).
        variance: variance map or its name; default ``LinearVariance(k=4, a=5)``.
        prior: confidence prior or its name; default ``PowerPrior(gamma=1)``.
        reduction: ``"mean"`` (over valid elements), ``"sum"`` or ``"none"`` (0 at invalid
            elements).
        full: add :math:`\log 2` and the prior's :math:`\log Z`, making the value an exact
            negative log-likelihood (plus the logit penalty, when it is not 0).
        logit_penalty: weight :math:`\lambda \ge 0` of the ridge on the logit; default
            ``0.003``. ``0`` gives the paper's loss. With ``confidence`` instead of ``logits`` the
            logit is computed from the clamped confidence.
        validate_args: check the values that would otherwise give a wrong number silently
            (confidence in :math:`[0, 1]`, no negative or NaN weights); default ``True``, as in
            :mod:`torch.distributions`. It never waits for the device (a device-side assert off
            the CPU); ``False`` skips the checks.

    Shape:
        - pred, target: :math:`(*)`, the same shape.
        - confidence or logits, mask: broadcastable to :math:`(*)`.
        - output: scalar, or :math:`(*)` for ``reduction="none"``.

    Raises:
        TypeError: an input that is not a tensor or has a wrong dtype (``pred``, ``confidence``
            and ``logits`` floating point, ``target`` real, ``mask`` bool or floating point),
            a flag that is not a bool, or a reduction that is not a string.
        ValueError: for shape mismatches, an input on another device than ``pred``, for
            giving both or neither of ``confidence`` and ``logits``, for an unknown reduction,
            and (with ``validate_args``, on the CPU) for bad values.

    Example:
        >>> import torch
        >>> import focused_loss.functional as FF
        >>> pred = torch.tensor([1.0, 2.0]); target = torch.tensor([1.0, 12.0])
        >>> FF.focused_l1_loss(pred, target, torch.tensor([1.0, 0.0]), prior="uniform",
        ...                    reduction="none", logit_penalty=0.0)
        tensor([0.0000, 3.6094])
    """
    return _focused(
        _L1, pred, target, confidence, logits, mask,
        variance, prior, reduction, full, logit_penalty, validate_args, "focused_l1_loss",
    )


def focused_l2_loss(
    pred: Tensor,
    target: Tensor,
    confidence: Tensor | None = None,
    *,
    logits: Tensor | None = None,
    mask: Tensor | None = None,
    variance: str | VarianceMap | None = None,
    prior: str | Prior | None = None,
    reduction: Reduction = "mean",
    full: bool = False,
    logit_penalty: float = DEFAULT_LOGIT_PENALTY,
    validate_args: bool = True,
) -> Tensor:
    r"""Focused L2 (Gaussian) loss; :math:`b(c)` is the standard deviation.

    .. math::

        \ell_i = \frac{(y_i - f_i)^2}{2\, b(c_i)^2} + \log b(c_i) - \log \tilde p(c_i)
                 + \frac{\lambda}{2} \operatorname{logit}(c_i)^2
                 \;\big[+ \tfrac12 \log 2\pi + \log Z\big]_{\text{full}}

    reduced over the valid elements by :func:`reduce_loss`. With :math:`b \equiv 1` and a uniform
    prior this is half the squared error. Double backward works as in :func:`focused_l1_loss`.

    Args:
        pred, target, confidence, logits, mask, variance, prior, reduction, validate_args:
            as in :func:`focused_l1_loss`.
        full: add :math:`\tfrac12 \log 2\pi` and the prior's :math:`\log Z`; the value then equals
            ``nn.GaussianNLLLoss(full=True)`` with ``var = b(c)**2`` plus the prior's
            :math:`-\log p(c)` (plus the logit penalty, when it is not 0).
        logit_penalty: weight of the ridge :math:`\tfrac{\lambda}{2} \operatorname{logit}(c)^2`,
            as in :func:`focused_l1_loss`.

    Shape:
        As in :func:`focused_l1_loss`.

    Example:
        >>> import torch
        >>> import focused_loss.functional as FF
        >>> FF.focused_l2_loss(torch.tensor([0.0]), torch.tensor([2.0]), torch.tensor([1.0]),
        ...                    prior="uniform", logit_penalty=0.0)
        tensor(2.)
    """
    return _focused(
        _L2, pred, target, confidence, logits, mask,
        variance, prior, reduction, full, logit_penalty, validate_args, "focused_l2_loss",
    )


def masked_l1_loss(
    pred: Tensor,
    target: Tensor,
    confidence: Tensor | None = None,
    *,
    logits: Tensor | None = None,
    mask: Tensor | None = None,
    reduction: Reduction = "mean",
    validate_args: bool = True,
) -> Tensor:
    r"""Plain L1 loss :math:`|y_i - f_i|` over valid elements, with the focused losses' signature.

    It is the no-confidence baseline: non-finite targets and masked elements are excluded exactly
    as in :func:`focused_l1_loss`, so a model trained with either sees the same pixels. Its
    second derivative is zero almost everywhere; double backward gives it, with a graph.

    Args:
        pred, target, mask, reduction, validate_args: as in :func:`focused_l1_loss`.
        confidence, logits: must be ``None``; they exist so that the call matches the focused
            losses (e.g. inside :class:`~focused_loss.MultiScaleLoss`).

    Raises:
        TypeError: as :func:`focused_l1_loss`.
        ValueError: if ``confidence`` or ``logits`` is given, for shape mismatches, and for an
            input on another device than ``pred``.

    Example:
        >>> import torch
        >>> import focused_loss.functional as FF
        >>> FF.masked_l1_loss(torch.zeros(3), torch.tensor([1.0, float("nan"), 3.0]))
        tensor(2.)
    """
    if confidence is not None or logits is not None:
        raise ValueError("masked_l1_loss takes no confidence or logits; pass None")
    return _focused(
        _PLAIN_L1, pred, target, None, None, mask,
        None, None, reduction, False, 0.0, validate_args, "masked_l1_loss",
    )


# Loss kinds for the fused kernel.
_L1, _L2, _PLAIN_L1 = "l1", "l2", "plain_l1"


def _focused(
    kind: str,
    pred: Tensor,
    target: Tensor,
    confidence: Tensor | None,
    logits: Tensor | None,
    mask: Tensor | None,
    variance: str | VarianceMap | None,
    prior: str | Prior | None,
    reduction: str,
    full: bool,
    logit_penalty: float,
    validate_args: bool,
    name: str,
) -> Tensor:
    choice_parameter(name, "reduction", reduction, _REDUCTIONS)
    confidence_input = _check_inputs(name, kind, pred, target, confidence, logits, mask)
    bool_parameter(name, "full", full)
    bool_parameter(name, "validate_args", validate_args)
    if not torch.compiler.is_compiling():  # the modules check it once, at construction
        logit_penalty = real_parameter(name, "logit_penalty", logit_penalty, at_least=0.0,
                                       float32=True)
    if validate_args and not torch.compiler.is_compiling():
        _validate_values(name, confidence, mask)
    variance_map = LinearVariance() if variance is None else resolve_variance(variance, owner=name)
    prior_obj = PowerPrior() if prior is None else resolve_prior(prior, owner=name)

    dtype = torch.promote_types(pred.dtype, target.dtype)
    if confidence_input is not None:
        dtype = torch.promote_types(dtype, confidence_input.dtype)
    dtype = torch.promote_types(dtype, torch.float32)
    spec = _KernelSpec(
        kind=kind,
        dtype=dtype,
        variance=variance_map,
        prior=prior_obj,
        from_logits=logits is not None,
        constant=_constant_term(kind, prior_obj) if full else 0.0,
        logit_penalty=logit_penalty,
        reduction=reduction,
        grad_enabled=torch.is_grad_enabled(),
        linear_power=_linear_power(variance_map, prior_obj) if logits is not None else None,
    )
    compiling = torch.compiler.is_compiling()
    if not compiling and _under_transform(pred, target, confidence_input, mask):
        # torch.func transforms and forward-mode AD cannot run the fused Function (its forward
        # reads ctx); the formula of record is a plain composition, which they all support.
        with _without_autocast(pred.device.type):
            return _differentiable_loss(spec, pred, target, confidence_input, mask)
    # The casts happen inside, so that the inputs saved for double backward are the caller's
    # tensors and not full-size copies.
    if compiling:
        # AOTAutograd's partitioner may move the gradient math into the backward graph: without
        # a mask it saved the target's validity (bool) and the difference and recomputed the
        # gradients in a second loop, 2.8 times slower. Telling it to save what the forward
        # saves keeps one loop.
        return checkpoint(
            _FusedFocusedLoss.apply, pred, target, confidence_input, mask, spec,
            use_reentrant=False, context_fn=_SAVE_EVERYTHING,
        )
    return _FusedFocusedLoss.apply(pred, target, confidence_input, mask, spec)


def _under_transform(*tensors: Tensor | None) -> bool:
    """True inside a ``torch.func`` transform (``grad``, ``vmap``, ``jvp``, ``jacrev``, ...) or
    when an input carries a forward-mode tangent (``torch.autograd.forward_ad``)."""
    return torch._C._are_functorch_transforms_active() or any(
        tensor is not None and forward_ad.unpack_dual(tensor).tangent is not None
        for tensor in tensors
    )


def _kernel_mask(mask: Tensor | None, spec: _KernelSpec) -> Tensor | None:
    """The mask as the fused kernel and its recomputation weigh with it: a bool mask as given;
    float weights in the computation's dtype, for "mean" divided by their largest
    (:func:`_weight_scale`)."""
    if mask is None or mask.dtype == torch.bool:
        return mask
    if spec.reduction == "mean":  # in the wider dtype: no weight rounds to 0 or loses digits
        mask = mask.to(torch.promote_types(mask.dtype, spec.dtype))
        mask = mask / _weight_scale(mask)
    return mask.to(spec.dtype)


def _must_save(ctx: object, op: object, *args: object, **kwargs: object) -> CheckpointPolicy:
    return CheckpointPolicy.MUST_SAVE


# Selective activation checkpointing with a save-everything policy: under torch.compile, a
# directive to the partitioner (nothing is recomputed).
_SAVE_EVERYTHING = functools.partial(create_selective_checkpoint_contexts, _must_save)


class _LinearPower(NamedTuple):
    """``b(c) = a - k c`` and ``p(c) ~ c**gamma``: the parameters of the hand-fused kernel."""

    k: float
    a: float
    gamma: float


class _KernelSpec(NamedTuple):
    """Static description of one fused loss evaluation; immutable, so that a compiler treats it
    as a constant."""

    kind: str
    dtype: torch.dtype  # of the computation: the inputs' promoted dtype, at least float32
    variance: VarianceMap
    prior: Prior
    from_logits: bool
    constant: float  # added to every valid element (``full=True``), else 0
    logit_penalty: float  # lambda of the ridge lambda/2 * logit**2
    reduction: str
    # Function.forward always runs without grad mode, and needs_input_grad ignores
    # torch.no_grad(), so the caller's grad mode is recorded to skip gradients in evaluation.
    grad_enabled: bool
    # Set when the paper's linear map and power prior run in the hand-fused kernel.
    linear_power: _LinearPower | None


def _constant_term(kind: str, prior: Prior) -> float:
    """What ``full=True`` adds per element: the likelihood's constant and the prior's log Z."""
    return (_HALF_LOG_2PI if kind == _L2 else _LOG_2) + prior.log_normalizer


def _linear_power(variance: VarianceMap, prior: Prior) -> _LinearPower | None:
    """The parameters for ``LinearVariance`` with ``PowerPrior`` / ``UniformPrior``, else None.

    The paper's configuration gets a hand-fused kernel; every other map or prior runs through its
    ``loss_terms`` interface. Exact types, since a subclass may change the math.
    """
    if type(variance) is LinearVariance and type(prior) in (PowerPrior, UniformPrior):
        return _LinearPower(variance.k, variance.a, cast(PowerPrior, prior).gamma)
    return None


# On CPU the elementwise chain runs over chunks of this many elements, in a few preallocated
# scratch buffers that stay in cache: no op allocates its output and no full-size temporary
# streams through memory. Compiled code and other devices run in one chunk: a compiler fuses the
# chain itself, and a loop would be unrolled and guard on the size.
_CPU_CHUNK = 1 << 17
_SCRATCH_BUFFERS = 8


def _flat(tensor: Tensor, shape: torch.Size) -> Tensor:
    """``tensor`` broadcast to ``shape`` as a contiguous 1-D tensor (a copy only if needed)."""
    return tensor.expand(shape).contiguous().view(-1)


class _FusedFocusedLoss(torch.autograd.Function):
    """Reduced (or per-element) weighted loss whose gradients are computed in the forward pass.

    Every term is elementwise, so d loss_i / d input_i is known once the forward math is done.
    Saving those derivatives, already multiplied by the weight (one map per differentiable input,
    plus the mean's 1 / count as a scalar), is cheaper in time and memory than saving the
    intermediates that autograd would keep. The inputs are saved as well, as references, for a
    backward in grad mode (double backward), which differentiates :func:`_differentiable_loss`.
    """

    @staticmethod
    def forward(ctx, pred, target, confidence_input, mask, spec):
        ctx.spec = spec
        inputs = (pred, target, confidence_input, mask)  # as given, for a backward in grad mode
        pred, target = pred.to(spec.dtype), target.to(spec.dtype)
        if confidence_input is not None:
            confidence_input = confidence_input.to(spec.dtype)
        mask = _kernel_mask(mask, spec)
        shape = pred.shape
        need_pred = spec.grad_enabled and (ctx.needs_input_grad[0] or ctx.needs_input_grad[1])
        need_confidence_grad = (
            spec.grad_enabled and confidence_input is not None and ctx.needs_input_grad[2]
        )
        flat_pred, flat_target = _flat(pred, shape), _flat(target, shape)
        flat_confidence = None if confidence_input is None else _flat(confidence_input, shape)
        flat_mask = None if mask is None else _flat(mask, shape)
        n = flat_pred.numel()
        if pred.device.type == "cpu" and not torch.compiler.is_compiling():
            parts = [slice(start, start + _CPU_CHUNK) for start in range(0, n, _CPU_CHUNK)]
            scratch_size = min(n, _CPU_CHUNK)
        else:
            parts, scratch_size = [slice(None)], n
        if spec.kind == _PLAIN_L1:
            kernel = _plain_l1_chunk
        elif spec.linear_power is not None:
            kernel = _linear_power_chunk
        else:
            kernel = _generic_chunk

        like = flat_pred
        scratch = [like.new_empty(scratch_size) for _ in range(_SCRATCH_BUFFERS)]
        per_element = torch.empty_like(like) if spec.reduction == "none" else None
        grad_pred = torch.empty_like(like) if need_pred else None
        grad_confidence = torch.empty_like(like) if need_confidence_grad else None
        total = like.new_zeros(())
        count = like.new_zeros(())  # the mean's denominator: total weight
        with _without_autocast(pred.device.type):
            for part in parts:
                size = flat_pred[part].numel()
                loss, weight = kernel(
                    spec,
                    flat_pred[part],
                    flat_target[part],
                    None if flat_confidence is None else flat_confidence[part],
                    None if flat_mask is None else flat_mask[part],
                    None if grad_pred is None else grad_pred[part],
                    None if grad_confidence is None else grad_confidence[part],
                    [buffer[:size] for buffer in scratch],
                )
                if per_element is not None:
                    if spec.constant != 0.0:
                        loss.add_(spec.constant)
                    torch.mul(loss, weight, out=per_element[part])
                else:
                    total += loss.mul_(weight).sum()
                    count += weight.sum()
        if spec.constant != 0.0:
            total += spec.constant * count
        inv_count = None
        if spec.reduction == "mean":
            # An empty mask gives 0 / 1 = 0 instead of 0 / 0, without a data-dependent branch.
            inv_count = torch.where(count > 0, count, torch.ones_like(count)).reciprocal()
        ctx.shapes = (shape, None if confidence_input is None else confidence_input.shape)
        ctx.save_for_backward(grad_pred, grad_confidence, inv_count, *inputs)
        if per_element is not None:
            return per_element.view(shape)
        return total * inv_count if inv_count is not None else total

    @staticmethod
    def backward(ctx, grad_out):
        grad_pred, grad_confidence, inv_count, *inputs = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph=True: the gradient needs a graph
            return _grad_with_graph(ctx.spec, ctx.needs_input_grad, grad_out, *inputs)
        shape, confidence_shape = ctx.shapes
        if inv_count is not None:  # "mean": a scalar times a scalar, no full-size work
            grad_out = grad_out * inv_count
        if grad_out.dim() > 0:
            grad_out = grad_out.reshape(-1)
        # Unless this backward keeps the graph for another one, nothing reads the saved maps
        # again: scaling them in place spares two full-size allocations and their first writes.
        scale = torch.Tensor.mul_ if _may_overwrite_saved_maps(grad_out) else torch.mul
        g_pred = g_target = g_confidence = None
        if grad_pred is not None:
            g = scale(grad_pred, grad_out).view(shape)
            g_pred = g if ctx.needs_input_grad[0] else None
            g_target = g.neg() if ctx.needs_input_grad[1] else None
        if grad_confidence is not None:
            g_confidence = scale(grad_confidence, grad_out).view(shape).sum_to_size(
                confidence_shape)
        return g_pred, g_target, g_confidence, None, None


# Whether the running backward keeps the graph (``retain_graph=True``). A private function, but it
# is the one AOTAutograd asks before a compiled backward may overwrite saved tensors.
_current_backward_keeps_graph = getattr(
    torch._C._autograd, "_get_current_graph_task_keep_graph", None)


def _may_overwrite_saved_maps(grad_out: Tensor) -> bool:
    """True if no later backward reads the saved gradient maps, so that this one may scale them
    in place: the graph is freed and ``grad_out`` is a plain tensor (a batched one, as with
    ``is_grads_batched=True``, carries a batch dimension that the maps lack).

    False wherever that cannot be known, and while compiling, where the backward is traced and
    AOTAutograd decides about its own buffers.
    """
    functorch = torch._C._functorch
    if (_current_backward_keeps_graph is None or torch.compiler.is_compiling()
            or type(grad_out) is not Tensor
            or functorch.is_functorch_wrapped_tensor(grad_out)  # vmap, grad, jvp
            or functorch.is_legacy_batchedtensor(grad_out)):  # is_grads_batched=True
        return False
    return not _current_backward_keeps_graph()


def _without_autocast(device_type: str) -> contextlib.AbstractContextManager[object]:
    """Autocast turned off for the kernel, where the device has autocast at all: entering it for
    another device (``meta``, used for shape inference) raises."""
    if torch.amp.is_autocast_available(device_type):
        return torch.autocast(device_type=device_type, enabled=False)
    return contextlib.nullcontext()


def _grad_with_graph(
    spec: _KernelSpec,
    needs_input_grad: tuple[bool, ...],
    grad_out: Tensor,
    pred: Tensor,
    target: Tensor,
    confidence_input: Tensor | None,
    mask: Tensor | None,
) -> tuple[Tensor | None, ...]:
    """The backward of :class:`_FusedFocusedLoss` as a differentiable function of its inputs
    and ``grad_out``: autograd through :func:`_differentiable_loss`, recomputed from the saved
    inputs, which keep their own graph."""
    wanted = [
        (i, tensor) for i, tensor in enumerate((pred, target, confidence_input))
        if needs_input_grad[i] and tensor is not None
    ]
    with _without_autocast(pred.device.type):
        loss = _differentiable_loss(spec, pred, target, confidence_input, mask)
    # allow_unused: a user's map and prior may ignore the confidence; None is a zero gradient.
    grads = torch.autograd.grad(
        loss, [tensor for _, tensor in wanted], grad_out, create_graph=True, allow_unused=True
    )
    result: list[Tensor | None] = [None] * 5
    for (i, _), grad in zip(wanted, grads, strict=True):
        result[i] = grad
    return tuple(result)


def _sigmoid_accurate_derivatives(logit: Tensor) -> Tensor:
    """``sigmoid(logit)`` whose autograd derivatives, first and second, are accurate for every
    logit. Autograd of ``torch.sigmoid`` takes dc/dl = c (1 - c) from the rounded c, which loses
    1 - c as c nears 1 and is 0 once c rounds to 1 (logits above 16.6 in float32); here each sign
    of the logit has its own form, whose exp cannot overflow and whose derivatives do not cancel.
    """
    positive = torch.exp(-logit.clamp(min=0.0))  # clamp passes the gradient at 0 to this branch
    negative = torch.exp(logit.clamp(max=0.0))
    return torch.where(logit >= 0, 1.0 / (1.0 + positive), negative / (1.0 + negative))


def _differentiable_loss(
    spec: _KernelSpec,
    pred: Tensor,
    target: Tensor,
    confidence_input: Tensor | None,
    mask: Tensor | None,
) -> Tensor:
    """The fused loss's value as a plain composition of differentiable torch ops.

    It is the formula of record for the generic kernel (the variance map's ``scale_and_log``,
    the prior's ``neg_log_prob``), used for the closed-form configuration too, with the
    same sanitising, weights and reduction; a backward in grad mode differentiates it.
    """
    pred, target = pred.to(spec.dtype), target.to(spec.dtype)
    valid = target.abs() < math.inf  # False for NaN and +-inf
    # The mask is a constant, as in the fused kernel: no gradient of it flows.
    mask = None if mask is None else _kernel_mask(mask.detach(), spec)
    if mask is None:
        weight = valid.to(spec.dtype)
    else:
        weight = torch.where(valid, mask.to(spec.dtype), 0.0)
    # Sanitised before any arithmetic, so that no NaN reaches a zero-weight element's gradients.
    diff = pred - torch.where(valid, target, 0.0)
    if confidence_input is None:  # masked_l1_loss
        loss = diff.abs()
    else:
        confidence_input = confidence_input.to(spec.dtype)
        if spec.from_logits:
            logit = confidence_input
            confidence = _sigmoid_accurate_derivatives(logit)
            # 1 - c without cancellation, as in the kernels, with accurate derivatives too
            complement = _sigmoid_accurate_derivatives(-logit)
            prior_term = spec.prior.neg_log_prob(confidence, logits=logit)
        else:
            confidence = confidence_input
            complement = None
            eps = torch.finfo(spec.dtype).eps
            # as in the kernels: finite at c = 0 and 1
            clamped = confidence_input.clamp(eps, 1.0 - eps)
            prior_term = spec.prior.neg_log_prob(clamped)
            logit = torch.logit(clamped)
        b, log_b = spec.variance.scale_and_log(confidence, complement=complement)
        data = diff.square() / (2.0 * b.square()) if spec.kind == _L2 else diff.abs() / b
        loss = data + log_b + prior_term
        if spec.logit_penalty != 0.0:
            loss = loss + (0.5 * spec.logit_penalty) * logit.square()
    loss = (loss + spec.constant) * weight
    if spec.reduction == "none":
        return loss
    total = loss.sum()
    if spec.reduction == "sum":
        return total
    count = weight.sum()
    # An empty mask gives 0 / 1 = 0 instead of 0 / 0, as in the fused kernel.
    return total / torch.where(count > 0, count, torch.ones_like(count))


# Chunk kernels. Each returns the unweighted per-element loss (without ``spec.constant``) and the
# float weight, and writes the weighted gradients into the given outputs (None: not needed).
# ``scratch`` holds buffers of the chunk's size that the kernel may overwrite; results may live
# in them.


@torch.library.custom_op("focused_loss::mask_bytes", mutates_args=())
def _mask_bytes(mask: Tensor) -> Tensor:
    """A bool mask's bytes as a uint8 copy, in an op that inductor does not fuse. Inductor's CPU
    code loads a bool tensor element by element and a uint8 one as a vector: a masked sum of
    three float32 maps of 2.4M elements took 4.5 ms with a bool mask and 1.2 ms with its bytes
    (a dtype ``view`` inside the graph compiles to the same scalar loop). The copy takes 0.2 ms.
    """
    return mask.view(torch.uint8).clone()


@_mask_bytes.register_fake
def _(mask: Tensor) -> Tensor:
    return torch.empty_like(mask, dtype=torch.uint8)


def _diff_and_weight(
    pred: Tensor, target: Tensor, mask: Tensor | None, diff_out: Tensor, weight_out: Tensor
) -> tuple[Tensor, Tensor]:
    """``f - y`` with NaN / inf targets replaced by 0, and the weight: 0 where the target is
    NaN or +-inf, else the mask (1 if none)."""
    # Sanitise before any arithmetic, so an invalid target's (zero-weight) loss and gradients
    # are finite. A NaN prediction is left alone and shows in the loss.
    if torch.compiler.is_compiling():
        # The compiler fuses this into one loop. The eager tricks below (a byte view of the
        # mask, nan_to_num), or a bool `&`, would stop inductor's CPU code from vectorising.
        valid = target.abs() < math.inf  # False for NaN and +-inf
        if mask is None:
            weight = valid.to(pred.dtype)
        else:
            if mask.dtype == torch.bool and mask.device.type == "cpu":
                mask = _mask_bytes(mask)
            weight = torch.where(valid, mask.to(pred.dtype), 0.0)
        return pred - torch.where(valid, target, 0.0), weight
    clean = torch.nan_to_num(target, nan=0.0, posinf=0.0, neginf=0.0, out=diff_out)
    # The sanitised target differs from the target exactly at NaN and +-inf; comparing straight
    # into floats is several times cheaper than isfinite and a conversion.
    weight = torch.eq(clean, target, out=weight_out)
    if mask is not None:
        # Viewed as bytes, a bool mask multiplies several times faster than as bool.
        weight.mul_(mask.view(torch.uint8) if mask.dtype == torch.bool else mask)
    return torch.sub(pred, clean, out=clean), weight


def _plain_l1_chunk(
    spec, pred, target, confidence_input, mask, grad_pred_out, grad_confidence_out, scratch
):
    diff, weight = _diff_and_weight(pred, target, mask, scratch[0], scratch[1])
    loss = torch.abs(diff, out=scratch[2])
    if grad_pred_out is not None:
        torch.mul(diff.sign_(), weight, out=grad_pred_out)
    return loss, weight


def _linear_power_chunk(spec, pred, target, logits, mask, grad_pred_out, grad_logits_out, scratch):
    r"""Linear map :math:`b = a - k c` and power prior, from logits, fused by hand.

    With :math:`c = \sigma(\ell)`, :math:`H = |d| / b` (L1) or :math:`(d / b)^2` (L2):
    :math:`\partial \ell_i / \partial \ell = (1 - c)\,\big(k c (H - 1) / b - \gamma\big)`.
    """
    k, a, gamma = spec.linear_power
    penalty = spec.logit_penalty
    compiling = torch.compiler.is_compiling()
    # -log c = max(-l, 0) - log max(c, 1 - c): the log's argument lies in [1/2, 1], so this is
    # accurate for every finite l, and several times cheaper than logsigmoid on CPU. For the
    # default gamma = 1 it shares one log with log b, log(b / max(c, 1 - c)).
    if not compiling:
        # c and 1 - c from one exp, neither by cancellation: with e = exp(l), 1 - c = 1 / (1 + e)
        # and c = e (1 - c). Capping l at -log(smallest normal number) keeps 1 - c normal, so
        # that c = e (1 - c) rounds to at most 1; past the cap the true 1 - c is below that
        # number anyway. Cheaper than two sigmoids.
        cap = -math.log(torch.finfo(logits.dtype).tiny)
        e = torch.clamp(logits, max=cap, out=scratch[2]).exp_()
    # In eager code the clamp above was the logits' first read. What comes straight from them
    # follows while they are in cache: gamma min(l, 0) less the ridge lambda / 2 l^2 (subtracted
    # from the loss below) and the ridge's gradient lambda l. The target and the prediction are
    # read last, just before the terms that use them.
    logit_terms = None
    if gamma != 0.0:
        logit_terms = torch.clamp(logits, max=0.0, out=scratch[7])
        if gamma != 1.0:
            logit_terms.mul_(gamma)
        if penalty != 0.0:
            logit_terms.addcmul_(logits, logits, value=-0.5 * penalty)
    elif penalty != 0.0:
        logit_terms = torch.mul(logits, logits, out=scratch[7]).mul_(-0.5 * penalty)
    if penalty != 0.0 and grad_logits_out is not None:
        torch.mul(logits, penalty, out=grad_logits_out)  # the rest is added to it below
    if compiling:
        # Exp, log and division dominate the compiled loop's time; it takes one of each. With
        # e = exp(-|l|), (1 + e) c and (1 + e) (1 - c) are 1 and e in the order of l's sign (no
        # cancellation near c = 1), max(c, 1 - c) = 1 / (1 + e), and D = (1 + e) b > 0.
        e = torch.exp(-logits.abs())
        one_plus_e = 1.0 + e
        positive = logits >= 0
        scaled_c = torch.where(positive, 1.0, e)
        scaled_complement = torch.where(positive, e, 1.0)
        scaled_b = (a - k) * one_plus_e + k * scaled_complement  # see the eager b below
        inv_d = (scaled_b * one_plus_e).reciprocal()  # 1 / ((1 + e) D)
        high = scaled_b * inv_d  # 1 / (1 + e)
        c = scaled_c * high
        complement = scaled_complement * high
        inv_b = one_plus_e * one_plus_e * inv_d
        loss = torch.log(scaled_b if gamma == 1.0 else scaled_b * high)
    else:
        complement = torch.add(e, 1.0, out=scratch[3]).reciprocal_()
        c = e.mul_(complement)
        # b = (a - k) + k (1 - c) rather than a - k c, which cancels where b is much less than a
        # (a = 1.0001, k = 1: 7e-4 relative at logit 17); a - k is taken in double precision.
        b = torch.add(c.new_full((), a - k), complement, alpha=k, out=scratch[4])
        inv_b = torch.reciprocal(b, out=scratch[5])
        if gamma == 1.0:
            loss = b.div_(torch.maximum(c, complement, out=scratch[6])).log_()
        else:
            loss = b.log_()
    if gamma != 0.0 and gamma != 1.0:
        loss.sub_(torch.maximum(c, complement, out=scratch[6]).log_(), alpha=gamma)
    if logit_terms is not None:
        loss.sub_(logit_terms)
    diff, weight = _diff_and_weight(pred, target, mask, scratch[0], scratch[1])
    if spec.kind == _L2:
        scaled = torch.mul(diff, inv_b, out=scratch[6])  # d / b
        if grad_pred_out is not None:  # d / b^2
            torch.mul(scaled, inv_b, out=grad_pred_out).mul_(weight)
        scaled_error = scaled.square_()
        loss.add_(scaled_error, alpha=0.5)
    else:
        scaled_error = torch.abs(diff, out=scratch[6]).mul_(inv_b)
        loss.add_(scaled_error)
    if grad_logits_out is not None:
        grad = scaled_error.sub_(1.0).mul_(c)
        grad = torch.addcmul(grad.new_full((), -gamma), grad, inv_b, value=k, out=grad)
        if penalty != 0.0:
            grad_logits_out.addcmul_(grad, complement)
        else:
            torch.mul(grad, complement, out=grad_logits_out)
        grad_logits_out.mul_(weight)
    if spec.kind != _L2 and grad_pred_out is not None:  # sign(d) / b
        torch.mul(diff.sign_(), inv_b, out=grad_pred_out).mul_(weight)
    return loss, weight


def _generic_chunk(
    spec, pred, target, confidence_input, mask, grad_pred_out, grad_confidence_out, scratch
):
    """Any variance map and prior, through their ``loss_terms``."""
    diff, weight = _diff_and_weight(pred, target, mask, scratch[0], scratch[1])
    squared = spec.kind == _L2
    if spec.from_logits:
        logits = confidence_input
        confidence = prior_c = torch.sigmoid(logits)
        complement = torch.sigmoid(torch.neg(logits))  # 1 - c without cancellation near c = 1
    else:
        logits = complement = None
        confidence = confidence_input
        eps = torch.finfo(confidence_input.dtype).eps
        prior_c = confidence_input.clamp(eps, 1.0 - eps)

    log_b, scale, grad_log_b = spec.variance.loss_terms(confidence, complement=complement)
    # scale = 1/b (Laplace) or 1/(2 b^2) (Gauss); power = d log(scale) / d log(1/b)
    power = 2.0 if squared else 1.0
    if squared:
        scale = scale.square_().mul_(0.5)
    residual = diff.square() if squared else diff.abs()  # rho(y - f)
    data_term = residual.mul_(scale)
    prior_value, prior_grad = spec.prior.loss_terms(
        prior_c, logits=logits, complement=complement, need_grad=grad_confidence_out is not None
    )

    loss = data_term + log_b
    _add_(loss, prior_value)
    penalty = spec.logit_penalty
    if penalty != 0.0:
        logit = logits if logits is not None else torch.logit(prior_c)
        loss.addcmul_(logit, logit, value=0.5 * penalty)

    if grad_pred_out is not None:
        # d/df = rho'(f - y) * scale, rho' = sign (L1) or 2 (f - y) (L2)
        slope = diff.mul_(2.0) if squared else diff.sign_()
        torch.mul(slope.mul_(scale), weight, out=grad_pred_out)

    if grad_confidence_out is not None:
        # d loss / dc = d log b / dc * (1 - power * rho * scale)
        grad_c = torch.rsub(data_term, 1.0, alpha=power).mul_(grad_log_b)
        if logits is not None:
            grad_c.mul_(confidence).mul_(complement)  # dc/dl = c (1 - c)
            _add_(grad_c, prior_grad)
            if penalty != 0.0:
                grad_c.add_(logit, alpha=penalty)
        else:
            # The prior and the ridge see the clamped confidence, constant outside
            # [eps, 1 - eps]: there they add no gradient (as autograd of the formula finds).
            # The clamp left exactly the confidences inside unchanged.
            inside = torch.eq(confidence_input, prior_c, out=torch.empty_like(grad_c))
            if isinstance(prior_grad, Tensor):
                grad_c.addcmul_(prior_grad, inside)
            elif prior_grad != 0.0:
                grad_c.add_(inside, alpha=prior_grad)
            if penalty != 0.0:  # d logit / dc = 1 / (c (1 - c))
                grad_c.addcdiv_(logit.mul_(inside), prior_c * (1.0 - prior_c), value=penalty)
        torch.mul(grad_c, weight, out=grad_confidence_out)
    return loss, weight


def _add_(tensor: Tensor, value: Tensor | float) -> None:
    """In-place add that skips a constant zero (e.g. the uniform prior's terms)."""
    if isinstance(value, Tensor) or value != 0.0:
        tensor.add_(value)


def _check_inputs(
    name: str,
    kind: str,
    pred: Tensor,
    target: Tensor,
    confidence: Tensor | None,
    logits: Tensor | None,
    mask: Tensor | None,
) -> Tensor | None:
    """Shape and type checks (free: no device synchronisation). Returns confidence or logits."""
    tensor_parameter(name, "pred", pred)
    tensor_parameter(name, "target", target, kind="real")
    same_device(name, "target", target, pred, to="pred")
    if target.shape != pred.shape:
        raise ValueError(
            f"{name}: target of shape {tuple(target.shape)} does not match pred of shape "
            f"{tuple(pred.shape)}"
        )
    if kind == _PLAIN_L1:
        confidence_input = None
    elif (confidence is None) == (logits is None):
        given = "both" if confidence is not None else "neither"
        raise ValueError(f"{name}: pass exactly one of confidence and logits, got {given}")
    else:
        arg, confidence_input = (
            ("confidence", confidence) if confidence is not None else ("logits", logits)
        )
        confidence_input = tensor_parameter(name, arg, confidence_input)
        same_device(name, arg, confidence_input, pred, to="pred")
        broadcastable(name, arg, confidence_input, pred.shape, to="pred")
    if mask is not None:
        tensor_parameter(name, "mask", mask, kind="bool or floating-point")
        same_device(name, "mask", mask, pred, to="pred")
        broadcastable(name, "mask", mask, pred.shape, to="pred")
    return confidence_input


def _validate_values(
    name: str, confidence: Tensor | None, mask: Tensor | None, arg: str = "mask"
) -> None:
    """The checks that catch values which would give a wrong number silently: confidence outside
    [0, 1] or NaN, and weights that are NaN, infinite or negative. Logits need none: any value is
    a confidence, and a NaN shows in the loss. Each tensor costs one ``aminmax`` pass (a NaN
    makes both extremes NaN, which fails every comparison). On the CPU a failure raises with what
    was found; on other devices the check is a device-side assert, so nothing waits for it."""
    checks = []
    if confidence is not None and confidence.numel():
        low, high = torch.aminmax(unwrapped(confidence))
        checks.append(((low >= 0) & (high <= 1), "confidence", confidence))
    if mask is not None and mask.is_floating_point() and mask.numel():
        low, high = torch.aminmax(unwrapped(mask))
        checks.append(((low >= 0) & (high < math.inf), arg, mask))
    for ok, what, tensor in checks:
        label = f"{what} of shape {tuple(tensor.shape)}"
        if tensor.device.type == "cpu" and not bool(ok):  # say what was found
            raise ValueError(f"{name}: {label}" + _value_problem(what, unwrapped(tensor)))
        tensor_values(name, label, ok, "has values outside the allowed range")


def _value_problem(what: str, tensor: Tensor) -> str:
    """Why a tensor failed :func:`_validate_values` (computed only then)."""
    if what == "confidence":
        if bool(torch.isnan(tensor).any()):
            return " has NaN values"
        return (f" must lie in [0, 1], found values in [{tensor.min().item()}, "
                f"{tensor.max().item()}]")
    if bool(torch.isnan(tensor).any()):
        return " has NaN weights"
    if bool(torch.isinf(tensor).any()):
        return " has infinite weights"
    return " has negative weights"
