"""A small in-memory cache of results computed from arrays, keyed by their content.

A build registers one reference onto every scan, from several threads at once: what depends
on the reference alone (its registration copy, its curvature) is computed once, by the first
thread that asks, while the others wait for it.
"""

from __future__ import annotations

import hashlib
import threading
from typing import Callable, Hashable

import numpy as np

from mmbuild.errors import InputError

__all__ = ["ContentCache", "content_key"]


def content_key(*arrays: np.ndarray) -> str:
    """A 128-bit hash (hex) of the arrays' dtypes, shapes and bytes.

    Parameters
    ----------
    *arrays : array_like
        Any number of arrays (``None`` allowed, hashed as a marker).

    Returns
    -------
    str
    """
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        if a is None:
            h.update(b"none;")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class ContentCache:
    """The results of the last ``size`` keys, each computed once even when asked for by
    several threads at once (thread-safe).

    Parameters
    ----------
    size : int
        Entries kept (the oldest is dropped first).
    """

    def __init__(self, size: int):
        if int(size) < 1:
            raise InputError("size", f"must be at least 1, got {size}")
        self.size = int(size)
        self._lock = threading.Lock()
        self._items: dict = {}
        self._pending: dict = {}

    def get(self, key: Hashable, compute: Callable[[], object]):
        """The value kept for ``key``, else ``compute()`` (stored before it is returned; a
        second thread asking for the same key meanwhile waits for it rather than computing it
        again; an exception is raised to the caller that computed, and nothing is stored)."""
        with self._lock:
            if key in self._items:
                return self._items[key]
            gate = self._pending.setdefault(key, threading.Lock())
        with gate:
            with self._lock:
                if key in self._items:
                    return self._items[key]
            try:
                value = compute()
                with self._lock:
                    while len(self._items) >= self.size:
                        self._items.pop(next(iter(self._items)))
                    self._items[key] = value
            finally:
                with self._lock:
                    self._pending.pop(key, None)
        return value

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def clear(self) -> None:
        """Forget every kept value."""
        with self._lock:
            self._items.clear()
