"""The loop owner's last word on every torque: finite, within limits, within the rate limit."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from services.controller.jit import kernel

NEEDS_FALLBACK = -1  # guard_k: a non-finite torque and no previous command to replace it


@kernel
def guard_k(t, tau_max, step, prev, has_prev: bool, out) -> int:
    """out (n,) = the torque to send for ``t`` (n,): limited to ±tau_max, then to ±step around
    ``prev`` (with ``has_prev``), which then keeps ``out``. Returns 0, 1 if a clamp acted, +2
    if ``t`` was not finite and ``prev`` replaced it, or :data:`NEEDS_FALLBACK` (nothing
    written) if it was not finite and there is no ``prev``."""
    n = t.shape[0]
    finite = True
    for i in range(n):
        if not np.isfinite(t[i]):
            finite = False
    if not finite and not has_prev:
        return NEEDS_FALLBACK
    src = t if finite else prev
    clamped = False
    for i in range(n):
        x = src[i]
        m = tau_max[i]
        y = -m if -m > x else x
        y = m if m < y else y
        if has_prev:
            lo, hi = prev[i] - step[i], prev[i] + step[i]
            y = lo if lo > y else y
            y = hi if hi < y else y
        if y != x:
            clamped = True
        out[i] = y
    for i in range(n):
        prev[i] = out[i]
    return (1 if clamped else 0) + (0 if finite else 2)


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
        self._tau_max_arr = np.array(self.tau_max, dtype=float).reshape(-1)
        self._step_arr = np.array(self._step_max, dtype=float).reshape(-1)
        # The previous command: what the next one's rate limit and fallback use.
        self._has_prev = self.previous is not None
        self._prev_arr = np.zeros(len(self._tau_max_arr))
        if self._has_prev:
            self._prev_arr[:] = np.asarray(self.previous, float)

    def count(self, code: int, applied: np.ndarray) -> None:
        """Take the result of a :func:`guard_k` call made on this guard's arrays (the service's
        compiled answer): count it and keep ``applied`` as :attr:`previous`."""
        if code & 2:
            self.nonfinite += 1
        if code & 1:
            self.clamped += 1
        self._has_prev = True
        self.previous = applied

    def apply(self, tau: np.ndarray, fallback: np.ndarray | Callable[[], np.ndarray]) -> np.ndarray:
        """The torque to send for computed ``tau`` (7,).

        ``fallback`` replaces a non-finite ``tau`` when no command was sent yet: an array, or a
        function returning one (called only then, e.g. the gravity torques of the state).
        The compiled :func:`guard_k`.
        """
        if type(tau) is np.ndarray and tau.dtype == np.float64 and tau.ndim == 1:
            t = tau
        else:
            t = np.asarray(tau, dtype=float).reshape(-1)
        n = len(self._tau_max_arr)
        if len(t) != n:
            raise ValueError(f"torque has {len(t)} values, expected {n}")
        out = np.empty(n)
        code = guard_k(t, self._tau_max_arr, self._step_arr, self._prev_arr, self._has_prev, out)
        if code == NEEDS_FALLBACK:
            self.nonfinite += 1
            fb = np.asarray(fallback() if callable(fallback) else fallback, float).reshape(-1)
            if len(fb) != n or not np.isfinite(fb).all():
                fb = np.zeros(n)
            code = guard_k(fb, self._tau_max_arr, self._step_arr, self._prev_arr, False, out)
        elif code & 2:
            self.nonfinite += 1
        if code & 1:
            self.clamped += 1
        self._has_prev = True
        # A new array each tick, also kept as ``previous`` (for inspection; the guard itself
        # keeps its own copy, so a caller changing the array changes nothing here).
        self.previous = out
        return out
