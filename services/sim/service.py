"""The sim service: the simulated robot on the bridge protocol (``state`` out, ``command`` in).

lockstep: tick k+1 is simulated only after the command for tick k arrived, so a run is
    reproducible from (scenario, seed) and runs as fast as the pipeline allows.
realtime: wall-clock paced at 1 kHz, whatever the other processes do: the loop never waits for a
    command. The newest command is applied; a command older than the watchdog makes the bridge
    hold (damped gravity compensation) instead of letting the arm fall. Each tick counts the age
    of the newest command (:class:`CommandAges`); each new command, how long after its state's
    publication it was sent and taken.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import deque
from typing import NamedTuple

import numpy as np

from common.bridge_log import DEFAULT_EVERY_TICKS, BridgeLog
from common.config import load_table, with_options
from common.errors import ComplyError, ConfigError
from common.messages import (
    BATCH_MAX_ROWS,
    Command,
    DecodeStats,
    EpisodeEvent,
    Reason,
    State,
    Status,
    starts_canonical,
)
from common.process import (
    RejectLog,
    StopFlag,
    add_common_arguments,
    setup_logging,
    start_service,
)
from common.samples import Durations
from common.transport import Inbox, declare_alive, wait_for_services, wait_for_subscriber
from services.sim.bridge import RobotState, SimRobot, state_size
from services.sim.config import SimServiceConfig
from services.sim.wire import StateEncoder, Taken, decode_command

STOP_CHECK_S = 0.2
"""Longest a lockstep wait blocks before it looks at the stop flag again [s]."""

FRESH_TICKS = 1
"""A tick's command is fresh if it was computed for the state of this tick or of the one before:
the realtime bridge publishes state k and takes the commands that came ``command_window_s``
later, so the answer to state k is applied at tick k (age 0) when it came within that window,
else at tick k + 1 (age 1)."""

AGE_BUCKETS = ((0, 0), (1, 1), (2, 2), (3, 5), (6, 10), (11, 20))
"""The histogram of command ages [ticks] in the ``EPISODE`` line: these inclusive ranges, then
``>20`` and ``none`` (no command received yet)."""

_AGE_EXACT = 1000
"""Ages up to this many ticks are counted one by one (older ones together, with the maximum)."""

_PUBLISHED_RING = 64
"""Publication times kept of the newest states (a power of two above the watchdog's 20 ticks)."""


class CommandAges:
    """Per tick, the age of the newest command the bridge had [ticks]: one counter increment per
    tick in a preallocated list, folded into :data:`AGE_BUCKETS` and percentiles at the end.

    ``count(age)`` with ``age`` ≥ 0, or ``count_none()`` before any command came. The counts
    sum to the ticks counted.
    """

    def __init__(self) -> None:
        self.counts = [0] * (_AGE_EXACT + 2)  # index _AGE_EXACT + 1: older than _AGE_EXACT
        self.none = 0
        self.max = -1

    def count(self, age: int) -> None:
        """One tick whose newest command is ``age`` ticks old."""
        if age > self.max:
            self.max = age
        self.counts[age if age <= _AGE_EXACT else _AGE_EXACT + 1] += 1

    def count_none(self) -> None:
        """One tick before any command came."""
        self.none += 1

    @property
    def ticks(self) -> int:
        """Ticks counted."""
        return sum(self.counts) + self.none

    def _percentile(self, q: float) -> int | None:
        """Nearest-rank percentile of the counted ages (ticks without a command left out)."""
        n = sum(self.counts)
        if n == 0:
            return None
        rank = max(1, math.ceil(q / 100.0 * n))
        seen = 0
        for age, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return age if age <= _AGE_EXACT else self.max
        return self.max

    def summary(self) -> dict:
        """``ticks``; ``by_age``: the histogram (:data:`AGE_BUCKETS`, ``>20``, ``none``), which
        sums to ``ticks``; ``p50_ticks`` / ``p99_ticks`` / ``max_ticks``: of the ticks that had
        a command (None when none had); ``fresh_max_age``: :data:`FRESH_TICKS`;
        ``no_fresh_share``: the share of ticks whose newest command was older than that, or
        that had none; ``no_fresh_share_after_first``: the same of the ticks after the first
        command came (the start-up, before the controller's first answer, left out)."""
        counts = self.counts
        by_age = {
            (f"{lo}" if lo == hi else f"{lo}-{hi}"): sum(counts[lo : hi + 1])
            for lo, hi in AGE_BUCKETS
        }
        top = AGE_BUCKETS[-1][1]
        by_age[f">{top}"] = sum(counts[top + 1 :])
        by_age["none"] = self.none
        ticks = self.ticks
        fresh = sum(counts[: FRESH_TICKS + 1])
        after = ticks - self.none  # ticks from the first command on
        return {
            "ticks": ticks,
            "by_age": by_age,
            "p50_ticks": self._percentile(50),
            "p99_ticks": self._percentile(99),
            "max_ticks": self.max if self.max >= 0 else None,
            "fresh_max_age": FRESH_TICKS,
            "no_fresh_share": round((ticks - fresh) / ticks, 6) if ticks else None,
            "no_fresh_share_after_first": round((after - fresh) / after, 6) if after else None,
        }


class Published(NamedTuple):
    """A state the bridge published: its tick, its ``t_wall`` and its payload."""

    tick: int
    t_wall: float
    payload: bytes


def state_message(s: RobotState, seq: int) -> State:
    """The wire message of a robot state (the service itself encodes with
    :class:`~services.sim.wire.StateEncoder`, to the same bytes)."""
    return State(
        seq=seq,
        t_sim=s.t_sim,
        t_wall=time.time(),
        tick=s.tick,
        q=s.q,
        dq=s.dq,
        tau_measured=s.tau_measured,
        p_world_tool=s.p_world_tool,
        quat_world_tool=s.quat_world_tool,
        v_world_tool=s.v_world_tool,
        wrench_tool=s.wrench_tool,
        contact=s.contact,
        held=s.held,
    )


class SimService:
    """Runs one scenario episode on Zenoh."""

    def __init__(self, scenario, session, keys, config: SimServiceConfig, log) -> None:
        self.scenario = scenario
        self.config = config
        self.log = log
        self.keys = keys
        self.session = session
        self.robot = SimRobot(scenario)
        self.pub_state = session.declare_publisher(keys.state, express=True)
        self.pub_episode = session.declare_publisher(keys.episode)
        self.commands = Inbox(session, keys.command, capacity=256)
        self.log_batches = BridgeLog(
            session.declare_publisher(keys.state_log),
            session.declare_publisher(keys.command_log),
            config.log_every_ticks,
        )
        self.stats = DecodeStats()
        self.reject_log = RejectLog(log)
        self.late_commands = 0  # well-formed commands older than the watchdog (or re-sent)
        # Only a bridge that waits for decisions listens to the supervisor's status.
        self.statuses = (
            Inbox(session, keys.status, capacity=256) if config.decision_every_ticks else None
        )
        self.status_stats = DecodeStats()
        self.decisions_live = False  # the supervisor is detecting: wait for its decisions
        self.decision_tick = -1  # newest decided tick seen
        self.decision_waits = 0
        self.decision_timeouts = 0
        # Lockstep: how long each tick waited for its command, and each barrier for its decision.
        self.command_wait_s = Durations(over_s=0.002)
        self.decision_wait_s = Durations(over_s=0.005)
        self.seq = 0
        self.published_tick = self.robot.tick  # the newest state published (or about to be)
        self.episode_seq = 0
        self.held_ticks = 0
        self.periods_s = Durations()  # realtime loop periods
        self.ages = CommandAges()  # per tick: the newest command's age [ticks]
        # Realtime, per new command: from its state's publication to the command's t_wall (the
        # controller's clock: when it sent it) and to the tick the bridge took it (its own).
        self.sent_after_s = Durations(over_s=0.001)
        self.taken_after_s = Durations(over_s=0.002)
        self.sent_unknown = 0  # commands whose t_wall is not within [0, 1 s] after their state's
        self._published_tick = [-1] * _PUBLISHED_RING
        self._published_wall = [0.0] * _PUBLISHED_RING
        self._published_clock = [0.0] * _PUBLISHED_RING
        self.first_command_wait_s: float | None = None  # realtime: the wait before tick 0
        self.normal_force_n: deque[float] = deque(maxlen=1000)  # the last second's
        dof = self.robot.dof
        self._values = np.empty(state_size(dof))  # the robot's report of the tick
        self._fz = self.robot.slices[6].start + 2  # wrench_tool's fz in the report's values
        self._encode_state = StateEncoder(dof).encode

    def _publish_episode(self, event: str, detail: str = "", index: int = -1) -> None:
        msg = EpisodeEvent(
            seq=self.episode_seq,
            t_sim=self.robot.t_sim,
            t_wall=time.time(),
            event=event,
            tick=self.robot.tick,
            scenario=self.scenario.name,
            detail=detail,
            index=index,
        )
        self.episode_seq += 1
        self.pub_episode.put(msg.encode())

    def publish_state(self) -> Published:
        """Publish the state of the robot's current tick (and log it for the bridge's log)."""
        robot, values = self.robot, self._values
        contact, held = robot.read_state(values)
        tick = robot.tick
        self.published_tick = tick
        t_wall = time.time()
        payload = self._encode_state(values, self.seq, robot.t_sim, t_wall, tick, contact, held)
        self.seq += 1
        self.pub_state.put(payload)
        self.log_batches.state(payload, robot.t_sim)
        self.normal_force_n.append(-values[self._fz])
        return Published(tick, t_wall, payload)

    def _remember_published(self, msg: Published, clock: float) -> None:
        """Realtime: when the state of ``msg.tick`` was published (its ``t_wall``, and ``clock``
        on ``time.perf_counter``), for the latency of the command that answers it."""
        i = msg.tick & (_PUBLISHED_RING - 1)
        self._published_tick[i] = msg.tick
        self._published_wall[i] = msg.t_wall
        self._published_clock[i] = clock

    def _time_command(self, cmd: Command | Taken, clock: float) -> None:
        """Realtime: the latencies of a new command taken at ``clock`` (``time.perf_counter``)."""
        i = cmd.tick & (_PUBLISHED_RING - 1)
        if self._published_tick[i] != cmd.tick:
            return  # older than the ring (and so than the watchdog: it was counted late)
        self.taken_after_s.append(clock - self._published_clock[i])
        sent = cmd.t_wall - self._published_wall[i]
        if 0.0 <= sent <= 1.0:
            self.sent_after_s.append(sent)
        else:  # another host's clock, or a wrong t_wall: no latency to tell
            self.sent_unknown += 1

    def _command(self, payload: bytes, published_tick: int) -> Command | Taken | None:
        """The command of ``payload`` if it is for a tick this bridge has published
        (``published_tick`` is the newest) and at most ``watchdog_ticks`` old; otherwise None,
        counted (a future tick as rejected, an older one as late). The plain form is read
        without a message object (:func:`~services.sim.wire.decode_command`); anything else
        goes through ``Command.decode``, which counts its rejections."""
        cmd = decode_command(payload, self.robot.dof)
        row = payload  # the log's row: the plain form starts with v and type
        if cmd is not None:
            self.stats.ok += 1
        else:
            cmd = self.stats.decode(Command, payload)
            if cmd is None:
                self.reject_log("command", self.stats)
                return None
            if len(cmd.tau) != self.robot.dof:
                self.stats.reject(
                    Reason.LENGTH,
                    f"command.tau: {len(cmd.tau)} values, the arm has {self.robot.dof} joints",
                )
                self.reject_log("command", self.stats)
                return None
            if not starts_canonical(payload, "command"):  # valid in another key order
                row = cmd.encode()
        age = published_tick - cmd.tick
        if age < 0:
            self.stats.reject(
                Reason.FUTURE,
                f"command.tick {cmd.tick} is ahead of the newest published state "
                f"(tick {published_tick})",
            )
            self.reject_log("command", self.stats)
            return None
        if age > self.config.watchdog_ticks:
            self.late_commands += 1
            return None
        self.log_batches.command(row)
        return cmd

    def advance(self, tau: np.ndarray | None) -> None:
        """Step the robot one tick with ``tau`` (None: hold), publishing the disturbances' events
        it crossed."""
        for event, index in self.robot.step(tau):
            kind = self.scenario.disturbances[index].kind
            self.log.info("t=%.3f s %s %d (%s)", self.robot.t_sim, event, index, kind)
            self._publish_episode(event, kind, index)
        self.held_ticks += int(self.robot.held)
        self.log_batches.flush_due()

    def start(self, stop: StopFlag) -> bool:
        """Wait for the awaited services and for a subscriber of ``state``."""
        cfg = self.config
        if cfg.await_services:
            self.log.info("waiting for %s", ", ".join(cfg.await_services))
            wait_for_services(
                self.session,
                self.keys,
                cfg.await_services,
                cfg.start_timeout_s,
                stop=lambda: bool(stop),
            )
        if not wait_for_subscriber(self.pub_state, cfg.start_timeout_s, stop=lambda: bool(stop)):
            if not stop:
                self.log.error("nobody subscribes to %s", self.keys.state)
            return False
        self._publish_episode("start")
        return not stop

    def take_statuses(self, first: bytes | None = None) -> None:
        """Take the waiting statuses (``first``, one already taken from the inbox, before
        them)."""
        waiting = self.statuses.drain()
        for payload in waiting if first is None else [first, *waiting]:
            st = self.status_stats.decode(Status, payload)
            if st is None:
                self.reject_log("status", self.status_stats)
                continue
            if st.tick > self.published_tick:  # a decision on a state not published yet
                self.status_stats.reject(
                    Reason.FUTURE,
                    f"status.tick {st.tick} is ahead of the newest published state "
                    f"(tick {self.published_tick})",
                )
                self.reject_log("status", self.status_stats)
                continue
            live = st.detecting and not st.failsafe
            if live != self.decisions_live:
                self.log.info(
                    "t=%.3f s %s for supervisor decisions (status of tick %d)",
                    self.robot.t_sim,
                    "waiting" if live else "no longer waiting",
                    st.tick,
                )
            self.decisions_live = live
            self.decision_tick = max(self.decision_tick, st.tick)

    def _await_decision(self, tick: int, stop: StopFlag) -> None:
        """Lockstep barrier: the supervisor's status of ``tick`` (or a time-out)."""
        self.take_statuses()
        if not self.decisions_live or self.decision_tick >= tick:
            return
        self.decision_waits += 1
        t0 = time.monotonic()
        deadline = t0 + self.config.decision_timeout_s
        try:
            self._wait_decision(tick, deadline, stop)
        finally:
            self.decision_wait_s.append(time.monotonic() - t0)

    def _wait_decision(self, tick: int, deadline: float, stop: StopFlag) -> None:
        while self.decisions_live and self.decision_tick < tick and not stop:
            left = deadline - time.monotonic()
            if left <= 0.0:
                self.decision_timeouts += 1
                self.log.warning(
                    "no supervisor decision for tick %d after %.1f s: going on",
                    tick,
                    self.config.decision_timeout_s,
                )
                return
            # Blocks until a status comes (no polling); wakes at least every STOP_CHECK_S.
            payload = self.statuses.recv(min(left, STOP_CHECK_S))
            if payload is not None:
                self.take_statuses(payload)

    def run_lockstep(self, n_ticks: int, stop: StopFlag) -> bool:
        """Lockstep episode; False if the controller stalled past ``max_stall_s``."""
        cfg = self.config
        delay = cfg.command_delay_ticks
        answered: deque[np.ndarray] = deque(maxlen=delay + 1)  # the newest commands' torques
        for _ in range(n_ticks):
            if stop:
                return False
            msg = self.publish_state()
            t_sent = time.monotonic()
            waited = 0.0
            while True:
                payload = self.commands.recv(cfg.resend_after_s)
                if payload is None:
                    waited += cfg.resend_after_s
                    if waited >= cfg.max_stall_s or stop:
                        self.log.error("no command for tick %d after %.0f s", msg.tick, waited)
                        return False
                    self.pub_state.put(msg.payload)  # lost or late: ask again
                    continue
                cmd = self._command(payload, msg.tick)
                if cmd is not None and cmd.tick == msg.tick:
                    break
                if cmd is not None:
                    self.late_commands += 1  # an answer to a state already answered
            self.command_wait_s.append(time.monotonic() - t_sent)
            # The step applies the command of this tick (with a command delay, of the tick that
            # many before), whatever the decision on it: it runs while the predictor and the
            # supervisor judge the tick, and the next state goes out once their decision has
            # (the controller gets the mode first).
            answered.append(cmd.tau)
            if len(answered) > delay:
                self.ages.count(delay)
                self.advance(answered[0])
            else:
                self.ages.count_none()  # no command of that age yet: hold
                self.advance(None)
            every = cfg.decision_every_ticks
            if every and msg.tick % every == 0:
                self._await_decision(msg.tick, stop)
        return True

    def _first_command(self, stop: StopFlag) -> Command | Taken | None:
        """Realtime, before the clock starts: the state of tick 0, published (again every
        ``resend_after_s``) until its command comes, for ``first_command_s`` at most; the
        command, or None (then the episode starts holding)."""
        cfg = self.config
        t0 = time.monotonic()
        deadline = t0 + cfg.first_command_s
        resend = t0 + cfg.resend_after_s
        msg = self.publish_state()
        try:
            while not stop and (now := time.monotonic()) < deadline:
                if now >= resend:  # lost, or the controller has no task yet: ask again
                    self.pub_state.put(msg.payload)
                    resend = now + cfg.resend_after_s
                payload = self.commands.recv(min(resend, deadline) - now)
                if payload is None:
                    continue
                cmd = self._command(payload, msg.tick)
                if cmd is not None and cmd.tick == msg.tick:
                    return cmd
            if not stop:
                self.log.warning(
                    "no command for tick 0 after %.0f s: starting the clock, holding",
                    cfg.first_command_s,
                )
            return None
        finally:
            self.first_command_wait_s = time.monotonic() - t0

    def run_realtime(self, n_ticks: int, stop: StopFlag) -> bool:
        """Wall-clock paced episode at 1 / dt. The loop never waits for a command: each tick it
        publishes the state at its deadline, sleeps ``command_window_s``, takes the commands
        that came and steps, then sleeps until the next deadline (a tick that ends past it
        starts the next at once, without the window: the clock is caught up, not slowed down).
        With the controller awaited, the clock starts once it has answered the state of tick 0
        (:meth:`_first_command`)."""
        dt = self.robot.dt_s
        window = self.config.command_window_s
        watchdog = self.config.watchdog_ticks
        ages = self.ages
        latest: Command | Taken | None = None
        if "controller" in self.config.await_services:
            latest = self._first_command(stop)
        t_next = time.perf_counter()
        t_prev = None
        for _ in range(n_ticks):
            if stop:
                return False
            t_next += dt
            now = time.perf_counter()
            if t_next > now:
                time.sleep(t_next - now)
            now = time.perf_counter()
            if t_prev is not None:
                self.periods_s.append(now - t_prev)
            t_prev = now
            msg = self.publish_state()
            self._remember_published(msg, now)
            if window:
                pause = t_next + window - time.perf_counter()
                if pause > 0:
                    time.sleep(pause)
            for payload in self.commands.drain():
                cmd = self._command(payload, msg.tick)
                if cmd is not None and (latest is None or cmd.tick > latest.tick):
                    latest = cmd
                    self._time_command(cmd, time.perf_counter())
            if latest is None:
                ages.count_none()
                self.advance(None)
                continue
            age = msg.tick - latest.tick  # ≥ 0: a command ahead of the state was rejected
            ages.count(age)
            self.advance(latest.tau if age <= watchdog else None)
        return True

    def summary(self, wall_s: float) -> dict:
        """Episode figures printed at the end (and read by tests)."""
        f = np.asarray(self.normal_force_n)
        out = {
            "scenario": self.scenario.name,
            "mode": self.scenario.mode,
            "ticks": self.robot.tick,
            "sim_s": round(self.robot.t_sim, 3),
            "wall_s": round(wall_s, 3),
            "realtime_factor": round(self.robot.t_sim / wall_s, 3) if wall_s > 0 else None,
            "held_ticks": self.held_ticks,
            "commands_rejected": self.stats.total_rejected,
            "commands_rejected_by": {str(k): n for k, n in sorted(self.stats.rejected.items())},
            "commands_late": self.late_commands,
            "statuses_rejected": self.status_stats.total_rejected,
            "decision_waits": self.decision_waits,
            "decision_timeouts": self.decision_timeouts,
            "log_batches": self.log_batches.batches,
            "normal_force_last_1s_n": round(float(f.mean()), 4) if f.size else None,
            "drags": self.robot.disturbances.drags(),
        }
        out["command_age"] = self.ages.summary()
        if len(self.command_wait_s):
            out["command_wait"] = self.command_wait_s.percentiles_us()
        if len(self.decision_wait_s):
            out["decision_wait"] = self.decision_wait_s.percentiles_us()
        if self.first_command_wait_s is not None:
            out["first_command_wait_s"] = round(self.first_command_wait_s, 3)
        if len(self.periods_s):
            out["period"] = self.periods_s.percentiles_us()
            out["period"]["over_2ms"] = self.periods_s.over
        if len(self.taken_after_s) or self.sent_unknown:
            out["command_sent_after"] = {
                **self.sent_after_s.percentiles_us(),
                "n": len(self.sent_after_s),
                "over_1ms": self.sent_after_s.over,
                "unknown": self.sent_unknown,
            }
            out["command_taken_after"] = {
                **self.taken_after_s.percentiles_us(),
                "n": len(self.taken_after_s),
                "over_2ms": self.taken_after_s.over,
            }
        return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply sim``."""
    parser.add_argument("--scenario", required=True, help="scenario TOML file")
    parser.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default=None,
        help="override the scenario's mode",
    )
    parser.add_argument(
        "--await",
        dest="await_services",
        default=None,
        help="comma-separated services to wait for before the first tick ('' = none; default "
        "[sim] await_services, controller)",
    )
    parser.add_argument(
        "--decision-every",
        type=int,
        default=None,
        help="lockstep: wait for the supervisor's decision every N ticks (the predictor's "
        "scoring period; default [sim] decision_every_ticks, 0 = never)",
    )
    parser.add_argument(
        "--log-every",
        type=int,
        default=None,
        help="publish the bridge's log (the states published and commands taken, for the "
        f"recorder and comply eval) every N states (1-{BATCH_MAX_ROWS}; default [sim] "
        f"log_every_ticks, {DEFAULT_EVERY_TICKS})",
    )
    parser.add_argument(
        "--command-window-us",
        type=float,
        default=None,
        help="realtime: after publishing a state, wait this long [µs] before taking the commands "
        "that came and stepping, so the answer to that state is applied at its tick (0-900; "
        f"default [sim] command_window_s, {SimServiceConfig.command_window_s * 1e6:g} µs)",
    )
    parser.add_argument(
        "--host-router",
        default=None,
        metavar="ENDPOINT",
        help="be the run's Zenoh router, listening on ENDPOINT (e.g. tcp/127.0.0.1:7447): the "
        "other services connect to the bridge, and the 1 kHz path crosses one socket each way; "
        "after the episode the bridge keeps the router up until it is stopped (SIGINT/SIGTERM)",
    )
    parser.add_argument(
        "--auth",
        default=None,
        metavar="DIR",
        help="with --host-router: admit only the credentials in DIR and let each role send "
        "only what it may, as comply router --auth does",
    )
    add_common_arguments(parser, realtime_path=True)


def config_from_args(args: argparse.Namespace) -> SimServiceConfig:
    """Table ``[sim]`` of ``--config`` (or the defaults), then the options given; ConfigError
    naming the key (or the option) of a value that is not allowed."""
    config = load_table(SimServiceConfig, args.config, "sim")
    awaited = args.await_services
    window_us = args.command_window_us
    return with_options(
        config,
        "sim",
        await_services=None if awaited is None else tuple(x for x in awaited.split(",") if x),
        decision_every_ticks=args.decision_every,
        log_every_ticks=args.log_every,
        command_window_s=None if window_us is None else window_us * 1e-6,
    )


def main(args: argparse.Namespace) -> int:
    """Run the bridge alone for one episode; exit 0 when it completed."""
    if args.auth and not args.host_router:
        setup_logging("sim").error("--auth is for --host-router (the router's credentials)")
        return 2
    try:  # a bad config is named before anything connects
        config = config_from_args(args)
    except ConfigError as exc:
        setup_logging("sim").error("%s", exc)
        return 2
    started = start_service("sim", args)
    if started is None:
        return 2
    log, stop, session, keys, scenario = started
    mode = args.mode or scenario.mode
    token = declare_alive(session, keys, "sim")
    try:
        service = SimService(scenario, session, keys, config, log)
        if not service.start(stop):
            return 1
        n_ticks = round(scenario.duration_s / service.robot.dt_s)
        log.info("episode %r: %d ticks, %s", scenario.name, n_ticks, mode)
        t0 = time.perf_counter()
        run = service.run_lockstep if mode == "lockstep" else service.run_realtime
        completed = run(n_ticks, stop)
        service.log_batches.flush()  # the episode's last states before its end
        service._publish_episode("end", "completed" if completed else "aborted")
        summary = service.summary(time.perf_counter() - t0) | {"completed": completed}
        print("EPISODE " + json.dumps(summary), flush=True)
        if args.host_router:
            log.info("episode over; the router stays up until this process is stopped")
            while not stop:
                time.sleep(0.05)
        return 0 if completed else 1
    except ComplyError as exc:
        log.error("%s", exc)
        return 1
    finally:
        token.undeclare()
        session.close()
