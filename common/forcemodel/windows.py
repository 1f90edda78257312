"""Sliding windows of the predictor's inputs, from the controller's 1 kHz telemetry.

A window ending at tick e has L samples, oldest first; sample j is the mean of the per-tick
values over the S ticks ``[e − (L−1−j)·S − S + 1, e − (L−1−j)·S]`` (S = sample period in
ticks). Averaging over the sample period rather than picking every S-th tick keeps the 1 kHz
sensor noise and vibration from aliasing into the 30 Hz samples, and still moves the newest
sample as soon as the newest tick does (a 20 N spike over the last 5 ticks of a 33-tick sample
shifts it by 3 N).

Training (:func:`windows_at`, vectorised over many end ticks) and serving
(:func:`window_of_recent`, the last L·S ticks) use this one definition; a test keeps them equal.
"""

from __future__ import annotations

import numpy as np

from common.errors import ModelError


def sample_ticks(sample_period_s: float, dt_s: float) -> int:
    """Sample period in control ticks (≥ 1); e.g. 0.033 s at 1 kHz → 33."""
    s = round(sample_period_s / dt_s)
    if s < 1 or abs(s * dt_s - sample_period_s) > 1e-9 + 1e-6 * sample_period_s:
        raise ModelError(
            f"sample_period_s = {sample_period_s} is not a whole number of control ticks "
            f"of {dt_s} s"
        )
    return s


def window_of_recent(x_recent: np.ndarray, window: int, stride: int) -> np.ndarray:
    """The window (L, D) from the last ``L·S`` per-tick rows ``x_recent`` (L·S, D)."""
    if x_recent.shape[0] != window * stride:
        raise ValueError(f"expected {window * stride} rows, got {x_recent.shape[0]}")
    return x_recent.reshape(window, stride, -1).mean(axis=1)


def windows_at(x: np.ndarray, ends: np.ndarray, window: int, stride: int) -> np.ndarray:
    """Windows (B, L, D) of per-tick rows x (N, D) ending at row indices ``ends`` (B,).

    Every end must satisfy ``ends ≥ L·S − 1`` (a full window of history).
    """
    ends = np.asarray(ends, dtype=np.int64)
    if ends.size and (ends.min() < window * stride - 1 or ends.max() >= x.shape[0]):
        raise ValueError("a window end lies outside the data (need L·S − 1 ≤ end < N)")
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0, dtype=np.float64)])
    # Right edge (inclusive) of each sample: end − (L−1−j)·S, for j = 0..L−1.
    right = ends[:, None] - (window - 1 - np.arange(window))[None, :] * stride  # (B, L)
    return (c[right + 1] - c[right + 1 - stride]) / stride
