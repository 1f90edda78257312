"""Controller compute bench: what one tick of the adaptive force-impedance controller costs.

Run: ``.venv/bin/python -m bench.bench_controller [--quick] [--ticks N]``.

The controller (``ForceImpedanceController.step``: VMP, the force / direction / torque PIDs,
the friction regression, the impedance law, Pinocchio's kinematics and dynamics, the null-space
posture term) runs in closed loop with the simulated robot in this process, wiping the surface
of ``deploy/scenarios/<surface>.toml``; only ``step`` is timed, the sim tick is not. Rows, in
one run, interleaved in blocks of ticks so that a change in the machine's load hits each alike:

  <surface> normal     full stiffness, wiping
  <surface> adaptive   the stiffness ramping down and held compliant (the mode switches at the
                       block's start, as a ``mode`` message would)
  <surface> recovery   the stiffness ramping back up

and ``TorqueGuard.apply`` (the clamps and NaN guard the service runs after ``step``) on flat.
Surfaces: flat and wave (the most contact geometry). The garbage collector is off while timing.
"""

from __future__ import annotations

import argparse
import gc
import time
from dataclasses import dataclass, field
from pathlib import Path

from bench.stats import OtherLoad, load_average, percentiles_us
from common.robot import RobotModel
from common.scenario import load_scenario
from services.controller.force_impedance import (
    ControllerConfig,
    ForceImpedanceController,
    task_spec_from_message,
)
from services.controller.safety import TorqueGuard
from services.sim.bridge import SimRobot
from services.supervisor.task import task_message

SCENARIOS = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"
WARMUP_TICKS = 3000  # settle, approach and start wiping before timing
BLOCK_TICKS = 500
MODES = ("normal", "adaptive", "recovery")


@dataclass
class _World:
    surface: str
    sim: SimRobot
    model: RobotModel
    controller: ForceImpedanceController
    guard: TorqueGuard
    samples: dict[str, list[int]] = field(default_factory=lambda: {m: [] for m in MODES})
    guard_ns: list[int] = field(default_factory=list)

    def tick(self, timed: str | None) -> None:
        state = self.sim.state()
        t0 = time.perf_counter_ns()
        out = self.controller.step(state.t_sim, state.q, state.dq, state.wrench_tool)
        t1 = time.perf_counter_ns()
        tau = self.guard.apply(out.tau, fallback=self.model.gravity(state.q))
        t2 = time.perf_counter_ns()
        if timed is not None:
            self.samples[timed].append(t1 - t0)
            self.guard_ns.append(t2 - t1)
        self.sim.step(tau)


def _world(surface: str) -> _World:
    scenario = load_scenario(SCENARIOS / f"{surface}.toml")
    sim = SimRobot(scenario)
    model = RobotModel()
    task = task_spec_from_message(task_message(scenario, 0))
    ctl = ForceImpedanceController(model, task, ControllerConfig(), kind="adaptive", dt_s=sim.dt_s)
    guard = TorqueGuard(model.limits.tau_max, model.limits.dtau_max, sim.dt_s)
    return _World(surface, sim, model, ctl, guard)


def run(ticks: int, surfaces: tuple[str, ...] = ("flat", "wave")) -> dict:
    worlds = [_world(s) for s in surfaces]
    for w in worlds:
        for _ in range(WARMUP_TICKS):
            w.tick(None)
    per_row = ticks // (len(MODES) * BLOCK_TICKS)
    gc.disable()
    try:
        for _ in range(max(per_row, 1)):
            for w in worlds:
                for mode in MODES:
                    w.controller.set_mode(mode, w.sim.state().t_sim)
                    for _ in range(BLOCK_TICKS):
                        w.tick(mode)
                # untimed: let recovery finish, then full stiffness for the next "normal" block
                while w.controller.law.scale < 1.0:
                    w.tick(None)
                w.controller.set_mode("normal", w.sim.state().t_sim)
    finally:
        gc.enable()
    rows = {}
    for w in worlds:
        for mode in MODES:
            rows[f"{w.surface} {mode}"] = percentiles_us(w.samples[mode])
    rows["TorqueGuard.apply (flat)"] = percentiles_us(worlds[0].guard_ns)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a short run, to try the bench")
    p.add_argument("--ticks", type=int, default=None, help="timed ticks per surface")
    args = p.parse_args()
    ticks = args.ticks or (3000 if args.quick else 30000)
    print(f"load average at start: {load_average()}")
    other = OtherLoad().start()
    rows = run(ticks)
    print(f"{'row':28s} {'p50':>8s} {'p99':>8s} {'max':>9s} [µs]      n")
    for name, r in rows.items():
        print(f"{name:28s} {r['p50_us']:8.1f} {r['p99_us']:8.1f} {r['max_us']:9.1f} {r['n']:10d}")
    print(other.text())


if __name__ == "__main__":
    main()
