"""The supervisor service: task, anomaly detection, the mode machine, fail-safe.

- Publishes the scenario's ``Task`` at start and then periodically, and answers queries on
  the task key with it (a controller that starts late asks instead of waiting).
- Judges every ``Score`` of the predictor: the abnormal score (``abnormal.py``) drives the mode
  machine (``modes.py``). A transition is published as a ``Mode`` that takes effect at the tick
  after the score's, with its cause; every decision is published as a ``Status`` (in lockstep
  the robot bridge waits for it, so the effect lands on the next tick).
- Start-up: a supervisor that starts while an episode is already running (a restart: the
  robot bridge's states flow before its liveliness token exists) starts ``adaptive`` and goes
  normal only through recovery, after judged scores (:func:`running_episode`).
- Fail-safe: once a predictor has been seen, if its liveliness token vanishes or scores stop for
  ``score_deadline_s``, the robot is held compliant (``adaptive``) and the status says why.
  Without any predictor the supervisor keeps ``normal`` and says it is not detecting.
The supervisor is the only writer of ``mode``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import zenoh

from common.config import load_table, with_options
from common.errors import ComplyError, ConfigError
from common.forcemodel.sumrule import relative_score
from common.messages import TICK_S, DecodeStats, Mode, Reason, Score, State, Status
from common.process import RejectLog, add_common_arguments, setup_logging, start_service
from common.transport import Inbox, alive_services, declare_alive
from services.supervisor.abnormal import (
    PERIOD_SCORES,
    period_warning,
    score_period,
)
from services.supervisor.config import SupervisorConfig
from services.supervisor.modes import ModeMachine, Transition
from services.supervisor.task import task_message

STOP_CHECK_S = 0.2
"""Longest the loop blocks waiting for a score before it looks at the stop flag again [s]."""

JOIN_PROBE_S = 0.5
"""How long a starting supervisor listens for the robot bridge's states before it declares its
liveliness token [s] (:func:`running_episode`). A bridge that runs publishes one every tick in
realtime, every tick or at least every 0.2 s (its re-sends) in lockstep; a bridge that waits
for the supervisor's token before tick 0 publishes none."""

JOIN_ROUND_TRIP_S = 2.0
"""Longest wait for the round trip through the router that starts the probe [s]."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply supervisor``."""
    parser.add_argument("--scenario", required=True, help="scenario TOML file")
    parser.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="abnormal-score threshold (default [supervisor.detector] threshold, -0.0033)",
    )
    parser.add_argument(
        "--reference-offset",
        type=float,
        default=None,
        help="tolerance the deficit is measured from (default [supervisor.detector] "
        "reference_offset, -0.5)",
    )
    parser.add_argument(
        "--score-every-ticks",
        type=int,
        default=None,
        help="scoring period the threshold was calibrated for, in control ticks (default "
        "[supervisor.detector] score_every_ticks, 11)",
    )
    add_common_arguments(parser)


class Supervisor:
    """Decisions on scores; publishing is done by the caller-supplied publishers."""

    def __init__(
        self,
        config: SupervisorConfig,
        session: zenoh.Session,
        keys,
        log,
        lockstep: bool = False,
        min_target_force_n: float | None = None,
        episode_ticks: int | None = None,
        period_s: float | None = None,
    ) -> None:
        """episode_ticks: the episode's last tick; a score of a later tick is refused as from
        the future (None: no bound). period_s: the task's pattern period, which turns a
        score's phase into the time the wiping has run (None: not known, the phase is not
        used)."""
        self.config = config
        self.episode_ticks = episode_ticks
        self.score_tick = -1  # tick of the newest score judged: scores come in tick order
        self.reject_log = RejectLog(log)
        self.deadline_s = config.lockstep_score_deadline_s if lockstep else config.score_deadline_s
        self.log = log
        self.keys = keys
        self.machine = ModeMachine(config.modes, config.detector, min_target_force_n)
        self.period_s = period_s
        self.pub_mode = session.declare_publisher(keys.mode)
        self.pub_status = session.declare_publisher(keys.status, express=True)
        self.scores = Inbox(session, keys.score, capacity=1024)
        self.stats = DecodeStats()
        self.seq_mode = self.seq_status = 0
        self.effective_tick = 0
        self.last_tick = 0
        self.last_t_sim = 0.0
        self.last_score = 0.0  # relative score and its reference of the last decision, for Status
        self.last_reference = 0.0
        self.cause = "start"
        self.failsafe = False
        self.predictor_seen = False
        self.predictor_alive = False
        self.last_score_wall: float | None = None
        self.no_reference_logged = False
        self.score_ticks: list[int] = []  # the first PERIOD_SCORES scores' ticks
        self.transitions: list[Transition] = []
        self._liveliness = session.liveliness().declare_subscriber(
            keys.alive("predictor"), self._on_liveliness, history=True
        )

    def join_running_episode(self, tick: int, t_sim: float) -> None:
        """Start adaptive: the episode was already running at state ``tick`` (sim time
        ``t_sim`` [s]) when this supervisor started. The first mode, effective at the next
        tick, says so; normal comes only through recovery, after judged scores."""
        self.machine.begin("adaptive", t_sim)
        self.last_tick, self.last_t_sim = tick, t_sim
        self.effective_tick = tick + 1
        self.cause = (
            f"supervisor started during a running episode (tick {tick}): compliant until "
            "judged scores say normal"
        )
        self.log.warning("%s", self.cause)

    def _on_liveliness(self, sample) -> None:
        # Runs on Zenoh's thread: only flags, and wakes the loop, which acts on them.
        alive = sample.kind == zenoh.SampleKind.PUT
        self.predictor_alive = alive
        if alive:
            self.predictor_seen = True
        self.scores.wake()

    def publish_mode(self) -> None:
        """The mode in force (on change, and periodically)."""
        msg = Mode(
            seq=self.seq_mode,
            t_sim=self.last_t_sim,
            t_wall=time.time(),
            mode=self.machine.mode,
            effective_tick=self.effective_tick,
            cause=self.cause[:200],
        )
        self.seq_mode += 1
        self.pub_mode.put(msg.encode())

    def _publish_status(self, detecting: bool, decided: Transition | None = None) -> None:
        """The decision on the last score (or the fail-safe), with the last score's values;
        at a transition its abnormal score is the one the transition was decided on."""
        a = self.machine.abnormal
        value = a.value if decided is None else decided.abnormal_score
        msg = Status(
            seq=self.seq_status,
            t_sim=self.last_t_sim,
            t_wall=time.time(),
            tick=self.last_tick,
            mode=self.machine.mode,
            score=self.last_score,
            reference=self.last_reference,
            abnormal_score=min(value, 0.0),
            threshold=a.config.threshold,
            detecting=detecting,
            failsafe=self.failsafe,
            cause=self.cause[:200],
        )
        self.seq_status += 1
        self.pub_status.put(msg.encode())

    def _transition(self, tr: Transition, tick: int) -> None:
        self.transitions.append(tr)
        self.cause = tr.cause
        self.effective_tick = tick + 1
        self.log.info(
            "t=%.3f s tick %d: %s → %s (%s)", tr.t_s, tick, tr.from_mode, tr.to_mode, tr.cause
        )
        self.publish_mode()

    def _relative(self, score: Score) -> float | None:
        """The relative score of ``score`` (``sumrule.relative_score``), None without
        references."""
        det = self.config.detector
        if det.reference is not None:
            refs = [det.reference] * len(score.models)
        elif score.references.size == len(score.models) and len(score.models):
            refs = score.references.tolist()
        else:
            return None
        try:
            return relative_score(score.per_model.tolist(), refs, score.weights.tolist())
        except ConfigError as exc:  # e.g. every weight 0: judged as no reference
            self.log.warning("score of tick %d not judged: %s", score.tick, exc)
            return None

    def _check_period(self, tick: int) -> None:
        """Warn once if the first scores come at another period than θ was calibrated for."""
        if len(self.score_ticks) == PERIOD_SCORES:
            return
        self.score_ticks.append(tick)
        if len(self.score_ticks) == PERIOD_SCORES:
            warning = period_warning(score_period(self.score_ticks), self.config.detector)
            if warning:
                self.log.warning("%s", warning)

    def on_score(self, payload: bytes) -> None:
        """Judge one score payload."""
        score = self.stats.decode(Score, payload)
        if score is not None:
            if self.episode_ticks is not None and score.tick > self.episode_ticks:
                text = f"score.tick {score.tick} is past the episode's last tick"
                self.stats.reject(Reason.FUTURE, f"{text} ({self.episode_ticks})")
                score = None
            elif score.tick <= self.score_tick:
                text = f"score.tick {score.tick} is not after the newest score judged"
                self.stats.reject(Reason.STALE, f"{text} ({self.score_tick})")
                score = None
        if score is None:
            self.reject_log("score", self.stats)
            return
        self.score_tick = score.tick
        self.predictor_seen = True
        self.last_score_wall = time.monotonic()
        self.last_tick, self.last_t_sim = score.tick, score.t_sim
        self._check_period(score.tick)
        if self.failsafe and self.predictor_alive:  # scores from a predictor without its
            self.failsafe = False  # token (a link flapping) do not end the fail-safe
            self.cause = "scores are back"
            self.log.info("scores are back: judging again (from %s)", self.machine.mode)
        if self.failsafe:  # held compliant until the predictor is alive again
            self._publish_status(detecting=False)
            return
        relative = self._relative(score)
        if relative is None:
            if not self.no_reference_logged:
                self.log.error(
                    "models %s carry no calibrated reference and none is configured "
                    "(detector.reference): not detecting",
                    ", ".join(score.models),
                )
                self.no_reference_logged = True
            self._publish_status(detecting=False)
            return
        self.last_score = relative
        self.last_reference = self.config.detector.reference_offset
        # The tool frame's z points into the surface: the surface pushes the sponge along −z.
        pressing_n = -float(score.f_measured_tool[2])
        wiping_s = None
        if self.period_s is not None and score.phase >= 0.0:
            wiping_s = score.phase * self.period_s
        tr = self.machine.step(
            score.t_sim,
            relative,
            self.last_reference,
            score.stiffness_scale,
            pressing_n,
            score.controller_mode,
            wiping_s,
        )
        if tr is not None:
            self._transition(tr, score.tick)
        self._publish_status(detecting=True, decided=tr)

    def check_failsafe(self) -> None:
        """Go compliant when the predictor vanished or its scores stopped."""
        if self.failsafe or not self.predictor_seen:
            return
        why = None
        if not self.predictor_alive and self.last_score_wall is not None:
            why = "predictor's liveliness token vanished"
        elif (
            self.last_score_wall is not None
            and time.monotonic() - self.last_score_wall > self.deadline_s
        ):
            why = f"no score for {self.deadline_s:g} s"
        if why is None:
            return
        self.failsafe = True
        self.log.warning("fail-safe: %s; holding the robot compliant", why)
        tr = self.machine.force("adaptive", self.last_t_sim, f"fail-safe: {why}")
        if tr is not None:
            self._transition(tr, self.last_tick)
        else:
            self.cause = f"fail-safe: {why}"
        self._publish_status(detecting=False)

    def close(self) -> None:
        """Undeclare subscriptions."""
        self._liveliness.undeclare()
        self.scores.close()


def running_episode(
    session: zenoh.Session, keys, sup: Supervisor, probe_s: float = JOIN_PROBE_S, stop=None
) -> State | None:
    """The newest state of an episode that is already running, or None if none came in
    ``probe_s`` [s]. Call it before declaring the supervisor's liveliness token.

    The signal is the robot bridge's ``state``: a bridge started with the supervisor waits for
    the supervisor's token before its first tick, so no state can come before the token in
    the normal case; a running bridge publishes states every tick in realtime. A lockstep
    bridge waits at every decision tick for the ``Status`` of that tick while the last one
    said detecting, and after a crash of the supervisor it waits out its decision time-out
    (10 s) at each of them; so this publishes a ``Status`` that says the supervisor is not
    detecting (true: it has judged nothing yet), which lets the bridge step on (its states then
    show the episode), as before the first score of an episode. In the normal case the bridge
    was not waiting for decisions, and the status changes nothing.
    """
    states = Inbox(session, keys.state, capacity=8)
    stats = DecodeStats()
    try:
        # A round trip through the router first: once it answered, the router has the state
        # subscription above and this session knows the router's subscribers, so the window
        # does not run out while they are still on their way (a new session, a loaded machine).
        t0 = time.monotonic()
        alive_services(session, keys, timeout_s=JOIN_ROUND_TRIP_S)
        start = time.monotonic()
        released_s = None
        while not (stop is not None and stop):
            now = time.monotonic()
            if released_s is None and sup.pub_status.matching_status.matching:
                sup._publish_status(detecting=False)  # a put before the match could be dropped
                released_s = now - start
            payload = states.recv(min(0.01, max(start + probe_s - now, 0.0)))
            if payload is not None:
                newest = None
                for p in (payload, *states.drain()):
                    state = stats.decode(State, p)
                    if state is not None and (newest is None or state.tick > newest.tick):
                        newest = state
                if newest is not None:
                    return newest
            if time.monotonic() >= start + probe_s:
                break
        sup.log.info(
            "no state in %.2f s before the liveliness token (after a %.2f s round trip; "
            "not-detecting status %s): the episode starts with this supervisor",
            time.monotonic() - start,
            start - t0,
            "not sent: nobody subscribes" if released_s is None else f"sent at {released_s:.2f} s",
        )
        return None
    finally:
        states.close()


HELD_UP_S = 1.0
"""A turn of the loop later than this is logged: the fail-safe deadline cannot act meanwhile."""


def config_from_args(args: argparse.Namespace) -> SupervisorConfig:
    """Table ``[supervisor]`` of ``--config`` (or the defaults), then ``--threshold``,
    ``--reference-offset`` and ``--score-every-ticks`` over its ``[supervisor.detector]``;
    ConfigError naming the key if a value is not allowed."""
    config = load_table(SupervisorConfig, args.config, "supervisor")
    detector = with_options(
        config.detector,
        "supervisor.detector",
        threshold=args.threshold,
        reference_offset=getattr(args, "reference_offset", None),
        score_every_ticks=getattr(args, "score_every_ticks", None),
    )
    return config if detector is config.detector else replace(config, detector=detector)


def main(args: argparse.Namespace) -> int:
    """Publish the task, judge scores and publish modes until SIGINT / SIGTERM."""
    try:  # a bad config is named before anything connects
        config = config_from_args(args)
    except ComplyError as exc:
        setup_logging("supervisor").error("%s", exc)
        return 2
    started = start_service("supervisor", args)
    if started is None:
        return 2
    log, stop, session, keys, scenario = started
    task = scenario.task
    sup = Supervisor(
        config,
        session,
        keys,
        log,
        lockstep=scenario.mode == "lockstep",
        min_target_force_n=task.force_n - task.force_amplitude_n,
        episode_ticks=round(scenario.duration_s / TICK_S),
        period_s=task.period_s,
    )
    pub_task = session.declare_publisher(keys.task)
    task_payload = task_message(scenario, 0).encode()

    def answer_task(query) -> None:
        query.reply(keys.task, task_payload)

    queryable = session.declare_queryable(keys.task, answer_task)
    joined = running_episode(session, keys, sup, stop=stop)
    if joined is not None:
        sup.join_running_episode(joined.tick, joined.t_sim)
    token = declare_alive(session, keys, "supervisor")
    log.info(
        "supervising %r: threshold %g, reference offset %g, horizon %g s",
        scenario.name,
        config.detector.threshold,
        config.detector.reference_offset,
        config.detector.horizon_s,
    )
    seq_task = 0
    next_task = next_mode = last_turn = time.monotonic()
    first = None  # the score the wait below returned
    try:
        while not stop:
            turn = time.monotonic()
            # A put that blocked, a starved process (the wait below lasts ≤ STOP_CHECK_S):
            if turn - last_turn > HELD_UP_S + STOP_CHECK_S:
                log.warning("loop held up for %.2f s", turn - last_turn)
            last_turn = turn
            for p in sup.scores.drain() if first is None else [first, *sup.scores.drain()]:
                sup.on_score(p)
            sup.check_failsafe()
            now = time.monotonic()
            if now >= next_task:
                pub_task.put(task_message(scenario, seq_task).encode())
                seq_task += 1
                next_task = now + config.task_period_s
            if now >= next_mode:
                sup.publish_mode()
                next_mode = now + config.mode_period_s
            # Block until a score comes, the predictor's token changes (its callback wakes the
            # wait), the next periodic message or the scores' deadline is due: no polling.
            due = min(next_task, next_mode)
            if sup.last_score_wall is not None and not sup.failsafe:
                due = min(due, sup.last_score_wall + sup.deadline_s)
            alive = sup.predictor_alive
            first = sup.scores.recv(
                min(max(due - time.monotonic(), 0.0), STOP_CHECK_S),
                until=lambda alive=alive: sup.predictor_alive != alive,
            )
    finally:
        log.info(
            "transitions: %d; scores rejected: %d; scores of a controller in another mode: %d",
            len(sup.transitions),
            sup.stats.total_rejected,
            sup.machine.stale_scores,
        )
        sup.close()
        queryable.undeclare()
        token.undeclare()
        session.close()
    return 0
