"""Sim step bench: what one tick of the simulated robot costs, and the hold controller's compute.

Run: ``.venv/bin/python -m bench.bench_sim_step [--quick] [--ticks N]``.

Rows, measured in one run, interleaved in blocks of ticks so that a change in the machine's load
hits every row alike:
  mj_step <surface>          bare ``mujoco.mj_step`` of the world (no bridge code around it)
  mj_forward <surface>       bare ``mujoco.mj_forward`` right after it (state() starts with one)
  SimRobot.step <surface>    ``SimRobot.step(tau)``: disturbances, checks, clip, mj_step
  SimRobot.state <surface>   ``SimRobot.state()``: mj_forward, F/T wrench, twist, copies
  step+state <surface>       one bridge tick, the sum of the two
surfaces: ``free air`` (flat world with the surface parked far below: no contact), ``flat`` and
``wave`` (the sponge pressing 10 N on the plane / on the wave of ``deploy/scenarios/wave.toml``,
built by ``services/sim/world.py``). The ``contact`` column is the share of timed ticks in which
the sponge touched the surface. Torques come from
:class:`~services.controller.hold.HoldController` and are computed outside the timed part.

The controller's compute, ``HoldController.torque`` on the same inputs, in four settings:
  hot            called back to back (what an isolated micro-benchmark sees)
  after sim tick interleaved with a SimRobot tick in this process (caches shared with MuJoCo)
  after 0.5 ms sleep / spin   called once after waiting 0.5 ms, sleeping or busy-spinning: the
                 controller service's situation, which waits for the next state between calls
The garbage collector is off while timing, as in the codec bench.
"""

from __future__ import annotations

import argparse
import gc
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from bench.stats import OtherLoad, load_average, percentiles_us
from common.robot import RobotModel
from common.scenario import load_scenario
from services.controller.hold import HoldConfig, HoldController
from services.sim.bridge import SimRobot
from services.sim.world import PARK_POS

SCENARIOS = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"
WARMUP_TICKS = 1000  # 1 s of sim time: the sponge settles on the surface before timing starts
BLOCK_TICKS = 250  # ticks of one case before the next case runs
PUSH_N = 10.0
WAIT_S = 0.5e-3


@dataclass
class _Case:
    """One simulated world, its controller and the samples of its timed parts [ns]."""

    surface: str  # "free air", "flat" or "wave"
    bare: bool  # time mujoco.mj_step alone instead of SimRobot.step + state
    robot: SimRobot
    controller: HoldController
    step_ns: list[int] = field(default_factory=list)
    state_ns: list[int] = field(default_factory=list)
    torque_ns: list[int] = field(default_factory=list)
    contact_ticks: int = 0

    def tick(self, timed: bool) -> None:
        clock = time.perf_counter_ns
        robot = self.robot
        if self.bare:
            m, d, w = robot._m, robot._d, robot.world
            q, dq = d.qpos[w.qpos_adr].copy(), d.qvel[w.dof_adr].copy()
            tau = self.controller.torque(q, dq)
            d.ctrl[:] = np.clip(tau, -w.tau_max, w.tau_max)
            t0 = clock()
            mujoco.mj_step(m, d)
            t1 = clock()
            mujoco.mj_forward(m, d)  # what SimRobot.state() starts with
            t2 = clock()
            if timed:
                self.step_ns.append(t1 - t0)
                self.state_ns.append(t2 - t1)
                self.contact_ticks += robot._contact()
            return
        s = self._last_state
        t0 = clock()
        tau = self.controller.torque(s.q, s.dq)
        t1 = clock()
        robot.step(tau)
        t2 = clock()
        s = robot.state()
        t3 = clock()
        self._last_state = s
        if timed:
            self.torque_ns.append(t1 - t0)
            self.step_ns.append(t2 - t1)
            self.state_ns.append(t3 - t2)
            self.contact_ticks += s.contact

    def __post_init__(self) -> None:
        self._last_state = self.robot.state()


def _make_case(surface: str, bare: bool, model: RobotModel) -> _Case:
    scenario = load_scenario(SCENARIOS / ("wave.toml" if surface == "wave" else "flat.toml"))
    robot = SimRobot(scenario)
    push = PUSH_N
    if surface == "free air":
        robot._d.mocap_pos[robot.world.surface_mocap] = PARK_POS
        mujoco.mj_forward(robot._m, robot._d)
        push = 0.0  # nothing to press on: hold the pose
    return _Case(surface, bare, robot, HoldController(model, HoldConfig(push_n=push)))


def _torque_rows(model: RobotModel, iterations: int) -> dict[str, list[int]]:
    """HoldController.torque timed hot, after a 0.5 ms sleep and after a 0.5 ms spin [ns]."""
    scenario = load_scenario(SCENARIOS / "flat.toml")
    s = SimRobot(scenario).state()
    q, dq = s.q, s.dq
    controller = HoldController(model, HoldConfig(push_n=PUSH_N))
    clock = time.perf_counter_ns

    def spin() -> None:
        deadline = time.perf_counter() + WAIT_S
        while time.perf_counter() < deadline:
            pass

    waits: dict[str, Callable[[], None] | None] = {
        "hot": None,
        "after 0.5 ms sleep": lambda: time.sleep(WAIT_S),
        "after 0.5 ms spin": spin,
    }
    rows: dict[str, list[int]] = {name: [] for name in waits}
    for _ in range(200):
        controller.torque(q, dq)
    # Interleave the settings in blocks too.
    block = 200
    while len(rows["hot"]) < iterations:
        for name, wait in waits.items():
            for _ in range(min(block, iterations - len(rows[name]))):
                if wait is not None:
                    wait()
                t0 = clock()
                controller.torque(q, dq)
                rows[name].append(clock() - t0)
    return rows


def run(ticks: int = 20000, torque_iterations: int = 5000) -> dict[str, dict[str, float]]:
    """Time every row; returns ``{row: {"p50_us", "p99_us", "max_us", "n", ...}}``."""
    model = RobotModel()
    surfaces = ("free air", "flat", "wave")
    cases = [_make_case(s, bare, model) for bare in (True, False) for s in surfaces]
    for case in cases:
        for _ in range(WARMUP_TICKS):
            case.tick(timed=False)

    gc_was_enabled = gc.isenabled()
    gc.disable()  # GC pauses are not the sim's cost; the codec bench does the same
    try:
        done = 0
        while done < ticks:
            n = min(BLOCK_TICKS, ticks - done)
            for case in cases:
                for _ in range(n):
                    case.tick(timed=True)
            done += n
        torque = _torque_rows(model, torque_iterations)
    finally:
        if gc_was_enabled:
            gc.enable()

    rows: dict[str, dict[str, float]] = {}
    for case in cases:
        contact = case.contact_ticks / len(case.step_ns)
        if case.bare:
            rows[f"mj_step {case.surface}"] = {**percentiles_us(case.step_ns), "contact": contact}
            rows[f"mj_forward {case.surface}"] = {
                **percentiles_us(case.state_ns),
                "contact": contact,
            }
    for case in cases:
        if case.bare:
            continue
        contact = case.contact_ticks / len(case.step_ns)
        total = [a + b for a, b in zip(case.step_ns, case.state_ns, strict=True)]
        rows[f"SimRobot.step {case.surface}"] = {**percentiles_us(case.step_ns), "contact": contact}
        rows[f"SimRobot.state {case.surface}"] = {
            **percentiles_us(case.state_ns),
            "contact": contact,
        }
        rows[f"step+state {case.surface}"] = {**percentiles_us(total), "contact": contact}
    flat = next(c for c in cases if not c.bare and c.surface == "flat")
    rows["torque hot"] = percentiles_us(torque["hot"])
    rows["torque after sim tick"] = percentiles_us(flat.torque_ns)
    rows["torque after 0.5 ms sleep"] = percentiles_us(torque["after 0.5 ms sleep"])
    rows["torque after 0.5 ms spin"] = percentiles_us(torque["after 0.5 ms spin"])
    return rows


def format_rows(rows: dict[str, dict[str, float]]) -> str:
    """The result table as text."""
    lines = [f"{'row':<28} {'p50 [us]':>9} {'p99 [us]':>9} {'max [us]':>9} {'n':>6} {'contact':>8}"]
    for row, r in rows.items():
        contact = f"{r['contact']:>8.0%}" if "contact" in r else f"{'':>8}"
        lines.append(
            f"{row:<28} {r['p50_us']:>9.1f} {r['p99_us']:>9.1f} {r['max_us']:>9.0f} "
            f"{int(r['n']):>6} {contact}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (2000 ticks per row)")
    parser.add_argument("--ticks", type=int, default=None, help="timed ticks per row")
    args = parser.parse_args(argv)
    ticks = args.ticks or (2000 if args.quick else 20000)
    print(f"bench_sim_step: {ticks} ticks per world, load average {load_average()}", flush=True)
    load = OtherLoad().start()
    rows = run(ticks, torque_iterations=min(ticks, 5000))
    print(format_rows(rows))
    print(load.text())


if __name__ == "__main__":
    main()
