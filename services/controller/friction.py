"""The online friction regression |F_t| = μ·F_n of the surface-normal estimate (:mod:`normal`).

The measured force of a sliding sponge is the surface's reaction N·n plus friction against the
sliding; n̂ is the measured force corrected for the friction this estimate predicts, and μ is
learned from the force split along the sliding direction (docs/controller.md, "One tick" 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.controller.jit import kernel

FRICTION_STATE = 2  # st = (Σ λ^k F_n², Σ λ^k F_n F_t), with the prior
FRICTION_PARAMS = 4  # prm = (forgetting, min_normal_n, min_speed_m_s, max_ratio)


@kernel
def friction_mu(st) -> float:
    """μ̂ of the regression state ``st``."""
    return max(st[1] / st[0], 0.0)


@kernel
def friction_force(st, prm, f_normal_n: float, speed_m_s: float) -> float:
    """The friction force's magnitude [N] predicted (:meth:`FrictionEstimator.force`)."""
    mu = max(st[1] / st[0], 0.0)
    if prm[2] <= 0.0:
        return mu * f_normal_n
    slip = min(1.0, max(speed_m_s, 0.0) / prm[2])
    return slip * mu * f_normal_n


@kernel
def friction_update(st, prm, f_normal_n: float, f_tangential_n: float, speed_m_s: float):
    """Add one sample to ``st`` (:meth:`FrictionEstimator.update`); returns μ̂."""
    if f_normal_n >= prm[1] and speed_m_s >= prm[2] and f_tangential_n <= prm[3] * f_normal_n:
        lam = prm[0]
        st[0] = lam * st[0] + f_normal_n * f_normal_n
        st[1] = lam * st[1] + f_normal_n * f_tangential_n
    return max(st[1] / st[0], 0.0)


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
    st: np.ndarray = field(init=False, repr=False)
    prm: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.st = np.array([self.prior_weight, self.prior_weight * self.mu_init])
        self.prm = np.array(
            [self.forgetting, self.min_normal_n, self.min_speed_m_s, self.max_ratio], float
        )

    def bind(self, st: np.ndarray, prm: np.ndarray) -> None:
        """Keep the state and parameters in ``st``, ``prm`` (views of the controller's
        buffers) from now on, starting from the current ones."""
        st[:] = self.st
        prm[:] = self.prm
        self.st, self.prm = st, prm

    @property
    def mu(self) -> float:
        """Current estimate of the sliding friction coefficient."""
        return friction_mu(self.st)

    def force(self, f_normal_n: float, speed_m_s: float) -> float:
        """The friction force's magnitude [N] the estimate predicts: μ̂·F_n from ``min_speed_m_s``
        up, growing linearly with the speed below it (a regularised Coulomb law: slower sliding
        rubs with less, which is also why μ is not learned there); the full μ̂·F_n at any speed
        when ``min_speed_m_s`` is 0."""
        return friction_force(self.st, self.prm, float(f_normal_n), float(speed_m_s))

    def update(self, f_normal_n: float, f_tangential_n: float, speed_m_s: float) -> float:
        """Add one sample (normal force, tangential force magnitude [N], sliding speed)."""
        return friction_update(
            self.st, self.prm, float(f_normal_n), float(f_tangential_n), float(speed_m_s)
        )


def sliding_force(
    estimator: FrictionEstimator, pressing_n: float, velocity: list[float]
) -> list[float]:
    """The estimated sliding friction for ``pressing_n`` [N] at a sliding ``velocity`` (3,)
    world, as a force (3,) along it: what the arm must push with to slide at that velocity
    (the estimator's regularised law, so it fades to 0 with the speed; zero below 1e-9 m/s,
    where there is no direction)."""
    out = np.zeros(3)
    sliding_force_k(estimator.st, estimator.prm, float(pressing_n), np.array(velocity, float), out)
    return out.tolist()


@kernel
def sliding_force_k(st, prm, pressing_n: float, v, out) -> None:
    """out (3,) += :func:`sliding_force` of the regression ``st``, ``prm`` at velocity ``v``."""
    speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if speed <= 1e-9:
        return
    g = friction_force(st, prm, pressing_n, speed) / speed
    out[0] += g * v[0]
    out[1] += g * v[1]
    out[2] += g * v[2]
