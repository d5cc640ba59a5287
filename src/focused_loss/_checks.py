"""One place for the checks of scalar parameters, so every constructor refuses bad values alike.

Each check names the parameter and the value it got, and refuses NaN and infinity before any
range test (``nan > 0`` is False, but ``inf > 0`` is True and would slip through).
"""

from __future__ import annotations

import math
import numbers

__all__ = ["real_parameter"]


def real_parameter(
    owner: str,
    name: str,
    value: object,
    *,
    above: float | None = None,
    at_least: float | None = None,
) -> float:
    """``value`` as a finite float, checked against an open (``above``) or closed (``at_least``)
    lower bound.

    Raises:
        TypeError: ``value`` is not a real number (a bool counts as none).
        ValueError: ``value`` is NaN, infinite, or below the bound.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{owner}: {name} must be a real number, got {type(value).__name__}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{owner}: {name} must be finite, got {name}={number}")
    if above is not None and not number > above:
        raise ValueError(f"{owner} needs {name} > {above:g}, got {name}={number}")
    if at_least is not None and not number >= at_least:
        raise ValueError(f"{owner} needs {name} >= {at_least:g}, got {name}={number}")
    return number
