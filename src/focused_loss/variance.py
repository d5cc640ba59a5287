r"""Variance maps: how a confidence :math:`c \in [0, 1]` sets the scale :math:`b(c)` of the loss.

A variance map is a decreasing function :math:`b : [0, 1] \to [b_{\min}, b_{\max}]` with
:math:`b_{\min} > 0`: a confident pixel (:math:`c = 1`) gets the smallest scale, so its error
counts fully, and an unconfident one (:math:`c = 0`) the largest, so its error is attenuated.

Write your own map by subclassing :class:`VarianceMap` and implementing
:meth:`~focused_loss.VarianceMap.__call__` and the two bounds;
:meth:`~focused_loss.VarianceMap.log_b` and :meth:`~focused_loss.VarianceMap.grad_log_b` have
generic defaults that you may override with closed forms for speed.
"""

from __future__ import annotations

import math
import struct
from abc import ABC, abstractmethod
from collections.abc import Callable

import torch
from torch import Tensor

from ._checks import FLOAT32_TINY, real_parameter
from ._derivative import elementwise_derivative
from ._registry import Registry

__all__ = [
    "ExponentialVariance",
    "LinearVariance",
    "VarianceMap",
    "available",
    "get",
    "register",
    "unregister",
    "resolve",
]


class VarianceMap(ABC):
    """Interface of a variance map :math:`c \\mapsto b(c)`, applied elementwise.

    The built-in maps compute :meth:`grad_log_b` and :meth:`loss_terms` (and
    :class:`ExponentialVariance` its :meth:`log_b`) in closed form for their own :math:`b(c)`
    only: in a subclass they fall back to the generic versions here (autograd of :meth:`log_b`,
    itself the log of a subclass's own :meth:`__call__`), so a subclass that changes the map gets
    matching values and gradients.

    From logits the losses also have :math:`1 - c` without cancellation, ``sigmoid(-logits)``
    (``1 - sigmoid(logits)`` carries the rounding error of :math:`c`, which near :math:`c = 1` is
    as large as :math:`1 - c`). They pass it as ``complement`` to :meth:`loss_terms` and
    :meth:`scale_and_log`; the defaults ignore it, and :class:`LinearVariance` uses it.
    """

    @abstractmethod
    def __call__(self, confidence: Tensor) -> Tensor:
        """The scale :math:`b(c) > 0` for each confidence in :math:`[0, 1]`."""

    @property
    @abstractmethod
    def b_min(self) -> float:
        """Smallest scale, reached at full confidence."""

    @property
    @abstractmethod
    def b_max(self) -> float:
        """Largest scale, reached at zero confidence."""

    def log_b(self, confidence: Tensor) -> Tensor:
        """:math:`\\log b(c)`; override when a closed form is more accurate."""
        return torch.log(self(confidence))

    def grad_log_b(self, confidence: Tensor) -> Tensor:
        """:math:`\\frac{d}{dc} \\log b(c)`, elementwise.

        The default differentiates :meth:`log_b` with autograd (forward mode under
        :func:`torch.compile`); built-in maps override it with the closed form, which the fused
        loss kernels call once per forward.
        """
        return elementwise_derivative(self.log_b, confidence)

    def loss_terms(
        self, confidence: Tensor, *, complement: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor | float]:
        r""":math:`(\log b,\; 1 / b,\; d \log b / dc)` in one call, as the fused losses need them.

        The default combines :meth:`log_b` and :meth:`grad_log_b`; override it to share work.
        The derivative may be a Python float when it is constant. ``complement`` is
        :math:`1 - c` computed without cancellation, given with logits (as to a prior's
        ``loss_terms``); an override takes it too, and may ignore it, as the default does.
        """
        log_b = self.log_b(confidence)
        return log_b, torch.neg(log_b).exp_(), self.grad_log_b(confidence)

    def scale_and_log(
        self, confidence: Tensor, *, complement: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        r""":math:`(b,\; \log b)` as differentiable tensors: the formula of record that the losses'
        double backward differentiates (:meth:`loss_terms` holds its closed-form derivative).

        The default is ``(self(confidence), self.log_b(confidence))`` and ignores ``complement``
        (:math:`1 - c` computed without cancellation, as in :meth:`loss_terms`).
        """
        return self(confidence), self.log_b(confidence)


class LinearVariance(VarianceMap):
    r"""The paper's linear map :math:`b(c) = a - k c`.

    Args:
        k: slope, :math:`k > 0`.
        a: value at :math:`c = 0`. Must satisfy :math:`a > k` so that :math:`b` stays positive on
            :math:`[0, 1]`; the paper asks :math:`a \ge k + 1`, so that :math:`b \ge 1` and the
            focused loss never amplifies an error beyond plain L1.

    Raises:
        ValueError: if ``k <= 0``, ``a <= k`` (also after rounding to float32, where ``a - k``
            must be at least its smallest normal number, 1.2e-38), or either is not finite in
            float32.

    Example:
        >>> import torch
        >>> from focused_loss import LinearVariance
        >>> LinearVariance(k=4.0, a=5.0)(torch.tensor([0.0, 0.5, 1.0]))
        tensor([5., 3., 1.])
    """

    def __init__(self, k: float = 4.0, a: float = 5.0) -> None:
        k = real_parameter("LinearVariance", "k", k, above=0.0, float32=True)
        a = real_parameter("LinearVariance", "a", a, float32=True)
        # In float32 too, where the loss is computed: a = 4.0000001 rounds to k = 4 there, and a
        # b_min below float32's smallest normal number makes |d| / b overflow.
        if not (a > k and _float32(a) - _float32(k) >= FLOAT32_TINY):
            raise ValueError(
                f"LinearVariance needs a > k so that b = a - k*c > 0 on [0, 1] (also in float32, "
                f"with a - k at least {FLOAT32_TINY:.3g}), got k={k}, a={a} (the paper uses "
                "a >= k + 1)"
            )
        self.k = k
        self.a = a

    @property
    def b_min(self) -> float:
        return self.a - self.k

    @property
    def b_max(self) -> float:
        return self.a

    def __call__(self, confidence: Tensor, *, complement: Tensor | None = None) -> Tensor:
        """:math:`b(c)`; ``complement``, if given, is :math:`1 - c` computed exactly (e.g.
        ``sigmoid(-logits)``) and is used in place of ``1 - confidence``."""
        # (a - k) + k (1 - c): a - k c would cancel where b is much less than a; a - k is taken
        # in double precision. 1 - c from a rounded c is exact for c >= 1/2 but keeps c's
        # rounding error (at logit 17 in float32 larger than 1 - c itself): the exact
        # complement, when the caller has it, avoids that.
        if complement is None:
            complement = torch.rsub(confidence, 1.0)
        return torch.add(self.b_min, complement, alpha=self.k)

    def grad_log_b(self, confidence: Tensor) -> Tensor:
        if type(self) is not LinearVariance:  # the closed form is of this class's own b(c)
            return super().grad_log_b(confidence)
        return torch.reciprocal(self(confidence)).mul_(-self.k)

    def loss_terms(
        self, confidence: Tensor, *, complement: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor | float]:
        if type(self) is not LinearVariance:
            return super().loss_terms(confidence)
        b = self(confidence, complement=complement)
        inv_b = torch.reciprocal(b)
        return b.log_(), inv_b, inv_b * -self.k

    def scale_and_log(
        self, confidence: Tensor, *, complement: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        if type(self) is not LinearVariance:
            return super().scale_and_log(confidence)
        b = self(confidence, complement=complement)
        return b, torch.log(b)

    def __repr__(self) -> str:
        return f"LinearVariance(k={self.k}, a={self.a})"


class ExponentialVariance(VarianceMap):
    r"""Log-linear map :math:`b(c) = b_{\max} (b_{\min} / b_{\max})^{c}`.

    :math:`\log b` falls linearly from :math:`\log b_{\max}` at :math:`c = 0` to
    :math:`\log b_{\min}` at :math:`c = 1`, so equal steps in confidence scale the error by equal
    factors.

    Args:
        b_min: scale at full confidence, :math:`b_{\min} > 0`.
        b_max: scale at zero confidence, :math:`b_{\max} > b_{\min}`.

    Raises:
        ValueError: unless ``1.2e-38 <= b_min < b_max`` (float32's smallest normal number),
            both finite in float32.

    Example:
        >>> import torch
        >>> from focused_loss import ExponentialVariance
        >>> ExponentialVariance(b_min=1.0, b_max=4.0)(torch.tensor([0.0, 0.5, 1.0]))
        tensor([4., 2., 1.])
    """

    def __init__(self, b_min: float = 1.0, b_max: float = 5.0) -> None:
        # At least float32's smallest normal number: a subnormal b_min makes |d| / b overflow.
        b_min = real_parameter("ExponentialVariance", "b_min", b_min, at_least=FLOAT32_TINY,
                               float32=True)
        b_max = real_parameter("ExponentialVariance", "b_max", b_max, float32=True)
        if not b_min < b_max:
            raise ValueError(
                f"ExponentialVariance needs 0 < b_min < b_max, got b_min={b_min}, b_max={b_max}"
            )
        self._b_min = b_min
        self._b_max = b_max
        self._log_b_max = math.log(b_max)
        self._slope = math.log(b_min) - math.log(b_max)

    @property
    def b_min(self) -> float:
        return self._b_min

    @property
    def b_max(self) -> float:
        return self._b_max

    def _closed_log_b(self, confidence: Tensor) -> Tensor:
        return torch.add(self._log_b_max, confidence, alpha=self._slope)

    def log_b(self, confidence: Tensor) -> Tensor:
        # The closed form is of this class's own b(c): a subclass's __call__ is its map.
        if type(self).__call__ is not ExponentialVariance.__call__:
            return super().log_b(confidence)
        return self._closed_log_b(confidence)

    def __call__(self, confidence: Tensor) -> Tensor:
        # exp of a subclass's own log_b, if it has one; else of the closed form, not of log_b,
        # which would come back here through a subclass's __call__ that calls this one.
        own = type(self).log_b is not ExponentialVariance.log_b
        return torch.exp(self.log_b(confidence) if own else self._closed_log_b(confidence))

    def grad_log_b(self, confidence: Tensor) -> Tensor:
        if type(self) is not ExponentialVariance:
            return super().grad_log_b(confidence)
        return torch.full_like(confidence, self._slope)

    def loss_terms(
        self, confidence: Tensor, *, complement: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor | float]:
        if type(self) is not ExponentialVariance:
            return super().loss_terms(confidence)
        log_b = self.log_b(confidence)
        return log_b, torch.neg(log_b).exp_(), self._slope

    def __repr__(self) -> str:
        return f"ExponentialVariance(b_min={self._b_min}, b_max={self._b_max})"


def _float32(value: float) -> float:
    """``value`` rounded to float32, without a tensor: ``Tensor.item()`` breaks the graph when
    a map is built inside compiled code (the functional losses' default map)."""
    return float(struct.unpack("f", struct.pack("f", value))[0])


_BUILTINS: dict[str, Callable[[], VarianceMap]] = {
    "linear": LinearVariance,
    "exponential": ExponentialVariance,
}
_REGISTRY: Registry[VarianceMap] = Registry("variance map", VarianceMap, _BUILTINS)  # type: ignore[type-abstract]


def available() -> list[str]:
    """Names accepted wherever a variance map may be given as a string.

    Example:
        >>> from focused_loss import variance
        >>> variance.available()
        ['exponential', 'linear']
    """
    return _REGISTRY.available()


def get(name: str) -> VarianceMap:
    """The variance map registered under ``name``, with its default parameters."""
    return _REGISTRY.get(name)


def register(name: str, factory: Callable[[], VarianceMap]) -> None:
    """Make ``name`` stand for the variance map ``factory()`` returns, wherever a map may be given
    as a string; as :func:`focused_loss.priors.register` does for priors (the same rules and
    errors)."""
    _REGISTRY.register(name, factory)


def unregister(name: str) -> None:
    """Remove a name that :func:`register` added; as :func:`focused_loss.priors.unregister` does
    (the built-in ``linear`` and ``exponential`` stay)."""
    _REGISTRY.unregister(name)


def resolve(spec: str | VarianceMap, *, owner: str | None = None) -> VarianceMap:
    """Return a :class:`VarianceMap` given one or its registered name. Errors start with ``owner``
    (the caller that was given ``spec``), if given."""
    return _REGISTRY.resolve(spec, owner=owner)
