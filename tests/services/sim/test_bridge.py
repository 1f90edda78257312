"""The simulated robot in-process: F/T acceptance, every surface, every disturbance, bad commands,
determinism.

The hold controller (through the torque guard, as the controller service runs it) presses the
sponge onto the surface; it holds the tool still, which is what these checks need. Runs are short:
1.5–3 s of sim time at a 1 ms tick.
"""

from dataclasses import dataclass, field, fields

import mujoco
import numpy as np
import pytest

from common.pattern import pattern_uv
from common.robot import N_JOINTS, RobotModel
from common.scenario import load_scenario, scenario_from_dict
from services.controller.hold import HoldConfig, HoldController
from services.controller.safety import TorqueGuard
from services.sim.bridge import RobotConfig, RobotState, SimRobot
from services.sim.disturbances import SURFACE_RETURN_S, min_clearance_m
from services.sim.world import PARK_POS, build_world, obstacle_footprint_radius
from tests.support.paths import REPO, SCENARIOS

ROOT = REPO
SHAPES = ("flat", "slope", "step", "half_circle", "wave")
NOISE_FREE = RobotConfig(ft_noise_n=0.0, ft_noise_nm=0.0)


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


@dataclass
class Run:
    """States and disturbance events of a run, indexed by the tick the step was made at."""

    sim: SimRobot
    controller: HoldController
    states: list[RobotState] = field(default_factory=list)
    events: dict[int, list[tuple[str, int]]] = field(default_factory=dict)

    def array(self, name: str) -> np.ndarray:
        """One state field over the run, shape (ticks, ...)."""
        return np.array([getattr(s, name) for s in self.states])


def run_hold(sim: SimRobot, robot: RobotModel, ticks: int, push_n: float, each=None) -> Run:
    """Step ``sim`` ``ticks`` times under the hold controller, calling ``each(sim, tick)``."""
    controller = HoldController(robot, HoldConfig(push_n=push_n))
    guard = TorqueGuard(robot.limits.tau_max, robot.limits.dtau_max, sim.dt_s)
    out = Run(sim, controller)
    state = sim.state()
    for _ in range(ticks):
        tick = sim.tick
        tau = guard.apply(controller.torque(state.q, state.dq), fallback=robot.gravity(state.q))
        events = sim.step(tau)
        if events:
            out.events[tick] = events
        state = sim.state()
        out.states.append(state)
        if each is not None:
            each(sim, tick)
    return out


def ticks_for(sim: SimRobot, seconds: float) -> int:
    return round(seconds / sim.dt_s)


def _mat(quat: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion (w, x, y, z)."""
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quat)
    return R.reshape(3, 3)


# --- F/T acceptance ---------------------------------------------------------------------------


@pytest.mark.parametrize("push_n", [10.0, 15.0])
@pytest.mark.parametrize("shape", ["flat", "slope"])
def test_ft_normal_force_equals_the_push(robot, shape, push_n):
    sim = SimRobot(load_scenario(SCENARIOS / f"{shape}.toml"))
    run = run_hold(sim, robot, ticks_for(sim, 2.5), push_n)
    last = slice(-ticks_for(sim, 0.5), None)
    wrench = run.array("wrench_tool")[last]  # (K, 6) environment on tool, tool frame
    assert run.array("contact")[last].all()
    # The environment pushes back along -z of the tool (z points into the surface).
    normal_n = -wrench[:, 2].mean()
    assert normal_n == pytest.approx(push_n, rel=0.02)
    # Steady: what varies is the sensor noise (0.05 N), not a bouncing contact.
    assert wrench[:, 2].std() < 0.1
    # In the world, the force points out of the surface along its normal ...
    state = run.states[-1]
    f_world = _mat(state.quat_world_tool) @ wrench[:, :3].mean(axis=0)
    n = sim.world.geometry.normal_world(np.zeros(2))
    assert f_world @ n == pytest.approx(push_n, rel=0.02)
    # ... and the tangential rest is small: static friction holding the tool where it touched
    # down (~1 mm off the hold point: a pure normal push also accelerates the arm sideways
    # through its off-diagonal inertia) against the hold's tangential spring, which it mirrors.
    f_t = f_world - n * (f_world @ n)
    ctl = run.controller
    P_t = np.eye(3) - np.outer(n, n)
    spring = ctl.config.stiffness_n_per_m * P_t @ (ctl.p0 - state.p_world_tool)
    np.testing.assert_allclose(f_t, -spring, atol=0.1)
    assert np.linalg.norm(f_t) < 0.2 * push_n
    assert np.linalg.norm(f_t) < sim.scenario.surface.friction * normal_n  # inside the cone


@pytest.mark.parametrize(
    "surface",
    [
        {"shape": "flat"},
        {"shape": "slope", "angle_deg": 30.0},
        {"shape": "slope", "angle_deg": -30.0},
    ],
    ids=["flat", "slope+30", "slope-30"],
)
def test_ft_reads_zero_in_free_air(robot, surface):
    """The tool's weight is compensated at any sensor orientation: in free air, noise only."""
    scenario = scenario_from_dict({"duration_s": 3.0, "surface": surface})
    sim = SimRobot(scenario, robot_config=NOISE_FREE)
    run = run_hold(sim, robot, ticks_for(sim, 0.5), push_n=0.0)
    assert not run.array("contact").any()
    wrench = run.array("wrench_tool")
    # Uncompensated, the sensor would read the tool's weight, about 1.5 N.
    assert sim.world.tool.tool_mass_kg * 9.81 > 1.0
    assert np.abs(wrench[:, :3]).max() < 1e-3
    assert np.abs(wrench[:, 3:]).max() < 1e-4
    # Held by the bridge instead of the controller: the same.
    for _ in range(50):
        sim.step(None)
        assert np.abs(sim.state().wrench_tool).max() < 1e-3


def test_ft_noise_is_white_with_the_configured_std(robot):
    sim = SimRobot(scenario_from_dict({"duration_s": 3.0}))
    wrench = run_hold(sim, robot, 1000, push_n=0.0).array("wrench_tool")
    cfg = sim.config
    np.testing.assert_allclose(wrench[:, :3].std(axis=0), cfg.ft_noise_n, rtol=0.15)
    np.testing.assert_allclose(wrench[:, 3:].std(axis=0), cfg.ft_noise_nm, rtol=0.15)
    assert np.abs(wrench[:, :3].mean(axis=0)).max() < 5 * cfg.ft_noise_n / np.sqrt(1000)


# --- Every surface ----------------------------------------------------------------------------


@pytest.mark.parametrize("shape", SHAPES)
def test_world_surface_matches_the_analytic_profile(shape):
    """Ray casts onto the compiled MuJoCo surface land on SurfaceGeometry's points."""
    world = build_world(load_scenario(SCENARIOS / f"{shape}.toml"))
    m, d, geo = world.model, world.data, world.geometry
    mujoco.mj_forward(m, d)
    down = np.array([0.0, 0.0, -1.0])
    geom = np.zeros(1, np.int32)
    for u in np.linspace(-0.2, 0.2, 21):
        if shape == "step" and abs(u) < 0.005:
            continue  # the edge itself
        for v in (-0.1, 0.0, 0.1):
            p = geo.point_world(np.array([u, v]))
            dist = mujoco.mj_ray(m, d, p - 0.1 * down, down, None, True, -1, geom)
            assert geom[0] in world.surface_geoms
            # Curved shapes are chains of 1 cm chords (in x): the chord's sagitta over the
            # half-cylinder's 53° walls is ~0.2 mm vertically; planar shapes are exact.
            tol = 3e-4 if shape in ("half_circle", "wave") else 1e-5
            assert dist - 0.1 == pytest.approx(0.0, abs=tol)


@pytest.mark.parametrize("run_m", [0.0, 0.04, 0.08])
def test_a_step_is_built_as_its_analytic_profile(run_m):
    """Ray casts across the riser (vertical, or a cosine over run_m) land on h(x)."""
    scenario = scenario_from_dict(
        {"surface": {"shape": "step", "step_height_m": 0.02, "step_run_m": run_m}}
    )
    world = build_world(scenario)
    m, d, geo = world.model, world.data, world.geometry
    mujoco.mj_forward(m, d)
    down = np.array([0.0, 0.0, -1.0])
    geom = np.zeros(1, np.int32)
    for u in np.linspace(-0.05, 0.05, 61):  # the riser and both treads next to it
        if run_m == 0.0 and abs(u) < 1e-3:
            continue  # the vertical edge itself
        p = geo.point_world(np.array([u, 0.05]))
        dist = mujoco.mj_ray(m, d, p - 0.1 * down, down, None, True, -1, geom)
        assert geom[0] in world.surface_geoms
        assert dist - 0.1 == pytest.approx(0.0, abs=1e-4)  # 16 chords: sagitta < 0.05 mm


@pytest.mark.parametrize("shape", SHAPES)
def test_every_shape_runs_with_the_sponge_pressed_on(robot, shape):
    scenario = load_scenario(SCENARIOS / f"{shape}.toml")
    sim = SimRobot(scenario)
    start = sim.state()
    # The start pose keeps a gap, also under a flat sponge on a curved surface.
    assert not start.contact
    run = run_hold(sim, robot, ticks_for(sim, 1.5), scenario.task.force_n)
    last = run.states[-1]
    assert run.array("contact")[-100:].all()
    assert last.tick == ticks_for(sim, 1.5)
    assert last.t_sim == pytest.approx(last.tick * sim.dt_s)
    shapes = {
        "q": (N_JOINTS,),
        "dq": (N_JOINTS,),
        "tau_measured": (N_JOINTS,),
        "p_world_tool": (3,),
        "quat_world_tool": (4,),
        "v_world_tool": (6,),
        "wrench_tool": (6,),
    }
    for f in fields(RobotState):
        value = getattr(last, f.name)
        if f.name in shapes:
            assert value.shape == shapes[f.name] and value.dtype == np.float64, f.name
            assert np.all(np.isfinite(run.array(f.name))), f.name
    assert isinstance(last.contact, bool) and isinstance(last.held, bool)
    assert not run.array("held").any()
    norms = np.linalg.norm(run.array("quat_world_tool"), axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-12)

    geo = sim.world.geometry
    start_point = geo.point_world(pattern_uv(scenario.task.pattern, scenario.task.size_m, 0.0))
    # Within a few mm: the sponge compresses under the push, and its flat 9 cm face bridges the
    # half-cylinder's trough and the wave's curve (~4–5 mm above the start point itself).
    assert np.linalg.norm(last.p_world_tool - start_point) < 0.008
    # The sponge rests on the surface: the highest surface point under its face is at the face,
    # pressed in by the sponge's compression (a few mm at 10 N).
    u, v = np.meshgrid(np.linspace(-0.1, 0.1, 201), np.linspace(-0.06, 0.06, 13))
    points = geo.point_world(np.stack([u, v], axis=-1).reshape(-1, 2))  # (K, 3)
    s = (points - last.p_world_tool) @ _mat(last.quat_world_tool)  # (K, 3) in the tool frame
    sx, sy = (0.5 * x for x in sim.world.tool.sponge_size_m[:2])
    under = (np.abs(s[:, 0]) <= sx) & (np.abs(s[:, 1]) <= sy)
    assert -0.008 < s[under, 2].min() < 0.0005
    normal_n = -run.array("wrench_tool")[-300:, 2].mean()
    assert normal_n == pytest.approx(scenario.task.force_n, rel=0.03)


# --- Every disturbance ------------------------------------------------------------------------

AT_S, DURATION_S, EPISODE_S = 1.0, 1.0, 3.0


def disturbed(kind: str, **keys) -> SimRobot:
    return SimRobot(
        scenario_from_dict(
            {
                "duration_s": EPISODE_S,
                "disturbances": [
                    {"kind": kind, "at_s": AT_S, "duration_s": DURATION_S, **keys},
                ],
            }
        )
    )


def windows(sim: SimRobot) -> tuple[slice, slice, slice]:
    """Tick ranges (state indices) before, during and after the disturbance."""
    a, b = ticks_for(sim, AT_S), ticks_for(sim, AT_S + DURATION_S)
    return slice(0, a), slice(a, b), slice(b, None)


def assert_events_at_the_window(run: Run) -> None:
    """Start and end at the window's edges, and one onset inside it: at the start itself for
    a disturbance that acts at once, at the first contact for an obstacle."""
    a, b = ticks_for(run.sim, AT_S), ticks_for(run.sim, AT_S + DURATION_S)
    edges = {t: [e for e in evs if e[0] != "disturbance_onset"] for t, evs in run.events.items()}
    assert {t: e for t, e in edges.items() if e} == {
        a: [("disturbance_start", 0)],
        b: [("disturbance_end", 0)],
    }
    onsets = [t for t, evs in run.events.items() for e in evs if e[0] == "disturbance_onset"]
    assert len(onsets) <= 1 and all(a <= t < b for t in onsets)
    kind = run.sim.scenario.disturbances[0].kind
    if kind not in ("collision", "block"):
        assert onsets == [a]


@pytest.mark.parametrize("kind", ["collision", "block"])
def test_obstacle_appears_beside_the_sponge_on_the_path(robot, kind):
    sim = disturbed(kind)
    w = sim.world
    mocap = w.obstacle_mocap["obstacle_0"]
    obstacle_geoms = {
        g for g in range(w.model.ngeom) if w.model.body_mocapid[w.model.geom_bodyid[g]] == mocap
    }
    pos, touching, ray_hits = [], [], []
    down = np.array([0.0, 0.0, -1.0])

    def record(sim, tick):
        d = sim.world.data
        pos.append(d.mocap_pos[mocap].copy())
        pairs = d.contact.geom[: d.ncon]
        touching.append(
            any(set(pair) & w.robot_geoms and set(pair) & obstacle_geoms for pair in pairs)
        )
        geom = np.zeros(1, np.int32)
        mujoco.mj_ray(w.model, d, d.mocap_pos[mocap] - 0.1 * down, down, None, True, -1, geom)
        ray_hits.append(int(geom[0]) in obstacle_geoms)

    run = run_hold(sim, robot, ticks_for(sim, EPISODE_S), 10.0, each=record)
    assert_events_at_the_window(run)
    before, during, after = windows(sim)
    pos = np.array(pos)
    np.testing.assert_array_equal(pos[before], np.tile(PARK_POS, (before.stop, 1)))
    np.testing.assert_array_equal(pos[after], np.tile(PARK_POS, (len(pos) - after.start, 1)))
    placed = pos[during]
    np.testing.assert_array_equal(placed, np.tile(placed[0], (len(placed), 1)))  # it stays put
    p = placed[0]
    dist = sim.scenario.disturbances[0]
    # On the surface (flat at the centre's height) ...
    assert p[2] == pytest.approx(sim.scenario.surface.center_m[2], abs=1e-9)
    # ... clear of the sponge along the line between them, and no robot geom ever touches it ...
    tool = run.states[during.start - 1].p_world_tool
    rel = (w.geometry.R_world_surface.T @ (p - tool))[:2]
    u = rel / np.linalg.norm(rel)
    assert np.linalg.norm(rel) >= min_clearance_m(w, dist, u) - 1e-9
    assert not any(touching)
    # ... and reaching the path: some path point lies under the obstacle's footprint.
    task = sim.scenario.task
    path = w.geometry.point_world(
        pattern_uv(task.pattern, task.size_m, np.linspace(0, 2 * np.pi, 721))
    )
    assert np.linalg.norm(path - p, axis=1).min() <= obstacle_footprint_radius(dist)
    # Visible: a ray from above hits the obstacle while it is there, the surface once it is gone.
    assert all(ray_hits[during])
    geom = np.zeros(1, np.int32)
    mujoco.mj_ray(w.model, w.data, p - 0.1 * down, down, None, True, -1, geom)
    assert int(geom[0]) in w.surface_geoms
    # The held tool did not move.
    assert np.linalg.norm(run.states[-1].p_world_tool - tool) < 0.001


def test_drag_pulls_the_tool_and_lets_go(robot):
    sim = disturbed("drag", direction=[0.0, 1.0, 0.0], force_n=30.0, ramp_s=0.1)
    run = run_hold(sim, robot, ticks_for(sim, EPISODE_S), 10.0)
    assert_events_at_the_window(run)
    before, during, _ = windows(sim)
    p = run.array("p_world_tool")  # (T, 3)
    home = p[before][-100:].mean(axis=0)
    top = slice(during.start + ticks_for(sim, 0.4), during.stop - ticks_for(sim, 0.1))
    dy = p[top, 1] - home[1]
    # 30 N against the 1500 N/m tangential stiffness (less what friction holds): ~2 cm along +y.
    assert np.all(dy > 0.01) and np.all(dy < 0.03)
    assert np.abs(p[top, 0] - home[0]).max() < 0.003
    # The sensor sees the pull (environment on tool): along +y in the world.
    R = np.array([_mat(s.quat_world_tool) for s in run.states[top]])  # (K, 3, 3)
    f_world = np.einsum("kij,kj->ki", R, run.array("wrench_tool")[top, :3])
    assert 20.0 < f_world[:, 1].mean() < 35.0
    # After: back at the start, pressing again.
    np.testing.assert_allclose(p[-ticks_for(sim, 0.5) :].mean(axis=0), home, atol=0.002)
    assert run.array("contact")[-ticks_for(sim, 0.5) :].all()
    np.testing.assert_array_equal(sim.world.data.xfrc_applied[sim.world.tool_body], 0.0)


def test_a_hand_drag_pulls_less_the_more_the_arm_yields(robot):
    """A hand (spring to a grip walking away) against the hold controller: its force stays
    under force_n, grows with the hand's lead, and the sim reports it and the tool's travel."""
    soft = dict(direction=[0.0, 1.0, 0.0], force_n=30.0, ramp_s=0.1, hand_speed_m_s=0.05)
    sim = disturbed("drag", hand_stiffness_n_per_m=300.0, **soft)
    run = run_hold(sim, robot, ticks_for(sim, EPISODE_S), 10.0)
    assert_events_at_the_window(run)
    (drag,) = sim.disturbances.drags()
    # The hand walks 0.05 m/s · DURATION_S; the hold's 1500 N/m (plus friction) keeps the tool
    # within a fraction of that, so the spring's force is about 300 N/m · the walk's lead.
    walk = 0.05 * DURATION_S
    assert 0.0 < drag["max_displacement_m"] < walk / 2
    assert 0.2 * 300.0 * walk / 2 < drag["mean_force_n"] < 300.0 * walk
    assert drag["peak_force_n"] <= 30.0 + 1e-9
    # A stiffer hand on the same arm is capped at force_n.
    stiff = disturbed("drag", hand_stiffness_n_per_m=5000.0, **soft)
    run_hold(stiff, robot, ticks_for(stiff, EPISODE_S), 10.0)
    (capped,) = stiff.disturbances.drags()
    assert capped["peak_force_n"] == pytest.approx(30.0, rel=1e-6)
    assert capped["mean_force_n"] > drag["mean_force_n"]
    np.testing.assert_array_equal(stiff.world.data.xfrc_applied[stiff.world.tool_body], 0.0)


def test_lose_contact_drops_the_surface_and_brings_it_back(robot):
    sim = disturbed("lose_contact", drop_m=0.05)
    w = sim.world
    surface = []
    run = run_hold(
        sim,
        robot,
        ticks_for(sim, EPISODE_S),
        10.0,
        each=lambda sim, tick: surface.append(w.data.mocap_pos[w.surface_mocap].copy()),
    )
    assert_events_at_the_window(run)
    before, during, after = windows(sim)
    surface = np.array(surface)
    home = np.asarray(sim.scenario.surface.center_m)
    contact = run.array("contact")
    assert contact[before][-100:].all()
    # The drop is sudden: the first state of the window is already out of contact.
    np.testing.assert_allclose(surface[during.start], home - [0, 0, 0.05], atol=1e-12)
    assert not contact[during.start : during.start + ticks_for(sim, 0.3)].any()
    # It comes back smoothly (smoothstep: peak speed 1.5 drop / rise time), not in one jump.
    rise = np.abs(np.diff(surface[during.start :, 2]))
    assert rise.max() < 1.5 * 0.05 / SURFACE_RETURN_S * sim.dt_s + 1e-12
    np.testing.assert_array_equal(surface[after], np.tile(home, (len(surface) - after.start, 1)))
    # The surface lifts the tool back without slamming into it (a one-tick return: ~500 N).
    returning = slice(during.stop - ticks_for(sim, SURFACE_RETURN_S), None)
    assert np.abs(run.array("wrench_tool")[returning, :3]).max() < 40.0
    # Back on top of the surface (not pushed through it), pressing with the set force again.
    last = slice(-ticks_for(sim, 0.5), None)
    assert contact[last].all()
    p = run.array("p_world_tool")
    np.testing.assert_allclose(p[last], np.tile(p[during.start - 1], (-last.start, 1)), atol=0.002)
    assert -run.array("wrench_tool")[last, 2].mean() == pytest.approx(10.0, rel=0.05)


def test_friction_change_sets_and_restores_the_surface_friction(robot):
    sim = disturbed("friction", friction=1.5)
    w = sim.world
    geoms = list(w.surface_geoms)
    mu, mu_contact = [], []

    def record(sim, tick):
        d = sim.world.data
        mu.append(w.model.geom_friction[geoms, 0].copy())
        # What the physics uses: the sliding friction of the sponge's contacts (nan: none).
        sponge = [i for i in range(d.ncon) if w.sponge_geom in d.contact.geom[i]]
        mu_contact.append(d.contact.friction[sponge[0], 0] if sponge else np.nan)

    run = run_hold(sim, robot, ticks_for(sim, EPISODE_S), 10.0, each=record)
    assert_events_at_the_window(run)
    before, during, after = windows(sim)
    mu = np.array(mu)  # (T, n_geoms)
    assert sim.scenario.surface.friction == 0.5
    np.testing.assert_array_equal(mu[before], 0.5)
    np.testing.assert_array_equal(mu[during], 1.5)
    np.testing.assert_array_equal(mu[after], 0.5)
    assert run.array("contact")[-100:].all()
    # The sponge's contacts take the surface's value (the sponge's own is low on purpose).
    mu_contact = np.array(mu_contact)
    assert np.all(run.array("contact") == ~np.isnan(mu_contact))
    np.testing.assert_array_equal(mu_contact[before][-100:], 0.5)
    np.testing.assert_array_equal(mu_contact[during][1:], 1.5)
    np.testing.assert_array_equal(mu_contact[after][1:], 0.5)


# --- Torque commands --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "tau",
    [
        None,
        np.full(N_JOINTS, np.nan),
        np.array([0, 0, np.inf, 0, 0, 0, 0.0]),
        np.array([0, 0, 0, 0, 0, 0, -np.inf]),
        np.zeros(N_JOINTS - 1),
        np.zeros(N_JOINTS + 1),
        np.zeros((1, N_JOINTS)),
        np.zeros((N_JOINTS, 1)),
    ],
    ids=["none", "nan", "inf", "-inf", "short", "long", "row", "column"],
)
def test_bad_commands_make_the_bridge_hold(robot, tau):
    sim = SimRobot(load_scenario(SCENARIOS / "flat.toml"))
    run_hold(sim, robot, 20, 10.0)  # moving a little, so the hold has velocity to damp
    w, d = sim.world, sim.world.data
    sim.state()  # refreshes qfrc_bias at the current state, as before every step
    hold = np.clip(
        d.qfrc_bias[w.dof_adr] - sim.config.hold_damping_nms * d.qvel[w.dof_adr],
        -w.tau_max,
        w.tau_max,
    )
    sim.step(tau)
    state = sim.state()
    assert state.held
    assert np.all(np.isfinite(d.ctrl))
    np.testing.assert_array_equal(d.ctrl, hold)
    np.testing.assert_array_equal(state.tau_measured, hold)
    # A good command ends the hold.
    sim.step(robot.gravity(state.q))
    assert not sim.state().held


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_finite_commands_are_clipped_to_the_torque_limits(sign):
    sim = SimRobot(load_scenario(SCENARIOS / "flat.toml"))
    w = sim.world
    tau = sign * np.array([500.0, 10, 500, -10, 50, 1, -50])
    sim.step(tau)
    state = sim.state()
    expected = np.clip(tau, -w.tau_max, w.tau_max)
    np.testing.assert_array_equal(w.data.ctrl, expected)
    np.testing.assert_array_equal(state.tau_measured, expected)
    assert not state.held
    np.testing.assert_array_equal(w.tau_max, [87, 87, 87, 87, 12, 12, 12])


# --- Determinism ------------------------------------------------------------------------------


def deterministic_run(robot: RobotModel, seed: int) -> Run:
    scenario = scenario_from_dict(
        {
            "duration_s": 3.0,
            "seed": seed,
            "disturbances": [
                {"kind": "drag", "at_s": 0.2, "duration_s": 0.2, "direction": [1, 1, 0]}
            ],
        }
    )
    return run_hold(SimRobot(scenario), robot, 500, 10.0)


def test_same_scenario_and_seed_give_bit_identical_states(robot):
    a, b = deterministic_run(robot, 7), deterministic_run(robot, 7)
    assert a.events == b.events
    assert len(a.states) == len(b.states) == 500
    for sa, sb in zip(a.states, b.states, strict=True):
        for f in fields(RobotState):
            assert np.array_equal(getattr(sa, f.name), getattr(sb, f.name)), (sa.tick, f.name)
    # The run did something worth comparing: contact, then the drag.
    assert a.array("contact").any() and a.events


class FullSteps(SimRobot):
    """The bridge as it stepped before: every step a whole ``mj_step``."""

    def read_state(self, out):
        report = super().read_state(out)
        self._forward_fresh = False
        return report


def test_a_step_after_the_states_forward_pass_is_a_whole_mj_step(robot, monkeypatch):
    """After ``read_state``'s ``mj_forward`` a step computes only what the control changes
    (``mj_step2``), unless a disturbance moved what the position stage reads: the states are
    the same to the bit as with a whole ``mj_step`` every tick, through every kind that moves
    something (an obstacle, the surface, its friction, a force on the tool)."""
    scenario = scenario_from_dict(
        {
            "duration_s": 3.0,
            "disturbances": [
                {"kind": "collision", "at_s": 0.3, "duration_s": 0.3},
                {"kind": "lose_contact", "at_s": 0.8, "duration_s": 0.3, "drop_m": 0.01},
                {"kind": "friction", "at_s": 1.2, "duration_s": 0.3, "friction": 0.2},
                {"kind": "drag", "at_s": 1.6, "duration_s": 0.3, "direction": [1, 1, 0]},
            ],
        }
    )
    halves = [0]
    step2 = mujoco.mj_step2

    def counted(m, d):
        halves[0] += 1
        step2(m, d)

    monkeypatch.setattr(mujoco, "mj_step2", counted)
    a = run_hold(SimRobot(scenario), robot, 2000, 10.0)
    took = halves[0]
    b = run_hold(FullSteps(scenario), robot, 2000, 10.0)
    assert halves[0] == took  # the reference never took the short step
    assert a.events == b.events and len(a.events) >= 8
    for sa, sb in zip(a.states, b.states, strict=True):
        for f in fields(RobotState):
            assert np.array_equal(getattr(sa, f.name), getattr(sb, f.name)), (sa.tick, f.name)
    assert a.array("contact").any()
    # Most steps were the short one; the ticks that moved a body or a friction were not.
    moved = 2 + 2 + 2 + ticks_for(a.sim, 0.3)  # starts and ends, the surface every tick
    assert 2000 - moved - 5 <= took <= 2000 - moved + 5


def test_another_seed_changes_only_the_sensor_noise(robot):
    a, b = deterministic_run(robot, 7), deterministic_run(robot, 8)
    wa, wb = a.array("wrench_tool"), b.array("wrench_tool")
    assert np.all(np.any(wa != wb, axis=1))  # different noise at every tick
    assert np.abs(wa - wb).max() < 1.0  # ... of the sensor's size
    # The hold controller ignores the F/T reading, so the physics is the same.
    np.testing.assert_array_equal(a.array("q"), b.array("q"))


def test_the_services_state_payload_is_the_codecs_bytes(robot):
    """StateEncoder (the sim service's path) gives exactly the bytes of State(...).encode() and
    of State.encode_trusted for the robot's own report, pressing on the surface, for seq and tick
    across msgpack's integer encodings, and decodes to the same message."""
    from common.messages import State
    from services.sim.bridge import N_STATE_VALUES
    from services.sim.service import state_message
    from services.sim.wire import StateEncoder

    sim = SimRobot(scenario_from_dict({"surface": {"shape": "wave"}}))
    run = run_hold(sim, robot, 300, push_n=10.0)
    assert any(s.contact for s in run.states[-50:])
    enc = StateEncoder()
    values = np.empty(N_STATE_VALUES)
    for seq in (0, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**40):
        s = sim.state()
        arrays = (s.q, s.dq, s.tau_measured, s.p_world_tool, s.quat_world_tool)
        values[:] = np.concatenate([*arrays, s.v_world_tool, s.wrench_tool])
        contact, held = s.contact, s.held
        msg = state_message(s, seq)
        fields = {name: getattr(msg, name) for name in State._codec.names}
        ticks = {**fields, "tick": seq}
        payload = enc.encode(values, seq, msg.t_sim, msg.t_wall, seq, contact, held)
        assert payload == State(**ticks).encode() == State.encode_trusted(**ticks)
        assert State.decode(payload) == State(**ticks)


@pytest.mark.parametrize("index", [0, 13, 39])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_the_state_encoder_refuses_a_non_finite_report(index, bad):
    from common.messages import InvalidMessage, Reason
    from services.sim.bridge import N_STATE_VALUES
    from services.sim.wire import StateEncoder

    values = np.zeros(N_STATE_VALUES)
    values[index] = bad
    with pytest.raises(InvalidMessage) as e:
        StateEncoder().encode(values, 0, 0.0, 1.0, 0, False, False)
    assert e.value.reason is Reason.NON_FINITE


def test_read_state_gives_the_numbers_of_state(robot):
    """The service's report (one array) and RobotState hold the same numbers, to the bit."""
    from services.sim.bridge import N_STATE_VALUES, STATE_SLICES

    sim = SimRobot(scenario_from_dict({"surface": {"shape": "flat"}}))
    run_hold(sim, robot, 200, push_n=10.0)
    twin = SimRobot(scenario_from_dict({"surface": {"shape": "flat"}}))
    run_hold(twin, robot, 200, push_n=10.0)
    values = np.empty(N_STATE_VALUES)
    contact, held = sim.read_state(values)
    s = twin.state()
    arrays = (s.q, s.dq, s.tau_measured, s.p_world_tool, s.quat_world_tool, s.v_world_tool)
    for a, sl in zip((*arrays, s.wrench_tool), STATE_SLICES, strict=True):
        assert values[sl].tobytes() == a.tobytes()
    assert (contact, held) == (s.contact, s.held) == (True, False)


def _codec_outcome(payload):
    from common.messages import Command, InvalidMessage

    try:
        c = Command.decode(payload)
    except InvalidMessage:
        return None
    return (c.tick, c.t_wall, c.tau.tobytes())


def test_the_bridges_command_decode_takes_the_codecs_values():
    """decode_command (the bridge's plain path) gives Command.decode's values for the codec's
    payloads, across msgpack's integer encodings."""
    from common.messages import Command
    from services.sim.wire import decode_command

    rng = np.random.default_rng(3)
    for k in (0, 1, 127, 128, 255, 256, 65535, 65536, 2**32, 2**62):
        tau = rng.normal(0.0, 20.0, 7)
        for payload in (
            Command(seq=k, t_sim=k * 1e-3, t_wall=1.7e9, tick=k, tau=tau).encode(),
            Command.encode_trusted(seq=3, t_sim=0.0, t_wall=0.0, tick=k, tau=tau),
        ):
            got = decode_command(payload)
            assert got is not None
            assert (got.tick, got.t_wall, got.tau.tobytes()) == _codec_outcome(payload)
            assert not got.tau.flags.writeable


def test_the_bridges_command_decode_accepts_nothing_the_codec_refuses():
    """Every payload one byte off a valid command (each position, several values), truncated,
    extended, with a non-finite or huge torque or a negative time: decode_command returns None
    or exactly what Command.decode accepts, so every refusal is the codec's, with its reason."""
    import struct

    import msgpack

    from common.messages import Command
    from services.sim.wire import decode_command

    good = Command(seq=200, t_sim=0.2, t_wall=1.7e9, tick=200, tau=np.arange(7.0) - 3).encode()
    payloads = [good[:n] for n in range(len(good))] + [good + b"\x00", b"", "text", 7]
    for i in range(len(good)):
        for v in (0x00, 0x7F, 0x80, 0xC0, 0xCB, 0xCC, 0xCF, 0xFF, good[i] ^ 0x01):
            payloads.append(good[:i] + bytes((v,)) + good[i + 1 :])
    m = msgpack.unpackb(good)
    for name, value in [
        ("tau", struct.pack("<7d", 0, 0, np.nan, 0, 0, 0, 0)),
        ("tau", struct.pack("<7d", np.inf, 0, 0, 0, 0, 0, 0)),
        ("tau", struct.pack("<7d", 1e308, 1e308, 0, 0, 0, 0, 0)),
        ("t_wall", -1.0),
        ("t_sim", float("nan")),
        ("tick", -1),
        ("tick", 1 << 63),
        ("seq", 2**64 - 1),
    ]:
        payloads.append(msgpack.packb({**m, name: value}, use_bin_type=True))
    payloads.append(msgpack.packb(dict(reversed(list(m.items()))), use_bin_type=True))
    taken = 0
    for p in payloads:
        got = decode_command(p)
        if got is not None:
            taken += 1
            assert (got.tick, got.t_wall, got.tau.tobytes()) == _codec_outcome(p), p
    assert taken > 0
    # Finite torques whose sum overflows: the codec takes them, decode_command leaves them to it.
    huge = msgpack.packb({**m, "tau": struct.pack("<7d", 1e308, 1e308, 0, 0, 0, 0, 0)})
    assert decode_command(huge) is None and _codec_outcome(huge) is not None


# --- what the robot description says the bridge does -------------------------------------------


def test_an_arm_that_adds_gravity_holds_still_on_a_zero_command_and_one_that_does_not_falls(
    tmp_path,
):
    from tests.support.descriptions import franka_like

    moved = {}
    for name, robot in (("panda", "panda"), ("franka", str(franka_like(tmp_path)))):
        sim = SimRobot(scenario_from_dict({"robot": {"description": robot}}))
        q0 = sim.state().q
        for _ in range(200):
            sim.step(np.zeros(N_JOINTS))
        moved[name] = float(np.max(np.abs(sim.state().q - q0)))
    assert moved["franka"] < 1e-3 < 0.05 < moved["panda"]


def test_an_uncompensated_wrench_holds_the_tool_s_weight(tmp_path):
    from common.robot import tool_weight_wrench
    from tests.support.descriptions import franka_like

    scenario = {"robot": {"start": "ready"}}  # the tool in free air
    plain = SimRobot(scenario_from_dict(scenario), robot_config=NOISE_FREE)
    scenario["robot"]["description"] = str(franka_like(tmp_path))
    raw = SimRobot(scenario_from_dict(scenario), robot_config=NOISE_FREE)
    a, b = plain.state(), raw.state()
    np.testing.assert_array_equal(a.q, b.q)
    R = RobotModel().tool_pose(a.q)[1]
    weight = tool_weight_wrench(RobotModel().tool, R, plain.model.opt.gravity)
    np.testing.assert_allclose(b.wrench_tool - a.wrench_tool, weight, atol=1e-9)
    assert abs(weight[2]) > 1.0  # the 0.15-kg tool: 1.5 N, not lost in round-off
