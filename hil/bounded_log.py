"""A detail log of bounded size: the first N entries and the last N, with an unbounded count.

A rig runs for hours and bad traffic may come every cycle, so a list of every rejected frame
or event would grow with the run. :class:`BoundedLog` keeps the first ``first`` entries (what
started it) and the most recent ``last`` (what is going on now), counts every entry
(``total``) and how many were left out between the two (``dropped``). It reads like the list
of the kept entries (``len``, indexing, slicing, iteration, ``==`` against a list), so code
that printed or compared the old lists reads it unchanged.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator, Sequence
from typing import Any, Generic, TypeVar, overload

T = TypeVar("T")

DETAIL_KEEP = 1000
"""Entries kept at each end of the nodes' rejection and event logs (the counts are exact)."""


class BoundedLog(Sequence[T], Generic[T]):
    """The first ``first`` and the last ``last`` of the entries appended; ``total`` counts all."""

    __slots__ = ("_first", "_last", "first_n", "total")

    def __init__(self, first: int = DETAIL_KEEP, last: int = DETAIL_KEEP) -> None:
        if first < 0 or last < 0:
            raise ValueError(f"bounded log: first {first} and last {last} must be >= 0")
        self.first_n = first
        self._first: list[T] = []
        self._last: deque[T] = deque(maxlen=last)
        self.total = 0

    def append(self, entry: T) -> None:
        self.total += 1
        if len(self._first) < self.first_n:
            self._first.append(entry)
        elif self._last.maxlen:
            self._last.append(entry)

    @property
    def dropped(self) -> int:
        """Entries counted but no longer kept (between the first and the last ones)."""
        return self.total - len(self._first) - len(self._last)

    def __len__(self) -> int:
        return len(self._first) + len(self._last)

    def __iter__(self) -> Iterator[T]:
        yield from self._first
        yield from self._last

    @overload
    def __getitem__(self, index: int) -> T: ...

    @overload
    def __getitem__(self, index: slice) -> list[T]: ...

    def __getitem__(self, index: int | slice) -> T | list[T]:
        if isinstance(index, slice):
            return list(self)[index]
        n = len(self)
        i = index + n if index < 0 else index
        if not 0 <= i < n:
            raise IndexError(f"bounded log index {index} out of range ({n} kept)")
        head = len(self._first)
        return self._first[i] if i < head else self._last[i - head]

    def __eq__(self, other: object) -> bool:
        if isinstance(other, BoundedLog | list | tuple):
            return list(self) == list(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]  # mutable, like a list

    def __repr__(self) -> str:
        return f"BoundedLog({list(self)!r}, total={self.total})"

    def summary(self) -> dict[str, Any]:
        """What a statistics file shows: the count, what was left out, the kept entries."""
        return {"total": self.total, "dropped": self.dropped, "kept": list(self)}
