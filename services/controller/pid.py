"""PID controllers producing velocity sources (the friction estimate is in :mod:`friction`).

In the paper's framework every force task is a velocity source: a PID on a force (or direction,
or torque) error whose output is a velocity added to the VMP's (V_d = V_VMP + V_f + V_r + V_t).

The update is the compiled kernel :func:`pid_update` over the PID's two arrays: its state
``st`` = (has a previous error, integral (dim), filtered derivative (dim), previous error (dim))
and its gains ``prm`` = (kp, ki, kd, derivative_tau_s, integral_limit, output_limit); the
controller's tick calls the same kernel on views of its state buffer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.controller.friction import FrictionEstimator  # noqa: F401  (its former home)
from services.controller.jit import kernel

PID_PARAMS = 6  # len(prm)


def pid_state_size(dim: int) -> int:
    """len(st) of a PID of ``dim`` components."""
    return 1 + 3 * dim


@kernel
def pid_update(st, prm, e, out, dt_s: float, scale: float, integrate: bool) -> None:
    """out (dim,) = the PID's output for the error ``e`` (dim,) after ``dt_s`` [s]; ``scale``
    multiplies the three gains; ``integrate`` False holds the integral. Updates ``st``."""
    dim = e.shape[0]
    kp, ki, kd, tau, lim, out_lim = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    has_prev = st[0] != 0.0
    a = dt_s / (tau + dt_s) if has_prev else 0.0
    n2 = 0.0  # |out|² left to right
    for k in range(dim):
        x, i, d = e[k], st[1 + k], st[1 + dim + k]
        if integrate:
            i = i + x * dt_s
            i = -lim if -lim > i else i
            i = lim if lim < i else i
        if has_prev:
            d = d + a * ((x - st[1 + 2 * dim + k]) / dt_s - d)
        o = scale * (kp * x + ki * i + kd * d)
        st[1 + k] = i
        st[1 + dim + k] = d
        st[1 + 2 * dim + k] = x
        out[k] = o
        n2 += o * o
    st[0] = 1.0
    if out_lim > 0.0:
        n = math.sqrt(n2)
        if n > out_lim:
            f = out_lim / n
            for k in range(dim):
                out[k] = out[k] * f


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
    st: np.ndarray = field(init=False, repr=False)
    prm: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.st = np.zeros(pid_state_size(self.dim))
        self.prm = np.array([float(getattr(self, g)) for g in _GAINS])

    def __setattr__(self, name: str, value) -> None:
        object.__setattr__(self, name, value)
        if name in _GAINS and "prm" in self.__dict__:
            self.prm[_GAINS.index(name)] = value

    def bind(self, st: np.ndarray, prm: np.ndarray) -> None:
        """Keep the state and the gains in ``st`` and ``prm`` (views of the controller's
        buffers) from now on, starting from the current ones."""
        st[:] = self.st
        prm[:] = self.prm
        self.st, self.prm = st, prm

    @property
    def integral(self) -> np.ndarray:
        """The integral state (dim,), a copy."""
        return self.st[1 : 1 + self.dim].copy()

    def reset(self) -> None:
        """Forget the integral and the derivative history."""
        self.st[:] = 0.0

    def update(
        self, error: np.ndarray, dt_s: float, scale: float = 1.0, integrate: bool = True
    ) -> np.ndarray:
        """Output for ``error`` after ``dt_s`` [s]; ``scale`` multiplies all three gains.

        ``integrate=False`` holds the integral (conditional integration: the caller's anti-windup
        while the output cannot act, e.g. a force loop before contact).

        The integral keeps accumulating the error (bounded) but enters the output scaled, so a
        gain ramp-down also ramps the integral's action down instead of freezing it.
        """
        e = np.array(error, dtype=float).reshape(-1)
        if len(e) != self.dim:
            raise ValueError(f"PID error has {len(e)} components, expected {self.dim}")
        out = np.empty(self.dim)
        pid_update(self.st, self.prm, e, out, float(dt_s), float(scale), bool(integrate))
        return out

    def update_list(
        self, e: list[float], dt_s: float, scale: float = 1.0, integrate: bool = True
    ) -> list[float]:
        """:meth:`update` on a list of ``dim`` floats, returning one."""
        return self.update(e, dt_s, scale, integrate).tolist()

    def update1(
        self, error: float, dt_s: float, scale: float = 1.0, integrate: bool = True
    ) -> float:
        """:meth:`update` of a one-component PID on a float, returning one."""
        return float(self.update([error], dt_s, scale, integrate)[0])


_GAINS = ("kp", "ki", "kd", "derivative_tau_s", "integral_limit", "output_limit")
