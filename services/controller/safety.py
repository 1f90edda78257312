"""The loop owner's last word on every torque: finite, within limits, within the rate limit."""

from __future__ import annotations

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

    def apply(self, tau: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """The torque to send for computed ``tau`` (7,); ``fallback`` if none was sent yet."""
        if not np.all(np.isfinite(tau)):
            self.nonfinite += 1
            tau = self.previous if self.previous is not None else fallback
            if not np.all(np.isfinite(tau)):
                tau = np.zeros_like(self.tau_max)
        out = np.clip(tau, -self.tau_max, self.tau_max)
        if self.previous is not None:
            out = np.clip(out, self.previous - self._step_max, self.previous + self._step_max)
        if not np.array_equal(out, tau):
            self.clamped += 1
        self.previous = out
        return out
