"""A tiny explicit name -> factory registry shared by priors and variance maps."""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """Maps short names to zero-argument factories of one kind of pluggable object.

    Args:
        kind: what the registry holds (``"prior"``, ``"variance map"``), used in error messages.
        base: the class every registered or passed-in object must be an instance of.
    """

    def __init__(self, kind: str, base: type[T]) -> None:
        self._kind = kind
        self._base = base
        self._factories: dict[str, Callable[[], T]] = {}

    def register(self, name: str, factory: Callable[[], T]) -> None:
        """Register ``factory`` (called with no arguments) under ``name``."""
        if name in self._factories:
            raise ValueError(f"{self._kind} {name!r} is already registered")
        self._factories[name] = factory

    def available(self) -> list[str]:
        """Sorted names that :meth:`get` accepts."""
        return sorted(self._factories)

    def get(self, name: str) -> T:
        """A fresh default instance of the object registered under ``name``."""
        try:
            factory = self._factories[name]
        except KeyError:
            raise ValueError(
                f"unknown {self._kind} {name!r}; available: {', '.join(self.available())}"
            ) from None
        return factory()

    def resolve(self, spec: str | T) -> T:
        """Return ``spec`` itself if it is already an instance, else look the name up."""
        if isinstance(spec, str):
            return self.get(spec)
        if isinstance(spec, self._base):
            return spec
        raise TypeError(
            f"expected a {self._kind} name or a {self._base.__name__} instance, "
            f"got {type(spec).__name__}"
        )
