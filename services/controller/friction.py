"""The online friction regression |F_t| = μ·F_n of the surface-normal estimate (:mod:`normal`).

The measured force of a sliding sponge is the surface's reaction N·n plus friction against the
sliding; n̂ is the measured force corrected for the friction this estimate predicts, and μ is
learned from the force split along the sliding direction (docs/controller.md, "One tick" 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class FrictionEstimator:
    """Online linear regression |F_t| = μ·F_n through the origin, with exponential forgetting.

    forgetting: weight kept per update (0.999 at 1 kHz ≈ a 1 s memory).
    mu_init: prior μ, with ``prior_weight`` [N²] of confidence.
    min_normal_n / min_speed_m_s: update only while pressing and sliding.
    max_ratio: a sample with more tangential than ``max_ratio`` × normal force is not sliding
        friction (an edge or an obstacle pushing against the motion) and is skipped.
    """

    forgetting: float = 0.999
    mu_init: float = 0.3
    prior_weight: float = 10.0
    min_normal_n: float = 2.0
    min_speed_m_s: float = 0.005
    max_ratio: float = 1.5
    _sxy: float = field(init=False)
    _sxx: float = field(init=False)

    def __post_init__(self) -> None:
        self._sxx = self.prior_weight
        self._sxy = self.prior_weight * self.mu_init

    @property
    def mu(self) -> float:
        """Current estimate of the sliding friction coefficient."""
        return max(self._sxy / self._sxx, 0.0)

    def force(self, f_normal_n: float, speed_m_s: float) -> float:
        """The friction force's magnitude [N] the estimate predicts: μ̂·F_n from ``min_speed_m_s``
        up, growing linearly with the speed below it (a regularised Coulomb law: slower sliding
        rubs with less, which is also why μ is not learned there); the full μ̂·F_n at any speed
        when ``min_speed_m_s`` is 0."""
        if self.min_speed_m_s <= 0.0:
            return self.mu * f_normal_n
        slip = min(1.0, max(speed_m_s, 0.0) / self.min_speed_m_s)
        return slip * self.mu * f_normal_n

    def update(self, f_normal_n: float, f_tangential_n: float, speed_m_s: float) -> float:
        """Add one sample (normal force, tangential force magnitude [N], sliding speed)."""
        if (
            f_normal_n >= self.min_normal_n
            and speed_m_s >= self.min_speed_m_s
            and f_tangential_n <= self.max_ratio * f_normal_n
        ):
            lam = self.forgetting
            self._sxx = lam * self._sxx + f_normal_n * f_normal_n
            self._sxy = lam * self._sxy + f_normal_n * f_tangential_n
        return self.mu


def sliding_force(
    estimator: FrictionEstimator, pressing_n: float, velocity: list[float]
) -> list[float]:
    """The estimated sliding friction for ``pressing_n`` [N] at a sliding ``velocity`` (3,)
    world, as a force (3,) along it: what the arm must push with to slide at that velocity
    (the estimator's regularised law, so it fades to 0 with the speed; zero below 1e-9 m/s,
    where there is no direction)."""
    v0, v1, v2 = velocity
    speed = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if speed <= 1e-9:
        return [0.0, 0.0, 0.0]
    g = estimator.force(pressing_n, speed) / speed
    return [g * v0, g * v1, g * v2]
