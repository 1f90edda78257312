"""The loop owner's last word on every torque: finite, within limits, within the rate limit."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


@dataclass
class TorqueGuard:
    """Clamps torques and their rate of change; replaces non-finite commands.

    tau_max: (7,) torque limits [N·m].
    dtau_max: (7,) torque-rate limits [N·m/s].
    dt_s: control period [s].
    fallback: what a non-finite command is replaced by — the previous applied command.
    """

    tau_max: np.ndarray
    dtau_max: np.ndarray
    dt_s: float
    previous: np.ndarray | None = None
    nonfinite: int = 0  # commands replaced because they held NaN / inf
    clamped: int = 0  # ticks where the torque or rate clamp was active
    _step_max: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self._step_max = self.dtau_max * self.dt_s
        self._tau_max = np.asarray(self.tau_max, dtype=float).tolist()
        self._step = np.asarray(self._step_max, dtype=float).tolist()
        # The previous command as floats: what the next one's rate limit and fallback use.
        self._prev = None if self.previous is None else np.asarray(self.previous, float).tolist()

    def apply(self, tau: np.ndarray, fallback: np.ndarray | Callable[[], np.ndarray]) -> np.ndarray:
        """The torque to send for computed ``tau`` (7,).

        ``fallback`` replaces a non-finite ``tau`` when no command was sent yet: an array, or a
        function returning one (called only then, e.g. the gravity torques of the state).
        Element by element in Python floats (7 values: cheaper than numpy's per-call cost; the
        same min / max, so the same result).
        """
        if type(tau) is np.ndarray and tau.dtype == np.float64:
            t = tau.tolist()
        else:
            t = np.asarray(tau, dtype=float).tolist()
        if len(t) != len(self._tau_max):
            raise ValueError(f"torque has {len(t)} values, expected {len(self._tau_max)}")
        prev = self._prev
        if not all(map(math.isfinite, t)):
            self.nonfinite += 1
            if prev is not None:
                t = prev
            else:
                t = np.asarray(fallback() if callable(fallback) else fallback, float).tolist()
            if len(t) != len(self._tau_max) or not all(map(math.isfinite, t)):
                t = [0.0] * len(self._tau_max)
        # min(max(x, lo), hi) written out: ``lo if lo > x else x`` is exactly max(x, lo) (NaN
        # and signed zeros included), without two builtin calls per joint and limit.
        out = []
        if prev is None:
            for x, m in zip(t, self._tau_max, strict=True):
                x = -m if -m > x else x
                out.append(m if m < x else x)
        else:  # the limit, then the rate limit around the previous command
            for x, m, p, s in zip(t, self._tau_max, prev, self._step, strict=True):
                x = -m if -m > x else x
                x = m if m < x else x
                lo, hi = p - s, p + s
                x = lo if lo > x else x
                out.append(hi if hi < x else x)
        if out != t:
            self.clamped += 1
        self._prev = out
        # A new array each tick, also kept as ``previous`` (for inspection; the guard itself
        # works on its floats, so a caller changing the array changes nothing here).
        self.previous = np.array(out)
        return self.previous
