"""The one registry pattern: named entries of one kind (encoders, text encoders, simulators).

A :class:`Registry` maps names to entries, refuses a name registered twice and answers an unknown name with one
error naming the closest registered names (``unknown encoder 'vjepa21_vitl16': did you mean 'vjepa2_1_vitl16'?``).
A registry whose entries are registered by modules imported on first use takes a ``load`` callable, run once before
the first lookup.  This module imports nothing else of ``vjepa_wam``.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """Entries of one ``kind`` by name.

    Args:
        kind: what an entry is, as error messages name it (``"encoder"``, ``"text encoder"``, ``"sim env"``).
        load: called once before the first lookup (imports the modules that register entries); None: nothing to load.
    """

    def __init__(self, kind: str, load: Callable[[], None] | None = None) -> None:
        self.kind = kind
        self._entries: dict[str, T] = {}
        self._load = load

    def _ensure_loaded(self) -> None:
        if self._load is not None:
            load, self._load = self._load, None
            load()

    def register(self, name: str, entry: T) -> T:
        """Adds ``entry`` as ``name`` and returns it; a name registered twice raises ValueError."""
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is already registered: pick another name")
        self._entries[name] = entry
        return entry

    def names(self) -> list[str]:
        """Every registered name, sorted."""
        self._ensure_loaded()
        return sorted(self._entries)

    def entries(self) -> Iterator[T]:
        """Every entry, in name order."""
        return (self._entries[name] for name in self.names())

    def __contains__(self, name: object) -> bool:
        self._ensure_loaded()
        return name in self._entries

    def get(self, name: str) -> T:
        """The entry of ``name``; an unknown name raises ValueError naming the closest registered names."""
        self._ensure_loaded()
        if name not in self._entries:
            raise ValueError(self.unknown(name))
        return self._entries[name]

    def unknown(self, name: str) -> str:
        """The message for an unknown ``name``: the closest registered names, else all of them."""
        names = self.names()
        close = difflib.get_close_matches(str(name), names, n=3, cutoff=0.3)
        if close:
            return f"unknown {self.kind} {name!r}: did you mean {' or '.join(map(repr, close))}? (registered: " \
                   f"{', '.join(names)})"
        return f"unknown {self.kind} {name!r}: registered are {', '.join(names) or 'none'}"
