"""The task-space impedance law of the paper, on velocity sources.

    F_m = D_c (V_d − V) + K_c ∫(V_d − V) dt + M_c d/dt (V_d − V)

The integral of the velocity error is kept as a reference pose (p_ref, R_ref) integrated from
the desired twist V_d, so that ∫(V_d − V) = (p_ref − p, log(R_ref Rᵀ)) exactly, without drift
(:class:`ReferencePose`). K_c, D_c, M_c follow the adaptation factor (:class:`ImpedanceGains`,
rebuilt only when the factor changes). Two limits act on the pressing part of the pose error
(:func:`hold_pressing_on_ramp`, :func:`limit_pressing`), and beyond the workspace radius a
spring pulls the tool back (:func:`workspace_pull`). The torque is τ = Jᵀ F_m + C(q, q̇)q̇ + g(q)
+ N(q)·τ_null (:mod:`dynamics`).

The per-tick arithmetic is compiled (the ``*_k`` kernels, :mod:`jit`); the list functions and
the classes here call them (what the tests exercise), the controller's tick calls them on its
buffers.
"""

from __future__ import annotations

import numpy as np

from services.controller.adaptive import scaled
from services.controller.config import ControllerConfig
from services.controller.jit import dot3, exp3, kernel, log3, norm3

_MIN_STIFFNESS = 1e-9  # [N/m]: the press limit divides by K_c, which reaches 0 when released

GAINS_PARAMS = 8
"""prm of :class:`ImpedanceGains`: the six maxima (k_t, k_r, d_t, d_r, m_t, m_r) and the
damping floors (translational, rotational)."""
RATE_STATE = 12  # the filtered rate of the velocity error (6), the previous error (6)
REF_STATE = 12  # the reference position (3) and rotation (3, 3) row by row
REF_PARAMS = 2  # max_error_m, max_error_rad


@kernel
def gains_k(prm, scale: float, out) -> None:
    """out (6,) = (k_t, k_r, d_t, d_r, m_t, m_r) at adaptation factor ``scale``
    (:meth:`ImpedanceGains.at`)."""
    for i in range(6):
        floor = prm[4 + i] if i == 2 or i == 3 else 0.0
        out[i] = floor + (prm[i] - floor) * scale


@kernel
def wrench_k(g, e_x, e_v, de_v, with_inertia: bool, out) -> None:
    """out (6,) = K·e_x + D·e_v (+ M·ė_v with ``with_inertia``) for gains ``g`` (6,)."""
    for i in range(6):
        r = 0 if i < 3 else 1
        if with_inertia:
            out[i] = g[r] * e_x[i] + g[2 + r] * e_v[i] + g[4 + r] * de_v[i]
        else:
            out[i] = g[r] * e_x[i] + g[2 + r] * e_v[i]


@kernel
def error_rate_k(st, tau_s: float, e_v, dt: float) -> None:
    """The filtered rate st[0:6] of the velocity error after ``e_v`` (6,), ``dt`` [s] later;
    st[6:12] keeps ``e_v`` (:class:`VelocityErrorRate`)."""
    a = dt / (tau_s + dt)
    for i in range(6):
        d = st[i]
        st[i] = d + a * ((e_v[i] - st[6 + i]) / dt - d)
        st[6 + i] = e_v[i]


@kernel
def hold_pressing_k(e_x, n, k: float, k_prev: float, share: float) -> bool:
    """:func:`hold_pressing_on_ramp` on e_x (6,), in place."""
    if not (k > k_prev > 0.0 and share > 0.0):
        return False
    c = share * (1.0 - k_prev / k) * dot3(e_x, n)
    e_x[0] -= c * n[0]
    e_x[1] -= c * n[1]
    e_x[2] -= c * n[2]
    return True


@kernel
def limit_pressing_k(e_x, n, f_target: float, margin_n: float, k: float) -> bool:
    """:func:`limit_pressing` on e_x (6,), in place."""
    e_press = -dot3(e_x, n)
    limit = (f_target + margin_n) / max(k, _MIN_STIFFNESS)
    if e_press <= limit:
        return False
    c = e_press - limit
    e_x[0] += c * n[0]
    e_x[1] += c * n[1]
    e_x[2] += c * n[2]
    return True


@kernel
def workspace_pull_k(wrench, d, v, radius_m: float, stiffness: float, damping: float) -> None:
    """:func:`workspace_pull` on wrench (6,), in place."""
    r = norm3(d)
    if r <= radius_m:
        return
    u0, u1, u2 = d[0] / r, d[1] / r, d[2] / r
    c = stiffness * (r - radius_m) + damping * (v[0] * u0 + v[1] * u1 + v[2] * u2)
    wrench[0] -= c * u0
    wrench[1] -= c * u1
    wrench[2] -= c * u2


@kernel
def _matmul3(A, B, out) -> None:
    """out (3, 3) = A B."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@kernel
def _matmul3_t(A, B, out) -> None:
    """out (3, 3) = A Bᵀ."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[j, 0] + A[i, 1] * B[j, 1] + A[i, 2] * B[j, 2]


@kernel
def ref_integrate_k(st, prm, v_d, dt_s: float, p, R, e_x) -> None:
    """Advance the reference pose ``st`` by the twist ``v_d`` (6,) over ``dt_s``; e_x (6,) =
    the pose error (:meth:`ReferencePose.integrate`)."""
    for i in range(3):
        st[i] = st[i] + v_d[i] * dt_s
    Rr = st[3:12].reshape((3, 3))
    E = np.empty((3, 3))
    exp3(v_d[3] * dt_s, v_d[4] * dt_s, v_d[5] * dt_s, E)
    M = np.empty((3, 3))
    _matmul3(E, Rr, M)
    Rr[:, :] = M
    for i in range(3):
        e_x[i] = st[i] - p[i]
    n = norm3(e_x)
    if n > prm[0]:
        f = prm[0] / n
        for i in range(3):
            e_x[i] = e_x[i] * f
            st[i] = p[i] + e_x[i]
    _matmul3_t(Rr, R, M)  # R_ref Rᵀ
    w = e_x[3:6]
    log3(M, w)
    n = norm3(w)
    if n > prm[1]:
        f = prm[1] / n
        w[0], w[1], w[2] = w[0] * f, w[1] * f, w[2] * f
        exp3(w[0], w[1], w[2], E)
        _matmul3(E, R, M)
        Rr[:, :] = M


@kernel
def ref_follow_k(st, p, e_p) -> None:
    """Put the reference position st[0:3] at p + e_p[:3]."""
    for i in range(3):
        st[i] = p[i] + e_p[i]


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
        self.prm = np.array([*self._max, *self._d_floor], dtype=float)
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
    out = np.empty(6)
    inertia = de_v is not None
    de = np.asarray(de_v if inertia else e_v, float)
    args = (np.asarray(e_x, float), np.asarray(e_v, float), de)
    wrench_k(np.asarray(gains, float), *args, inertia, out)
    return out.tolist()


class VelocityErrorRate:
    """ė_v = d/dt (V_d − V), low-pass filtered with ``velocity_error_filter_s`` (the M_c term)."""

    def __init__(self, config: ControllerConfig) -> None:
        self._tau_s = config.velocity_error_filter_s
        self.st = np.zeros(RATE_STATE)

    def bind(self, st: np.ndarray) -> None:
        """Keep the state in ``st`` (a view of the controller's buffer) from now on."""
        st[:] = self.st
        self.st = st

    @property
    def rate(self) -> list[float]:
        """The filtered rate (6,)."""
        return self.st[0:6].tolist()

    def update(self, e_v: list[float], dt: float) -> list[float]:
        """The filtered rate (6,) after the velocity error ``e_v`` (6,) ``dt`` [s] later."""
        error_rate_k(self.st, self._tau_s, np.asarray(e_v, float), float(dt))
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
    e = np.array([*e_x[:3], 0.0, 0.0, 0.0], float)
    done = hold_pressing_k(e, np.asarray(n, float), float(k), float(k_prev), float(share))
    e_x[0], e_x[1], e_x[2] = e[0], e[1], e[2]
    return done


def limit_pressing(
    e_x: list[float], n: list[float], f_target: float, margin_n: float, k: float
) -> bool:
    """Cap the pressing part of the pose error, −e_x·n, at (F_d + margin)/K, in place; True if
    it was capped.

    While the stiffness is low the force source keeps moving the reference into the surface,
    and recovering stiffness would then press far too hard.
    """
    e = np.array([*e_x[:3], 0.0, 0.0, 0.0], float)
    done = limit_pressing_k(e, np.asarray(n, float), float(f_target), float(margin_n), float(k))
    e_x[0], e_x[1], e_x[2] = e[0], e[1], e[2]
    return done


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
    w = np.array(wrench[:6], float)
    args = (np.asarray(d, float), np.asarray(v, float), float(radius_m))
    workspace_pull_k(w, *args, float(stiffness_n_per_m), float(damping_ns_per_m))
    wrench[0], wrench[1], wrench[2] = w[0], w[1], w[2]


class ReferencePose:
    """The integral state of the impedance law: a pose integrated from V_d.

    max_error_m / max_error_rad: bound of |p_ref − p| and of the rotation error; when the tool is
    blocked, the reference waits for it instead of winding up (the force stays bounded by
    K_c·max_error). State ``st``: the position (3) and the rotation (3, 3) row by row.
    """

    def __init__(self, max_error_m: float = 0.03, max_error_rad: float = 0.3) -> None:
        self.st = np.zeros(REF_STATE)
        self.st[3:12] = np.eye(3).ravel()
        self.prm = np.array([max_error_m, max_error_rad], dtype=float)

    def bind(self, st: np.ndarray, prm: np.ndarray) -> None:
        """Keep the state and parameters in ``st``, ``prm`` (views of the controller's
        buffers) from now on, starting from the current ones."""
        st[:] = self.st
        prm[:] = self.prm
        self.st, self.prm = st, prm

    @property
    def max_error_m(self) -> float:
        """Bound of |p_ref − p| [m]."""
        return float(self.prm[0])

    @property
    def max_error_rad(self) -> float:
        """Bound of the rotation error [rad]."""
        return float(self.prm[1])

    @property
    def p(self) -> np.ndarray:
        """The reference position (3,) world [m], a copy."""
        return self.st[0:3].copy()

    @p.setter
    def p(self, value) -> None:
        self.st[0:3] = value

    @property
    def R(self) -> np.ndarray:
        """The reference rotation (3, 3) world, a copy."""
        return self.st[3:12].reshape(3, 3).copy()

    @R.setter
    def R(self, value) -> None:
        self.st[3:12] = np.asarray(value, dtype=float).ravel()

    def reset(self, p_world: np.ndarray, R_world: np.ndarray) -> None:
        """Put the reference on the measured pose (no pose error)."""
        self.st[0:3] = p_world
        self.st[3:12] = np.asarray(R_world, dtype=float).ravel()

    def integrate(self, v_d: np.ndarray, dt_s: float, p: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Advance by the desired twist ``v_d`` (6,) over ``dt_s``; return the pose error (6,).

        The error is (p_ref − p, log(R_ref Rᵀ)) in world, clamped to the bounds (the reference is
        pulled back along with it).
        """
        e = np.empty(6)
        args = (np.asarray(v_d, float), float(dt_s), np.asarray(p, float), np.asarray(R, float))
        ref_integrate_k(self.st, self.prm, *args, e)
        return e

    def integrate_list(
        self, v_d: list[float], dt_s: float, p: list[float], R: np.ndarray
    ) -> list[float]:
        """:meth:`integrate` on lists: ``v_d`` (6,), ``p`` (3,) → e_x (6,)."""
        return self.integrate(v_d, dt_s, p, R).tolist()

    def follow(self, p: list[float], e_p: list[float]) -> None:
        """Put the reference position at ``p`` + ``e_p`` (after a limit changed the error)."""
        ref_follow_k(self.st, np.asarray(p, float), np.asarray(e_p[:3], float))
