r"""Confidence priors :math:`p(c)` on :math:`[0, 1]`.

The focused losses add :math:`-\log p(c)` per element. A prior needs two things:

* :meth:`Prior.neg_log_prob <focused_loss.Prior.neg_log_prob>` - :math:`-\log p(c)` up to the
  normalising constant, computed from the logits :math:`\ell` with
  :math:`\log c = \operatorname{logsigmoid}(\ell)` and
  :math:`\log(1 - c) = \operatorname{logsigmoid}(-\ell)` when they are given (finite for any finite
  logit, where :math:`\log(\operatorname{sigmoid}(\ell))` underflows to :math:`-\infty`);
* :attr:`Prior.log_normalizer <focused_loss.Prior.log_normalizer>` - :math:`\log Z` with
  :math:`p(c) = \tilde p(c) / Z`, added by ``full=True`` so that the loss is an exact negative
  log-likelihood.

Write your own prior by subclassing :class:`Prior`;
:meth:`Prior.grad_neg_log_prob <focused_loss.Prior.grad_neg_log_prob>` has a generic autograd
default that built-in priors replace with closed forms.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable

import torch
from torch import Tensor

from ._checks import FLOAT32_MAX, real_parameter
from ._derivative import elementwise_derivative
from ._registry import Registry

__all__ = [
    "BetaPrior",
    "PowerPrior",
    "Prior",
    "UniformPrior",
    "available",
    "get",
    "register",
    "unregister",
    "resolve",
]


class Prior(ABC):
    """Interface of a confidence prior, applied elementwise.

    The built-in priors compute :meth:`grad_neg_log_prob` and :meth:`loss_terms` in closed form
    for their own :meth:`neg_log_prob` only: in a subclass they fall back to the generic
    versions here (autograd of :meth:`neg_log_prob`), so a subclass that changes the value gets
    matching gradients, and may override the others again for speed.

    A prior is not an :class:`~torch.nn.Module`: the built-in ones take plain numbers (a tensor
    or ``nn.Parameter`` is refused), which stay fixed during training.
    """

    @abstractmethod
    def neg_log_prob(self, confidence: Tensor, *, logits: Tensor | None = None) -> Tensor:
        r"""Unnormalised :math:`-\log \tilde p(c)`.

        Args:
            confidence: :math:`c \in [0, 1]`; ignored for the value when ``logits`` is given
                (then ``confidence == sigmoid(logits)``).
            logits: optional :math:`\ell` with :math:`c = \sigma(\ell)`, for stable logs.
        """

    @property
    @abstractmethod
    def log_normalizer(self) -> float:
        r""":math:`\log Z`, with :math:`\tilde p(c) = Z\, p(c)`, so that
        :math:`-\log p(c) = -\log \tilde p(c) + \log Z`."""

    def grad_neg_log_prob(self, confidence: Tensor, *, logits: Tensor | None = None) -> Tensor:
        """Derivative of :meth:`neg_log_prob` with respect to ``logits`` if they are given, else
        with respect to ``confidence``.

        The default uses autograd (forward mode under :func:`torch.compile`); built-in priors
        override it with the closed form.
        """
        if logits is None:
            return elementwise_derivative(self.neg_log_prob, confidence)
        return elementwise_derivative(
            lambda z: self.neg_log_prob(torch.sigmoid(z), logits=z), logits)

    def loss_terms(
        self,
        confidence: Tensor,
        *,
        logits: Tensor | None = None,
        complement: Tensor | None = None,
        need_grad: bool = True,
    ) -> tuple[Tensor | float, Tensor | float | None]:
        """:meth:`neg_log_prob` and (if ``need_grad``) :meth:`grad_neg_log_prob` in one call.

        The fused losses call this once per chunk. ``complement`` is :math:`1 - c` computed
        without cancellation (``sigmoid(-logits)``), given together with ``logits``. Either term
        may be a Python float when it is constant. Override it to share work between the terms.
        """
        value = self.neg_log_prob(confidence, logits=logits)
        grad = self.grad_neg_log_prob(confidence, logits=logits) if need_grad else None
        return value, grad


class PowerPrior(Prior):
    r"""The paper's prior :math:`p(c) = (\gamma + 1)\, c^{\gamma}`.

    :math:`-\log \tilde p(c) = -\gamma \log c`, and :math:`\log Z = -\log(\gamma + 1)`. Larger
    :math:`\gamma` pushes confidences up, so fewer pixels are given up on.

    Args:
        gamma: exponent :math:`\gamma \ge 0`; ``0`` is :class:`UniformPrior`.

    Raises:
        ValueError: if ``gamma`` is negative or not finite.

    Example:
        >>> import torch
        >>> from focused_loss import PowerPrior
        >>> PowerPrior(gamma=2.0).neg_log_prob(torch.tensor([1.0, 0.5]))
        tensor([-0.0000, 1.3863])
    """

    def __init__(self, gamma: float = 1.0) -> None:
        self.gamma = real_parameter(type(self).__name__, "gamma", gamma, at_least=0.0, float32=True)

    @property
    def log_normalizer(self) -> float:
        return -math.log1p(self.gamma)

    def neg_log_prob(self, confidence: Tensor, *, logits: Tensor | None = None) -> Tensor:
        if logits is not None:
            return torch.nn.functional.logsigmoid(logits).mul_(-self.gamma)
        # xlogy keeps 0 * log 0 = 0 for gamma = 0.
        return torch.xlogy(self.gamma, confidence).neg_()

    def grad_neg_log_prob(self, confidence: Tensor, *, logits: Tensor | None = None) -> Tensor:
        if type(self) is not PowerPrior:  # a subclass may change the value (see Prior)
            return super().grad_neg_log_prob(confidence, logits=logits)
        if logits is not None:
            # d/dl [-gamma log sigmoid(l)] = -gamma (1 - sigmoid(l)) = -gamma sigmoid(-l)
            return torch.sigmoid(-logits).mul_(-self.gamma)
        return torch.reciprocal(confidence).mul_(-self.gamma)

    def loss_terms(self, confidence, *, logits=None, complement=None, need_grad=True):
        if type(self) is not PowerPrior or logits is None or complement is None:
            return super().loss_terms(confidence, logits=logits, need_grad=need_grad)
        return _neg_log_sigmoid(logits, confidence, complement).mul_(self.gamma), (
            complement * -self.gamma if need_grad else None
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(gamma={self.gamma})"


class UniformPrior(PowerPrior):
    """Uniform prior on :math:`[0, 1]` (:math:`\\gamma = 0`), the Kendall & Gal special case.

    The prior term is zero; the loss is then the plain heteroscedastic likelihood.

    Example:
        >>> import torch
        >>> from focused_loss import UniformPrior
        >>> UniformPrior().neg_log_prob(torch.tensor([0.0, 0.3]))
        tensor([0., 0.])
    """

    def __init__(self) -> None:
        super().__init__(gamma=0.0)

    def neg_log_prob(self, confidence: Tensor, *, logits: Tensor | None = None) -> Tensor:
        return torch.zeros_like(confidence if logits is None else logits)

    def grad_neg_log_prob(self, confidence: Tensor, *, logits: Tensor | None = None) -> Tensor:
        if type(self) is not UniformPrior:
            return super().grad_neg_log_prob(confidence, logits=logits)
        return torch.zeros_like(confidence if logits is None else logits)

    def loss_terms(self, confidence, *, logits=None, complement=None, need_grad=True):
        if type(self) is not UniformPrior:
            return super().loss_terms(confidence, logits=logits, complement=complement,
                                      need_grad=need_grad)
        return 0.0, (0.0 if need_grad else None)

    def __repr__(self) -> str:
        return "UniformPrior()"


class BetaPrior(Prior):
    r"""Beta prior :math:`p(c) = c^{\alpha - 1} (1 - c)^{\beta - 1} / B(\alpha, \beta)`.

    ``BetaPrior(gamma + 1, 1)`` equals ``PowerPrior(gamma)``; :math:`\beta > 1` additionally keeps
    confidences away from exactly 1.

    Args:
        alpha: :math:`\alpha > 0`.
        beta: :math:`\beta > 0`.

    Raises:
        ValueError: unless both parameters are positive and finite, and small enough for the
            log normaliser :math:`\log B(\alpha, \beta)` to be a finite float.

    Example:
        >>> import torch
        >>> from focused_loss import BetaPrior
        >>> BetaPrior(alpha=2.0, beta=2.0).neg_log_prob(torch.tensor([0.5]))
        tensor([1.3863])
    """

    def __init__(self, alpha: float = 2.0, beta: float = 1.0) -> None:
        self.alpha = real_parameter("BetaPrior", "alpha", alpha, above=0.0, float32=True)
        self.beta = real_parameter("BetaPrior", "beta", beta, above=0.0, float32=True)
        # Finite in float32, where the loss adds it (full=True). math.lgamma cannot overflow here:
        # alpha + beta is at most twice float32's largest number.
        log_z = self.log_normalizer
        if not abs(log_z) <= FLOAT32_MAX:
            raise ValueError(f"BetaPrior: alpha={self.alpha} and beta={self.beta} are too large "
                             "for a finite log normaliser in float32")

    @property
    def log_normalizer(self) -> float:
        a, b = self.alpha, self.beta
        return math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b)

    def neg_log_prob(self, confidence: Tensor, *, logits: Tensor | None = None) -> Tensor:
        am1, bm1 = self.alpha - 1.0, self.beta - 1.0
        if logits is not None:
            # A term whose coefficient is 0 is left out, as xlogy does for probabilities: at an
            # infinite logit it would be 0 * logsigmoid(-inf) = NaN.
            value = None
            for coefficient, z in ((am1, logits), (bm1, torch.neg(logits))):
                if coefficient != 0.0:
                    term = torch.nn.functional.logsigmoid(z).mul_(-coefficient)
                    value = term if value is None else value.add_(term)
            return torch.zeros_like(logits) if value is None else value
        return torch.xlogy(am1, confidence).add_(torch.xlogy(bm1, 1.0 - confidence)).neg_()

    def grad_neg_log_prob(self, confidence: Tensor, *, logits: Tensor | None = None) -> Tensor:
        if type(self) is not BetaPrior:
            return super().grad_neg_log_prob(confidence, logits=logits)
        am1, bm1 = self.alpha - 1.0, self.beta - 1.0
        if logits is not None:
            # d/dl: -(alpha-1)(1 - c) + (beta-1) c, with c = sigmoid(l)
            return torch.sigmoid(-logits).mul_(-am1).add_(torch.sigmoid(logits).mul_(bm1))
        return torch.reciprocal(confidence).mul_(-am1).add_(
            torch.reciprocal(1.0 - confidence).mul_(bm1)
        )

    def __repr__(self) -> str:
        return f"BetaPrior(alpha={self.alpha}, beta={self.beta})"


def _neg_log_sigmoid(logits: Tensor, confidence: Tensor, complement: Tensor) -> Tensor:
    """-log sigmoid(l) from l, c = sigmoid(l) and 1 - c = sigmoid(-l), as
    max(-l, 0) - log(max(c, 1 - c)): the log's argument, sigmoid(|l|), lies in [1/2, 1], so this
    is accurate for every finite l, and much cheaper on CPU than logsigmoid (which also fills a
    buffer for its own backward)."""
    return torch.maximum(confidence, complement).log_().sub_(logits.neg().clamp_min_(0.0)).neg_()


_BUILTINS: dict[str, Callable[[], Prior]] = {
    "power": PowerPrior,
    "uniform": UniformPrior,
    "beta": BetaPrior,
}
_REGISTRY: Registry[Prior] = Registry("prior", Prior, _BUILTINS)  # type: ignore[type-abstract]


def available() -> list[str]:
    """Names accepted wherever a prior may be given as a string.

    Example:
        >>> from focused_loss import priors
        >>> priors.available()
        ['beta', 'power', 'uniform']
    """
    return _REGISTRY.available()


def get(name: str) -> Prior:
    """The prior registered under ``name``, with its default parameters."""
    return _REGISTRY.get(name)


def register(name: str, factory: Callable[[], Prior]) -> None:
    """Make ``name`` stand for the prior ``factory()`` returns, wherever a prior
    may be given as a string (:func:`get`, the losses, :func:`~focused_loss.optimal_confidence`).

    ``factory`` is called with no arguments at every lookup: a class with defaults, or a
    ``lambda`` that fixes parameters. Names are global to the process, and registering one twice
    is refused (:func:`unregister` first to replace one). :doc:`/extending` has an example.

    Raises:
        TypeError: ``name`` is not a non-empty str, or ``factory`` is not callable.
        ValueError: ``name`` is already registered.
    """
    _REGISTRY.register(name, factory)


def unregister(name: str) -> None:
    """Remove a name that :func:`register` added, e.g. to register it again with other
    parameters (a notebook cell run twice).

    Raises:
        ValueError: ``name`` is built in (``power``, ``uniform``, ``beta``) or not registered.
    """
    _REGISTRY.unregister(name)


def resolve(spec: str | Prior, *, owner: str | None = None) -> Prior:
    """Return a :class:`Prior` given one or its registered name. Errors start with ``owner``
    (the caller that was given ``spec``), if given."""
    return _REGISTRY.resolve(spec, owner=owner)
