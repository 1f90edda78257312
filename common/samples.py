"""Percentiles of a long stream in constant memory: what a service keeps of its per-tick
timings for its exit summary, whatever the episode's length."""

from __future__ import annotations

import numpy as np


class Reservoir:
    """A uniform random sample of at most ``size`` values of a stream (algorithm R, by batch),
    with the exact count and maximum: percentiles in constant memory."""

    def __init__(self, size: int, seed: int = 0) -> None:
        self.values = np.empty(size)
        self.n = 0
        self.max = -np.inf
        self._rng = np.random.default_rng(seed)

    def add(self, x: np.ndarray) -> None:
        """Account for the values ``x``."""
        if not x.size:
            return
        self.max = max(self.max, float(x.max()))
        size = self.values.size
        take = min(max(size - self.n, 0), x.size)
        self.values[self.n : self.n + take] = x[:take]
        rest = x[take:]
        if rest.size:  # value i of the stream replaces a random kept one with p = size / (i+1)
            i = self.n + take + np.arange(rest.size)
            j = (self._rng.random(rest.size) * (i + 1)).astype(np.int64)
            keep = j < size
            self.values[j[keep]] = rest[keep]
        self.n += x.size

    def sample(self) -> np.ndarray:
        """The values kept."""
        return self.values[: min(self.n, self.values.size)]


class Durations:
    """Durations [s] appended one per tick (a list append: cheap on the 1 kHz path), folded by
    chunks into a :class:`Reservoir`; the count over ``over_s``, the count and the maximum are
    exact. Memory is bounded by ``size + chunk`` values over any episode length."""

    def __init__(self, size: int = 100_000, chunk: int = 4096, over_s: float = 0.002) -> None:
        self._chunk: list[float] = []
        self._chunk_len = chunk
        self._res = Reservoir(size)
        self.over_s = over_s
        self.over = 0

    def append(self, x: float) -> None:
        """Account for one duration [s]."""
        chunk = self._chunk
        chunk.append(x)
        if len(chunk) >= self._chunk_len:
            self._fold()

    def _fold(self) -> None:
        if self._chunk:
            a = np.asarray(self._chunk, dtype=float)
            self.over += int(np.count_nonzero(a > self.over_s))
            self._res.add(a)
            self._chunk.clear()

    @property
    def kept(self) -> int:
        """Values held in memory (at most ``size + chunk``)."""
        return min(self._res.n, self._res.values.size) + len(self._chunk)

    def __len__(self) -> int:
        return self._res.n + len(self._chunk)

    def percentiles_us(self) -> dict[str, float | None]:
        """p50 / p99 (of the sample) and max (exact) in µs, rounded to 0.1 µs; None each when
        empty (the services' summary lines are strict JSON: no NaN)."""
        self._fold()
        a = self._res.sample() * 1e6
        if a.size == 0:
            return {"p50_us": None, "p99_us": None, "max_us": None}
        return {
            "p50_us": round(float(np.percentile(a, 50)), 1),
            "p99_us": round(float(np.percentile(a, 99)), 1),
            "max_us": round(self._res.max * 1e6, 1),
        }
