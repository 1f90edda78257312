"""The controller service: one command per state, never blocking on anything else.

Receives ``state``, computes the controller's torque, passes it through the torque guard
(limits, rate, NaN) and publishes ``command`` stamped with the state's tick, and (for the
force-impedance controllers) ``telemetry`` of the same tick. A state that comes twice (the
lockstep bridge asking again) gets the same command again, not a second integration.

It answers no state before it has a ``Task``: in lockstep the bridge then simply waits, so runs
stay reproducible; in realtime the bridge holds. ``mode`` messages apply at their
``effective_tick``; if they stop coming for ``mode_timeout_s`` after the first one, the
controller goes compliant (adaptive mode) on its own and says why.
"""

from __future__ import annotations

import argparse
import json
import logging
import time

import numpy as np
import pinocchio as pin

from common.config import non_default, with_options
from common.errors import ComplyError
from common.keys import Keys
from common.messages import (
    BATCH_MAX_ROWS,
    DecodeStats,
    Mode,
    Reason,
    State,
    Task,
    Telemetry,
    encode_batch,
)
from common.process import (
    RejectLog,
    add_common_arguments,
    setup_logging,
    start_service,
)
from common.robot import PANDA, RobotModel, configured_robot
from common.robot_description import RobotDescription
from common.samples import Durations
from common.spatial import all_finite
from common.transport import Inbox, declare_alive
from services.controller.config import ControllerConfig, TimingConfig, load_config
from services.controller.force_impedance import (
    CONTROLLERS,
    O_TAU,
    ForceImpedanceController,
    Output,
    task_spec_from_message,
)
from services.controller.hold import HoldConfig, HoldController
from services.controller.safety import NEEDS_FALLBACK, TorqueSafety, joint_limits_k
from services.controller.wire import (
    COMMAND_KEYS,
    COMMAND_OFFSETS,
    MODE_BYTES,
    MODE_INDEX,
    MODE_OFFSETS,
    SI_TICK,
    TELEMETRY_KEYS,
    TELEMETRY_OFFSETS,
    answer_k,
    decode_state_k,
    encode_command_k,
    encode_telemetry_k,
    state_rows,
    state_tables,
)

KINDS = ("hold", *CONTROLLERS)
DT_S = 0.001


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply controller``."""
    parser.add_argument(
        "--controller",
        choices=KINDS,
        default="adaptive",
        help="control law (default adaptive); hold only presses and holds",
    )
    parser.add_argument(
        "--telemetry-every",
        type=int,
        default=None,
        metavar="N",
        help="publish the telemetry of N ticks in one batch, with the command of every N-th "
        f"tick (1 to {BATCH_MAX_ROWS}; default [controller.timing] telemetry_every_ticks, "
        f"{TimingConfig.telemetry_every_ticks}: the predictor's scoring period)",
    )
    parser.add_argument(
        "--description",
        default=None,
        metavar="NAME|TOML",
        help="the robot's description: a shipped name (panda) or a file (default [robot] "
        "description, panda; docs/robots.md)",
    )
    add_common_arguments(parser, realtime_path=True)


def telemetry_message(
    out: Output,
    state: State,
    mode: str,
    tau_applied: np.ndarray,
    compute_s: float,
    seq: int,
    t_wall: float,
    limits: int = 0,
) -> Telemetry:
    """The ``Telemetry`` of one tick: the controller's output, the state it answered, the guard
    (``limits``: the ``LIMIT_*`` bits of what acted).

    A non-finite computed torque (the guard replaced it) is logged as the applied one: a wire
    message carries no NaN.
    """
    tau = out.tau if all_finite(out.tau) else tau_applied
    return Telemetry(
        seq=seq,
        t_sim=state.t_sim,
        t_wall=t_wall,
        tick=state.tick,
        mode=mode,
        phase=out.phase,
        f_target_n=out.f_target_n,
        f_measured_n=out.f_measured_n,
        n_target_world=out.n_target_world,
        v_tool=out.v_tool,
        wrench_tool=state.wrench_tool,
        p_ref_world=out.p_ref_world,
        p_path_world=out.p_path_world,
        pose_error=out.pose_error,
        stiffness_scale=out.stiffness_scale,
        k_trans_n_per_m=out.k_trans_n_per_m,
        kp_force=out.kp_force,
        friction_mu=out.friction_mu,
        tau_computed=tau,
        tau_applied=tau_applied,
        compute_us=compute_s * 1e6,
        q=state.q,
        dq=state.dq,
        tau_measured=state.tau_measured,
        limits=limits,
    )


def telemetry_payload(
    out: Output,
    state: State,
    mode: str,
    tau_applied: np.ndarray,
    compute_s: float,
    seq: int,
    t_wall: float,
    computed_finite: bool | None = None,
    limits: int = 0,
) -> bytes:
    """``telemetry_message(...).encode()`` without building and validating the message again
    (``Telemetry.encode_trusted``): every field is the controller's own number or the decoded
    state's, and the one that can be non-finite, the computed torque, is replaced as there.
    ``computed_finite``: whether ``out.tau`` is finite, if the caller knows (the torque guard
    does); checked here if None."""
    finite = all_finite(out.tau) if computed_finite is None else computed_finite
    return Telemetry.encode_trusted(
        seq=seq,
        t_sim=state.t_sim,
        t_wall=t_wall,
        tick=state.tick,
        mode=mode,
        phase=out.phase,
        f_target_n=out.f_target_n,
        f_measured_n=out.f_measured_n,
        n_target_world=out.n_target_world,
        v_tool=out.v_tool,
        wrench_tool=state.wrench_tool,
        p_ref_world=out.p_ref_world,
        p_path_world=out.p_path_world,
        pose_error=out.pose_error,
        stiffness_scale=out.stiffness_scale,
        k_trans_n_per_m=out.k_trans_n_per_m,
        kp_force=out.kp_force,
        friction_mu=out.friction_mu,
        tau_computed=out.tau if finite else tau_applied,
        tau_applied=tau_applied,
        compute_us=compute_s * 1e6,
        q=state.q,
        dq=state.dq,
        tau_measured=state.tau_measured,
        limits=limits,
    )


class ControllerService:
    """The state → command loop around one control law."""

    def __init__(
        self,
        kind: str,
        session,
        keys,
        log,
        config: TimingConfig = TimingConfig(),
        law_config: ControllerConfig = ControllerConfig(),
        description: RobotDescription = PANDA,
    ):
        """``law_config``: the gains and options of the force-impedance law of every task;
        ``description``: the robot (its arm, tool and limits)."""
        self.kind = kind
        self.law_config = law_config
        self.session, self.keys = session, keys
        self.log = log
        self.config = config
        self.model = RobotModel(description)
        self.safety = TorqueSafety(self.model, law_config, DT_S)
        self.guard, self.joint_limits = self.safety.guard, self.safety.limits
        self.dof = n = self.model.dof
        self._limited = np.empty(n)  # the tick's torque after the joint limits
        # An arm that adds gravity itself (the description's gravity = "bridge") gets the
        # applied torque less g(q) in its Command; else the whole torque (offset zeros).
        self._bridge_gravity = description.gravity == "bridge"
        self._offset, self._sent = np.zeros(n), np.empty(n)
        self._pin = (self.model.model, self.model.data)  # M and M⁻¹ for the joint limits
        self.states = Inbox(session, keys.state, capacity=8)
        self.tasks = Inbox(session, keys.task, capacity=4)
        self.modes = Inbox(session, keys.mode, capacity=32)
        self.pub_command = session.declare_publisher(keys.command, express=True)
        self.pub_telemetry = session.declare_publisher(keys.telemetry, express=True)
        self.stats = {"state": DecodeStats(), "task": DecodeStats(), "mode": DecodeStats()}
        self._state_stats = self.stats["state"]
        self.reject_log = RejectLog(log)
        self.mode_tick = -1  # effective tick of the newest mode applied in this timeline
        self.law: HoldController | ForceImpedanceController | None = None
        self.task: Task | None = None
        self.pending_modes: list[Mode] = []
        self.last_mode_wall: float | None = None
        self.failsafe = False
        self.seq = 0
        self.last_tick = -1
        self.last_t_sim = -1.0
        self.last_payload = b""
        self._rows: list[bytes] = []  # telemetry of the batch not yet published
        self._rows_block = -1
        self._rows_t_sim = 0.0
        self.batch_seq = 0
        self.compute_s = Durations()
        # The compiled codec's buffers (services/controller/wire.py): the decoded state's
        # integers and floats, scratch, the encoded bytes.
        self._tables = tables = state_tables(n)  # the State's key table for this arm
        L = self._layout = tables.layout
        self._si = np.zeros(2, dtype=np.int64)
        self._sv = sv = np.zeros(L.SIZE)
        self._x = sv[L.Q : L.WRENCH + 6]  # (q, q̇, F/T): the tick's input
        self._wrench = sv[L.WRENCH : L.WRENCH + 6]
        self._q, self._dq = sv[L.Q : L.Q + n], sv[L.DQ : L.DQ + n]
        self._taum = sv[L.TAU : L.TAU + n]
        self._scratch = np.zeros(1024, dtype=np.uint8)
        self._buf = np.zeros(4096, dtype=np.uint8)

    # -- inputs that are not the state ---------------------------------------------------------

    def fetch_task(self, timeout_s: float) -> bool:
        """Ask the supervisor for the task in force (a query); True if one came."""
        try:
            replies = self.session.get(self.keys.task, timeout=timeout_s)
            for reply in replies:
                if reply.ok is not None:
                    self.take_task(reply.ok.payload.to_bytes())
        except Exception as exc:  # zenoh raises its own errors for an unreachable router
            self.log.warning("task query failed: %s", exc)
        return self.task is not None

    def _reject(self, what: str, reason: Reason, text: str) -> None:
        self.stats[what].reject(reason, text)
        self.reject_log(what, self.stats[what])

    def take_task(self, payload: bytes) -> None:
        task = self.stats["task"].decode(Task, payload)
        if task is None:
            self.reject_log("task", self.stats["task"])
            return
        now_s = max(self.last_t_sim, 0.0)
        if task.t_sim > now_s + self.config.task_lead_s:
            self._reject(
                "task", Reason.FUTURE, f"task.t_sim {task.t_sim:g} s is ahead of {now_s:g} s"
            )
            return
        if self.task is not None and task.episode == self.task.episode:
            return  # the periodic repeat of the task in force
        self.task = task
        if self.kind == "hold":
            self.law = HoldController(self.model, HoldConfig(push_n=task.force_n))
        else:
            self.law = ForceImpedanceController(
                self.model, task_spec_from_message(task), self.law_config, kind=self.kind
            )
        self.log.info(
            "task %r: %s %.3f m every %.1f s at %.1f N",
            task.episode,
            task.pattern,
            task.size_m,
            task.period_s,
            task.force_n,
        )

    def _poll_task(self) -> None:
        for payload in self.tasks.drain():
            self.take_task(payload)
        if self.law is None:
            self.fetch_task(timeout_s=0.05)

    def _poll_modes(self, tick: int, t_sim: float) -> None:
        for payload in self.modes.drain():
            mode = self.stats["mode"].decode(Mode, payload)
            if mode is None:
                self.reject_log("mode", self.stats["mode"])
                continue
            # The supervisor decides on a score of a tick this controller already answered and
            # makes it effective at the next one: anything later is not a decision of now.
            if mode.effective_tick > tick + 1:
                self._reject(
                    "mode",
                    Reason.FUTURE,
                    f"mode.effective_tick {mode.effective_tick} is past the next tick ({tick + 1})",
                )
                continue
            if mode.effective_tick < self.mode_tick:
                self._reject(
                    "mode",
                    Reason.STALE,
                    f"mode.effective_tick {mode.effective_tick} is older than the mode in "
                    f"force (effective at tick {self.mode_tick})",
                )
                continue
            self.last_mode_wall = time.monotonic()
            self.pending_modes.append(mode)
        if not isinstance(self.law, ForceImpedanceController):
            self.pending_modes.clear()
            return
        due: list[Mode] = []
        if self.pending_modes:  # (most ticks have none: no lists to build)
            due = [m for m in self.pending_modes if m.effective_tick <= tick]
            self.pending_modes = [m for m in self.pending_modes if m.effective_tick > tick]
        for m in due:
            if self.failsafe:
                break
            self.mode_tick = max(self.mode_tick, m.effective_tick)
            if m.mode != self.law.mode:
                self.log.info("t=%.3f s mode %s (%s)", t_sim, m.mode, m.cause)
            self.law.set_mode(m.mode, t_sim)
        stale = (
            self.last_mode_wall is not None
            and time.monotonic() - self.last_mode_wall > self.config.mode_timeout_s
        )
        if stale and not self.failsafe:
            self.failsafe = True
            self.log.warning("no mode for %.1f s: going compliant", self.config.mode_timeout_s)
            self.law.set_mode("adaptive", t_sim)
        elif not stale and self.failsafe:
            self.failsafe = False
            self.log.info("modes are back: following the supervisor again")

    # -- one state -----------------------------------------------------------------------------

    def _decode_state(self, payload: bytes) -> bool:
        """Decode a state payload that is not the plain case of the compiled decoder
        (:func:`decode_state_k`) with ``State.decode``, which has the last word, into the
        service's rows; False (counted) if rejected."""
        stats = self.stats["state"]
        state = stats.decode(State, payload)
        if state is not None:
            counts = {len(state.q), len(state.dq), len(state.tau_measured)}
            if counts != {self.dof}:
                stats.reject(
                    Reason.LENGTH,
                    f"state.q, dq, tau_measured: {len(state.q)}, {len(state.dq)}, "
                    f"{len(state.tau_measured)} values, the robot has {self.dof} joints",
                )
                state = None
        if state is None:
            self.reject_log("state", stats)
            return False
        state_rows(state, self._si, self._sv, self._layout)
        return True

    def _answer(self, law: ForceImpedanceController, tick: int, t_sim: float, t0: float) -> bool:
        """One tick of the force-impedance law, the guard and both encodings in two compiled
        calls (:meth:`ForceImpedanceController.tick`, :func:`answer_k`); False, with nothing
        sent, if the guard needs its fallback torque (the caller's slow path then)."""
        self._scales = k_imp, k_src = law.tick(t_sim, self._x)
        if law.notes:  # the planned approach: planned, done
            for note in law.notes:
                self.log.info("%s", note)
            law.notes.clear()
        compute_s = time.perf_counter() - t0  # the step; the guard runs with the encoding
        now = time.time()
        g = self.guard
        applied, limited, lim = np.empty(self.dof), self._limited, self.joint_limits
        q, dq = self._q, self._dq
        m, d = self._pin
        g.start_from(law.nle)
        bits = joint_limits_k(
            q, dq, law.nle, law.row[O_TAU : O_TAU + self.dof], pin.crba(m, d, q),
            pin.computeMinverse(m, d, q), lim.params, lim.horizon_s, limited,
        )  # fmt: skip
        if self._bridge_gravity:
            self._offset[:] = pin.computeGeneralizedGravity(m, d, q)
        code, bits, n_c, n_t = answer_k(
            law.row, limited, bits, g._tau_max_arr, g._step_arr, g._prev_arr, g._has_prev,
            applied, self._offset, self._sent, self._buf, self._scratch,
            MODE_INDEX[law.law.mode], self.seq, t_sim, now, tick, self._wrench, k_imp,
            law.config.kp_force * k_src, compute_s * 1e6, q, dq, self._taum, True,
        )  # fmt: skip
        if code == NEEDS_FALLBACK:
            return False
        g.count(code, applied)
        self.joint_limits.count(bits)
        self.compute_s.append(compute_s)
        buf = self._buf
        self.last_payload = buf[:n_c].tobytes()
        self.last_tick = tick
        self.pub_command.put(self.last_payload)
        self._queue_telemetry(buf[n_c : n_c + n_t].tobytes(), tick, t_sim)
        self.seq += 1
        return True

    def _queue_telemetry(self, payload: bytes, tick: int, t_sim: float) -> None:
        """Add one tick's telemetry to the batch; publish the batch with the block's last tick
        (a multiple of ``telemetry_every_ticks``). A tick of another block (the bridge skipped
        ticks, or started again) first publishes what is pending."""
        every = self.config.telemetry_every_ticks
        block = -(-tick // every)
        rows = self._rows
        if rows and block != self._rows_block:
            self.flush_telemetry()
        rows.append(payload)
        self._rows_block, self._rows_t_sim = block, t_sim
        if tick % every == 0:
            self.flush_telemetry()

    def flush_telemetry(self) -> None:
        """Publish the pending telemetry as one ``telemetry_batch`` (nothing if none)."""
        if not self._rows:
            return
        self.pub_telemetry.put(
            encode_batch(self._rows, self.batch_seq, self._rows_t_sim, time.time())
        )
        self.batch_seq += 1
        self._rows.clear()

    def handle(self, payload: bytes) -> bool:
        """Answer one state payload with a command (and telemetry); False if the payload was
        rejected (malformed, or from the future), True if it was a state of this timeline."""
        si, sv = self._si, self._sv
        t = self._tables
        if type(payload) is bytes and not decode_state_k(
            payload, si, sv, self._scratch, t.rows, t.bounds, t.keys
        ):
            self._state_stats.ok += 1  # the plain case, decoded by the compiled codec
        elif not self._decode_state(payload):
            return False
        tick, t_sim = int(si[SI_TICK]), float(sv[self._layout.T_SIM])
        if tick == self.last_tick:
            self.pub_command.put(self.last_payload)
            return True
        if self.last_tick >= 0 and tick > self.last_tick + self.config.max_state_jump_ticks:
            self._reject(
                "state",
                Reason.FUTURE,
                f"state.tick {tick} is more than {self.config.max_state_jump_ticks} "
                f"ticks past the newest state answered ({self.last_tick})",
            )
            return False
        if tick < self.last_tick:  # the bridge started again: a new timeline
            self.mode_tick = -1
            self.pending_modes.clear()
        self.last_t_sim = t_sim
        self._poll_task()
        law = self.law
        if law is None:
            return True  # no task yet: the bridge waits (lockstep) or holds (realtime)
        self._poll_modes(tick, t_sim)
        t0 = time.perf_counter()
        if isinstance(law, ForceImpedanceController) and self._answer(law, tick, t_sim, t0):
            return True
        sv = self._sv
        q, dq = self._q, self._dq
        out = law if isinstance(law, ForceImpedanceController) else None
        if out is not None:  # the guard needs the fallback torque: no command was sent yet
            k_imp, k_src = self._scales
            tau = law.row[0 : self.dof].copy()
        else:
            tau = law.torque(q.copy(), dq.copy())
        nle = self.model.nonlinear_effects(q, dq)
        replaced = self.guard.nonfinite
        applied = self.safety.apply(q, dq, nle, tau, lambda: self.model.gravity(q.copy()))
        finite = self.guard.nonfinite == replaced  # the guard replaced no non-finite torque
        bits = self.safety.bits
        compute_s = time.perf_counter() - t0
        self.compute_s.append(compute_s)
        now = time.time()
        # Command and telemetry from the controller's own numbers, encoded by the compiled
        # codec (the bytes of Message.encode_trusted; the torque is the guard's, finite).
        buf, scratch = self._buf, self._scratch
        sent = applied - self.model.gravity(q) if self._bridge_gravity else applied
        n = encode_command_k(
            buf, COMMAND_KEYS, COMMAND_OFFSETS, self.seq, t_sim, now, tick, sent, scratch
        )
        self.last_payload = buf[:n].tobytes()
        self.last_tick = tick
        self.pub_command.put(self.last_payload)
        if out is not None:
            n = encode_telemetry_k(
                buf, TELEMETRY_KEYS, TELEMETRY_OFFSETS, MODE_BYTES, MODE_OFFSETS,
                MODE_INDEX[law.law.mode], self.seq, t_sim, now, tick, law.row, self._wrench,
                tau if finite else applied, applied, k_imp, law.config.kp_force * k_src,
                compute_s * 1e6, q, dq, self._taum, bits, scratch,
            )  # fmt: skip
            self._queue_telemetry(buf[:n].tobytes(), tick, t_sim)
        self.seq += 1
        return True

    def summary(self) -> dict:
        """Figures printed when the service stops."""
        return {
            "controller": self.kind,
            "commands": self.seq,
            "telemetry_batches": self.batch_seq,
            "compute": self.compute_s.percentiles_us(),
            "inputs": {k: v.as_dict() for k, v in self.stats.items()},
            "nonfinite": self.guard.nonfinite,
            "clamped": self.guard.clamped,
            "limits": dict(self.joint_limits.counts),
        }


def main(args: argparse.Namespace) -> int:
    """Serve commands until SIGINT / SIGTERM."""
    try:  # a bad config is named before anything connects
        law_config, config = load_config(args.config)
        config = with_options(
            config, "controller.timing", telemetry_every_ticks=args.telemetry_every
        )
        description = configured_robot(args.config, args.description)
    except ComplyError as exc:
        setup_logging("controller").error("%s", exc)
        return 2
    started = start_service("controller", args)
    if started is None:
        return 2
    log, stop, session, keys = started.log, started.stop, started.session, started.keys
    try:
        service = ControllerService(
            args.controller, session, keys, log, config, law_config, description
        )
        log.info("robot: %s (%s)", description.name, description.source)
        changed = non_default(law_config)
        log.info(
            "control law: %s",
            ", ".join(f"{k} = {v}" for k, v in changed.items()) if changed else "defaults",
        )
    except ComplyError as exc:
        log.error("%s", exc)
        return 2
    # The compiled tick is loaded from numba's cache (or compiled, the first time after a change
    # of the controller's modules) before the first state, not during it.
    log.info("controller kernels ready in %.2f s", warm_up())
    # Ask for the task before saying we are alive, so the bridge rarely waits or holds for it.
    deadline = time.monotonic() + 2.0
    while not service.fetch_task(timeout_s=0.2) and time.monotonic() < deadline and not stop:
        time.sleep(0.05)
    if service.task is None:
        log.warning(
            "no task on %s yet (is the supervisor running?); answering no state until one comes",
            keys.task,
        )
    token = declare_alive(session, keys, "controller")
    log.info("controller %r serving %s", args.controller, keys.command)
    waited = 0.0
    cfg = service.config
    try:
        while not stop:
            if service._rows:  # a batch is pending: out when the states pause
                payload = service.states.recv(timeout_s=cfg.telemetry_flush_s)
                if payload is None:
                    service.flush_telemetry()
                    continue
            else:
                payload = service.states.recv(timeout_s=cfg.state_timeout_s)
            if payload is None:
                waited += cfg.state_timeout_s
                if abs(waited - 10.0) < 1e-6:
                    log.warning("no state for 10 s")
                continue
            waited = 0.0
            # Answer the newest state only: after a stall, older ones are worth nothing; but a
            # rejected payload (malformed, from the future) must not hide the state before it.
            for p in reversed([payload, *service.states.drain()]):
                if service.handle(p):
                    break
    finally:
        service.flush_telemetry()
        print("CONTROLLER " + json.dumps(service.summary()), flush=True)
        token.undeclare()
        session.close()
    return 0


class NullSession:
    """A Zenoh session that connects to nothing, for running :class:`ControllerService` in
    one process (the warm-up, benchmarks, tests): its subscribers deliver nothing (the caller
    hands each state to ``handle``), its publishers keep the last payload put
    (``publishers[key].last``), and a query gets no reply."""

    class Subscriber:
        """A subscriber that never receives."""

        handler = None

        def try_recv(self):
            return None

        def undeclare(self) -> None:
            pass

    class Publisher:
        """A publisher that keeps the last payload."""

        last: bytes = b""

        def put(self, payload: bytes) -> None:
            self.last = payload

        def undeclare(self) -> None:
            pass

    def __init__(self) -> None:
        self.publishers: dict[str, NullSession.Publisher] = {}

    def declare_subscriber(self, key, *args, **kwargs) -> Subscriber:
        return self.Subscriber()

    def declare_publisher(self, key, *args, **kwargs) -> Publisher:
        return self.publishers.setdefault(key, self.Publisher())

    def get(self, *args, **kwargs) -> list:
        return []


def warm_up() -> float:
    """Compile (or load from the cache) every kernel of the controller service's tick — the
    State decode, the law's tick, the guard and the Command / Telemetry encoding — by running
    them once on a flat task; returns the seconds it took. ``make setup`` runs it (``python -m
    services.controller.service``), so the first controller process of a fresh checkout does not
    compile."""

    t0 = time.perf_counter()
    service = ControllerService("adaptive", NullSession(), Keys(), logging.getLogger("warm_up"))
    task = Task(
        seq=0, t_sim=0.0, t_wall=0.0, episode="warm-up", pattern="circle", size_m=0.1,
        period_s=4.0, force_n=10.0, force_amplitude_n=0.0, settle_s=1.0,
        anchor_world=np.array([0.5, 0.0, 0.3]), quat_world_task=np.array([1.0, 0.0, 0.0, 0.0]),
    )  # fmt: skip
    service.take_task(task.encode())
    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])  # a posture off the singularities
    for k in range(2):
        state = State(
            seq=k, t_sim=0.001 * k, t_wall=0.0, tick=k, q=q, dq=np.zeros(7),
            tau_measured=np.zeros(7), p_world_tool=np.zeros(3),
            quat_world_tool=np.array([1.0, 0.0, 0.0, 0.0]), v_world_tool=np.zeros(6),
            wrench_tool=np.zeros(6), contact=False, held=False,
        )  # fmt: skip
        service.handle(state.encode())
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"controller kernels ready in {warm_up():.1f} s")
