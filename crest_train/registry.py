"""One generic registry for every pluggable kind (tasks, experts, policies, algos, ...).

A registry maps names to objects (classes or factories). Registration is a decorator or a call;
a lookup miss raises ``ValueError("unknown <kind> '<name>'; known: a, b, c")``. A registry may
be filled lazily (``loader`` imports the modules that register, on the first lookup) and may
resolve families of names too many to list (``add_resolver``: LIBERO's ``libero_<suite>/<i>``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator


class Registry[T]:
    """Name -> object, with a listing, a factory and a miss that names the known entries.

    Args:
        kind: what the entries are, for error messages (``algo``, ``perturbation family``).
        loader: called once before the first lookup or listing (imports the registering
            modules); None when entries register at import of the registry's own module.
    """

    def __init__(self, kind: str, loader: Callable[[], object] | None = None):
        self.kind = kind
        self._entries: dict[str, T] = {}
        self._resolvers: list[tuple[str, Callable[[str], T | None]]] = []
        self._loader = loader

    def _load(self) -> None:
        if self._loader is not None:
            loader, self._loader = self._loader, None
            loader()

    def register(self, name: str, obj: T | None = None):
        """Register ``obj`` under ``name``; without ``obj``, a decorator that registers.

        Raises:
            ValueError: ``name`` is registered already.
        """

        def add(o: T) -> T:
            if name in self._entries:
                raise ValueError(f"{self.kind} '{name}' registered twice")
            self._entries[name] = o
            return o

        return add if obj is None else add(obj)

    def add_resolver(self, pattern: str):
        """Decorator: ``resolver(name) -> entry or None`` for names not registered.

        Args:
            pattern: the names it resolves, for error messages (``libero_<suite>/<i>``).
        """

        def deco(resolver: Callable[[str], T | None]) -> Callable[[str], T | None]:
            self._resolvers.append((pattern, resolver))
            return resolver

        return deco

    def known(self) -> list[str]:
        """Sorted registered names (resolved families are not listed)."""
        self._load()
        return sorted(self._entries)

    def patterns(self) -> list[str]:
        """The name patterns the resolvers accept."""
        self._load()
        return [p for p, _ in self._resolvers]

    def find(self, name: str) -> T | None:
        """The entry of ``name`` (registered, else resolved), or None."""
        self._load()
        if name in self._entries:
            return self._entries[name]
        for _, resolver in self._resolvers:
            found = resolver(name)
            if found is not None:
                return found
        return None

    def get(self, name: str) -> T:
        """The entry of ``name``.

        Raises:
            ValueError: ``unknown <kind> '<name>'; known: ...`` (and the resolvers' patterns).
        """
        found = self.find(name)
        if found is None:
            known = ", ".join([*self.known(), *self.patterns()])
            raise ValueError(f"unknown {self.kind} '{name}'; known: {known}")
        return found

    def make(self, name: str, *args, **kwargs):
        """Call the entry of ``name`` (a class or factory) with the arguments."""
        return self.get(name)(*args, **kwargs)  # type: ignore[operator]

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and self.find(name) is not None

    def __iter__(self) -> Iterator[str]:
        return iter(self.known())

    def __len__(self) -> int:
        return len(self.known())

    def items(self) -> list[tuple[str, T]]:
        """(name, entry) pairs of the registered names, sorted."""
        self._load()
        return sorted(self._entries.items())
