"""Telemetry in, scores out: the tick buffer, the scoring schedule and the set swap.

No Zenoh here: the service decodes telemetry and publishes what :meth:`ScoringStream.feed`
returns; tests feed it messages directly.

Schedule. Every ``score_every_ticks`` (E) ticks a score is due: a received telemetry tick is
*due* when a multiple of E lies between the previous received tick (exclusive) and it
(inclusive) — with every tick received, exactly the ticks with ``tick % E == 0``, so lockstep
runs score the same ticks every time. A realtime controller that falls behind answers the
newest state only and sends no telemetry for the ticks it dropped: the multiple of E may be
one of them, and the window is then scored at the first tick received after it (its newest
row real data, not a forward-filled copy); with every other tick dropped, scoring a due
multiple only lost half the scores. A gap that spans several multiples scores once, and the
others count as ``skipped_gap``. A due tick is scored once every model of the set has a full
window (L·S consecutive ticks since the buffer's last reset). When the loop falls behind (the
newest waiting telemetry is more than ``max_lag_ticks`` past a due tick) it scores only the
newest due tick of what is waiting and counts the older ones as ``skipped_behind``; due ticks
within the lag are all scored, in order.

Swap. Another thread (the models queryable) hands over a new immutable :class:`ModelSet` with
:meth:`offer`. The loop takes it at its next due tick, before scoring it, as soon as the buffer
holds the new set's full window (the old set serves until then, so no due tick goes unscored),
and that tick is the swap's ``effective_tick``. With no telemetry coming there is no tick
boundary: :meth:`on_idle` swaps at once and the effective tick is None.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from common.messages import MODES, Score, Telemetry, row_fields
from common.robot import RobotModel
from services.predictor.baseline import MomentumThreshold
from services.predictor.buffer import (
    F_COLS,
    F_MEASURED_COL,
    F_TARGET_COL,
    FRICTION_COL,
    MODE_COL,
    MOMENTUM_COLS,
    ROW_WIDTH,
    V_COLS,
    Push,
    TickBuffer,
)
from services.predictor.config import PredictorConfig
from services.predictor.momentum import MomentumFeed
from services.predictor.scorer import ModelSet

COMPUTE_SAMPLES = 100_000
"""Scoring times kept for the exit summary (the newest ones)."""


@dataclass
class SwapTicket:
    """One handed-over set; ``done`` is set when it took effect or was superseded / cancelled.

    model_set: the set to serve.
    applied: it took effect.
    effective_tick: the first tick scored with it; None if it took effect while idle.
    """

    model_set: ModelSet
    done: threading.Event = field(default_factory=threading.Event)
    applied: bool = False
    effective_tick: int | None = None

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` [s]; True if the set took effect."""
        self.done.wait(timeout_s)
        return self.applied


@dataclass
class StreamCounters:
    """What the stream did, for the exit summary."""

    published: int = 0  # scores returned for publishing
    skipped_behind: int = 0  # due ticks not scored because a newer one was waiting
    skipped_gap: int = 0  # due multiples not scored: a gap spanned more than one (scored once)
    nonfinite: int = 0  # scores not published: a non-finite number
    not_full: int = 0  # due ticks before the set had a full window
    no_models: int = 0  # due ticks while the set was empty
    swaps: int = 0


def row_of(msg: Telemetry) -> np.ndarray:
    """The buffer row of one telemetry message: v_tool (6), wrench_tool[:3] (3),
    f_measured_n, f_target_n."""
    row = np.empty(ROW_WIDTH)
    row[V_COLS] = msg.v_tool
    row[F_COLS] = msg.wrench_tool[:3]
    row[F_MEASURED_COL] = msg.f_measured_n
    row[F_TARGET_COL] = msg.f_target_n
    row[MODE_COL] = MODES.index(msg.mode)
    row[FRICTION_COL] = msg.friction_mu
    row[MOMENTUM_COLS] = 0.0
    return row


def joints_of(msg: Telemetry) -> np.ndarray:
    """The momentum observer's input of one telemetry (``momentum.JOINT_INPUT``,): q, dq,
    tau_measured, wrench_tool."""
    return np.concatenate([msg.q, msg.dq, msg.tau_measured, msg.wrench_tool])


class TelemetryRow(NamedTuple):
    """What the stream takes of one telemetry: its tick, time, mode, adaptation factor, buffer
    row (:func:`row_of`), the momentum observer's input (:func:`joints_of`) and the pattern's
    phase. The service
    builds it from the decoded field values (:func:`telemetry_row`) instead of a Telemetry
    object; :meth:`ScoringStream.feed` takes either."""

    tick: int
    t_sim: float
    mode: str
    stiffness_scale: float
    row: np.ndarray
    joints: np.ndarray
    phase: float


_MODE_INDEX = {m: i for i, m in enumerate(MODES)}
_F8 = np.dtype("<f8")
_UNPACK6 = struct.Struct("<6d").unpack
_UNPACK3 = struct.Struct("<3d").unpack_from
_NAMES = [name for name, _ in row_fields(Telemetry)]
_TICK, _T_SIM, _MODE, _SCALE, _V, _W, _FM, _FT, _MU, _Q, _DQ, _TAU, _PHASE = (
    _NAMES.index(n)
    for n in (
        "tick",
        "t_sim",
        "mode",
        "stiffness_scale",
        "v_tool",
        "wrench_tool",
        "f_measured_n",
        "f_target_n",
        "friction_mu",
        "q",
        "dq",
        "tau_measured",
        "phase",
    )
)


def telemetry_row(values: tuple) -> TelemetryRow:
    """The :class:`TelemetryRow` of a Telemetry's field values
    (``common.messages.decode_values``, each array as its bytes): the same row as
    :func:`row_of` of the message."""
    row = np.empty(ROW_WIDTH)
    row[V_COLS] = _UNPACK6(values[_V])
    row[F_COLS] = _UNPACK3(values[_W])
    row[F_MEASURED_COL] = values[_FM]
    row[F_TARGET_COL] = values[_FT]
    mode = values[_MODE]
    row[MODE_COL] = _MODE_INDEX[mode]
    row[FRICTION_COL] = values[_MU]
    row[MOMENTUM_COLS] = 0.0
    joints = np.frombuffer(b"".join((values[_Q], values[_DQ], values[_TAU], values[_W])), _F8)
    return TelemetryRow(
        values[_TICK], values[_T_SIM], mode, values[_SCALE], row, joints, values[_PHASE]
    )


def has_momentum(model_set: ModelSet) -> bool:
    """The set serves the ``momentum`` baseline (the stream must run its observer)."""
    return any(isinstance(m.net, MomentumThreshold) for m in model_set.models)


class ScoringStream:
    """The predictor's scoring loop state. ``feed`` runs on one thread; ``offer``,
    ``snapshot`` and ``reserve`` may be called from another."""

    def __init__(
        self,
        config: PredictorConfig,
        model_set: ModelSet,
        log: logging.Logger | None = None,
        clock: Callable[[], float] = time.perf_counter,
        robot: RobotModel | None = None,
    ) -> None:
        """``robot``: the arm the ``momentum`` baseline observes (the Panda if None)."""
        self.config = config
        self.robot = robot
        self.every = config.score_every_ticks
        self.log = log or logging.getLogger("predictor")
        self.clock = clock
        self._set = model_set
        self.buffer = TickBuffer(model_set.need_ticks, config.max_fill_ticks)  # ≥ 1 row
        self._lock = threading.Lock()
        self._pending: SwapTicket | None = None
        self.counters = StreamCounters()
        self.compute_s: deque[float] = deque(maxlen=COMPUTE_SAMPLES)
        self.seq = 0
        self.momentum: MomentumFeed | None = None  # started when a momentum model is offered
        self._observe = has_momentum(model_set)

    @property
    def model_set(self) -> ModelSet:
        """The set served now."""
        return self._set

    # -- the other thread's side --------------------------------------------------------------

    def reserve(self, need_ticks: int) -> None:
        """Grow the buffer to hold ``need_ticks`` [ticks] (before a longer model arrives)."""
        with self._lock:
            self.buffer.reserve(need_ticks)

    def snapshot(self, n: int) -> np.ndarray:
        """A copy of up to ``n`` newest rows (k, ROW_WIDTH), oldest first (model warm-up)."""
        with self._lock:
            return self.buffer.recent(min(n, self.buffer.count))

    def offer(self, model_set: ModelSet) -> SwapTicket:
        """Hand over a set to serve from the next due tick; a waiting older offer is dropped."""
        ticket = SwapTicket(model_set)
        if has_momentum(model_set):
            self._observe = True  # the loop starts the observer at its next tick
        with self._lock:
            self.buffer.reserve(model_set.need_ticks)
            if self._pending is not None:
                self._pending.done.set()  # superseded, not applied
            self._pending = ticket
        return ticket

    def cancel(self, ticket: SwapTicket) -> bool:
        """Withdraw ``ticket`` if it has not taken effect; True if it had (too late)."""
        with self._lock:
            if self._pending is ticket:
                self._pending = None
                ticket.done.set()
            return ticket.applied

    # -- the loop's side ----------------------------------------------------------------------

    def _take_pending(self, tick: int | None) -> None:
        with self._lock:
            ticket = self._pending
            if ticket is None:
                return
            if tick is not None and ticket.model_set.need_ticks > self.buffer.count:
                return  # the old set serves until the new one's window is full
            self._pending = None
        self._set = ticket.model_set.took_effect(self._set, tick)
        ticket.effective_tick = tick
        ticket.applied = True
        self.counters.swaps += 1
        ticket.done.set()
        self.log.info("serving %s from tick %s", ", ".join(self._set.refs) or "no model", tick)

    def on_idle(self) -> None:
        """No telemetry is coming: a waiting set takes effect at once."""
        self._take_pending(None)

    def _dues(self, prev: int | None, tick: int) -> int:
        """Multiples of E in (prev, tick]: the scores due at received ``tick`` after ``prev``,
        the previous received tick (0 for a repeat of it; None or a later one: a new history,
        where only a multiple itself is due)."""
        if prev is None or tick < prev:
            return int(tick % self.every == 0)
        return tick // self.every - prev // self.every

    def feed(self, batch: Sequence[Telemetry | TelemetryRow]) -> list[Score]:
        """Consume telemetry (messages or :class:`TelemetryRow`) in tick order; the scores to
        publish, oldest first."""
        if not batch:
            return []
        last = self.buffer.last_tick
        newest_due = None
        for i, msg in enumerate(batch):
            if self._dues(last, msg.tick):
                newest_due = i
            last = msg.tick
        newest_tick = batch[-1].tick
        scores = []
        if self._observe and self.momentum is None:
            self.momentum = MomentumFeed(self.config.dt_s, self.robot)
        feed = self.momentum
        for i, msg in enumerate(batch):
            prev = self.buffer.last_tick
            row = msg.row if type(msg) is TelemetryRow else row_of(msg)
            if feed is not None and msg.tick != prev:
                joints = msg.joints if type(msg) is TelemetryRow else joints_of(msg)
                row[MOMENTUM_COLS] = feed.step(msg.tick, joints)
            with self._lock:
                outcome = self.buffer.push(msg.tick, row)
            if outcome is Push.DUPLICATE:
                continue
            dues = self._dues(prev, msg.tick)
            if dues == 0:
                continue
            self.counters.skipped_gap += dues - 1  # a gap over several multiples scores once
            lag = newest_tick - msg.tick  # < 0 if a new episode starts later in the batch
            if i != newest_due and not 0 <= lag <= self.config.max_lag_ticks:
                self.counters.skipped_behind += 1
                continue
            score = self._score_due(msg)
            if score is not None:
                scores.append(score)
        return scores

    def _score_due(self, msg: Telemetry | TelemetryRow) -> Score | None:
        self._take_pending(msg.tick)
        model_set = self._set
        if not model_set.models:
            self.counters.no_models += 1
            return None
        if self.buffer.count < model_set.need_ticks:
            self.counters.not_full += 1
            return None
        t0 = self.clock()
        with self._lock:
            rows = self.buffer.recent(model_set.need_ticks)  # (max L·S, ROW_WIDTH)
        result = model_set.score(rows)
        compute_s = self.clock() - t0
        self.compute_s.append(compute_s)
        if not result.finite:
            self.counters.nonfinite += 1
            n = self.counters.nonfinite
            if n == 1 or n % self.config.nonfinite_log_every == 0:
                self.log.warning(
                    "tick %d: non-finite score from %s (per model %s), not published; %d so far",
                    msg.tick,
                    ", ".join(model_set.refs),
                    result.per_model.tolist(),
                    n,
                )
            return None
        score = Score(
            seq=self.seq,
            t_sim=msg.t_sim,
            t_wall=time.time(),
            tick=msg.tick,
            models=model_set.refs,
            weights=result.weights,
            per_model=result.per_model,
            f_measured_tool=result.f_measured_tool,
            f_mean_tool=result.f_mean_tool,
            f_sigma_tool=result.f_sigma_tool,
            compute_us=compute_s * 1e6,
            references=np.asarray(model_set.references, dtype=float),
            controller_mode=msg.mode,
            stiffness_scale=msg.stiffness_scale,
            phase=msg.phase,
        )
        self.seq += 1
        self.counters.published += 1
        return score
