"""PID controllers producing velocity sources, and the online friction estimate.

In the paper's framework every force task is a velocity source: a PID on a force (or direction,
or torque) error whose output is a velocity added to the VMP's (V_d = V_VMP + V_f + V_r + V_t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class PID:
    """Discrete PID on a vector error, with a filtered derivative and a clamped integral.

    kp, ki, kd: gains (units: output per error, per error·s, per error/s).
    dim: size of the error vector.
    derivative_tau_s: first-order filter time constant of the derivative [s] (force signals are
        noisy; the raw difference would amplify sensor noise by 1/dt).
    integral_limit: bound of the integral state, per component, in output units / ki.
    output_limit: bound of the output's norm (0 = none).
    """

    kp: float
    ki: float = 0.0
    kd: float = 0.0
    dim: int = 1
    derivative_tau_s: float = 0.01
    integral_limit: float = np.inf
    output_limit: float = 0.0
    # The state, one Python float per component (the update works element by element).
    _integral: list[float] = field(init=False)
    _deriv: list[float] = field(init=False)
    _prev: list[float] | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.reset()

    @property
    def integral(self) -> np.ndarray:
        """The integral state (dim,), a copy."""
        return np.array(self._integral)

    def reset(self) -> None:
        """Forget the integral and the derivative history."""
        self._integral = [0.0] * self.dim
        self._deriv = [0.0] * self.dim
        self._prev = None

    def update(
        self, error: np.ndarray, dt_s: float, scale: float = 1.0, integrate: bool = True
    ) -> np.ndarray:
        """Output for ``error`` after ``dt_s`` [s]; ``scale`` multiplies all three gains.

        ``integrate=False`` holds the integral (conditional integration: the caller's anti-windup
        while the output cannot act, e.g. a force loop before contact).

        The integral keeps accumulating the error (bounded) but enters the output scaled, so a
        gain ramp-down also ramps the integral's action down instead of freezing it.

        Element by element in Python floats: for the 1–3 components of a velocity source that
        is a fraction of numpy's per-call cost (the same IEEE operations in the same order, so
        the same result to the bit), and the controller runs three of these every tick.
        """
        e = np.asarray(error, dtype=float).tolist()
        if len(e) != self.dim:
            raise ValueError(f"PID error has {len(e)} components, expected {self.dim}")
        if integrate:
            lim = self.integral_limit
            self._integral = [
                min(max(i + x * dt_s, -lim), lim) for i, x in zip(self._integral, e, strict=True)
            ]
        if self._prev is not None:
            a = dt_s / (self.derivative_tau_s + dt_s)
            self._deriv = [
                d + a * ((x - p) / dt_s - d)
                for d, x, p in zip(self._deriv, e, self._prev, strict=True)
            ]
        self._prev = e
        kp, ki, kd = self.kp, self.ki, self.kd
        out = [
            scale * (kp * x + ki * i + kd * d)
            for x, i, d in zip(e, self._integral, self._deriv, strict=True)
        ]
        if self.output_limit > 0.0:
            n2 = 0.0  # left to right, as numpy sums short vectors (not sum(): Python ≥ 3.12
            for x in out:  # compensates float sums, which would change the last bit)
                n2 += x * x
            n = math.sqrt(n2)
            if n > self.output_limit:
                f = self.output_limit / n
                out = [x * f for x in out]
        return np.array(out)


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
