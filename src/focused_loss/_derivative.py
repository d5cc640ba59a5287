"""The derivative of a user's elementwise function, for the generic defaults of priors and maps."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["elementwise_derivative"]


def elementwise_derivative(fn: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """``d fn(x)_i / d x_i`` of an elementwise ``fn``, without a graph to the caller's ``x``.

    Eagerly by autograd. While compiling by forward-mode AD instead: Dynamo cannot trace
    ``torch.autograd.grad``, and inside the losses' checkpoint region its saved tensors would
    replay the region (``torch.func.grad`` refuses such hooks); forward mode saves nothing.
    """
    x = x.detach()
    if torch.compiler.is_compiling():
        return torch.func.jvp(fn, (x,), (torch.ones_like(x),))[1]
    with torch.enable_grad():
        x.requires_grad_(True)
        value = fn(x)
        if not value.requires_grad:  # no graph to x: a flat prior, a constant map
            return torch.zeros_like(x)
        # materialize_grads: a value with a graph that bypasses x has a zero derivative too.
        (grad,) = torch.autograd.grad(value.sum(), x, materialize_grads=True)
    return grad
