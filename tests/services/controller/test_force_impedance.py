"""The force-impedance controller as a whole: its config, and the adaptive controller wiping on
the flat scenario in the in-process simulator, through the torque guard as the controller service
runs it.

Its parts have their own tests: test_sources.py (V_VMP, V_f, V_r, V_t), test_normal.py (the
surface-normal estimate), test_friction.py, test_impedance.py (the law, its gain schedule and
limits, the reference pose), test_dynamics.py (posture, inverse dynamics), test_adaptive.py,
test_pid.py, test_vmp.py.
"""

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import pytest

from common.errors import ConfigError
from common.messages import State, Telemetry
from common.robot import N_JOINTS, RobotModel
from common.scenario import load_scenario
from services.controller.force_impedance import (
    MAX_ELAPSED_TICKS,
    ControllerConfig,
    ForceImpedanceController,
    Output,
    task_spec_from_message,
)
from services.controller.friction import sliding_force
from services.controller.safety import TorqueGuard
from services.controller.service import telemetry_message, telemetry_payload
from services.sim.bridge import SimRobot
from services.supervisor.task import task_message
from tests.support.paths import REPO

ROOT = REPO
FLAT = load_scenario(ROOT / "deploy" / "scenarios" / "flat.toml")
CFG = ControllerConfig()
K_MAX = CFG.k_trans_n_per_m
DT_S = 0.001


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
        ({"friction_forgetting": 1.5}, "friction_forgetting"),
        ({"friction_forgetting": 0.0}, "friction_forgetting"),
        ({"slide_max_normal_share": 2.0}, "slide_max_normal_share"),
        ({"moment_target_nm": (0.0,)}, "moment_target_nm"),
        ({"moment_target_nm": (0.0, np.inf)}, "moment_target_nm"),
        ({"max_elapsed_ticks": 0}, "max_elapsed_ticks"),
        ({"vmp_kernels": 1}, "vmp_kernels"),
        ({"vmp_width": 0.0}, "vmp_width"),
    ],
)
def test_bad_controller_config_names_the_key(kwargs, key):
    with pytest.raises(ConfigError, match=key):
        ControllerConfig(**kwargs)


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
    p_tool, R_t = probe.p_tool, task.R_world_task
    start_uv = np.array([0.5 * task.size_m, 0.0])  # the circle's point at phase 0
    path_start = p_tool + 0.10 * R_t[:, 0] - height_m * R_t[:, 2]
    task = dataclasses.replace(task, anchor_world=path_start - R_t[:, :2] @ start_uv)
    # The law's own pull (after a drag threw the arm off), not the approach planned at a start.
    c = ForceImpedanceController(model, task, dataclasses.replace(CFG, approach_skip_m=1.0))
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
    while -(c.ref.p - c.p_tool) @ n < 0.005:  # no force: V_f presses at the approach speed
        c.step(tick * DT_S, q, dq, np.zeros(6))
        tick += 1
    wrench = np.concatenate([c.R_tool.T @ (c.task.target_force_n(0.0) * n), np.zeros(3)])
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
    assert [c.elapsed_s(t) for t in (5.0, 5.001, 5.003, 5.003, 6.0)] == pytest.approx(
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
        height = float((controller.p_tool - task.anchor_world) @ task.R_world_task[:, 2])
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
    # The service's trusted path gives the same bytes, without validating again.
    args = (state, adaptive_run.modes[tick], adaptive_run.tau_applied[tick], 1e-6, tick, 0.0)
    assert telemetry_payload(out, *args) == msg.encode()
    # A non-finite computed torque is logged as the applied one, on both paths.
    bad = dataclasses.replace(out, tau=np.full(N_JOINTS, np.nan))
    assert telemetry_payload(bad, *args) == telemetry_message(bad, *args).encode()
    assert Telemetry.decode(telemetry_payload(bad, *args)).tau_computed.tolist() == (
        adaptive_run.tau_applied[tick].tolist()
    )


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
        controller.t_start = state.t_sim - 10.0
        controller.q0 = state.q.tolist()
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
    push = sliding_force(controller.friction, 10.0, v.tolist())
    np.testing.assert_allclose(push, controller.friction.mu * 10.0 * v / 0.05)
    slow = sliding_force(controller.friction, 10.0, (v * 0.1).tolist())  # 5 mm/s: a quarter
    np.testing.assert_allclose(np.linalg.norm(slow), 0.25 * controller.friction.mu * 10.0)
    assert sliding_force(controller.friction, 10.0, [0.0, 0.0, 0.0]) == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("name", ["feedforward_inertia", "feedforward_friction"])
def test_a_feed_forward_share_beyond_one_is_refused(name):
    with pytest.raises(ConfigError, match=rf"{name} = 1.5: expected a finite number in \[0, 1\]"):
        ControllerConfig(**{name: 1.5})


def test_every_gain_of_the_tick_is_a_config_key(tmp_path):
    # The numbers the tick used as literals before it was split into rules are config keys
    # with those values as defaults (so the defaults change nothing), read from TOML as any.
    from services.controller.config import load_config

    defaults = {
        "force_integral_limit_ns": 20.0,
        "pid_derivative_filter_s": 0.01,
        "dir_integral_limit_rad_s": 0.5,
        "dir_velocity_limit_rad_s": 1.0,
        "torque_velocity_limit_rad_s": 0.5,
        "moment_target_nm": (0.0, 0.0),
        "velocity_error_filter_s": 0.005,
        "max_pose_error_m": 0.03,
        "max_pose_error_rad": 0.3,
        "cop_min_force_n": 2.0,
        "sliding_min_speed_m_s": 1e-4,
        "slide_max_normal_share": 0.866,
        "friction_mu_init": 0.3,
        "friction_prior_weight_n2": 10.0,
        "friction_forgetting": 0.999,
        "friction_min_normal_n": 2.0,
        "friction_max_ratio": 1.5,
        "pinv_damping": 1e-6,
        "max_elapsed_ticks": 20,
        "vmp_width": 1.0,
        "vmp_ridge": 1e-8,
        "vmp_fit_samples_per_kernel": 8,
    }
    for key, value in defaults.items():
        assert getattr(CFG, key) == value, key
    path = tmp_path / "controller.toml"
    path.write_text("[controller]\nmoment_target_nm = [0.1, -0.2]\nmax_pose_error_m = 0.02\n")
    cfg, _ = load_config(path)
    assert cfg.moment_target_nm == (0.1, -0.2) and cfg.max_pose_error_m == 0.02
    c = ForceImpedanceController(RobotModel(), flat_task(), cfg)
    assert c.ref.max_error_m == 0.02
