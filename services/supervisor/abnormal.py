"""The abnormal score: the paper's time integral of the score, made not to drift.

The paper integrates the score (a window log-likelihood) over time and goes adaptive when the
integral drops below an empirical threshold (−1000 on its scale). A plain integral of a
log-likelihood drifts without bound in normal operation (its sign and size depend on the
model's units), so we integrate only the *deficit* of the score below a reference calibrated
on normal data, and forget the past with a time constant (the horizon):

    d_k = max(0, r − s_k)                      deficit of score s_k below the reference r
    A_k = A_{k−1} · exp(−Δt_k / τ) − d_k · Δt_k   abnormal score, A ≤ 0  [log-likelihood · s]

Why this form:
- In normal operation s_k ≥ r almost always (r is a low quantile of held-out normal scores),
  so A stays at 0 instead of drifting; rare small deficits decay away with τ.
- It keeps the paper's point of integrating: one short, mild dip (a bump in the surface) adds
  only d·Δt and does not trigger; a sustained or a severe drop does. Because the score is a
  log-likelihood, a collision makes d large at once (a 10σ force in one window sample costs
  ~50 per axis), so A crosses the threshold at the first abnormal score.
- The threshold θ < 0 is on a scale we calibrate: normal episodes give min A ≈ 0; θ is chosen
  with a wide margin below the lowest A seen on normal data (docs/results.md).

With several models the reference of the combined score is r = min_m (r_m + log w_m): if any one
model finds the window normal (s_m ≥ r_m) then log Σ w p ≥ log w_m + s_m ≥ r, so there is no
deficit — the sum rule's "normal if any model says so" (paper, Fig. 5).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from common.errors import ConfigError


def combined_reference(references: Sequence[float], weights: Sequence[float]) -> float:
    """Reference of the sum-rule score: min_m (r_m + log w_m); weights sum to 1."""
    if len(references) != len(weights) or not references:
        raise ConfigError(f"{len(references)} references for {len(weights)} models")
    return min(r + math.log(w) for r, w in zip(references, weights, strict=True) if w > 0)


@dataclass(frozen=True)
class AbnormalConfig:
    """The abnormal score and its threshold.

    threshold: the supervisor goes adaptive when the abnormal score drops below this (< 0)
        [log-likelihood · s]. Calibrated on normal data (docs/results.md).
    horizon_s: τ, the time constant with which past deficits are forgotten [s].
    reference: the normal-score reference r when the models carry none (or to override them)
        [log-likelihood]; None = use the models' references (``Score.references``).
    reference_offset: added to the models' reference (negative = more tolerant)
        [log-likelihood].
    """

    threshold: float = -2.0
    horizon_s: float = 1.0
    reference: float | None = None
    reference_offset: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.threshold) and self.threshold < 0):
            raise ConfigError(f"detector.threshold = {self.threshold}: must be a finite value < 0")
        if not (math.isfinite(self.horizon_s) and self.horizon_s > 0):
            raise ConfigError(f"detector.horizon_s = {self.horizon_s}: must be > 0 s")
        if self.reference is not None and not math.isfinite(self.reference):
            raise ConfigError(f"detector.reference = {self.reference}: must be finite or unset")
        if not math.isfinite(self.reference_offset):
            raise ConfigError("detector.reference_offset must be finite")


class AbnormalScore:
    """A_k of the module docstring, updated one score at a time."""

    def __init__(self, config: AbnormalConfig) -> None:
        self.config = config
        self.value = 0.0
        self.deficit = 0.0
        self._t_s: float | None = None

    def reset(self, t_s: float | None = None) -> None:
        """Forget the past (entering a new mode); the next score integrates from ``t_s``."""
        self.value = 0.0
        self.deficit = 0.0
        self._t_s = t_s

    def update(self, score: float, reference: float, t_s: float) -> float:
        """Integrate the score ``score`` of time ``t_s`` [s] against ``reference``; returns A.

        The first score after a reset only sets the clock (Δt unknown); a score at a time
        not after the previous one is integrated with Δt = 0.
        """
        if not (math.isfinite(score) and math.isfinite(reference)):
            raise ValueError(f"non-finite score {score} or reference {reference}")
        self.deficit = max(0.0, reference - score)
        if self._t_s is None:
            self._t_s = t_s
            return self.value
        dt = max(t_s - self._t_s, 0.0)
        self._t_s = max(t_s, self._t_s)
        self.value = self.value * math.exp(-dt / self.config.horizon_s) - self.deficit * dt
        return self.value

    @property
    def abnormal(self) -> bool:
        """A is below the threshold."""
        return self.value < self.config.threshold
