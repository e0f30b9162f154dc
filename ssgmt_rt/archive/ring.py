"""A preallocated ring of full-rate telemetry rows (the black box, and the pre-trigger window of
``ssgmt capture``): fixed memory, appending never allocates, the oldest rows are overwritten."""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np


class Ring:
    def __init__(self, columns: Iterable[tuple[str, str]], capacity: int):
        if capacity < 1:
            raise ValueError(f"ring capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.dtypes = {name: np.dtype(dt) for name, dt in columns}
        if "tick" not in self.dtypes:
            raise ValueError("a ring needs the tick column")
        self.buf = {name: np.zeros(self.capacity, dtype=dt) for name, dt in self.dtypes.items()}
        self.head = 0  # next slot written
        self.count = 0  # rows held (<= capacity)

    def clear(self) -> None:
        self.head = 0
        self.count = 0

    def append(self, cols: Mapping[str, np.ndarray]) -> None:
        """Append the rows of ``cols`` (every ring column must be there; others are ignored)."""
        n = len(cols["tick"])
        if n == 0:
            return
        if n > self.capacity:  # only the newest fit
            cols = {k: v[n - self.capacity :] for k, v in cols.items()}
            n = self.capacity
        first = min(n, self.capacity - self.head)
        for name, buf in self.buf.items():
            src = cols[name]
            buf[self.head : self.head + first] = src[:first]
            if first < n:
                buf[: n - first] = src[first:]
        self.head = (self.head + n) % self.capacity
        self.count = min(self.capacity, self.count + n)

    def _order(self) -> np.ndarray:
        start = (self.head - self.count) % self.capacity
        return (start + np.arange(self.count)) % self.capacity

    @property
    def first_tick(self) -> int | None:
        return None if self.count == 0 else int(self.buf["tick"][(self.head - self.count) % self.capacity])

    @property
    def last_tick(self) -> int | None:
        return None if self.count == 0 else int(self.buf["tick"][(self.head - 1) % self.capacity])

    def window(self, tick_lo: int, tick_hi: int) -> dict[str, np.ndarray]:
        """Copies of the rows with ``tick_lo <= tick < tick_hi``, oldest first."""
        idx = self._order()
        ticks = self.buf["tick"][idx]
        keep = idx[(ticks >= tick_lo) & (ticks < tick_hi)]
        return {name: buf[keep].copy() for name, buf in self.buf.items()}

    def all(self) -> dict[str, np.ndarray]:
        idx = self._order()
        return {name: buf[idx].copy() for name, buf in self.buf.items()}
