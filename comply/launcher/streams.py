"""What ``comply eval`` keeps of an episode's streams: decoded on arrival, compact, bounded.

The evaluating process, a client of the router the sim hosts, sees every ``state``, ``telemetry``,
``score``, ``status``, ``mode`` and ``episode`` payload of the episode. :class:`EpisodeStreams`
decodes each on arrival (the Zenoh callbacks of :class:`~comply.launcher.episode.Tap`) and keeps
only what the evaluation (``episode.evaluate_record``) and the datasets of ``comply collect``
(``collect.episode_dataset``) use:

- per tick, in columns allocated for every tick of the scenario when the episode starts (and
  touched then, so the process's memory does not grow during the episode, whatever arrives):
  of the first state of each tick its time, tool position and contact flag; of the first
  telemetry of each tick its time, mode, force error, adaptation factor and compute time
  (with ``dataset=True`` also phase, tool twist and wrench, target and measured force);
  float64 wherever the metrics use the value, so an evaluation is bit-identical to one of the
  decoded messages;
- of the scores their compute times (one float each) and the set of models; of the statuses
  the thresholds, the fail-safe count and the lowest abnormal score while detecting; of the
  modes only the transitions; of the episode events the disturbance onsets; the largest
  contact force.

Messages are checked against the episode's clock: a tick (a mode's ``effective_tick``) beyond
the sim's last tick (``round(duration_s / dt)``, the tick of its ``end`` event), a ``t_sim``
after the episode's end, or an onset of a disturbance the scenario does not have is counted as
rejected, as is a payload that does not decode, and is never used. A repeated state or
telemetry of a tick (the lockstep bridge re-sends a state until it is answered) keeps the first.
"""

from __future__ import annotations

import math
import struct
import threading
from array import array
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from common.errors import ConfigError
from common.forcemodel.sumrule import relative_score
from common.messages import (
    MODES,
    DecodeStats,
    EpisodeEvent,
    InvalidMessage,
    Mode,
    Score,
    State,
    Status,
    Telemetry,
    batch_rows,
    decode_values,
    row_fields,
)
from common.robot import build_urdf, scenario_robot, urdf_joint_limits
from services.sim.world import WorldConfig

T_SIM_TOLERANCE_S = 1e-6
"""A message's ``t_sim`` may be this much after the episode's end (float round-off) [s]."""

_MODE_NAMES = np.array(MODES)
_MODE_INDEX = {m: i for i, m in enumerate(MODES)}
_F8 = np.dtype("<f8")
_UNPACK3 = struct.Struct("<3d").unpack_from  # the first three values of a Vec's bytes


def _slots(cls, *names: str) -> tuple[int, ...]:
    """Positions of ``names`` in the row values of ``cls`` (``decode_values``)."""
    order = [name for name, _ in row_fields(cls)]
    return tuple(order.index(name) for name in names)


_S_TICK, _S_T, _S_P, _S_WRENCH, _S_CONTACT, _S_DQ = _slots(
    State, "tick", "t_sim", "p_world_tool", "wrench_tool", "contact", "dq"
)
(
    _T_TICK,
    _T_T,
    _T_MODE,
    _T_FT,
    _T_FM,
    _T_SCALE,
    _T_COMPUTE,
    _T_PHASE,
    _T_V,
    _T_W,
    _T_MU,
    _T_LIMITS,
) = _slots(
    Telemetry,
    "tick",
    "t_sim",
    "mode",
    "f_target_n",
    "f_measured_n",
    "stiffness_scale",
    "compute_us",
    "phase",
    "v_tool",
    "wrench_tool",
    "friction_mu",
    "limits",
)


def _index_of(ticks: np.ndarray, wanted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions of ``wanted`` ticks in the sorted ``ticks`` and whether each is there."""
    wanted = np.asarray(wanted, dtype=np.int64)
    if ticks.size == 0:
        return np.zeros(wanted.shape, dtype=np.int64), np.zeros(wanted.shape, dtype=bool)
    idx = np.minimum(np.searchsorted(ticks, wanted), ticks.size - 1)
    return idx, ticks[idx] == wanted


@dataclass(frozen=True)
class StateColumns:
    """The states of one episode: the first of each tick, in tick order.

    tick (N,) int64; t_sim (N,) [s]; p_world_tool (N, 3) [m]; contact (N,) bool;
    dq (N, n) joint velocities [rad/s]; dq_max (n,) the arm's velocity limits [rad/s];
    peak_force_n: the largest |f| of the wrench over every state (None: no state).
    """

    tick: np.ndarray
    t_sim: np.ndarray
    p_world_tool: np.ndarray
    contact: np.ndarray
    dq: np.ndarray
    peak_force_n: float | None = None
    dq_max: np.ndarray | None = None

    def joint_speed_shares(self) -> np.ndarray:
        """Per state, the fastest joint's |dq_i| / dq_max_i (N,), dq_max the arm's velocity
        limits (its URDF's; the Panda's if not given)."""
        dq_max = self.dq_max
        if dq_max is None:
            dq_max = urdf_joint_limits(build_urdf(), "velocity")
        return np.max(np.abs(self.dq) / dq_max, axis=1)

    def __len__(self) -> int:
        return int(self.tick.size)

    def contact_at(self, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(contact, known) at ``ticks``: contact False and known False where no state."""
        idx, found = _index_of(self.tick, ticks)
        contact = self.contact[idx] & found if self.tick.size else found.copy()
        return contact, found


@dataclass(frozen=True)
class TelemetryColumns:
    """The telemetry of one episode: the first of each tick, in tick order.

    tick (N,) int64; t_sim (N,) [s]; mode (N,) str; f_error_n (N,): measured − target force
    [N]; stiffness_scale (N,); compute_us (N,) [µs]; limits (N,) int64, the joint limits that
    acted (``Telemetry.limits`` bits); wiping_start_s: the first time with a phase > 0 (None:
    the pattern never started). ``dataset``: for ``comply collect``, the
    columns ``phase``, ``f_target_n``, ``f_measured_n`` (N,), ``v_tool`` and ``wrench_tool``
    (N, 6); None when the episode was not recorded for a dataset.
    """

    tick: np.ndarray
    t_sim: np.ndarray
    mode: np.ndarray
    f_error_n: np.ndarray
    stiffness_scale: np.ndarray
    compute_us: np.ndarray
    limits: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    wiping_start_s: float | None = None
    dataset: dict[str, np.ndarray] | None = None

    def __len__(self) -> int:
        return int(self.tick.size)

    def mode_at(self, ticks: np.ndarray, default: str = "normal") -> np.ndarray:
        """The controller's mode at ``ticks``; ``default`` where no telemetry."""
        idx, found = _index_of(self.tick, ticks)
        if not self.tick.size:
            return np.full(found.shape, default)
        return np.where(found, self.mode[idx], default)


@dataclass(frozen=True)
class ScoreSummary:
    """The predictor's scores: how many, their compute times [µs], every model named, and per
    score with references its tick and relative score (the supervisor's
    ``sumrule.relative_score``: ≥ 0 when normal, the room the threshold leaves)."""

    count: int = 0
    compute_us: np.ndarray = field(default_factory=lambda: np.zeros(0))
    models: tuple[str, ...] = ()
    ticks: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    relative: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class StatusSummary:
    """The supervisor's statuses: how many, the thresholds seen (in first-seen order), how many
    were fail-safe, the lowest abnormal score of those that were detecting (None: none)."""

    count: int = 0
    thresholds: tuple[float, ...] = ()
    failsafe: int = 0
    min_abnormal_score: float | None = None


def tick_period_s() -> float:
    """The sim's tick [s] (``WorldConfig.dt_s``; imported on first use: it loads MuJoCo)."""
    return WorldConfig().dt_s


@dataclass(frozen=True)
class Transition:
    """A mode message whose mode differs from the one before it (or the first)."""

    effective_tick: int
    mode: str
    cause: str


class EpisodeStreams:
    """Thread-safe accumulator of one episode's streams (see the module's docstring).

    scenario: the episode's scenario; dt_s: the sim's tick (its ``WorldConfig.dt_s``);
    dataset: also keep the columns a ``comply collect`` dataset needs.
    """

    def __init__(self, scenario, dt_s: float | None = None, dataset: bool = False) -> None:
        if dt_s is None:
            dt_s = tick_period_s()
        self.last_tick = round(scenario.duration_s / dt_s)
        self.t_end_s = self.last_tick * dt_s
        self.n_disturbances = len(scenario.disturbances)
        self._lock = threading.Lock()
        self.stats = DecodeStats()
        self.out_of_episode = 0  # decoded, but beyond the episode's clock or its disturbances
        self.errors = 0  # failed for another reason (a bug here); also counted as rejected
        self.last_error = ""
        n = self.last_tick + 1
        # np.full touches every page now: the memory is taken when the episode starts.
        self._s_seen = np.full(n, False)
        self._s_t = np.full(n, math.nan)
        self._s_p = np.full((n, 3), math.nan)
        self._s_contact = np.full(n, False)
        self._peak_force: float | None = None
        self._peak_sq = 0.0  # a little below the peak's sum of squares (_state)
        robot = scenario_robot(scenario)  # the simulated arm: its joints and velocity limits
        self._dq_max = urdf_joint_limits(build_urdf(robot), "velocity", robot.joints)
        self._s_dq = np.full((n, robot.dof), math.nan)
        self.t_reached_s: float | None = None  # newest state time
        self._t_seen = np.full(n, False)
        self._t_t = np.full(n, math.nan)
        self._t_mode = np.full(n, 0, dtype=np.uint8)
        self._t_ferr = np.full(n, math.nan)
        self._t_scale = np.full(n, math.nan)
        self._t_compute = np.full(n, math.nan)
        self._t_limits = np.zeros(n, dtype=np.int64)
        self._wiping_start_s: float | None = None
        self._dataset: dict[str, np.ndarray] | None = None
        if dataset:
            self._dataset = {
                "phase": np.full(n, math.nan),
                "f_target_n": np.full(n, math.nan),
                "f_measured_n": np.full(n, math.nan),
                "v_tool": np.full((n, 6), math.nan),
                "wrench_tool": np.full((n, 6), math.nan),
                "friction_mu": np.full(n, math.nan),
            }
        self._score_compute = array("d")
        self._score_tick = array("q")
        self._score_rel = array("d")
        self._models: set[str] = set()
        self._n_status = 0
        self._thresholds: dict[float, None] = {}
        self._failsafe = 0
        self._min_abnormal: float | None = None
        self._transitions: list[Transition] = []
        self._last_mode: str | None = None
        self._onsets: dict[int, float] = {}
        # Per key, its decode and handler. State and telemetry (1 kHz each) are taken as their
        # field values, without a message object (common.messages.decode_values: the same
        # acceptance and rejections as State.decode / Telemetry.decode).
        self._handlers = {
            "state": (partial(decode_values, State), self._state),
            "telemetry": (partial(decode_values, Telemetry), self._telemetry),
            "score": (Score.decode, self._score),
            "status": (Status.decode, self._status),
            "mode": (Mode.decode, self._mode),
            "episode": (EpisodeEvent.decode, self._episode),
        }

    # ----------------------------------------------------------------- arrival

    def add(self, name: str, payload: bytes) -> None:
        """Decode and keep one payload of stream ``name`` (``episode.RECORDED``); of
        ``state`` and ``telemetry`` one message or each row of a batch (the bridge's
        ``state_batch``, the controller's ``telemetry_batch``)."""
        if name not in ("state", "telemetry"):
            self._add(name, payload)
            return
        try:
            rows = batch_rows(payload)
        except InvalidMessage as exc:
            with self._lock:
                self.stats.count_rejected(exc)
            return
        for row in rows:
            self._add(name, row)

    def _add(self, name: str, payload: bytes) -> None:
        decode, handler = self._handlers[name]
        with self._lock:
            try:
                msg = decode(payload)  # a message, or a row's values
            except InvalidMessage as exc:
                self.stats.count_rejected(exc)
                return
            try:
                if handler(msg):
                    self.stats.ok += 1
                else:
                    self.out_of_episode += 1
            except Exception as exc:  # on Zenoh's thread: count, never raise
                self.errors += 1
                self.last_error = f"{name}: {type(exc).__name__}: {exc}"

    def adder(self, name: str):
        """A Zenoh callback that adds each sample's payload under ``name``."""
        self._handlers[name]  # fails now for an unknown name (KeyError)

        def callback(sample) -> None:
            self.add(name, sample.payload.to_bytes())

        return callback

    def _in_episode(self, tick: int, t_sim: float) -> bool:
        return 0 <= tick <= self.last_tick and t_sim <= self.t_end_s + T_SIM_TOLERANCE_S

    def _state(self, v: tuple) -> bool:
        """A State's row values (``decode_values``) into the state columns."""
        k, t_sim = v[_S_TICK], v[_S_T]
        if not self._in_episode(k, t_sim):
            return False
        if self._s_seen[k]:
            return True  # a re-sent state: the first is kept
        self._s_seen[k] = True
        self._s_t[k] = t_sim
        self._s_p[k] = _UNPACK3(v[_S_P])
        self._s_contact[k] = v[_S_CONTACT]
        # The peak as np.linalg.norm gave it (the evaluation is bit-identical to the message
        # path's): computed where the sum of squares in Python floats may reach the peak's.
        fx, fy, fz = _UNPACK3(v[_S_WRENCH])
        sq = fx * fx + fy * fy + fz * fz
        if self._peak_force is None or sq >= self._peak_sq:
            f = float(np.linalg.norm(np.frombuffer(v[_S_WRENCH], _F8, 3)))
            if self._peak_force is None or f > self._peak_force:
                self._peak_force = f
                self._peak_sq = (1.0 - 1e-9) * sq
        dq = np.frombuffer(v[_S_DQ], _F8)
        if dq.size != self._s_dq.shape[1]:
            n = self._s_dq.shape[1]
            raise ValueError(f"state.dq: {dq.size} joints, the scenario's arm has {n}")
        self._s_dq[k] = dq
        if self.t_reached_s is None or t_sim > self.t_reached_s:
            self.t_reached_s = t_sim
        return True

    def _telemetry(self, v: tuple) -> bool:
        """A Telemetry's row values (``decode_values``) into the telemetry columns."""
        k, t_sim = v[_T_TICK], v[_T_T]
        if not self._in_episode(k, t_sim):
            return False
        if self._t_seen[k]:
            return True
        self._t_seen[k] = True
        self._t_t[k] = t_sim
        self._t_mode[k] = _MODE_INDEX[v[_T_MODE]]
        self._t_ferr[k] = v[_T_FM] - v[_T_FT]
        self._t_scale[k] = v[_T_SCALE]
        self._t_compute[k] = v[_T_COMPUTE]
        self._t_limits[k] = v[_T_LIMITS]
        if v[_T_PHASE] > 0.0 and (self._wiping_start_s is None or t_sim < self._wiping_start_s):
            self._wiping_start_s = t_sim
        d = self._dataset
        if d is not None:
            d["phase"][k] = v[_T_PHASE]
            d["f_target_n"][k] = v[_T_FT]
            d["f_measured_n"][k] = v[_T_FM]
            d["v_tool"][k] = np.frombuffer(v[_T_V], _F8)
            d["wrench_tool"][k] = np.frombuffer(v[_T_W], _F8)
            d["friction_mu"][k] = v[_T_MU]
        return True

    def _score(self, m: Score) -> bool:
        if not self._in_episode(m.tick, m.t_sim):
            return False
        self._score_compute.append(m.compute_us)
        self._models.update(m.models)
        if len(m.references) == len(m.per_model):
            try:
                rel = relative_score(m.per_model, m.references, m.weights)
            except ConfigError:
                return True  # weights the supervisor would refuse too: no relative score
            self._score_tick.append(m.tick)
            self._score_rel.append(rel)
        return True

    def _status(self, m: Status) -> bool:
        if not self._in_episode(m.tick, m.t_sim):
            return False
        self._n_status += 1
        self._thresholds.setdefault(m.threshold, None)
        self._failsafe += bool(m.failsafe)
        if m.detecting and (self._min_abnormal is None or m.abnormal_score < self._min_abnormal):
            self._min_abnormal = m.abnormal_score
        return True

    def _mode(self, m: Mode) -> bool:
        if not self._in_episode(m.effective_tick, m.t_sim):
            return False
        if self._last_mode is None or m.mode != self._last_mode:
            self._transitions.append(Transition(m.effective_tick, m.mode, m.cause))
        self._last_mode = m.mode
        return True

    def _episode(self, m: EpisodeEvent) -> bool:
        if not self._in_episode(m.tick, m.t_sim):
            return False
        if m.event == "disturbance_onset":
            if not 0 <= m.index < self.n_disturbances:
                return False
            self._onsets[m.index] = m.t_sim  # the last one, as a dict of all of them did
        return True

    # ----------------------------------------------------------------- reading

    @property
    def rejected(self) -> int:
        """Payloads not used: undecodable, beyond the episode, or failed here."""
        with self._lock:
            return self.stats.total_rejected + self.out_of_episode + self.errors

    def states(self) -> StateColumns:
        """The states so far."""
        with self._lock:
            seen = self._s_seen
            return StateColumns(
                tick=np.flatnonzero(seen).astype(np.int64),
                t_sim=self._s_t[seen],
                p_world_tool=self._s_p[seen],
                contact=self._s_contact[seen],
                dq=self._s_dq[seen],
                dq_max=self._dq_max,
                peak_force_n=self._peak_force,
            )

    def telemetry(self) -> TelemetryColumns:
        """The telemetry so far."""
        with self._lock:
            seen = self._t_seen
            dataset = None
            if self._dataset is not None:
                dataset = {k: v[seen] for k, v in self._dataset.items()}
            return TelemetryColumns(
                tick=np.flatnonzero(seen).astype(np.int64),
                t_sim=self._t_t[seen],
                mode=_MODE_NAMES[self._t_mode[seen]],
                f_error_n=self._t_ferr[seen],
                stiffness_scale=self._t_scale[seen],
                compute_us=self._t_compute[seen],
                limits=self._t_limits[seen],
                wiping_start_s=self._wiping_start_s,
                dataset=dataset,
            )

    def scores(self) -> ScoreSummary:
        with self._lock:
            return ScoreSummary(
                count=len(self._score_compute),
                compute_us=np.array(self._score_compute, dtype=float),
                models=tuple(sorted(self._models)),
                ticks=np.array(self._score_tick, dtype=np.int64),
                relative=np.array(self._score_rel, dtype=float),
            )

    def statuses(self) -> StatusSummary:
        with self._lock:
            return StatusSummary(
                count=self._n_status,
                thresholds=tuple(self._thresholds),
                failsafe=self._failsafe,
                min_abnormal_score=self._min_abnormal,
            )

    def transitions(self) -> list[Transition]:
        with self._lock:
            return list(self._transitions)

    def onsets_s(self) -> dict[int, float]:
        with self._lock:
            return dict(self._onsets)
