"""The loop owner's last word on every torque: the joints' position and velocity limits
(:func:`joint_limits_k`, :class:`JointLimits`), then finite, within the torque limits and within
the torque-rate limit (:func:`guard_k`, :class:`TorqueGuard`).

What acted on a tick is a bit of ``Telemetry.limits`` (``LIMIT_*``)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from common.messages import TELEMETRY_LIMITS
from common.robot import Limits, RobotModel
from services.controller.jit import kernel

NEEDS_FALLBACK = -1  # guard_k: a non-finite torque and no previous command to replace it
GUARD_TORQUE, GUARD_NONFINITE, GUARD_RATE = 1, 2, 4  # guard_k's result bits

# Bits of Telemetry.limits: what acted on the tick's torque.
LIMIT_POSITION = TELEMETRY_LIMITS["position"]  # a joint inside its position margin: pushed back
LIMIT_VELOCITY = TELEMETRY_LIMITS["velocity"]  # above ``velocity_damping_from``: damped
LIMIT_VELOCITY_CLAMP = TELEMETRY_LIMITS["velocity_clamp"]  # its acceleration bounded
LIMIT_TORQUE = TELEMETRY_LIMITS["torque"]  # the torque limit clamped a joint
LIMIT_RATE = TELEMETRY_LIMITS["torque_rate"]  # the torque-rate limit clamped a joint
LIMIT_NAMES = {bit: name for name, bit in TELEMETRY_LIMITS.items()}

# Rows of the parameter array of joint_limits_k, one column per joint.
L_LO, L_HI, L_K_POS, L_D_POS, L_V_SOFT, L_V_CLAMP, L_D_VEL, L_JERK = range(8)
L_ROWS = 8


@kernel
def limit_bits(guard_code: int) -> int:
    """The ``LIMIT_*`` bits of a :func:`guard_k` result (0 for :data:`NEEDS_FALLBACK`)."""
    if guard_code < 0:
        return 0
    return (LIMIT_TORQUE if guard_code & GUARD_TORQUE else 0) | (
        LIMIT_RATE if guard_code & GUARD_RATE else 0
    )


@kernel
def joint_limits_k(q, dq, nle, tau, M, Minv, L, horizon_s: float, out) -> int:
    """out (n,) = ``tau`` (n,) with the joints' limits enforced: ``q``, ``dq`` the joints'
    state, ``nle`` C q̇ + g, ``M`` and ``Minv`` the mass matrix and its inverse (their upper
    triangles are read, as Pinocchio's ``crba`` and ``computeMinverse`` fill them), ``L`` the
    parameters (rows ``L_*``, a column per joint). Returns the ``LIMIT_*`` bits of what acted.

    1. Inside a position margin a spring and a one-sided damper push the joint back.
    2. Above the soft velocity a damper brakes the joint, linear in the excess.
    3. The velocity clamp: the accelerations q̈ = M⁻¹(τ − C q̇ − g) are bounded so that each
       joint can still stop at its clamp velocity with its torque changing at a share of its
       rate limit (|q̈| ≤ √(2 j Δv), j that share of the rate limit over the joint's own
       inertia M_ii, Δv the speed left to the clamp velocity), and brake within
       ``horizon_s`` when above it; the torque is then C q̇ + g + M q̈ of the bounded q̈
       (every joint's, as M couples them). A non-finite ``tau`` is passed on as it is (the
       guard replaces it)."""
    n = tau.shape[0]
    flags = 0
    finite = True
    for i in range(n):
        t = tau[i]
        x, v = q[i], dq[i]
        if x < L[L_LO, i]:
            t += L[L_K_POS, i] * (L[L_LO, i] - x) - L[L_D_POS, i] * min(v, 0.0)
            flags |= LIMIT_POSITION
        elif x > L[L_HI, i]:
            t -= L[L_K_POS, i] * (x - L[L_HI, i]) + L[L_D_POS, i] * max(v, 0.0)
            flags |= LIMIT_POSITION
        over = abs(v) - L[L_V_SOFT, i]
        if over > 0.0:
            t -= (1.0 if v > 0.0 else -1.0) * L[L_D_VEL, i] * over
            flags |= LIMIT_VELOCITY
        if not np.isfinite(t):
            finite = False
        out[i] = t
    if not finite:
        return flags
    ddq = np.empty(n)
    for i in range(n):
        a = 0.0
        for k in range(n):
            a += (Minv[i, k] if i <= k else Minv[k, i]) * (out[k] - nle[k])
        ddq[i] = a
    clamped = False
    for i in range(n):
        v, v_c = dq[i], L[L_V_CLAMP, i]
        jerk = L[L_JERK, i] / M[i, i]
        hi = math.sqrt(2.0 * jerk * (v_c - v)) if v < v_c else (v_c - v) / horizon_s
        lo = -math.sqrt(2.0 * jerk * (v_c + v)) if v > -v_c else (-v_c - v) / horizon_s
        if ddq[i] > hi:
            ddq[i], clamped = hi, True
        elif ddq[i] < lo:
            ddq[i], clamped = lo, True
    if not clamped:
        return flags
    for i in range(n):
        t = nle[i]
        for k in range(n):
            t += (M[i, k] if i <= k else M[k, i]) * ddq[k]
        out[i] = t
    return flags | LIMIT_VELOCITY_CLAMP


def limit_params(limits: Limits, config) -> np.ndarray:
    """The parameter array (``L_ROWS``, n) of :func:`joint_limits_k` for the arm's ``limits``
    and the controller's config (``joint_margin_*``, ``velocity_*``)."""
    c = config
    tau_max, dq_max = np.asarray(limits.tau_max, float), np.asarray(limits.dq_max, float)
    L = np.zeros((L_ROWS, tau_max.size))
    margin = c.joint_margin_rad
    L[L_LO] = limits.q_min + margin
    L[L_HI] = limits.q_max - margin
    L[L_K_POS] = c.joint_margin_torque_share * tau_max / margin if margin > 0 else 0.0
    L[L_D_POS] = c.joint_margin_damping_nms_per_rad
    L[L_V_SOFT] = c.velocity_damping_from * dq_max
    L[L_V_CLAMP] = c.velocity_clamp_from * dq_max
    span = (c.velocity_clamp_from - c.velocity_damping_from) * dq_max
    L[L_D_VEL] = c.velocity_damping_torque_share * tau_max / span
    L[L_JERK] = c.velocity_clamp_rate_share * limits.dtau_max
    return L


@dataclass
class JointLimits:
    """The joints' position and velocity limits on every torque (:func:`joint_limits_k`),
    with a count of the ticks each ``LIMIT_*`` acted on
    (``counts``, by :data:`LIMIT_NAMES`; the guard's bits counted with them)."""

    params: np.ndarray  # (L_ROWS, n), limit_params
    horizon_s: float  # bound_acceleration's
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LIMIT_NAMES.values(), 0))

    def count(self, bits: int) -> None:
        """Count the ``LIMIT_*`` bits of one tick."""
        if bits:
            for bit, name in LIMIT_NAMES.items():
                if bits & bit:
                    self.counts[name] += 1

    def apply(self, q, dq, nle, tau, M, Minv) -> tuple[np.ndarray, int]:
        """``(tau with the limits enforced (a new array), the LIMIT_* bits)``
        (:func:`joint_limits_k`); counted by the caller with the guard's bits
        (:meth:`count`)."""
        q, dq, nle, M, Minv = (np.asarray(a, float) for a in (q, dq, nle, M, Minv))
        out = np.empty(len(tau))
        bits = joint_limits_k(
            q, dq, nle, np.asarray(tau, float), M, Minv, self.params, self.horizon_s, out
        )
        return out, bits


@kernel
def guard_k(t, tau_max, step, prev, has_prev: bool, out) -> int:
    """out (n,) = the torque to send for ``t`` (n,): limited to ±tau_max, then to ±step around
    ``prev`` (with ``has_prev``), which then keeps ``out``. Returns the bits
    :data:`GUARD_TORQUE` (the torque limit clamped), :data:`GUARD_RATE` (the rate limit
    clamped) and :data:`GUARD_NONFINITE` (``t`` was not finite and ``prev`` replaced it), or
    :data:`NEEDS_FALLBACK` (nothing written) if it was not finite and there is no ``prev``."""
    n = t.shape[0]
    finite = True
    for i in range(n):
        if not np.isfinite(t[i]):
            finite = False
    if not finite and not has_prev:
        return NEEDS_FALLBACK
    src = t if finite else prev
    code = 0 if finite else GUARD_NONFINITE
    for i in range(n):
        x = src[i]
        m = tau_max[i]
        y = -m if -m > x else x
        y = m if m < y else y
        if y != x:
            code |= GUARD_TORQUE
        if has_prev:
            z = y
            lo, hi = prev[i] - step[i], prev[i] + step[i]
            y = lo if lo > y else y
            y = hi if hi < y else y
            if y != z:
                code |= GUARD_RATE
        out[i] = y
    for i in range(n):
        prev[i] = out[i]
    return code


@dataclass
class TorqueGuard:
    """Clamps torques and their rate of change; replaces non-finite commands.

    tau_max: (n,) torque limits [N·m].
    dtau_max: (n,) torque-rate limits [N·m/s].
    dt_s: control period [s].
    fallback: what a non-finite command is replaced by — the previous applied command.
    """

    tau_max: np.ndarray
    dtau_max: np.ndarray
    dt_s: float
    previous: np.ndarray | None = None
    nonfinite: int = 0  # commands replaced because they held NaN / inf
    clamped: int = 0  # ticks where the torque or rate clamp was active
    last_code: int = 0  # the guard_k result of the last apply
    _step_max: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self._step_max = self.dtau_max * self.dt_s
        self._tau_max_arr = np.array(self.tau_max, dtype=float).reshape(-1)
        self._step_arr = np.array(self._step_max, dtype=float).reshape(-1)
        # The previous command: what the next one's rate limit and fallback use.
        self._has_prev = self.previous is not None
        self._prev_arr = np.zeros(len(self._tau_max_arr))
        if self._has_prev:
            self._prev_arr[:] = np.asarray(self.previous, float)

    def start_from(self, tau: np.ndarray) -> None:
        """Take ``tau`` (n,) as the previous command if none was sent yet: the first command's
        rate limit then counts from it (the arm's own C q̇ + g, what a bridge holds the arm
        with before the first command, ``docs/bridge.md``)."""
        if not self._has_prev:
            self._prev_arr[:] = tau
            self._has_prev = True
            self.previous = self._prev_arr.copy()

    def count(self, code: int, applied: np.ndarray) -> None:
        """Take the result of a :func:`guard_k` call made on this guard's arrays (the service's
        compiled answer): count it and keep ``applied`` as :attr:`previous`."""
        if code & GUARD_NONFINITE:
            self.nonfinite += 1
        if code & (GUARD_TORQUE | GUARD_RATE):
            self.clamped += 1
        self._has_prev = True
        self.previous = applied

    def apply(self, tau: np.ndarray, fallback: np.ndarray | Callable[[], np.ndarray]) -> np.ndarray:
        """The torque to send for computed ``tau`` (n,); its guard_k result in
        :attr:`last_code`.

        ``fallback`` replaces a non-finite ``tau`` when no command was sent yet: an array, or a
        function returning one (called only then, e.g. the gravity torques of the state).
        The compiled :func:`guard_k`.
        """
        if type(tau) is np.ndarray and tau.dtype == np.float64 and tau.ndim == 1:
            t = tau
        else:
            t = np.asarray(tau, dtype=float).reshape(-1)
        n = len(self._tau_max_arr)
        if len(t) != n:
            raise ValueError(f"torque has {len(t)} values, expected {n}")
        out = np.empty(n)
        code = guard_k(t, self._tau_max_arr, self._step_arr, self._prev_arr, self._has_prev, out)
        if code == NEEDS_FALLBACK:
            self.nonfinite += 1
            fb = np.asarray(fallback() if callable(fallback) else fallback, float).reshape(-1)
            if len(fb) != n or not np.isfinite(fb).all():
                fb = np.zeros(n)
            code = guard_k(fb, self._tau_max_arr, self._step_arr, self._prev_arr, False, out)
        elif code & GUARD_NONFINITE:
            self.nonfinite += 1
        if code & (GUARD_TORQUE | GUARD_RATE):
            self.clamped += 1
        self.last_code = code
        self._has_prev = True
        # A new array each tick, also kept as ``previous`` (for inspection; the guard itself
        # keeps its own copy, so a caller changing the array changes nothing here).
        self.previous = out
        return out


class TorqueSafety:
    """The joint limits, then the torque guard, on one torque: what the controller service
    applies to every law's torque (its compiled path computes the same numbers).

    The first command's rate limit counts from the arm's own C q̇ + g (``start_from``). After
    :meth:`apply`, ``bits`` holds the ``LIMIT_*`` bits of what acted (``Telemetry.limits``).
    """

    def __init__(self, model: RobotModel, config, dt_s: float) -> None:
        """``config``: the controller's (its ``joint_margin_*`` and ``velocity_*`` keys)."""
        lim = model.limits
        self.limits = JointLimits(limit_params(lim, config), config.velocity_clamp_horizon_s)
        self.guard = TorqueGuard(lim.tau_max, lim.dtau_max, dt_s)
        self._pin = (model.model, model.data)
        self.bits = 0

    def apply(self, q, dq, nle, tau, fallback) -> np.ndarray:
        """The torque to send for the law's ``tau`` (n,) at joints ``q``, ``dq`` with C q̇ + g
        ``nle``; ``fallback`` as :meth:`TorqueGuard.apply`'s."""
        m, d = self._pin
        q = np.asarray(q, float)
        M, Minv = pin.crba(m, d, q), pin.computeMinverse(m, d, q)
        limited, bits = self.limits.apply(q, dq, nle, tau, M, Minv)
        if np.isfinite(nle).all():
            self.guard.start_from(np.asarray(nle, float))
        applied = self.guard.apply(limited, fallback)
        self.bits = bits | limit_bits(self.guard.last_code)
        self.limits.count(self.bits)
        return applied
