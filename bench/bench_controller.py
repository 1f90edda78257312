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

and ``TorqueSafety.apply`` (the joint limits, the clamps and the NaN guard the service runs
after ``step``) on flat.
Surfaces: flat and wave (the most contact geometry). The garbage collector is off while timing.

The tick: on every timed state, the controller service's whole answer,
``ControllerService.handle`` (State decode → step → guard → Command and Telemetry encode; the
service in this process, its Zenoh session a stub whose publishers keep the last payload), is
timed side by side with the lean floor, :func:`lean_tick`, on the same state (which goes first
alternates every tick): what any implementation of the law has to compute with Pinocchio and
numpy — the kinematics and Jacobian, the twist, one pseudo-inverse solve, a task-space wrench
through Jᵀ with C q̇ + g, the null-space projection — without the rules' glue. Thread CPU time
(``time.thread_time_ns``, as the issue measured it; about 0.6 µs of it per sample is the clock
itself on this VM) and wall time; the ratio handle / floor per surface. The service's command
must be its lane's torque to the bit (``identical``).

``--config TOML`` runs the controller with the ``[controller]`` table of that ``comply.toml``
instead of the defaults. To time two commits against each other, run the bench in a
checkout of each (``git worktree add``) at the same time of day.
"""

from __future__ import annotations

import argparse
import gc
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from bench.stats import OtherLoad, load_average, percentiles_us
from common import messages
from common.keys import Keys
from common.robot import RobotModel
from common.scenario import load_scenario
from services.controller.config import load_config
from services.controller.dynamics import solve
from services.controller.force_impedance import (
    ControllerConfig,
    ForceImpedanceController,
    task_spec_from_message,
)
from services.controller.safety import TorqueSafety
from services.controller.service import ControllerService, NullSession
from services.sim.bridge import SimRobot
from services.sim.service import state_message
from services.supervisor.task import task_message

SCENARIOS = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"
WARMUP_TICKS = 3000  # settle, approach and start wiping before timing
BLOCK_TICKS = 500
MODES = messages.MODES  # a row per mode


@dataclass
class _Lane:
    """The controller and its guard with their timings."""

    controller: object
    guard: object
    samples: dict[str, list[int]] = field(default_factory=lambda: {m: [] for m in MODES})
    guard_ns: list[int] = field(default_factory=list)


def lean_tick(model: RobotModel, q: np.ndarray, dq: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """The floor a tick is measured against: Pinocchio's kinematics, Jacobian, C q̇ + g and
    M, M⁻¹ (the joint limits'), the twist, one pseudo-inverse solve, a damping wrench through
    Jᵀ and the null-space projection of a posture torque — a handful of numpy operations, no
    glue."""
    m, d, tool = model.model, model.data, model.tool_id
    pin.computeJointJacobians(m, d, q)
    pin.updateFramePlacement(m, d, tool)
    J = pin.getFrameJacobian(m, d, tool, pin.LOCAL_WORLD_ALIGNED)
    v = J.dot(dq)
    JJt = J.dot(J.T)
    JJt += eps
    J_pinv_T = solve(JJt, J)
    posture = -dq
    posture -= J.T.dot(J_pinv_T.dot(posture))
    pin.crba(m, d, q)
    pin.computeMinverse(m, d, q)
    return J.T.dot(-90.0 * v) + pin.nonLinearEffects(m, d, q, dq) + posture


@dataclass
class _Service:
    """One lane's controller service with its stub bus and timings."""

    service: ControllerService
    bus: NullSession
    command_key: str
    decode_command: object  # Command.decode
    cpu: list[int] = field(default_factory=list)
    wall: list[int] = field(default_factory=list)
    identical: bool = True


@dataclass
class _Ticker:
    """The controller service's ``handle`` of each lane and the lean floor on the same states
    (their order alternates every tick)."""

    services: list[_Service]
    floor_model: RobotModel
    eps: np.ndarray = field(default_factory=lambda: 1e-6 * np.eye(6))
    floor_cpu: list[int] = field(default_factory=list)
    floor_wall: list[int] = field(default_factory=list)
    seq: int = 0

    def set_mode(self, mode: str, t_s: float) -> None:
        for s in self.services:  # as a mode message the service applies at this tick
            s.service.law.set_mode(mode, t_s)

    def tick(self, state, expected: list[np.ndarray], timed: bool) -> None:
        payload = state_message(state, self.seq).encode()
        self.seq += 1
        clock, wall = time.thread_time_ns, time.perf_counter_ns
        jobs = [*self.services, None]  # None: the floor
        for job in jobs if self.seq % 2 else jobs[::-1]:
            c0, w0 = clock(), wall()
            if job is None:
                lean_tick(self.floor_model, state.q, state.dq, self.eps)
            else:
                job.service.handle(payload)
            c1, w1 = clock(), wall()
            if timed:
                cpu, wl = (self.floor_cpu, self.floor_wall) if job is None else (job.cpu, job.wall)
                cpu.append(c1 - c0)
                wl.append(w1 - w0)
        for job, tau in zip(self.services, expected, strict=True):
            command = job.decode_command(job.bus.publishers[job.command_key].last)
            job.identical &= command.tick == state.tick and np.array_equal(command.tau, tau)


def _ticker(scenario, config: ControllerConfig | None) -> _Ticker:
    bus = NullSession()
    law_config = config or ControllerConfig()
    service = ControllerService(
        "adaptive", bus, Keys(), logging.getLogger("bench"), law_config=law_config
    )
    service.take_task(task_message(scenario, 0).encode())
    return _Ticker([_Service(service, bus, Keys().command, messages.Command.decode)], RobotModel())


@dataclass
class _World:
    surface: str
    sim: SimRobot
    model: RobotModel
    lane: _Lane
    ticker: _Ticker | None = None  # the service's handle and the floor, on the same states

    @property
    def controller(self) -> ForceImpedanceController:
        return self.lane.controller

    def set_mode(self, mode: str) -> None:
        t = self.sim.state().t_sim
        self.lane.controller.set_mode(mode, t)
        if self.ticker is not None:
            self.ticker.set_mode(mode, t)

    def tick(self, timed: str | None) -> None:
        state = self.sim.state()
        gravity = self.model.gravity(state.q)  # the guard's fallback, outside the timing
        lane = self.lane
        t0 = time.perf_counter_ns()
        out = lane.controller.step(state.t_sim, state.q, state.dq, state.wrench_tool)
        t1 = time.perf_counter_ns()
        tau = lane.guard.apply(state.q, state.dq, lane.controller.nle, out.tau, gravity)
        t2 = time.perf_counter_ns()
        if timed is not None:
            lane.samples[timed].append(t1 - t0)
            lane.guard_ns.append(t2 - t1)
        if self.ticker is not None:  # the service's command against the applied torque
            self.ticker.tick(state, [tau], timed is not None)
        self.sim.step(tau)


def _world(surface: str, config: ControllerConfig | None = None, tick: bool = True) -> _World:
    scenario = load_scenario(SCENARIOS / f"{surface}.toml")
    sim = SimRobot(scenario)
    model = RobotModel()
    task = task_spec_from_message(task_message(scenario, 0))
    lane = _Lane(
        ForceImpedanceController(
            model, task, config or ControllerConfig(), kind="adaptive", dt_s=sim.dt_s
        ),
        TorqueSafety(RobotModel(), config or ControllerConfig(), sim.dt_s),
    )
    ticker = _ticker(scenario, config) if tick else None
    return _World(surface, sim, model, lane, ticker)


def run(
    ticks: int,
    surfaces: tuple[str, ...] = ("flat", "wave"),
    config: ControllerConfig | None = None,
    tick: bool = True,
) -> dict:
    """The rows of one run: ``"<surface> <mode>"`` (step), the guard, with ``tick`` the
    ``"tick <surface>"`` rows (handle and floor)."""
    worlds = [_world(s, config, tick) for s in surfaces]
    for w in worlds:
        for _ in range(WARMUP_TICKS):
            w.tick(None)
    per_row = ticks // (len(MODES) * BLOCK_TICKS)
    gc.disable()
    try:
        for _ in range(max(per_row, 1)):
            for w in worlds:
                for mode in MODES:
                    w.set_mode(mode)
                    for _ in range(BLOCK_TICKS):
                        w.tick(mode)
                # untimed: let recovery finish, then full stiffness for the next "normal" block
                while w.controller.law.scale < 1.0:
                    w.tick(None)
                w.set_mode("normal")
    finally:
        gc.enable()
    rows = {}
    for w in worlds:
        for mode in MODES:
            rows[f"{w.surface} {mode}"] = _row(w.lane.samples[mode])
    rows["TorqueSafety.apply (flat)"] = _row(worlds[0].lane.guard_ns)
    if tick:
        rows["tick"] = {w.surface: _tick_row(w.ticker) for w in worlds}
    return rows


def _tick_row(t: _Ticker) -> dict:
    floor = percentiles_us(t.floor_cpu)
    row = {"floor": floor, "floor_wall": percentiles_us(t.floor_wall)}
    for name, job in zip(("handle",), t.services, strict=True):
        h = percentiles_us(job.cpu)
        row[name] = h
        row[f"{name}_wall"] = percentiles_us(job.wall)
        row[f"{name}_identical"] = job.identical
        row[f"{name}_ratio_p50"] = h["p50_us"] / floor["p50_us"]
        row[f"{name}_ratio_p99"] = h["p99_us"] / floor["p99_us"]
    return row


def _row(samples: list[int]) -> dict:
    return percentiles_us(samples)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a short run, to try the bench")
    p.add_argument("--ticks", type=int, default=None, help="timed ticks per surface")
    p.add_argument(
        "--config",
        metavar="TOML",
        default=None,
        help="control-law config of the controller (default: built in)",
    )
    args = p.parse_args()
    config = None if args.config is None else load_config(args.config)[0]
    ticks = args.ticks or (3000 if args.quick else 30000)
    print(f"load average at start: {load_average()}")
    if args.config is not None:
        print(f"controller with {args.config}")
    other = OtherLoad().start()
    rows = run(ticks, config=config)
    tick_rows = rows.pop("tick", {})
    print(f"{'row':28s} {'p50':>8s} {'p99':>8s} {'max':>9s} [µs]      n")
    for name, r in rows.items():
        print(f"{name:28s} {r['p50_us']:8.1f} {r['p99_us']:8.1f} {r['max_us']:9.1f} {r['n']:10d}")
    if tick_rows:
        print()
        print("tick: ControllerService.handle (decode, step, guard, encode) against the lean")
        print("floor (lean_tick) on the same states; thread CPU time [µs], wall p50 in brackets;")
        print("ratio = handle / floor; the command must be the lane's torque")
        print(f"{'surface':8s} {'row':16s} {'p50':>16s} {'ratio':>6s} {'p99':>8s} {'ratio':>6s}")
        for surface, r in tick_rows.items():
            f = r["floor"]
            print(
                f"{surface:8s} {'floor':16s} {f['p50_us']:8.1f} ({r['floor_wall']['p50_us']:5.1f})"
                f" {'':6s} {f['p99_us']:8.1f}"
            )
            for name, label in (("handle", "handle"),):
                h, hw = r[name], r[f"{name}_wall"]["p50_us"]
                same = "identical" if r[f"{name}_identical"] else "DIFFERENT"
                q50, q99 = r[f"{name}_ratio_p50"], r[f"{name}_ratio_p99"]
                print(
                    f"{surface:8s} {label:16s} {h['p50_us']:8.1f} ({hw:5.1f}) {q50:6.2f}"
                    f" {h['p99_us']:8.1f} {q99:6.2f}  {same}"
                )
    print(other.text())


if __name__ == "__main__":
    main()
