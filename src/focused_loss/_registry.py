"""A tiny explicit name -> factory registry shared by priors and variance maps."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """Maps short names to zero-argument factories of one kind of pluggable object.

    Args:
        kind: what the registry holds (``"prior"``, ``"variance map"``), used in error messages.
        base: the class every registered or passed-in object must be an instance of.
        builtins: the library's own names and factories, which :meth:`unregister` keeps.
    """

    def __init__(self, kind: str, base: type[T], builtins: Mapping[str, Callable[[], T]]) -> None:
        self._kind = kind
        self._base = base
        self._builtins = frozenset(builtins)
        self._factories: dict[str, Callable[[], T]] = dict(builtins)

    def register(self, name: str, factory: Callable[[], T]) -> None:
        """Register ``factory`` (called with no arguments) under ``name``."""
        if not isinstance(name, str) or not name:
            raise TypeError(f"a {self._kind} name must be a non-empty str, got {name!r}")
        if not callable(factory):
            raise TypeError(f"{self._kind} {name!r}: the factory must be callable, got "
                            f"{type(factory).__name__}")
        if name in self._factories:
            raise ValueError(f"{self._kind} {name!r} is already registered")
        self._factories[name] = factory

    def unregister(self, name: str) -> None:
        """Remove a name that :meth:`register` added (the library's own names stay)."""
        if name in self._builtins:
            raise ValueError(f"{self._kind} {name!r} is built in and cannot be unregistered")
        if name not in self._factories:
            raise ValueError(f"{self._kind} {name!r} is not registered; registered: "
                             f"{', '.join(self.available())}")
        del self._factories[name]

    def available(self) -> list[str]:
        """Sorted names that :meth:`get` accepts."""
        return sorted(self._factories)

    def get(self, name: str, *, owner: str | None = None) -> T:
        """A fresh default instance of the object registered under ``name``; errors start with
        ``owner`` (the function or class that was given the name), if given."""
        prefix = "" if owner is None else f"{owner}: "
        if not isinstance(name, str):
            raise TypeError(f"{prefix}a {self._kind} name must be a str, got "
                            f"{type(name).__name__}")
        try:
            factory = self._factories[name]
        except KeyError:
            raise ValueError(
                f"{prefix}unknown {self._kind} {name!r}; available: "
                f"{', '.join(self.available())}"
            ) from None
        made = factory()
        if not isinstance(made, self._base):  # a user's factory: caught here, not in a kernel
            raise TypeError(f"{prefix}the {self._kind} registered as {name!r} made a "
                            f"{type(made).__name__}, not a {self._base.__name__}")
        return made

    def resolve(self, spec: str | T, *, owner: str | None = None) -> T:
        """Return ``spec`` itself if it is already an instance, else look the name up."""
        if isinstance(spec, str):
            return self.get(spec, owner=owner)
        if isinstance(spec, self._base):
            return spec
        prefix = "" if owner is None else f"{owner}: "
        if isinstance(spec, type) and issubclass(spec, self._base):  # the class, not an object
            got = f"the class {spec.__name__} itself; pass an instance, {spec.__name__}(...)"
        else:
            got = type(spec).__name__
        raise TypeError(
            f"{prefix}expected a {self._kind} name or a {self._base.__name__} instance, got {got}"
        )
