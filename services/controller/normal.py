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

from common.spatial import cross3_list, dot3, norm3, turn_towards3, unit3
from services.controller.config import ControllerConfig
from services.controller.friction import FrictionEstimator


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
        self._task_n = list(task_normal)
        self.n = list(task_normal)  # the estimate, outward
        self.cop = [0.0, 0.0, 0.0]  # filtered centre of pressure, tool frame [m]
        self._half = sponge_half_m
        self._cop_s = c.cop_filter_s
        self._cop_min_n = c.cop_min_force_n
        self._contact_n = c.contact_force_n
        self._min_speed = c.sliding_min_speed_m_s
        self._cone = c.slide_max_normal_share
        self._filter_s = c.n_filter_s
        self._relax_s = c.n_relax_s
        self._max_tilt_rad = math.radians(c.max_tilt_deg)

    def centre_of_pressure(self, wrench: list[float]) -> list[float]:
        """Centre of pressure (3,) in the tool frame [m], on the sponge's bottom plane (z = 0).

        A force f applied at r = (x, y, 0) gives the moment m = r × f about the tool point, so
        x = −m_y / f_z and y = m_x / f_z; bounded to the sponge's footprint; the tool point
        itself below ``cop_min_force_n`` (the moments of a tiny force are noise).
        """
        fz = wrench[2]
        if abs(fz) < self._cop_min_n:
            return [0.0, 0.0, 0.0]
        hx, hy = self._half
        return [min(max(-wrench[4] / fz, -hx), hx), min(max(wrench[3] / fz, -hy), hy), 0.0]

    def sliding_velocity(
        self, dt: float, wrench: list[float], v: list[float], R: np.ndarray
    ) -> list[float]:
        """The contact's velocity (3,) world: the tool point's ``v[:3]`` plus ω × r, r the
        filtered centre of pressure rotated to world by the tool's ``R`` (3, 3)."""
        a = dt / (self._cop_s + dt)
        c = self.centre_of_pressure(wrench)
        cop = self.cop
        cop = [
            cop[0] + a * (c[0] - cop[0]),
            cop[1] + a * (c[1] - cop[1]),
            cop[2] + a * (c[2] - cop[2]),
        ]
        self.cop = cop
        w = cross3_list(v[3:], R.dot(np.array(cop)).tolist())
        return [v[0] + w[0], v[1] + w[1], v[2] + w[2]]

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
        n = self.n
        speed = norm3(v_slide)
        f_n = dot3(f_world, n)
        friction = self.friction
        mu = friction.mu
        # Sliding means moving mostly along the surface: while approaching or lifting off the
        # motion is along the normal and is no evidence of friction (n̂ serves only as this
        # coarse gate).
        if speed > self._min_speed and abs(dot3(v_slide, n)) > self._cone * speed:
            speed = 0.0
        if f_n > self._contact_n and far < 1.0:
            # Friction on the tool opposes its sliding: f = N·n − F_t·v̂, so N·n = f + F_t·v̂.
            if speed > self._min_speed:
                c = friction.force(f_n, speed) / speed
                n_meas = [
                    f_world[0] + c * v_slide[0],
                    f_world[1] + c * v_slide[1],
                    f_world[2] + c * v_slide[2],
                ]
            else:
                n_meas = f_world
            a = dt / (self._filter_s + dt)
            u = unit3(n_meas)
            m = [n[0] + a * (u[0] - n[0]), n[1] + a * (u[1] - n[1]), n[2] + a * (u[2] - n[2])]
            self.n = turn_towards3(self._task_n, unit3(m), self._max_tilt_rad)
            # Isotropic friction acts along −v̂ only, so f splits into a normal part f − (f·v̂)v̂
            # and the friction −(f·v̂)v̂: the sample depends on neither μ̂ nor n̂.
            if speed > self._min_speed and phase > 0.0:
                f_against = -dot3(f_world, v_slide) / speed
                f_normal = [
                    f_world[0] + f_against * (v_slide[0] / speed),
                    f_world[1] + f_against * (v_slide[1] / speed),
                    f_world[2] + f_against * (v_slide[2] / speed),
                ]
                mu = friction.update(norm3(f_normal), max(f_against, 0.0), speed)
        elif f_n <= self._contact_n and self._relax_s > 0.0:
            a = dt / (self._relax_s + dt)
            t = self._task_n
            self.n = unit3(
                [n[0] + a * (t[0] - n[0]), n[1] + a * (t[1] - n[1]), n[2] + a * (t[2] - n[2])]
            )
        return f_n, mu
