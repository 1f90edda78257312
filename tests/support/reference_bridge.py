"""A robot bridge written from ``docs/bridge.md`` alone, on another physics than the sim's.

The arm is the project's Panda-with-tool model (``common.robot.RobotModel``, the controller's
own) integrated by Pinocchio's forward dynamics (ABA, semi-implicit Euler at 1 ms) with the
joints' viscous friction; the table is a penalty contact on the tool point (a spring-damper
along the surface's normal, regularised Coulomb friction along it), not MuJoCo's contact of a
sponge box. It speaks the protocol as the document says: the handshake, a ``State`` per tick,
the newest ``Command`` of a published tick applied if at most 20 ticks old, else the hold;
lockstep (wait for each tick's command) or realtime (1-kHz wall clock, never waiting).

Run as a process: ``python -m tests.support.reference_bridge --scenario FILE --mode lockstep
--robot NAME --connect ENDPOINT --seconds S``; it prints one ``RESULT {json}`` line at the end.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time

import numpy as np
import pinocchio as pin

from common.keys import Keys
from common.messages import Command, DecodeStats, EpisodeEvent, State
from common.pattern import pattern_uv
from common.robot import RobotModel
from common.scenario import load_scenario
from common.surface import SurfaceGeometry
from common.transport import (
    declare_alive,
    embedded_config,
    open_session,
    wait_for_services,
    wait_for_subscriber,
)

DT_S = 0.001
WATCHDOG_TICKS = 20
HOLD_DAMPING = 5.0  # [N·m·s/rad]
RESEND_S = 0.2
START_CLEARANCE_M = 0.02


class PenaltyArm:
    """The arm and a flat table: joint torques in, the State's fields out."""

    def __init__(self, geometry: SurfaceGeometry, task, stiffness=30_000.0, damping=150.0, mu=0.4):
        self.robot = RobotModel()
        self.model, self.data = self.robot.model, self.robot.data
        self.tool = self.robot.tool_id
        self.friction = np.array(self.robot.description.damping_nms_per_rad)
        self.tau_max = self.robot.limits.tau_max
        uv0 = pattern_uv(task.pattern, task.size_m, 0.0)
        p0, R_task = geometry.task_frame(uv0)
        self.plane_point, self.normal = p0, R_task[:, 2]
        self.k, self.c, self.mu = stiffness, damping, mu
        R_tool = R_task * np.array([1.0, -1.0, -1.0])  # z into the surface
        self.q = self.robot.inverse_kinematics(p0 + START_CLEARANCE_M * self.normal, R_tool)
        self.dq = np.zeros(7)
        self.tau_applied = np.zeros(7)
        self.f_world = np.zeros(3)

    def _kinematics(self):
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, self.q, self.dq)
        pin.updateFramePlacements(m, d)
        J = pin.computeFrameJacobian(m, d, self.q, self.tool, pin.LOCAL_WORLD_ALIGNED)
        T = d.oMf[self.tool]
        return T.translation.copy(), T.rotation.copy(), J

    def _contact_force(self, p, v) -> np.ndarray:
        n = self.normal
        depth = float(np.dot(self.plane_point - p, n))
        if depth <= 0.0:
            return np.zeros(3)
        vn = float(np.dot(v, n))
        fn = max(0.0, self.k * depth - self.c * vn)
        vt = v - vn * n
        speed = float(np.linalg.norm(vt))
        ft = -self.mu * fn * vt / max(speed, 0.01) if speed > 0 else np.zeros(3)
        return fn * n + ft

    def read(self) -> dict:
        """The State's arrays of the current tick."""
        p, R, J = self._kinematics()
        twist = J @ self.dq
        self.f_world = self._contact_force(p, twist[:3])
        quat = pin.Quaternion(R).coeffs()  # x, y, z, w
        return {
            "q": self.q.copy(),
            "dq": self.dq.copy(),
            "tau_measured": self.tau_applied.copy(),
            "p_world_tool": p,
            "quat_world_tool": np.array([quat[3], quat[0], quat[1], quat[2]]),
            "v_world_tool": twist,
            "wrench_tool": np.concatenate([R.T @ self.f_world, np.zeros(3)]),
            "contact": bool(np.any(self.f_world)),
        }

    def hold_torque(self) -> np.ndarray:
        """Damped gravity compensation."""
        nle = pin.nonLinearEffects(self.model, self.data, self.q, self.dq)
        return nle - HOLD_DAMPING * self.dq

    def step(self, tau: np.ndarray) -> None:
        """One period with joint torques ``tau`` (clamped to the arm's limits)."""
        self.tau_applied = np.clip(tau, -self.tau_max, self.tau_max)
        _, _, J = self._kinematics()
        tau_total = self.tau_applied - self.friction * self.dq + J[:3].T @ self.f_world
        ddq = pin.aba(self.model, self.data, self.q, self.dq, tau_total)
        self.dq = self.dq + DT_S * ddq
        self.q = pin.integrate(self.model, self.q, DT_S * self.dq)


def run(args: argparse.Namespace) -> dict:
    scenario = load_scenario(args.scenario)
    arm = PenaltyArm(SurfaceGeometry.from_scenario(scenario.surface), scenario.task)
    keys = Keys(robot=args.robot)
    session = open_session(embedded_config(args.connect))
    token = declare_alive(session, keys, "sim")
    pub_state = session.declare_publisher(keys.state)
    commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
    stats = DecodeStats()

    def on_command(sample) -> None:
        cmd = stats.decode(Command, sample.payload.to_bytes())  # None (counted) if malformed
        if cmd is not None:
            commands.put(cmd)

    sub = session.declare_subscriber(keys.command, on_command)
    wait_for_services(session, keys, ("controller", "supervisor"), timeout_s=60.0)
    if not wait_for_subscriber(pub_state, timeout_s=60.0):
        raise RuntimeError("nobody subscribes to the state")
    session.put(
        keys.episode,
        EpisodeEvent(
            seq=0, t_sim=0.0, t_wall=time.time(), event="start", tick=0, scenario=scenario.name
        ).encode(),
    )
    n_ticks = round(args.seconds / DT_S)
    newest: Command | None = None
    held = late = 0
    last_held = True  # the step into tick 0 applied no command
    answered: list[Command] = []  # lockstep: the commands of the last ticks, for --delay
    forces = []
    t_next = time.perf_counter()
    for tick in range(n_ticks):
        fields = arm.read()
        forces.append(float(np.dot(arm.f_world, arm.normal)))
        payload = State(
            seq=tick, t_sim=tick * DT_S, t_wall=time.time(), tick=tick, held=last_held, **fields
        ).encode()
        pub_state.put(payload)
        if args.mode == "lockstep":  # wait for this very tick's command, asking again
            waited = 0.0
            while newest is None or newest.tick != tick:
                try:
                    cmd = commands.get(timeout=RESEND_S)
                except queue.Empty:
                    waited += RESEND_S
                    if waited > 30.0:
                        raise RuntimeError(f"no command for tick {tick}") from None
                    pub_state.put(payload)
                    continue
                if cmd.tick == tick:
                    newest = cmd
            answered.append(newest)
            if args.delay:  # apply the command of the tick that many before (hold before it)
                newest = answered[-1 - args.delay] if len(answered) > args.delay else None
                del answered[: -args.delay - 1]
        else:  # realtime: take what came, never wait
            while True:
                try:
                    cmd = commands.get_nowait()
                except queue.Empty:
                    break
                if cmd.tick <= tick and (newest is None or cmd.tick > newest.tick):
                    newest = cmd
        last_held = newest is None or not 0 <= tick - newest.tick <= WATCHDOG_TICKS
        if last_held:
            held += 1
            arm.step(arm.hold_torque())
        else:
            late += int(tick != newest.tick)
            arm.step(np.asarray(newest.tau))
        if args.mode == "realtime":
            t_next += DT_S
            pause = t_next - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            else:
                t_next = time.perf_counter()  # late: catch up, do not slow down
    session.put(
        keys.episode,
        EpisodeEvent(
            seq=1, t_sim=n_ticks * DT_S, t_wall=time.time(), event="end", tick=n_ticks,
            scenario=scenario.name,
        ).encode(),
    )  # fmt: skip
    sub.undeclare()
    token.undeclare()
    session.close()
    return {
        "ticks": n_ticks,
        "held": held,
        "late": late,
        "rejected": stats.total_rejected,
        "force_n": forces,
        "target_n": scenario.task.force_n,
        "q_final": arm.q.tolist(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", required=True)
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--robot", default="panda")
    p.add_argument("--connect", required=True, help="the router's endpoint")
    p.add_argument("--seconds", type=float, default=6.0)
    p.add_argument(
        "--delay", type=int, default=0, help="lockstep: apply each command this many ticks late"
    )
    args = p.parse_args(argv)
    result = run(args)
    print("RESULT " + json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
