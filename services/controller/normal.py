"""The surface-normal estimate n̂ the force sources act along, corrected for friction.

The measured contact force of a sliding sponge is the surface's reaction N·n plus friction
against the sliding, so n̂ is the measured force f plus the friction the online regression
(:class:`~services.controller.friction.FrictionEstimator`) predicts, F_t·v̂, low-pass filtered
and kept within ``max_tilt_deg`` of the task's normal. v is the sliding velocity of the contact:
the tool point's velocity plus ω × r, r the centre of pressure from the F/T moments. Its
direction depends on measurements only, not on the normal or friction estimates, so neither
feeds back on itself through it. (Projecting the tool point's velocity on the plane ⟂ n̂ instead
makes the loop marginal: a forward tilt δ of n̂ adds N·sin δ of apparent friction, and μ̂ drifted
to 2× the true value on the half-cylinder, tilting n̂ further.)
"""

from __future__ import annotations

import math

import numpy as np

from services.controller.config import ControllerConfig
from services.controller.friction import (
    FRICTION_PARAMS,
    FRICTION_STATE,
    FrictionEstimator,
    friction_force,
    friction_update,
)
from services.controller.jit import dot3, kernel, norm3, turn_towards3, unit3

NORMAL_STATE = 6 + FRICTION_STATE  # st = (n̂ (3), the filtered centre of pressure (3), friction)
NORMAL_PARAMS = 14 + FRICTION_PARAMS
"""prm = (task normal (3), sponge half size x, y, cop_filter_s, cop_min_force_n,
contact_force_n, sliding_min_speed_m_s, slide_max_normal_share, n_filter_s, n_relax_s,
cos and sin of max_tilt_deg, then the friction regression's parameters)."""
_F = 14  # where the friction regression's state and parameters start


@kernel
def centre_of_pressure_k(prm, w, out) -> None:
    """out (3,) = the centre of pressure of the F/T reading ``w`` (6,), tool frame
    (:meth:`SurfaceNormal.centre_of_pressure`)."""
    fz = w[2]
    if abs(fz) < prm[6]:
        out[0], out[1], out[2] = 0.0, 0.0, 0.0
        return
    hx, hy = prm[3], prm[4]
    out[0] = min(max(-w[4] / fz, -hx), hx)
    out[1] = min(max(w[3] / fz, -hy), hy)
    out[2] = 0.0


@kernel
def sliding_velocity_k(st, prm, dt: float, w, v, R, out) -> None:
    """out (3,) = the contact's sliding velocity, world (:meth:`SurfaceNormal.sliding_velocity`);
    filters the centre of pressure in ``st``."""
    a = dt / (prm[5] + dt)
    centre_of_pressure_k(prm, w, out)  # out as scratch: c
    c0, c1, c2 = out[0], out[1], out[2]
    st[3] = st[3] + a * (c0 - st[3])
    st[4] = st[4] + a * (c1 - st[4])
    st[5] = st[5] + a * (c2 - st[5])
    r0 = R[0, 0] * st[3] + R[0, 1] * st[4] + R[0, 2] * st[5]
    r1 = R[1, 0] * st[3] + R[1, 1] * st[4] + R[1, 2] * st[5]
    r2 = R[2, 0] * st[3] + R[2, 1] * st[4] + R[2, 2] * st[5]
    out[0] = v[0] + (v[4] * r2 - v[5] * r1)
    out[1] = v[1] + (v[5] * r0 - v[3] * r2)
    out[2] = v[2] + (v[3] * r1 - v[4] * r0)


@kernel
def normal_update_k(st, prm, dt: float, f_world, v_slide, far: float, phase: float):
    """Take one measured force (:meth:`SurfaceNormal.update`); returns ``(f·n̂ before, μ̂)``."""
    fst, fprm = st[6:], prm[_F:]
    n = st[0:3]
    speed = norm3(v_slide)
    f_n = dot3(f_world, n)
    mu = max(fst[1] / fst[0], 0.0)
    if speed > prm[8] and abs(dot3(v_slide, n)) > prm[9] * speed:
        speed = 0.0
    m = np.empty(3)
    if f_n > prm[7] and far < 1.0:
        if speed > prm[8]:
            c = friction_force(fst, fprm, f_n, speed) / speed
            m[0] = f_world[0] + c * v_slide[0]
            m[1] = f_world[1] + c * v_slide[1]
            m[2] = f_world[2] + c * v_slide[2]
        else:
            m[0], m[1], m[2] = f_world[0], f_world[1], f_world[2]
        a = dt / (prm[10] + dt)
        unit3(m)
        m[0] = n[0] + a * (m[0] - n[0])
        m[1] = n[1] + a * (m[1] - n[1])
        m[2] = n[2] + a * (m[2] - n[2])
        unit3(m)
        turn_towards3(prm[0:3], m, prm[12], prm[13], n)
        if speed > prm[8] and phase > 0.0:
            f_against = -dot3(f_world, v_slide) / speed
            m[0] = f_world[0] + f_against * (v_slide[0] / speed)
            m[1] = f_world[1] + f_against * (v_slide[1] / speed)
            m[2] = f_world[2] + f_against * (v_slide[2] / speed)
            mu = friction_update(fst, fprm, norm3(m), max(f_against, 0.0), speed)
    elif f_n <= prm[7] and prm[11] > 0.0:
        a = dt / (prm[11] + dt)
        m[0] = n[0] + a * (prm[0] - n[0])
        m[1] = n[1] + a * (prm[1] - n[1])
        m[2] = n[2] + a * (prm[2] - n[2])
        unit3(m)
        n[0], n[1], n[2] = m[0], m[1], m[2]
    return f_n, mu


class SurfaceNormal:
    """n̂ (world, unit) and μ̂, updated from each F/T reading.

    task_normal: the task's outward normal (3,) world, where n̂ starts and what it relaxes to;
    sponge_half_m: half the sponge's footprint (x, y) [m], bounding the centre of pressure.
    """

    def __init__(
        self,
        task_normal: list[float],
        sponge_half_m: tuple[float, float],
        config: ControllerConfig,
    ) -> None:
        c = config
        self.friction = FrictionEstimator(
            forgetting=c.friction_forgetting,
            mu_init=c.friction_mu_init,
            prior_weight=c.friction_prior_weight_n2,
            min_normal_n=c.friction_min_normal_n,
            min_speed_m_s=c.slip_speed_m_s,
            max_ratio=c.friction_max_ratio,
        )
        hx, hy = sponge_half_m
        tilt = math.radians(c.max_tilt_deg)
        self.st = np.zeros(NORMAL_STATE)
        self.st[0:3] = task_normal
        self.prm = np.array(
            [
                *task_normal,
                hx,
                hy,
                c.cop_filter_s,
                c.cop_min_force_n,
                c.contact_force_n,
                c.sliding_min_speed_m_s,
                c.slide_max_normal_share,
                c.n_filter_s,
                c.n_relax_s,
                math.cos(tilt),
                math.sin(tilt),
                *self.friction.prm,
            ],
            dtype=float,
        )
        self.friction.bind(self.st[6:], self.prm[_F:])

    def bind(self, st: np.ndarray, prm: np.ndarray) -> None:
        """Keep the state and parameters in ``st``, ``prm`` (views of the controller's
        buffers) from now on, starting from the current ones (the friction's too)."""
        st[:] = self.st
        prm[:] = self.prm
        self.st, self.prm = st, prm
        self.friction.st, self.friction.prm = st[6:], prm[_F:]

    @property
    def n(self) -> list[float]:
        """The estimate n̂ (3,) world, outward, as floats."""
        return self.st[0:3].tolist()

    @n.setter
    def n(self, value) -> None:
        self.st[0:3] = value

    @property
    def cop(self) -> list[float]:
        """The filtered centre of pressure (3,), tool frame [m]."""
        return self.st[3:6].tolist()

    def centre_of_pressure(self, wrench: list[float]) -> list[float]:
        """Centre of pressure (3,) in the tool frame [m], on the sponge's bottom plane (z = 0).

        A force f applied at r = (x, y, 0) gives the moment m = r × f about the tool point, so
        x = −m_y / f_z and y = m_x / f_z; bounded to the sponge's footprint; the tool point
        itself below ``cop_min_force_n`` (the moments of a tiny force are noise).
        """
        out = np.empty(3)
        centre_of_pressure_k(self.prm, np.asarray(wrench, float), out)
        return out.tolist()

    def sliding_velocity(
        self, dt: float, wrench: list[float], v: list[float], R: np.ndarray
    ) -> list[float]:
        """The contact's velocity (3,) world: the tool point's ``v[:3]`` plus ω × r, r the
        filtered centre of pressure rotated to world by the tool's ``R`` (3, 3)."""
        out = np.empty(3)
        args = (np.asarray(wrench, float), np.asarray(v, float), np.asarray(R, float))
        sliding_velocity_k(self.st, self.prm, float(dt), *args, out)
        return out.tolist()

    def update(
        self, dt: float, f_world: list[float], v_slide: list[float], far: float, phase: float
    ) -> tuple[float, float]:
        """Take one measured force ``f_world`` (3,) and the contact's velocity; return
        ``(f·n̂ before this update, μ̂)``.

        While pressing (f·n̂ > ``contact_force_n``) and not far above the task plane (``far`` <
        1: a force measured in free air is something else pulling), n̂ follows the
        friction-corrected force and μ̂ learns from the force split along the sliding direction
        (only while the pattern runs, ``phase`` > 0: an impact on landing spins the tool and
        shows force "against" a contact velocity that is no sliding). Without a contact force
        n̂ relaxes towards the task's normal (``n_relax_s``; free air holds no evidence).
        """
        f = np.asarray(f_world, float)
        v = np.asarray(v_slide, float)
        return normal_update_k(self.st, self.prm, float(dt), f, v, float(far), float(phase))
