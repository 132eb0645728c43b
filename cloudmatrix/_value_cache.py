"""A few per-cloud results kept between relights, keyed by the values of the arrays (and
scalars) they were made from, never by object identity: an array changed in place is a new
cloud. The entry used longest ago goes first (a scene's clouds relit in turn each keep theirs).
Used by the light gradients' geometry, the own layer's
pairs and the fixed sky."""

from __future__ import annotations

import threading

import numpy as np


class ValueCache:
    def __init__(self, kept: int):
        self.kept = kept
        self._entries: list = []
        self._lock = threading.Lock()  # the fixed sky's worker thread and the caller's

    def __len__(self) -> int:
        return len(self._entries)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()

    def get(self, arrays, scalars=()):
        """The value stored for arrays equal (shape and values) to ``arrays`` and equal
        ``scalars``, or None."""
        with self._lock:
            entries = list(self._entries)
        for entry in entries:
            kept_arrays, kept_scalars, value = entry
            if kept_scalars == tuple(scalars) and all(
                    _equal(a, b) for a, b in zip(kept_arrays, arrays, strict=True)):
                self._touch(entry)
                return value
        return None

    def _touch(self, entry) -> None:
        with self._lock:  # by identity: entries hold arrays, whose == is elementwise
            at = [i for i, kept in enumerate(self._entries) if kept is entry]
            if at:  # (another thread may have dropped it)
                self._entries.append(self._entries.pop(at[0]))

    def put(self, arrays, scalars, value) -> list:
        """Keep ``value`` under copies of ``arrays`` and ``scalars``, dropping the entry used
        longest ago; returns the values dropped (their memory may be reused)."""
        entry = (tuple(np.array(a, copy=True) for a in arrays), tuple(scalars), value)
        dropped = []
        with self._lock:
            while len(self._entries) >= self.kept:
                dropped.append(self._entries.pop(0)[2])
            self._entries.append(entry)
        return dropped


def _equal(a, b) -> bool:
    """np.array_equal, after a look at three elements: a new cloud (even one moved by a hair)
    differs there, and a frame's ~36 lookups each compared whole (N, 3) arrays (~7 ms at 24k)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    if a.size and any(a.flat[i] != b.flat[i] for i in (0, a.size // 2, a.size - 1)):
        return False
    return np.array_equal(a, b)
