"""PID controllers producing velocity sources (the friction estimate is in :mod:`friction`).

In the paper's framework every force task is a velocity source: a PID on a force (or direction,
or torque) error whose output is a velocity added to the VMP's (V_d = V_VMP + V_f + V_r + V_t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.controller.friction import FrictionEstimator  # noqa: F401  (its former home)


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
        """
        e = np.asarray(error, dtype=float).tolist()
        if len(e) != self.dim:
            raise ValueError(f"PID error has {len(e)} components, expected {self.dim}")
        return np.array(self.update_list(e, dt_s, scale, integrate))

    def update_list(
        self, e: list[float], dt_s: float, scale: float = 1.0, integrate: bool = True
    ) -> list[float]:
        """:meth:`update` on a list of ``dim`` floats, returning one: the 1 kHz path.

        Element by element in Python floats: for the 1–3 components of a velocity source that
        is a fraction of numpy's per-call cost (the same IEEE operations in the same order, so
        the same result to the bit), and the controller runs three of these every tick.
        """
        lim = self.integral_limit
        integral, deriv, prev = self._integral, self._deriv, self._prev
        a = dt_s / (self.derivative_tau_s + dt_s) if prev is not None else 0.0
        kp, ki, kd = self.kp, self.ki, self.kd
        new_i, new_d, out = [], [], []
        n2 = 0.0  # |out|² left to right, as numpy sums short vectors (not sum(): Python ≥ 3.12
        for k in range(self.dim):  # compensates float sums, which would change the last bit)
            x, i, d = e[k], integral[k], deriv[k]
            if integrate:  # min(max(i + x dt, −lim), lim), written out (the same values)
                i = i + x * dt_s
                i = -lim if -lim > i else i
                i = lim if lim < i else i
            if prev is not None:
                d = d + a * ((x - prev[k]) / dt_s - d)
            o = scale * (kp * x + ki * i + kd * d)
            new_i.append(i)
            new_d.append(d)
            out.append(o)
            n2 += o * o
        self._integral, self._deriv, self._prev = new_i, new_d, e
        if self.output_limit > 0.0:
            n = math.sqrt(n2)
            if n > self.output_limit:
                f = self.output_limit / n
                out = [x * f for x in out]
        return out

    def update1(
        self, error: float, dt_s: float, scale: float = 1.0, integrate: bool = True
    ) -> float:
        """:meth:`update` of a one-component PID on a float (the force loop's), returning one;
        the same operations as :meth:`update_list`."""
        if integrate:
            lim = self.integral_limit
            self._integral = [min(max(self._integral[0] + error * dt_s, -lim), lim)]
        if self._prev is not None:
            a = dt_s / (self.derivative_tau_s + dt_s)
            d = self._deriv[0]
            self._deriv = [d + a * ((error - self._prev[0]) / dt_s - d)]
        self._prev = [error]
        out = scale * (self.kp * error + self.ki * self._integral[0] + self.kd * self._deriv[0])
        if self.output_limit > 0.0:
            n = math.sqrt(0.0 + out * out)
            if n > self.output_limit:
                out = out * (self.output_limit / n)
        return out
