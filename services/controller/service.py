"""The controller service: one command per state, never blocking on anything else.

Receives ``state``, computes the controller's torque, passes it through the torque guard
(limits, rate, NaN) and publishes ``command`` stamped with the state's tick. A state that comes
twice (the lockstep bridge asking again) gets the same command again, not a second integration.
"""

from __future__ import annotations

import argparse
import json
import time

from common.errors import ComplyError
from common.messages import Command, DecodeStats, State
from common.robot import RobotModel
from common.transport import Inbox, declare_alive
from services.common_loop import (
    StopFlag,
    add_common_arguments,
    percentiles_us,
    session_and_keys,
    setup_logging,
)
from services.controller.hold import HoldConfig, HoldController
from services.controller.safety import TorqueGuard

CONTROLLERS = ("hold",)
DT_S = 0.001


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply controller``."""
    parser.add_argument("--controller", choices=CONTROLLERS, default="hold")
    parser.add_argument(
        "--push-n",
        type=float,
        default=10.0,
        help="hold controller: pressing force along the tool z axis [N]",
    )
    add_common_arguments(parser)


def main(args: argparse.Namespace) -> int:
    """Serve commands until SIGINT / SIGTERM."""
    log = setup_logging("controller")
    stop = StopFlag()
    try:
        model = RobotModel()
        controller = HoldController(model, HoldConfig(push_n=args.push_n))
        session, keys = session_and_keys(args)
    except ComplyError as exc:
        log.error("%s", exc)
        return 2
    guard = TorqueGuard(model.limits.tau_max, model.limits.dtau_max, DT_S)
    states = Inbox(session, keys.state, capacity=8)
    pub = session.declare_publisher(keys.command, express=True)
    stats = DecodeStats()
    token = declare_alive(session, keys, "controller")
    log.info("controller %r serving %s", args.controller, keys.command)
    seq, last_tick, last_payload = 0, -1, b""
    compute_s: list[float] = []
    idle_s = 0.0
    try:
        while not stop:
            payload = states.recv(timeout_s=0.5)
            if payload is None:
                idle_s += 0.5
                if idle_s in (5.0, 60.0):
                    log.warning("no state for %.0f s", idle_s)
                continue
            idle_s = 0.0
            state = stats.decode(State, payload)
            if state is None:
                log.warning("rejected state: %s", stats.last_error)
                continue
            if state.tick == last_tick:
                pub.put(last_payload)
                continue
            t0 = time.perf_counter()
            tau = controller.torque(state.q, state.dq)
            applied = guard.apply(tau, fallback=model.gravity(state.q))
            compute_s.append(time.perf_counter() - t0)
            cmd = Command(
                seq=seq, t_sim=state.t_sim, t_wall=time.time(), tick=state.tick, tau=applied
            )
            last_payload, last_tick = cmd.encode(), state.tick
            pub.put(last_payload)
            seq += 1
    finally:
        summary = {
            "commands": seq,
            "compute": {k: round(v, 1) for k, v in percentiles_us(compute_s).items()},
            "states": stats.as_dict(),
            "nonfinite": guard.nonfinite,
            "clamped": guard.clamped,
        }
        print("CONTROLLER " + json.dumps(summary), flush=True)
        token.undeclare()
        session.close()
    return 0
