"""What every bench reports: percentiles of timed samples and how loaded the machine was."""

from __future__ import annotations

import os

import numpy as np


def percentiles_us(samples_ns: list[int] | np.ndarray) -> dict[str, float]:
    """p50 / p99 / max [µs] and the count of samples given in [ns] (nearest-rank percentiles)."""
    a = np.sort(np.asarray(samples_ns, dtype=float)) / 1e3
    n = a.size
    if n == 0:
        return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan"), "n": 0}
    return {
        "p50_us": float(a[n // 2]),
        "p99_us": float(a[min(n - 1, int(n * 0.99))]),
        "max_us": float(a[-1]),
        "n": n,
    }


def load_average() -> str:
    """The 1 / 5 / 15 min load averages, printed with every table to judge the noise."""
    return " / ".join(f"{x:.2f}" for x in os.getloadavg())
