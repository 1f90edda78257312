"""The force-impedance controller: its parts against closed forms, the whole in closed loop.

Parts: the PID velocity sources and the friction estimate, the paper's adaptation laws, the
impedance law and its reference pose. Whole: the adaptive controller wiping on the flat scenario
in the in-process simulator, through the torque guard as the controller service runs it.
"""

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from common.errors import ConfigError
from common.messages import State, Telemetry
from common.robot import N_JOINTS, RobotModel
from common.scenario import load_scenario
from services.controller.adaptive import AdaptationLaw, scaled
from services.controller.force_impedance import (
    MAX_ELAPSED_TICKS,
    ControllerConfig,
    ForceImpedanceController,
    Output,
    task_spec_from_message,
)
from services.controller.impedance import ReferencePose, impedance_wrench
from services.controller.pid import PID, FrictionEstimator
from services.controller.safety import TorqueGuard
from services.controller.service import telemetry_message
from services.sim.bridge import SimRobot
from services.supervisor.task import task_message

ROOT = Path(__file__).resolve().parent.parent
FLAT = load_scenario(ROOT / "deploy" / "scenarios" / "flat.toml")
CFG = ControllerConfig()
K_MAX = CFG.k_trans_n_per_m
DT_S = 0.001


# --- PID --------------------------------------------------------------------------------------


def test_pid_proportional():
    pid = PID(kp=2.5, dim=3)
    np.testing.assert_allclose(pid.update(np.array([1.0, -2.0, 0.4]), DT_S), [2.5, -5.0, 1.0])


def test_pid_integral_of_a_constant_is_a_ramp():
    pid = PID(kp=0.0, ki=0.5)
    for n in range(1, 201):
        out = pid.update(np.array([2.0]), 0.01)
        # ∫ 2 dt over n steps of 0.01 s (the integral includes the current sample).
        assert out[0] == pytest.approx(0.5 * 2.0 * n * 0.01, rel=1e-12)


def test_pid_filtered_derivative_of_a_ramp_converges_to_its_slope():
    tau_s, slope = 0.01, 3.0
    pid = PID(kp=0.0, kd=1.0, derivative_tau_s=tau_s)
    a = DT_S / (tau_s + DT_S)
    outs = [pid.update(np.array([slope * n * DT_S]), DT_S)[0] for n in range(200)]
    # No history on the first sample; then a first-order filter of the constant raw slope.
    expected = [slope * (1.0 - (1.0 - a) ** n) for n in range(200)]
    np.testing.assert_allclose(outs, expected, rtol=1e-9, atol=1e-12)
    assert outs[-1] == pytest.approx(slope, rel=1e-6)  # 200 ms = 20 τ


def test_pid_scale_multiplies_the_output_and_the_integral_keeps_accumulating():
    full, half = PID(1.0, 2.0, 0.1, dim=2), PID(1.0, 2.0, 0.1, dim=2)
    rng = np.random.default_rng(0)
    for _ in range(50):
        e = rng.standard_normal(2)
        np.testing.assert_allclose(
            half.update(e, DT_S, 0.3), 0.3 * full.update(e, DT_S), rtol=1e-12
        )
    # Scale 0: no output, but the integral still integrates (a ramp-down does not freeze it).
    before = full.integral.copy()
    np.testing.assert_array_equal(full.update(np.array([1.0, -1.0]), DT_S, 0.0), [0.0, 0.0])
    np.testing.assert_allclose(full.integral, before + np.array([DT_S, -DT_S]))


def test_pid_integral_is_clamped_per_component():
    pid = PID(kp=0.0, ki=2.0, dim=2, integral_limit=0.5)
    for _ in range(1000):
        out = pid.update(np.array([10.0, -10.0]), DT_S)
    np.testing.assert_allclose(pid.integral, [0.5, -0.5])
    np.testing.assert_allclose(out, [1.0, -1.0])
    # No wind-up: the error reversing moves the integral off the bound at once.
    pid.update(np.array([-10.0, 10.0]), DT_S)
    np.testing.assert_allclose(pid.integral, [0.49, -0.49])


def test_pid_output_norm_is_clamped_keeping_its_direction():
    pid = PID(kp=1.0, dim=3, output_limit=1.0)
    np.testing.assert_allclose(pid.update(np.array([3.0, 4.0, 0.0]), DT_S), [0.6, 0.8, 0.0])
    np.testing.assert_allclose(pid.update(np.array([0.3, 0.4, 0.0]), DT_S), [0.3, 0.4, 0.0])


def test_pid_rejects_an_error_of_the_wrong_size():
    with pytest.raises(ValueError, match="2 components, expected 3"):
        PID(kp=1.0, dim=3).update(np.zeros(2), DT_S)


def test_the_null_space_solve_is_numpy_s_to_the_bit():
    from services.controller.force_impedance import _solve

    rng = np.random.default_rng(3)
    for _ in range(50):
        J = rng.standard_normal((6, 7))
        A = J @ J.T + 1e-6 * np.eye(6)
        np.testing.assert_array_equal(_solve(A, J), np.linalg.solve(A, J))


def test_pid_reset_forgets_the_integral_and_the_derivative():
    used, fresh = PID(1.0, 1.0, 0.5), PID(1.0, 1.0, 0.5)
    for n in range(100):
        used.update(np.array([np.sin(0.1 * n)]), DT_S)
    used.reset()
    for n in range(20):
        e = np.array([0.2 * n])
        np.testing.assert_array_equal(used.update(e, DT_S), fresh.update(e, DT_S))


# --- FrictionEstimator ------------------------------------------------------------------------


def sliding_samples(mu: float, n: int, seed: int = 0) -> list[tuple[float, float, float]]:
    """(normal force, tangential force magnitude, speed) of a sponge sliding with friction μ."""
    rng = np.random.default_rng(seed)
    f_n = rng.uniform(3.0, 15.0, n)
    f_t = mu * f_n + 0.05 * rng.standard_normal(n)
    return list(zip(f_n, f_t, rng.uniform(0.01, 0.1, n), strict=True))


def test_friction_estimate_converges_to_the_true_mu():
    est = FrictionEstimator()
    for sample in sliding_samples(0.45, 5000):
        mu = est.update(*sample)
    assert mu == pytest.approx(0.45, abs=3e-3)
    # Forgetting: it follows a change of surface within a few memory lengths (1 s each).
    for sample in sliding_samples(0.2, 5000, seed=1):
        mu = est.update(*sample)
    assert mu == pytest.approx(0.2, abs=5e-3)


def test_friction_force_is_full_from_the_slip_speed_and_linear_below_it():
    est = FrictionEstimator(mu_init=0.5, min_speed_m_s=0.02)
    assert est.force(10.0, 0.05) == pytest.approx(5.0)
    assert est.force(10.0, 0.02) == pytest.approx(5.0)
    assert est.force(10.0, 0.01) == pytest.approx(2.5)
    assert est.force(10.0, 0.0) == 0.0
    coulomb = FrictionEstimator(mu_init=0.5, min_speed_m_s=0.0)
    assert coulomb.force(10.0, 1e-6) == pytest.approx(5.0)


def test_friction_estimate_ignores_samples_without_pressing_or_sliding():
    est = FrictionEstimator()
    mu0 = est.mu
    assert mu0 == est.mu_init
    for f_n, f_t, speed in [(1.0, 5.0, 0.05), (0.0, 3.0, 0.1), (10.0, 8.0, 0.001), (10.0, 8.0, 0)]:
        assert est.update(f_n, f_t, speed) == mu0
    for sample in sliding_samples(0.6, 3000):
        est.update(*sample)
    mu = est.mu
    assert est.update(1.5, 100.0, 0.05) == mu  # below min_normal_n
    assert est.update(20.0, 100.0, 0.0) == mu  # sticking, not sliding


# --- AdaptationLaw ----------------------------------------------------------------------------


def test_normal_mode_holds_the_maximum():
    law = AdaptationLaw()
    for t in (0.0, 1.0, 100.0):
        assert law.update(t) == 1.0
    assert law.at_max


def test_adaptive_mode_is_the_papers_linear_drop():
    # K(t) = max(K(t0) − α(t − t0), 0), α = K_max / drop_s, from K(t0) = K_max.
    law = AdaptationLaw(drop_s=0.25, recover_s=3.0)
    law.set_mode("adaptive", 2.0)
    assert law.mode == "adaptive"
    alpha = K_MAX / 0.25
    for t in (2.0, 2.05, 2.1, 2.2, 2.25, 2.3, 5.0):
        expected = max(K_MAX - alpha * (t - 2.0), 0.0)
        assert scaled(K_MAX, law.update(t)) == pytest.approx(expected, abs=1e-9)
    assert not law.at_max


def test_recovery_mode_is_the_papers_linear_rise():
    # K(t) = min(K(t0) + β(t − t0), K_max), β = K_max / recover_s, from K(t0) = 0.
    law = AdaptationLaw(drop_s=0.25, recover_s=3.0)
    law.set_mode("adaptive", 0.0)
    law.set_mode("recovery", 1.0)
    assert law.mode == "recovery"
    beta = K_MAX / 3.0
    for t in (1.0, 1.5, 2.5, 3.9, 4.0, 4.5, 10.0):
        expected = min(0.0 + beta * (t - 1.0), K_MAX)
        assert scaled(K_MAX, law.update(t)) == pytest.approx(expected, abs=1e-9)
    assert law.at_max
    assert law.mode == "recovery"  # only the supervisor declares "normal" again


def test_switching_mid_ramp_starts_the_new_ramp_from_the_current_value():
    law = AdaptationLaw(drop_s=0.25, recover_s=3.0)
    law.set_mode("adaptive", 0.0)
    law.set_mode("recovery", 0.1)  # t0 = 0.1 s, K(t0) = 1 − 0.1 / 0.25 = 0.6
    assert law.update(0.1) == pytest.approx(0.6, abs=1e-12)
    assert law.update(0.4) == pytest.approx(0.6 + 0.3 / 3.0, abs=1e-12)
    law.set_mode("adaptive", 0.4)  # re-entry: t0 = 0.4 s, K(t0) = 0.7
    assert law.update(0.4) == pytest.approx(0.7, abs=1e-12)
    assert law.update(0.5) == pytest.approx(0.7 - 0.1 / 0.25, abs=1e-12)
    assert law.update(0.575) == pytest.approx(0.0, abs=1e-12)
    assert law.update(0.6) == 0.0


def test_setting_the_same_mode_again_does_not_restart_the_ramp():
    law = AdaptationLaw(drop_s=0.25)
    law.set_mode("adaptive", 0.0)
    law.set_mode("adaptive", 0.1)
    assert law.update(0.2) == pytest.approx(1.0 - 0.2 / 0.25, abs=1e-12)


def test_normal_mode_is_the_maximum_at_once():
    law = AdaptationLaw()
    law.set_mode("adaptive", 0.0)
    law.update(1.0)
    law.set_mode("normal", 1.0)
    assert law.scale == 1.0
    assert law.update(1.0) == 1.0


def test_scaled_goes_from_the_floor_to_the_maximum():
    assert scaled(90.0, 0.0, 9.0) == 9.0
    assert scaled(90.0, 1.0, 9.0) == 90.0
    assert scaled(90.0, 0.5, 9.0) == pytest.approx(49.5)


def test_bad_mode_names_the_allowed_ones():
    law = AdaptationLaw()
    with pytest.raises(ConfigError, match=r"'panic'.*allowed: normal, adaptive, recovery"):
        law.set_mode("panic", 0.0)
    with pytest.raises(ConfigError, match=r"'panic'.*allowed: normal, adaptive, recovery"):
        AdaptationLaw(mode="panic")


@pytest.mark.parametrize(
    "drop_s, recover_s", [(0.0, 3.0), (0.25, 0.0), (-1.0, 3.0), (0.25, -3.0), (np.nan, 3.0)]
)
def test_bad_adaptation_times_raise(drop_s, recover_s):
    with pytest.raises(ConfigError, match=r"must be > 0 s"):
        AdaptationLaw(drop_s=drop_s, recover_s=recover_s)


# --- impedance law ----------------------------------------------------------------------------


def test_impedance_step_response_is_the_critically_damped_closed_form():
    # A unit point mass per axis pulled to a unit step of the reference: m ẍ = K(1 − x) + D(0 − ẋ).
    # With K = ω², D = 2ω: x(t) = 1 − (1 + ωt)·e^(−ωt).
    omega = np.array([2.0, 5.0, 10.0, 3.0, 7.0, 20.0])  # (6,) [rad/s], one per axis
    K, D, M = omega**2, 2.0 * omega, np.zeros(6)
    zero = np.zeros(6)

    def accel(x, v):
        return impedance_wrench(1.0 - x, zero - v, zero, K, D, M)  # / m = 1 kg

    dt, n = 1e-3, 2000
    x, v = np.zeros(6), np.zeros(6)
    worst = 0.0
    for i in range(1, n + 1):  # RK4
        k1x, k1v = v, accel(x, v)
        k2x, k2v = v + 0.5 * dt * k1v, accel(x + 0.5 * dt * k1x, v + 0.5 * dt * k1v)
        k3x, k3v = v + 0.5 * dt * k2v, accel(x + 0.5 * dt * k2x, v + 0.5 * dt * k2v)
        k4x, k4v = v + dt * k3v, accel(x + dt * k3x, v + dt * k3v)
        x = x + dt / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
        v = v + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        t = i * dt
        worst = max(worst, np.abs(x - (1.0 - (1.0 + omega * t) * np.exp(-omega * t))).max())
    assert worst < 1e-6
    assert np.all(x < 1.0)  # critically damped: no overshoot


def test_impedance_signs_and_units():
    K = np.array([2000.0] * 3 + [60.0] * 3)  # [N/m], [N·m/rad]
    D = np.array([90.0] * 3 + [3.0] * 3)  # [N·s/m], [N·m·s/rad]
    M = np.array([2.0] * 3 + [0.1] * 3)  # [kg], [kg·m²]
    zero = np.zeros(6)
    e = np.array([0.01, -0.002, 0.0, 0.1, 0.0, -0.05])  # [m, rad]
    # Reference ahead of the tool → force towards it: 1 cm at 2000 N/m is 20 N.
    np.testing.assert_allclose(
        impedance_wrench(e, zero, zero, K, D, M), [20.0, -4.0, 0.0, 6.0, 0.0, -3.0]
    )
    np.testing.assert_allclose(impedance_wrench(zero, e, zero, K, D, M), D * e)
    np.testing.assert_allclose(impedance_wrench(zero, zero, e, K, D, M), M * e)
    np.testing.assert_array_equal(impedance_wrench(zero, zero, zero, K, D, M), zero)


def rodrigues(w: np.ndarray) -> np.ndarray:
    """exp of the rotation vector ``w`` (3,), by Rodrigues' formula (independent of pinocchio)."""
    theta = float(np.linalg.norm(w))
    k = w / theta
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * Kx + (1.0 - np.cos(theta)) * Kx @ Kx


def test_reference_pose_integrates_a_constant_twist_exactly():
    p0 = np.array([0.5, 0.1, 0.3])
    R0 = rodrigues(np.array([0.1, 2.0, -0.3]))
    twist = np.array([0.02, -0.01, 0.03, 0.3, -0.2, 0.5])  # (6,) [m/s, rad/s], world
    ref = ReferencePose(max_error_m=np.inf, max_error_rad=np.inf)
    ref.reset(p0, R0)
    n, dt = 1000, DT_S
    for _ in range(n):
        e = ref.integrate(twist, dt, p0, R0)  # the tool stays at the start
    T = n * dt
    np.testing.assert_allclose(ref.p, p0 + twist[:3] * T, atol=1e-12)
    np.testing.assert_allclose(ref.R, rodrigues(twist[3:] * T) @ R0, atol=1e-12)
    np.testing.assert_allclose(ref.R, pin.exp3(twist[3:] * T) @ R0, atol=1e-12)
    np.testing.assert_allclose(e, twist * T, atol=1e-12)


def test_reference_pose_reset_gives_no_error():
    ref = ReferencePose()
    p, R = np.array([0.4, 0.0, 0.2]), rodrigues(np.array([3.0, 0.1, 0.0]))
    ref.reset(p, R)
    np.testing.assert_allclose(ref.integrate(np.zeros(6), DT_S, p, R), np.zeros(6), atol=1e-12)


def test_reference_pose_error_is_clamped_without_wind_up():
    p, R = np.array([0.4, 0.0, 0.2]), np.eye(3)
    ref = ReferencePose(max_error_m=0.01, max_error_rad=0.1)
    ref.reset(p, R)
    twist = np.array([0.03, 0.04, 0.0, 0.0, 0.0, 0.2])
    for _ in range(1000):  # blocked tool: 5 cm and 0.2 rad of reference motion
        e = ref.integrate(twist, DT_S, p, R)
    np.testing.assert_allclose(e[:3], [0.006, 0.008, 0.0], atol=1e-12)  # along the twist, 1 cm
    np.testing.assert_allclose(e[3:], [0.0, 0.0, 0.1], atol=1e-12)
    np.testing.assert_allclose(ref.p, p + e[:3], atol=1e-15)  # the reference waits for the tool
    # Reversing, the error shrinks at once instead of unwinding the excess first.
    e = ref.integrate(-twist, DT_S, p, R)
    np.testing.assert_allclose(e[:3], [0.006 - 0.03e-3, 0.008 - 0.04e-3, 0.0], atol=1e-12)
    np.testing.assert_allclose(e[3:], [0.0, 0.0, 0.1 - 0.2e-3], atol=1e-12)


# --- controller configuration -----------------------------------------------------------------


def flat_task():
    return task_spec_from_message(task_message(FLAT, 0))


def test_unknown_controller_names_the_allowed_ones():
    with pytest.raises(ConfigError, match=r"'pd'.*allowed: adaptive, fixed_stiff, fixed_compliant"):
        ForceImpedanceController(RobotModel(), flat_task(), kind="pd")


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"k_trans_n_per_m": -1.0}, "k_trans_n_per_m"),
        ({"kp_force": np.nan}, "kp_force"),
        ({"compliant_fraction": 1.5}, "compliant_fraction"),
        ({"drop_s": 0.0}, "drop_s"),
        ({"approach_near_m": 0.0}, "approach_near_m.*> 0 m"),
    ],
)
def test_bad_controller_config_names_the_key(kwargs, key):
    with pytest.raises(ConfigError, match=key):
        ControllerConfig(**kwargs)


def test_free_air_bounds_are_fast_far_above_the_task_plane_and_slow_near_it():
    # One blend for the approach along the normal and the pull back onto the path.
    cfg = ControllerConfig(far_approach_speed_m_s=0.2, approach_near_m=0.05)
    c = ForceImpedanceController(RobotModel(), flat_task(), cfg)
    speeds = [c._free_air_bound(0.05, c._far_blend(h)) for h in (-0.01, 0.0, 0.05, 0.075, 0.1, 1.0)]
    assert speeds == pytest.approx([0.05, 0.05, 0.05, 0.125, 0.2, 0.2])
    # A far speed below the near one never speeds the landing up.
    assert c._free_air_bound(0.3, 1.0) == 0.3


@pytest.mark.parametrize("height_m, speed_m_s", [(0.3, 0.2), (0.02, 0.05)])
def test_the_pull_back_onto_the_path_is_fast_only_far_above_the_task_plane(height_m, speed_m_s):
    # The tool held still 10 cm beside the path's start point (along the task's x, across the
    # pattern's velocity there), height_m above the task plane, no contact: the reference, which
    # integrates V_d, moves towards the path at the free-air bound of that height.
    state = SimRobot(FLAT).state()
    model = RobotModel()
    task = flat_task()
    probe = ForceImpedanceController(model, task, CFG)
    probe.step(0.0, state.q, np.zeros(N_JOINTS), np.zeros(6))
    p_tool, R_t = probe._p, task.R_world_task
    start_uv = np.array([0.5 * task.size_m, 0.0])  # the circle's point at phase 0
    path_start = p_tool + 0.10 * R_t[:, 0] - height_m * R_t[:, 2]
    task = dataclasses.replace(task, anchor_world=path_start - R_t[:, :2] @ start_uv)
    c = ForceImpedanceController(model, task, CFG)
    refs = [
        c.step(k * DT_S, state.q, np.zeros(N_JOINTS), np.zeros(6)).p_ref_world for k in range(41)
    ]
    along_x = (refs[40] - refs[0]) @ R_t[:, 0] / (40 * DT_S)
    assert along_x == pytest.approx(speed_m_s, rel=1e-3)


# --- closed loop on the flat scenario ---------------------------------------------------------

WIPE_TICKS = 3000  # 1 s pressing (settle), then 2 s of wiping
ADAPT_TICK = WIPE_TICKS  # supervisor says "adaptive" at 3.0 s
RECOVER_TICK = ADAPT_TICK + 400  # and "recovery" 400 ms later, once fully compliant
RECOVER_TICKS = round(CFG.recover_s / DT_S)
END_TICK = RECOVER_TICK + RECOVER_TICKS + 200
SWITCH_WINDOW = 500  # ticks after a switch in which the torque must stay continuous


@dataclass
class Episode:
    """One closed-loop run: the controller's outputs and the guard's view, per tick."""

    controller: ForceImpedanceController
    guard: TorqueGuard
    outputs: list[Output] = field(default_factory=list)
    modes: list[str] = field(default_factory=list)
    tau_applied: list[np.ndarray] = field(default_factory=list)
    clamped: list[int] = field(default_factory=list)  # guard.clamped after each tick
    nonfinite: list[int] = field(default_factory=list)  # guard.nonfinite after each tick

    def array(self, name: str) -> np.ndarray:
        """One Output field over the run, shape (ticks, ...)."""
        return np.array([getattr(o, name) for o in self.outputs])


def run_flat(kind: str, ticks: int, switches=None, nan_ticks=(), config=CFG) -> Episode:
    """Wipe on the flat scenario for ``ticks``, applying ``switches`` {tick: mode}.

    As the controller service does it: modes due at a tick are set before that tick's step, and
    every torque goes through the torque guard with gravity as the fallback.
    """
    switches = switches or {}
    sim = SimRobot(FLAT)
    model = RobotModel()
    controller = ForceImpedanceController(model, flat_task(), config, kind=kind, dt_s=sim.dt_s)
    guard = TorqueGuard(model.limits.tau_max, model.limits.dtau_max, sim.dt_s)
    run = Episode(controller, guard)
    state = sim.state()
    for tick in range(ticks):
        if tick in switches:
            controller.set_mode(switches[tick], state.t_sim)
        wrench = np.full(6, np.nan) if tick in nan_ticks else state.wrench_tool
        out = controller.step(state.t_sim, state.q, state.dq, wrench)
        tau = guard.apply(out.tau, fallback=model.gravity(state.q))
        run.outputs.append(out)
        run.modes.append(controller.mode)
        run.tau_applied.append(tau)
        run.clamped.append(guard.clamped)
        run.nonfinite.append(guard.nonfinite)
        sim.step(tau)
        state = sim.state()
    return run


@pytest.fixture(scope="module")
def adaptive_run() -> Episode:
    return run_flat("adaptive", END_TICK, {ADAPT_TICK: "adaptive", RECOVER_TICK: "recovery"})


def test_force_rmse_over_a_normal_phase_is_within_half_a_newton(adaptive_run):
    window = slice(1500, ADAPT_TICK)  # wiping, 0.5 s after settling, until the switch
    assert set(adaptive_run.modes[window]) == {"normal"}
    err = adaptive_run.array("f_measured_n")[window] - adaptive_run.array("f_target_n")[window]
    assert np.sqrt(np.mean(err**2)) <= 0.5
    assert adaptive_run.array("phase")[ADAPT_TICK - 1] > 0.4  # it did wipe (0.5 loop in 2 s)


def test_adaptive_mode_drops_the_stiffness_to_2_percent_within_300_ms(adaptive_run):
    k = adaptive_run.array("k_trans_n_per_m")
    assert np.all(k[:ADAPT_TICK] == K_MAX)
    assert k[ADAPT_TICK + 300] <= 0.02 * K_MAX
    drop = k[ADAPT_TICK:RECOVER_TICK]
    assert np.all(np.diff(drop) <= 0.0)
    assert set(adaptive_run.modes[ADAPT_TICK:RECOVER_TICK]) == {"adaptive"}
    assert adaptive_run.array("kp_force")[ADAPT_TICK + 300] == 0.0  # the PIDs drop with it


def test_recovery_mode_raises_the_stiffness_monotonically_back_to_max(adaptive_run):
    k = adaptive_run.array("k_trans_n_per_m")[RECOVER_TICK:]
    assert np.all(np.diff(k) >= 0.0)
    # The paper's law in the loop: K = β·(t − t0), β = K_max / recover_s, from K(t0) = 0.
    n = np.arange(len(k))
    np.testing.assert_allclose(k, np.minimum(K_MAX * n * DT_S / CFG.recover_s, K_MAX), atol=1e-6)
    assert k[RECOVER_TICKS - 2] < K_MAX
    assert np.all(k[RECOVER_TICKS + 1 :] == K_MAX)
    assert set(adaptive_run.modes[RECOVER_TICK:]) == {"recovery"}
    assert adaptive_run.controller.law.at_max


def recovery_overshoot_n(run: Episode) -> float:
    """The most the measured force exceeds its target in the recovery [N]."""
    f, f_d = run.array("f_measured_n"), run.array("f_target_n")
    return float(np.max(f[RECOVER_TICK:] - f_d[RECOVER_TICK:]))


def test_the_recovery_lands_without_pressing_past_the_target(adaptive_run):
    # The recovery starts from the released arm (no pose error, no integral) at zero stiffness;
    # the force loop's gain goes with K_c times its own scaled gains, slow at first. The
    # paper's controller (the pressing pose error kept as K_c rises, the integral gathering
    # the whole landing) presses past the target once the stiffness has grown.
    papers = run_flat(
        "adaptive",
        END_TICK,
        {ADAPT_TICK: "adaptive", RECOVER_TICK: "recovery"},
        config=dataclasses.replace(CFG, ramp_hold_force=0.0, integrate_force_in_recovery=True),
    )
    assert recovery_overshoot_n(papers) > 2.0
    assert recovery_overshoot_n(adaptive_run) < 0.5
    # ... and it does land: the target is reached within half the ramp (not a force that never
    # comes, which would also never press past it).
    f, f_d = adaptive_run.array("f_measured_n"), adaptive_run.array("f_target_n")
    at_target = np.flatnonzero(f[RECOVER_TICK:] >= f_d[RECOVER_TICK:])
    assert at_target.size and at_target[0] < RECOVER_TICKS // 2


@pytest.mark.parametrize("share", [1.0, 0.0])
def test_a_rising_stiffness_holds_the_impedance_s_pressing(share):
    # The arm held still, the reference pressed 5 mm into the surface, then the F/T reads the
    # target force along the normal: no force error and no integral (ki 0), so along the normal
    # the reference moves only by the ramp hold. Adaptive for 0.1 s (K at 60 %), then recovery.
    # Nothing moves it along the surface (no pattern, no pull onto the path), so its pose error
    # stays far inside the reference's bound.
    cfg = dataclasses.replace(CFG, ki_force=0.0, k_track_per_s=0.0, ramp_hold_force=share)
    state = SimRobot(FLAT).state()
    task = dataclasses.replace(flat_task(), settle_s=100.0, period_s=1e9)
    c = ForceImpedanceController(RobotModel(), task, cfg)
    q, dq = state.q, np.zeros(N_JOINTS)
    c.step(0.0, q, dq, np.zeros(6))
    n = c.task.R_world_task[:, 2]
    tick = 1
    while -(c.ref.p - c._p) @ n < 0.005:  # no force: V_f presses at the approach speed
        c.step(tick * DT_S, q, dq, np.zeros(6))
        tick += 1
    wrench = np.concatenate([c._R.T @ (c.task.target_force_n(0.0) * n), np.zeros(3)])
    press = []
    for mode, ticks in (("normal", 100), ("adaptive", 100), ("recovery", 500)):
        c.set_mode(mode, tick * DT_S)
        for _ in range(ticks):
            out = c.step(tick * DT_S, q, dq, wrench)
            assert out.f_measured_n == pytest.approx(out.f_target_n)
            press.append(-out.k_trans_n_per_m * float(out.pose_error[:3] @ n))
            tick += 1
    press = np.array(press)
    s_low = 1.0 - 0.099 / CFG.drop_s  # the last adaptive step, 99 ms after the switch
    assert press[199] == pytest.approx(s_low * press[99], rel=1e-9)  # the drop lets go
    # The recovery's ramp starts where the adaptive one is at its switch, 100 ms after its own.
    s_start = 1.0 - 0.1 / CFG.drop_s
    k_rise = (s_start + 0.499 / CFG.recover_s) / s_start
    if share:
        np.testing.assert_allclose(press[200:], press[200], rtol=1e-9)
    else:  # the pose error holds, so the pressing rises with K_c
        assert press[-1] == pytest.approx(k_rise * press[200], rel=1e-9)


def test_a_controller_that_sees_every_other_state_keeps_the_clock(adaptive_run):
    # A realtime controller that falls behind answers the newest state only: here it sees every
    # second tick and the bridge applies each command for two ticks. Each step integrates the
    # 2 ms that passed, so the pattern keeps the schedule the disturbances are placed by (one
    # period per step ran it at half speed) and the force is tracked as well as at 1 kHz.
    sim = SimRobot(FLAT)
    model = RobotModel()
    controller = ForceImpedanceController(model, flat_task(), CFG, dt_s=sim.dt_s)
    guard = TorqueGuard(model.limits.tau_max, model.limits.dtau_max, sim.dt_s)
    err = []
    for tick in range(0, ADAPT_TICK, 2):
        state = sim.state()
        out = controller.step(state.t_sim, state.q, state.dq, state.wrench_tool)
        if tick >= 1500:
            err.append(out.f_measured_n - out.f_target_n)
        tau = guard.apply(out.tau, fallback=model.gravity(state.q))
        sim.step(tau)
        sim.step(tau)
    every_tick = adaptive_run.array("phase")[ADAPT_TICK - 2]  # the same state's tick
    # the same to a period: the step at which wiping starts integrates the tick before it too
    assert abs(out.phase - every_tick) <= 1.5 * DT_S / FLAT.task.period_s
    assert out.phase > 0.4
    assert np.sqrt(np.mean(np.square(err))) <= 0.5


def test_the_workspace_bound_pulls_back_only_beyond_its_radius():
    c = ForceImpedanceController(RobotModel(), flat_task(), CFG, dt_s=DT_S)
    radius = c.task.size_m + CFG.workspace_margin_m
    u = np.array([0.6, 0.0, 0.8])
    v = np.concatenate([0.1 * u, np.zeros(3)])  # moving outwards at 0.1 m/s
    inside = np.arange(6.0)
    c._bound_to_workspace(inside, 0.99 * radius * u, v)
    np.testing.assert_array_equal(inside, np.arange(6.0))
    beyond = np.zeros(6)
    c._bound_to_workspace(beyond, (radius + 0.1) * u, v)
    pull = CFG.workspace_stiffness_n_per_m * 0.1 + CFG.workspace_damping_ns_per_m * 0.1
    np.testing.assert_allclose(beyond[:3], -pull * u, rtol=1e-12)
    assert np.all(beyond[3:] == 0.0)


def test_a_steady_push_on_the_compliant_arm_stops_near_the_workspace_bound(tmp_path):
    # 30 N for 2 s up and back on the released arm: without the bound it went 1.2 m, over its
    # base into a stretched elbow, and never came back to the surface.
    text = (ROOT / "deploy" / "scenarios" / "flat.toml").read_text()
    text += """
[[disturbances]]
kind = "drag"
at_s = 1.0
duration_s = 2.0
force_n = 30.0
direction = [-1.0, 0.0, 1.0]
"""
    path = tmp_path / "push.toml"
    path.write_text(text)
    scenario = load_scenario(path)
    sim = SimRobot(scenario)
    model = RobotModel()
    task = task_spec_from_message(task_message(scenario, 0))
    controller = ForceImpedanceController(model, task, CFG, dt_s=sim.dt_s)
    guard = TorqueGuard(model.limits.tau_max, model.limits.dtau_max, sim.dt_s)
    radius = task.size_m + CFG.workspace_margin_m
    farthest = 0.0
    for tick in range(3500):
        state = sim.state()
        if tick == 1000:
            controller.set_mode("adaptive", state.t_sim)
        out = controller.step(state.t_sim, state.q, state.dq, state.wrench_tool)
        sim.step(guard.apply(out.tau, fallback=model.gravity(state.q)))
        farthest = max(farthest, float(np.linalg.norm(state.p_world_tool - task.anchor_world)))
    assert radius < farthest < radius + 0.15


def test_a_stall_is_integrated_as_at_most_the_watchdog_s_periods():
    c = ForceImpedanceController(RobotModel(), flat_task(), CFG, dt_s=DT_S)
    assert [c._elapsed_s(t) for t in (5.0, 5.001, 5.003, 5.003, 6.0)] == pytest.approx(
        [DT_S, DT_S, 2 * DT_S, DT_S, MAX_ELAPSED_TICKS * DT_S]
    )


@pytest.mark.parametrize("switch_tick", [ADAPT_TICK, RECOVER_TICK], ids=["adaptive", "recovery"])
def test_no_torque_rate_clamp_at_a_mode_switch(adaptive_run, switch_tick):
    window = slice(switch_tick - 1, switch_tick + SWITCH_WINDOW)
    clamped = adaptive_run.clamped[window]
    assert clamped[0] == clamped[-1], "the torque guard clamped after the mode switch"
    tau = adaptive_run.array("tau")[window]  # (T, 7) as computed
    step_max = adaptive_run.guard.dtau_max * DT_S  # (7,) [N·m per tick]
    assert np.all(np.abs(np.diff(tau, axis=0)) <= step_max)
    np.testing.assert_array_equal(np.array(adaptive_run.tau_applied[window]), tau)


def drive(scenario, kind: str, ticks: int, switches=None):
    """Sim and controller in this process, the torque through the guard as the service does;
    yields ``(controller, task, output)`` every tick, after the controller's step."""
    switches = switches or {}
    sim = SimRobot(scenario)
    model = RobotModel()
    task = task_spec_from_message(task_message(scenario, 0))
    controller = ForceImpedanceController(model, task, CFG, kind=kind, dt_s=sim.dt_s)
    guard = TorqueGuard(model.limits.tau_max, model.limits.dtau_max, sim.dt_s)
    state = sim.state()
    for tick in range(ticks):
        if tick in switches:
            controller.set_mode(switches[tick], state.t_sim)
        out = controller.step(state.t_sim, state.q, state.dq, state.wrench_tool)
        yield controller, task, out
        sim.step(guard.apply(out.tau, fallback=model.gravity(state.q)))
        state = sim.state()


def test_a_drag_far_above_the_surface_teaches_the_estimates_nothing():
    # flat_drag's 30 N pull from 2.0 s, compliant from 2.065 s as the supervisor decided in
    # that episode: the arm is thrown up, and the sensor reads the pull as a pressing force.
    scenario = load_scenario(ROOT / "deploy" / "scenarios" / "flat_drag.toml")
    drag = dataclasses.replace(scenario.disturbances[0], at_s=2.0)
    scenario = dataclasses.replace(scenario, disturbances=(drag,))
    far, mu, n = [], [], []
    for controller, task, out in drive(scenario, "adaptive", 4500, {2065: "adaptive"}):
        height = float((controller._p - task.anchor_world) @ task.R_world_task[:, 2])
        far.append(height >= 2.0 * CFG.approach_near_m)
        mu.append(out.friction_mu)
        n.append(out.n_target_world)
    far, mu, n = np.array(far), np.array(mu), np.array(n)
    first = int(np.argmax(far))
    assert far[first:].all() and far.sum() > 1500, "the drag did not throw the arm up"
    assert np.all(mu[first:] == mu[first - 1])
    # n̂ learns nothing up there; it may only relax towards the task's normal (free air).
    tilt = np.arccos(np.clip(n[first - 1 :] @ task.R_world_task[:, 2], -1.0, 1.0))
    assert np.all(np.diff(tilt) <= 1e-12)


def test_a_lines_reversals_do_not_tilt_the_normal_estimate_on_a_flat_table():
    # flat_line: 10-cm strokes every 4 s; the sponge slows down to each reversal and rubs with
    # less than μN there. Correcting for the full μN tilted n̂ by up to 21° before each one.
    scenario = load_scenario(ROOT / "deploy" / "scenarios" / "flat_line.toml")
    tilt, phase = [], []
    # 1 s settling, then 1.5 loops: three reversals
    for _, task, out in drive(scenario, "fixed_stiff", 7000):
        tilt.append(
            np.degrees(np.arccos(np.clip(out.n_target_world @ task.R_world_task[:, 2], -1, 1)))
        )
        phase.append(out.phase)
    tilt, phase = np.array(tilt), np.array(phase)
    assert phase[-1] > 1.3
    assert tilt[phase > 0.1].max() < 6.0
    assert out.friction_mu == pytest.approx(0.5, abs=0.05)  # the table's μ


@pytest.mark.parametrize("relax_s", [0.5, 0.0])
def test_without_contact_the_normal_estimate_relaxes_to_the_tasks_normal(relax_s):
    # n̂ tilted 20° (as a drag's pull leaves it), the tool in free air: it returns to the
    # task's normal with the time constant n_relax_s, or stays put with 0.
    state = SimRobot(FLAT).state()
    task = flat_task()
    cfg = dataclasses.replace(CFG, n_relax_s=relax_s)
    c = ForceImpedanceController(RobotModel(), task, cfg)
    z = task.R_world_task[:, 2]
    tilted = np.cos(np.radians(20.0)) * z + np.sin(np.radians(20.0)) * task.R_world_task[:, 0]
    c.step(0.0, state.q, np.zeros(N_JOINTS), np.zeros(6))
    c.n_world = tilted.copy()
    ticks = 500  # one time constant of the default
    for k in range(1, ticks + 1):
        out = c.step(k * DT_S, state.q, np.zeros(N_JOINTS), np.zeros(6))
    tilt = np.degrees(np.arccos(np.clip(out.n_target_world @ z, -1.0, 1.0)))
    if relax_s == 0.0:
        assert tilt == pytest.approx(20.0, abs=1e-9)
    else:  # the chord shrinks by e^-1 (the angle almost so at 20°)
        chord = np.linalg.norm(out.n_target_world - z) / np.linalg.norm(tilted - z)
        assert chord == pytest.approx(np.exp(-ticks * DT_S / relax_s), rel=0.02)


def test_recovery_from_mid_ramp_keeps_the_torque_continuous():
    # Adaptive for 100 ms (stiffness at 60 %), recovery, adaptive again, recovery again.
    switches = {2000: "adaptive", 2100: "recovery", 2400: "adaptive", 2500: "recovery"}
    run = run_flat("adaptive", 2800, switches)
    assert run.clamped[-1] == run.clamped[1999] == 0
    k = run.array("k_trans_n_per_m")
    assert k[2100] == pytest.approx(0.6 * K_MAX)
    assert k[2500] == pytest.approx((0.6 + 0.3 / CFG.recover_s - 0.1 / CFG.drop_s) * K_MAX)
    assert np.all(run.array("f_measured_n")[2000:] > 3.0)  # never lets go of the surface


def test_fixed_stiff_ignores_modes():
    run = run_flat("fixed_stiff", 2500, {1500: "adaptive", 1800: "recovery"})
    np.testing.assert_array_equal(run.array("k_trans_n_per_m"), K_MAX)
    np.testing.assert_array_equal(run.array("stiffness_scale"), 1.0)
    np.testing.assert_array_equal(run.array("kp_force"), CFG.kp_force)
    assert set(run.modes) == {"normal"}


def test_fixed_compliant_runs_at_the_compliant_fraction():
    run = run_flat("fixed_compliant", 2500, {1500: "adaptive", 1800: "recovery"})
    k = run.array("k_trans_n_per_m")
    np.testing.assert_allclose(k, CFG.compliant_fraction * K_MAX, rtol=1e-12)
    np.testing.assert_array_equal(run.array("kp_force"), CFG.kp_force)  # PIDs stay at full gain
    assert set(run.modes) == {"normal"}
    assert run.clamped[-1] == 0


# --- outputs ----------------------------------------------------------------------------------

SHAPES = {
    "tau": (N_JOINTS,),
    "n_target_world": (3,),
    "v_tool": (6,),
    "p_ref_world": (3,),
    "p_path_world": (3,),
    "pose_error": (6,),
}


def test_outputs_are_finite_and_shaped(adaptive_run):
    for name, shape in SHAPES.items():
        values = adaptive_run.array(name)
        assert values.shape == (END_TICK, *shape), name
        assert np.all(np.isfinite(values)), name
    for name in ("phase", "f_target_n", "f_measured_n", "stiffness_scale", "kp_force"):
        assert np.all(np.isfinite(adaptive_run.array(name))), name
    np.testing.assert_allclose(np.linalg.norm(adaptive_run.array("n_target_world"), axis=1), 1.0)
    scale = adaptive_run.array("stiffness_scale")
    assert np.all((scale >= 0.0) & (scale <= 1.0))
    assert np.all(np.diff(adaptive_run.array("phase")) >= 0.0)
    assert 0.0 <= adaptive_run.array("friction_mu").min()


@pytest.mark.parametrize("tick", [0, ADAPT_TICK + 300, END_TICK - 1])
def test_outputs_make_a_valid_telemetry_message(adaptive_run, tick):
    out = adaptive_run.outputs[tick]
    state = State(
        seq=tick,
        t_sim=tick * DT_S,
        t_wall=0.0,
        tick=tick,
        q=np.zeros(7),
        dq=np.zeros(7),
        tau_measured=np.zeros(7),
        p_world_tool=np.zeros(3),
        quat_world_tool=[1.0, 0, 0, 0],
        v_world_tool=np.zeros(6),
        wrench_tool=np.zeros(6),
        contact=True,
        held=False,
    )
    msg = telemetry_message(
        out, state, adaptive_run.modes[tick], adaptive_run.tau_applied[tick], 1e-6, tick, 0.0
    )
    assert Telemetry.decode(msg.encode()).k_trans_n_per_m == out.k_trans_n_per_m


def test_a_nan_wrench_never_reaches_the_arm_and_does_not_stick():
    nan_ticks = {1500, *range(1700, 1710)}  # one dropped F/T sample, then a 10 ms burst
    run = run_flat("adaptive", 2000, nan_ticks=nan_ticks)
    applied = np.array(run.tau_applied)  # (T, 7)
    assert np.all(np.isfinite(applied))
    # The controller's state is not poisoned: its torque is finite again right after.
    tau = run.array("tau")
    after = [t for t in range(1500, 2000) if t not in nan_ticks]
    assert np.all(np.isfinite(tau[after]))
    assert run.nonfinite[-1] <= len(nan_ticks)
    assert np.all(np.abs(np.diff(applied, axis=0)) <= run.guard.dtau_max * DT_S + 1e-12)


def test_guard_falls_back_on_a_nonfinite_computed_torque():
    model = RobotModel()
    guard = TorqueGuard(model.limits.tau_max, model.limits.dtau_max, DT_S)
    first = guard.apply(np.full(N_JOINTS, 0.5), fallback=np.zeros(N_JOINTS))
    bad = np.full(N_JOINTS, 0.5)
    bad[3] = np.nan
    np.testing.assert_array_equal(guard.apply(bad, fallback=np.zeros(N_JOINTS)), first)
    assert guard.nonfinite == 1


# --- the pattern's feed-forward (off by default) ----------------------------------------------


def zigzag_force_errors(config: ControllerConfig, tmp_path, ticks: int = 5000) -> np.ndarray:
    """F − F_d per tick of a stiff zigzag on the flat table, from 2 s (a second of wiping in)."""
    text = (ROOT / "deploy" / "scenarios" / "flat.toml").read_text()
    path = tmp_path / "zigzag.toml"
    path.write_text(text.replace('pattern = "circle"', 'pattern = "zigzag"'))
    scenario = load_scenario(path)
    assert scenario.task.pattern == "zigzag"
    sim = SimRobot(scenario)
    model = RobotModel()
    task = task_spec_from_message(task_message(scenario, 0))
    controller = ForceImpedanceController(model, task, config, kind="fixed_stiff", dt_s=sim.dt_s)
    guard = TorqueGuard(model.limits.tau_max, model.limits.dtau_max, sim.dt_s)
    errors = []
    for tick in range(ticks):
        state = sim.state()
        out = controller.step(state.t_sim, state.q, state.dq, state.wrench_tool)
        if tick >= 2000:
            errors.append(out.f_measured_n - out.f_target_n)
        sim.step(guard.apply(out.tau, fallback=model.gravity(state.q)))
    return np.array(errors)


def test_the_feed_forward_is_off_by_default():
    assert CFG.feedforward_inertia == 0.0 and CFG.feedforward_friction == 0.0


def test_the_feed_forward_lowers_the_force_error_of_a_zigzag(tmp_path):
    # At every reversal of a stroke the impedance alone needs a pose error to turn the arm and
    # to drag the sponge against friction; both flip there and the sponge dips or lifts.
    off = zigzag_force_errors(CFG, tmp_path)
    on = zigzag_force_errors(
        dataclasses.replace(CFG, feedforward_inertia=1.0, feedforward_friction=1.0), tmp_path
    )
    rms_off, rms_on = (float(np.sqrt(np.mean(e**2))) for e in (off, on))
    assert rms_on < 0.8 * rms_off, (rms_on, rms_off)
    assert np.abs(on).max() < np.abs(off).max()


def test_the_inertia_feed_forward_is_the_mass_matrix_times_the_least_norm_acceleration():
    model = RobotModel()
    task = flat_task()
    cfg = dataclasses.replace(CFG, feedforward_inertia=0.5)
    sim = SimRobot(FLAT)
    state = sim.state()
    runs = []
    for config in (CFG, cfg):
        controller = ForceImpedanceController(model, task, config, kind="fixed_stiff")
        controller.phase = 0.3  # mid-pattern, where the VMP accelerates
        controller._t_start = state.t_sim - 10.0
        controller._q0 = state.q.copy()
        controller.ref.reset(*model.tool_pose(state.q))
        runs.append((controller, controller.step(state.t_sim, state.q, state.dq, np.zeros(6))))
    (c_off, off), (c_on, on) = runs
    assert c_on.phase == c_off.phase
    _, _, acc = c_on.vmp.evaluate_with_acceleration(c_on.phase, 1.0 / task.period_s)
    a_world = task.R_world_task[:, :2] @ acc
    assert np.linalg.norm(a_world) > 0.1  # the check below would be vacuous without it
    J = model.tool_jacobian(state.q)
    ddq = np.linalg.pinv(J)[:, :3] @ (0.5 * a_world)
    np.testing.assert_allclose(on.tau - off.tau, model.mass_matrix(state.q) @ ddq, atol=1e-6)


def test_the_friction_feed_forward_pushes_mu_n_along_the_pattern_velocity():
    controller = ForceImpedanceController(RobotModel(), flat_task(), CFG)
    v = np.array([0.03, -0.04, 0.0])  # 50 mm/s: above the slip speed
    push = controller._friction_push(10.0, v)
    np.testing.assert_allclose(push, controller.friction.mu * 10.0 * v / 0.05)
    slow = controller._friction_push(10.0, v * 0.1)  # 5 mm/s: the regularised law's quarter
    np.testing.assert_allclose(np.linalg.norm(slow), 0.25 * controller.friction.mu * 10.0)
    np.testing.assert_array_equal(controller._friction_push(10.0, np.zeros(3)), np.zeros(3))


@pytest.mark.parametrize("name", ["feedforward_inertia", "feedforward_friction"])
def test_a_feed_forward_share_beyond_one_is_refused(name):
    with pytest.raises(ConfigError, match=rf"{name} must be in \[0, 1\]"):
        ControllerConfig(**{name: 1.5})
