"""The task-space impedance law of the paper, on velocity sources.

    F_m = D_c (V_d − V) + K_c ∫(V_d − V) dt + M_c d/dt (V_d − V)

The integral of the velocity error is kept as a reference pose (p_ref, R_ref) integrated from
the desired twist V_d, so that ∫(V_d − V) = (p_ref − p, log(R_ref Rᵀ)) exactly, without drift
(:class:`ReferencePose`). K_c, D_c, M_c follow the adaptation factor (:class:`ImpedanceGains`,
rebuilt only when the factor changes). Two limits act on the pressing part of the pose error
(:func:`hold_pressing_on_ramp`, :func:`limit_pressing`), and beyond the workspace radius a
spring pulls the tool back (:func:`workspace_pull`). The torque is τ = Jᵀ F_m + C(q, q̇)q̇ + g(q)
+ N(q)·τ_null (:mod:`dynamics`).

The 1 kHz functions work on Python lists of floats (three or six components: numpy's per-call
cost is more than their arithmetic); the same IEEE operations in the same order as the array
expressions in their docstrings, so the same results to the bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from common.spatial import dot3, norm3
from services.controller.adaptive import scaled
from services.controller.config import ControllerConfig

_MIN_STIFFNESS = 1e-9  # [N/m]: the press limit divides by K_c, which reaches 0 when released


def impedance_wrench(
    pose_error: np.ndarray,
    velocity_error: np.ndarray,
    velocity_error_rate: np.ndarray,
    stiffness: np.ndarray,
    damping: np.ndarray,
    inertia: np.ndarray,
) -> np.ndarray:
    """F_m = K_c·e_x + D_c·e_v + M_c·ė_v with diagonal gains; all arguments (6,) or scalars.

    pose_error: ∫(V_d − V) [m, rad]; velocity_error: V_d − V [m/s, rad/s];
    velocity_error_rate: d/dt (V_d − V) [m/s², rad/s²]. Gains in N/m, N·s/m, kg (linear rows)
    and N·m/rad, N·m·s/rad, kg·m² (angular rows). Returns the wrench (force, moment) [N, N·m].
    """
    return stiffness * pose_error + damping * velocity_error + inertia * velocity_error_rate


class ImpedanceGains:
    """K_c, D_c, M_c at adaptation factor s: p(s) = floor + (p_max − floor)·s, each (6,)
    diagonal as (translational, rotational); D_c keeps ``d_floor_fraction`` of its maximum.

    :meth:`at` recomputes the six numbers only when s changes (it is 1 while wiping).
    """

    def __init__(self, config: ControllerConfig) -> None:
        c = config
        self._max = (
            c.k_trans_n_per_m,
            c.k_rot_nm_per_rad,
            c.d_trans_ns_per_m,
            c.d_rot_nms_per_rad,
            c.m_trans_kg,
            c.m_rot_kgm2,
        )
        f = c.d_floor_fraction
        self._d_floor = (f * c.d_trans_ns_per_m, f * c.d_rot_nms_per_rad)
        self.has_inertia = c.m_trans_kg > 0.0 or c.m_rot_kgm2 > 0.0
        self._scale: float | None = None
        self._gains = (0.0,) * 6

    def at(self, scale: float) -> tuple[float, float, float, float, float, float]:
        """``(k_t, k_r, d_t, d_r, m_t, m_r)`` at adaptation factor ``scale``."""
        if scale != self._scale:
            k_t, k_r, d_t, d_r, m_t, m_r = self._max
            self._gains = (
                scaled(k_t, scale),
                scaled(k_r, scale),
                scaled(d_t, scale, self._d_floor[0]),
                scaled(d_r, scale, self._d_floor[1]),
                scaled(m_t, scale),
                scaled(m_r, scale),
            )
            self._scale = scale
        return self._gains

    def diagonals(self, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """K_c, D_c, M_c (6,) each at ``scale`` (for :func:`impedance_wrench`)."""
        k_t, k_r, d_t, d_r, m_t, m_r = self.at(scale)
        return (
            np.array([k_t] * 3 + [k_r] * 3),
            np.array([d_t] * 3 + [d_r] * 3),
            np.array([m_t] * 3 + [m_r] * 3),
        )


def wrench(
    gains: tuple[float, ...],
    e_x: list[float],
    e_v: list[float],
    de_v: list[float] | None,
) -> list[float]:
    """F_m (6,) = K·e_x + D·e_v + M·ė_v for ``gains`` from :meth:`ImpedanceGains.at`; without
    the inertia term when ``de_v`` is None (M_c = 0)."""
    k_t, k_r, d_t, d_r, m_t, m_r = gains
    if de_v is None:
        return [
            k_t * e_x[0] + d_t * e_v[0],
            k_t * e_x[1] + d_t * e_v[1],
            k_t * e_x[2] + d_t * e_v[2],
            k_r * e_x[3] + d_r * e_v[3],
            k_r * e_x[4] + d_r * e_v[4],
            k_r * e_x[5] + d_r * e_v[5],
        ]
    return [
        k_t * e_x[0] + d_t * e_v[0] + m_t * de_v[0],
        k_t * e_x[1] + d_t * e_v[1] + m_t * de_v[1],
        k_t * e_x[2] + d_t * e_v[2] + m_t * de_v[2],
        k_r * e_x[3] + d_r * e_v[3] + m_r * de_v[3],
        k_r * e_x[4] + d_r * e_v[4] + m_r * de_v[4],
        k_r * e_x[5] + d_r * e_v[5] + m_r * de_v[5],
    ]


class VelocityErrorRate:
    """ė_v = d/dt (V_d − V), low-pass filtered with ``velocity_error_filter_s`` (the M_c term)."""

    def __init__(self, config: ControllerConfig) -> None:
        self._tau_s = config.velocity_error_filter_s
        self.rate = [0.0] * 6
        self._prev = [0.0] * 6

    def update(self, e_v: list[float], dt: float) -> list[float]:
        """The filtered rate (6,) after the velocity error ``e_v`` (6,) ``dt`` [s] later."""
        a = dt / (self._tau_s + dt)
        self.rate = [
            d + a * ((x - p) / dt - d) for d, x, p in zip(self.rate, e_v, self._prev, strict=True)
        ]
        self._prev = e_v
        return self.rate


def hold_pressing_on_ramp(
    e_x: list[float], n: list[float], k: float, k_prev: float, share: float
) -> bool:
    """While the stiffness rises (``k`` > ``k_prev`` > 0), take the pose error's part along
    ``n`` back by ``share``·(1 − K_prev/K), in place, so that K·e_n holds; True if it did.

    A rising stiffness on a held pose error presses harder by itself (K̇·e_n), faster than the
    force loop, whose gain goes with K_c · its scaled gains, corrects it. Array form:
    ``e_x[:3] -= (share * (1 - k_prev / k) * (e_x[:3] @ n)) * n``.
    """
    if not (k > k_prev > 0.0 and share > 0.0):
        return False
    c = share * (1.0 - k_prev / k) * dot3(e_x, n)
    e_x[0] -= c * n[0]
    e_x[1] -= c * n[1]
    e_x[2] -= c * n[2]
    return True


def limit_pressing(
    e_x: list[float], n: list[float], f_target: float, margin_n: float, k: float
) -> bool:
    """Cap the pressing part of the pose error, −e_x·n, at (F_d + margin)/K, in place; True if
    it was capped.

    While the stiffness is low the force source keeps moving the reference into the surface,
    and recovering stiffness would then press far too hard.
    """
    e_press = -dot3(e_x, n)
    limit = (f_target + margin_n) / max(k, _MIN_STIFFNESS)
    if e_press <= limit:
        return False
    c = e_press - limit
    e_x[0] += c * n[0]
    e_x[1] += c * n[1]
    e_x[2] += c * n[2]
    return True


def workspace_pull(
    wrench: list[float],
    d: list[float],
    v: list[float],
    radius_m: float,
    stiffness_n_per_m: float,
    damping_ns_per_m: float,
) -> None:
    """Add to ``wrench`` (6,), in place, the pull back of a tool beyond ``radius_m``: a spring
    on the distance past it and a damper on the radial speed, along the line from the task's
    anchor to the tool point (``d``: the tool point minus the anchor, (3,) world; ``v``: its
    twist, (6,) world). Nothing inside."""
    r = norm3(d)
    if r <= radius_m:
        return
    u = [d[0] / r, d[1] / r, d[2] / r]
    c = stiffness_n_per_m * (r - radius_m) + damping_ns_per_m * dot3(v, u)
    wrench[0] -= c * u[0]
    wrench[1] -= c * u[1]
    wrench[2] -= c * u[2]


@dataclass
class ReferencePose:
    """The integral state of the impedance law: a pose integrated from V_d.

    max_error_m / max_error_rad: bound of |p_ref − p| and of the rotation error; when the tool is
    blocked, the reference waits for it instead of winding up (the force stays bounded by
    K_c·max_error).
    """

    max_error_m: float = 0.03
    max_error_rad: float = 0.3
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    _p: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    @property
    def p(self) -> np.ndarray:
        """The reference position (3,) world [m], a copy."""
        return np.array(self._p)

    @p.setter
    def p(self, value) -> None:
        self._p = np.asarray(value, dtype=float).tolist()

    def reset(self, p_world: np.ndarray, R_world: np.ndarray) -> None:
        """Put the reference on the measured pose (no pose error)."""
        self._p = np.asarray(p_world, dtype=float).tolist()
        self.R = np.array(R_world, dtype=float)

    def integrate(self, v_d: np.ndarray, dt_s: float, p: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Advance by the desired twist ``v_d`` (6,) over ``dt_s``; return the pose error (6,).

        The error is (p_ref − p, log(R_ref Rᵀ)) in world, clamped to the bounds (the reference is
        pulled back along with it).
        """
        v = np.asarray(v_d, dtype=float).tolist()
        return np.array(self.integrate_list(v, dt_s, np.asarray(p, float).tolist(), R))

    def integrate_list(
        self, v_d: list[float], dt_s: float, p: list[float], R: np.ndarray
    ) -> list[float]:
        """:meth:`integrate` on lists (the 1 kHz path): ``v_d`` (6,), ``p`` (3,) → e_x (6,)."""
        pr = self._p
        pr = [pr[0] + v_d[0] * dt_s, pr[1] + v_d[1] * dt_s, pr[2] + v_d[2] * dt_s]
        self.R = pin.exp3(np.array([v_d[3] * dt_s, v_d[4] * dt_s, v_d[5] * dt_s])).dot(self.R)
        e = [pr[0] - p[0], pr[1] - p[1], pr[2] - p[2]]
        n = norm3(e)
        if n > self.max_error_m:
            f = self.max_error_m / n
            e = [e[0] * f, e[1] * f, e[2] * f]
            pr = [p[0] + e[0], p[1] + e[1], p[2] + e[2]]
        self._p = pr
        e_r = pin.log3(self.R.dot(R.T))
        n = norm3(e_r)
        if n > self.max_error_rad:
            e_r *= self.max_error_rad / n
            self.R = pin.exp3(e_r).dot(R)
        return e + e_r.tolist()

    def follow(self, p: list[float], e_p: list[float]) -> None:
        """Put the reference position at ``p`` + ``e_p`` (after a limit changed the error)."""
        self._p = [p[0] + e_p[0], p[1] + e_p[1], p[2] + e_p[2]]
