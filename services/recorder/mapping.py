"""From decoded messages to recorder batches: one small mapping per message type.

Each :class:`Mapping` names a message type's tag, how repeats are told apart, and a function
from a list of messages (one flush's worth, in arrival order) to
:mod:`batches <services.recorder.batches>`, which places them on the timelines. Adding a
message type means adding one function and one entry of :data:`MAPPINGS`; a registered type
without an entry is logged field by field by :func:`map_generic` under ``/<tag>/<field>``.

Entity paths (see ``docs/recorder.md`` for the full list):

- ``/state/*``: every field of the robot bridge's State, 1 kHz.
- ``/command/tau``: the controller's Command.
- ``/control/*``, ``/loop/compute_us``: the controller's Telemetry; ``/control/mode`` is a
  state track (one row per transition), ``/control/mode_marker`` a marker at each transition.
- ``/predictor/*``: the Score: combined and per-model scores, the force window sample and its
  prediction (mean ± 3σ).
- ``/supervisor/*``: Status (abnormal score, threshold, ...) and Mode (the requested mode).
- ``/episode/*``: the sim's EpisodeEvents: a text log, one state track per disturbance, markers.
- ``/task``, ``/world/*``: the task, and the 3-D scene (arm, surface, path, obstacles).

Timelines: ``sim_time`` is the message's ``t_sim`` [s]; ``tick`` is its control tick (a Mode's
``effective_tick``; ``round(t_sim / dt)`` for messages without a tick).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from common.forcemodel.sumrule import relative_score
from common.messages import (
    MAX_JOINTS,
    MESSAGE_TYPES,
    MODES,
    Command,
    EpisodeEvent,
    Message,
    Mode,
    Score,
    State,
    Status,
    Task,
    Telemetry,
)
from common.robot_description import ToolSpec
from common.surface import SurfaceGeometry
from services.recorder.batches import (
    RGB,
    Arrows,
    Boxes,
    Document,
    Points,
    Poses,
    Scalars,
    SeriesStyle,
    States,
    StateStyle,
    Strips,
    Texts,
)
from services.recorder.columns import Block, as_block
from services.recorder.config import MappingConfig
from services.recorder.scene import ArmScene, estimate_obstacle, quat_wxyz_to_matrix, scene_statics

JOINTS = tuple(f"joint {i + 1}" for i in range(MAX_JOINTS))  # an arm's first n name its series
XYZ = ("x", "y", "z")
QUAT = ("w", "x", "y", "z")
TWIST = ("vx", "vy", "vz", "wx", "wy", "wz")
WRENCH = ("fx", "fy", "fz", "mx", "my", "mz")
POSE_ERROR = ("ex", "ey", "ez", "rx", "ry", "rz")

MODE_COLORS: dict[str, RGB] = {
    "normal": (46, 160, 67),
    "adaptive": (214, 39, 40),
    "recovery": (255, 127, 14),
}
"""Colours of the modes on the state tracks (the browser test looks for them on screen)."""

MEASURED: RGB = (31, 119, 180)
PREDICTED: RGB = (255, 127, 14)
BAND: RGB = (255, 187, 120)
TARGET: RGB = (44, 160, 44)
MARKER: RGB = (148, 103, 189)
SCORE_SUM: RGB = (20, 20, 20)
THRESHOLD: RGB = (214, 39, 40)
DISTURBANCE: RGB = (127, 127, 127)
TOOL_PATH: RGB = (230, 60, 60)


def entity_part(name: str) -> str:
    """A free-form name (a model's ``name@version``) as one entity path segment."""
    return re.sub(r"[^A-Za-z0-9_\-]", "_", name) or "_"


@dataclass
class MapContext:
    """Per-episode state of the mapping: what was seen, for transitions and repeats.

    scenario: the episode's scenario if the recorder was given it (surface shape, obstacles).
    scene: the arm's geometry and kinematics (None: no 3-D arm).
    """

    config: MappingConfig = field(default_factory=MappingConfig)
    scenario: object | None = None
    scene: ArmScene | None = None
    repeats: Counter = field(default_factory=Counter)  # dropped repeats per tag
    last_tick: dict[str, int] = field(default_factory=dict)
    last_key: dict[str, object] = field(default_factory=dict)
    last_mode: str | None = None
    last_status_cause: str | None = None
    last_f_target_n: float = 0.0
    last_p_tool: np.ndarray | None = None
    path: list[np.ndarray] = field(default_factory=list)  # tool positions at the scene rate
    next_path_tick: int = 0
    models: set[str] = field(default_factory=set)
    generic_seen: set[str] = field(default_factory=set)

    @property
    def geometry(self) -> SurfaceGeometry | None:
        """The scenario's surface geometry, or None."""
        if self.scenario is None:
            return None
        return SurfaceGeometry.from_scenario(self.scenario.surface)


@dataclass(frozen=True)
class Mapping:
    """How one message type is recorded.

    tag: the message type's tag.
    fn: messages (one flush, arrival order, repeats removed) → batches; the mappings of the
        1 kHz types (``columns.ROW_TAGS``) take them as a :class:`~columns.Block` of columns,
        or as a list of messages.
    monotonic: keep only messages whose ``tick`` is newer than the last kept one (the lockstep
        bridge re-publishes a state until it is answered; the controller repeats its command).
    key: otherwise, a message equal to the previous one under ``key`` is a repeat (periodic
        re-publication of an unchanged task or mode); None keeps every message.
    """

    tag: str
    fn: Callable[[list, MapContext], list]
    monotonic: bool = False
    key: Callable[[Message], object] | None = None


_HEADER_FIELDS = frozenset(f.name for f in dataclasses.fields(Message))  # seq, t_sim, t_wall


def _content(m: Message) -> tuple:
    """Every field of a message but the header, arrays as bytes: equal for a re-publication."""
    return tuple(
        v.tobytes() if isinstance(v := getattr(m, f.name), np.ndarray) else v
        for f in dataclasses.fields(m)
        if f.name not in _HEADER_FIELDS
    )


def keep_new(mapping: Mapping, msgs: list[Message] | Block, ctx: MapContext):
    """The messages of ``msgs`` (a list, or a block of a monotonic type) that are not repeats;
    counts the repeats in ``ctx.repeats``."""
    if isinstance(msgs, Block):
        return _keep_new_rows(mapping, msgs, ctx)
    out = []
    tag = mapping.tag
    for m in msgs:
        if mapping.monotonic:
            if m.tick <= ctx.last_tick.get(tag, -1):
                ctx.repeats[tag] += 1
                continue
            ctx.last_tick[tag] = m.tick
        elif mapping.key is not None:
            k = mapping.key(m)
            if tag in ctx.last_key and ctx.last_key[tag] == k:
                ctx.repeats[tag] += 1
                continue
            ctx.last_key[tag] = k
        out.append(m)
    return out


def _keep_new_rows(mapping: Mapping, block: Block, ctx: MapContext) -> Block:
    """:func:`keep_new` of a block: a row is kept if its tick is above every tick before it
    (the last kept one's included), as the message-by-message rule keeps it."""
    if not mapping.monotonic:
        if mapping.key is None:
            return block
        raise TypeError(f"{mapping.tag}: repeats by key are found in lists of messages only")
    if not len(block):
        return block
    tag = mapping.tag
    ticks = block["tick"]
    last = ctx.last_tick.get(tag, -1)
    before = np.maximum.accumulate(np.concatenate(([last], ticks[:-1])))
    keep = ticks > before
    ctx.last_tick[tag] = max(last, int(ticks.max()))
    repeats = len(block) - int(np.count_nonzero(keep))
    if not repeats:
        return block
    ctx.repeats[tag] += repeats
    return block.take(keep)


# --------------------------------------------------------------------------- helpers


def _times(msgs: Sequence[Message], tick: Callable[[Message], int]) -> tuple[np.ndarray, ...]:
    t_s = np.fromiter((m.t_sim for m in msgs), dtype=np.float64, count=len(msgs))
    ticks = np.fromiter((tick(m) for m in msgs), dtype=np.int64, count=len(msgs))
    return t_s, ticks


def _column(msgs: Sequence[Message], name: str) -> np.ndarray:
    """One field of every message: (n,) for scalars, (n, k) for arrays."""
    first = getattr(msgs[0], name)
    if isinstance(first, np.ndarray):
        return np.stack([getattr(m, name) for m in msgs])
    return np.array([float(getattr(m, name)) for m in msgs])


def _series(entity: str, t_s, ticks, msgs, name: str) -> Scalars:
    return Scalars(entity, t_s, ticks, _column(msgs, name))


def _relative_scores(msgs: list[Score]) -> np.ndarray:
    """``sumrule.relative_score`` of each score with its models' references (NaN for a score
    whose models carry none, or with every weight 0)."""
    out = np.full(len(msgs), math.nan)
    for i, m in enumerate(msgs):
        if m.references.size == len(m.models) and float(np.max(m.weights)) > 0:
            out[i] = relative_score(m.per_model.tolist(), m.references.tolist(), m.weights.tolist())
    return out


def _tick_of(m: Message) -> int:
    return m.tick


# --------------------------------------------------------------------------- state

STATE_VECTORS = (
    ("/state/q", "q", JOINTS),
    ("/state/dq", "dq", JOINTS),
    ("/state/tau_measured", "tau_measured", JOINTS),
    ("/state/p_world_tool", "p_world_tool", XYZ),
    ("/state/quat_world_tool", "quat_world_tool", QUAT),
    ("/state/v_world_tool", "v_world_tool", TWIST),
    ("/state/wrench_tool", "wrench_tool", WRENCH),
)
STATE_FLAGS = (("/state/contact", "contact"), ("/state/held", "held"))


def map_state(msgs: Block | list[State], ctx: MapContext) -> list:
    """Every State field at 1 kHz; the arm, the force arrow and the tool path at the scene rate."""
    b = as_block(msgs)
    t_s, ticks = b["t_sim"], b["tick"]
    out: list = [Scalars(e, t_s, ticks, b[f]) for e, f, _ in STATE_VECTORS]
    out += [Scalars(e, t_s, ticks, b.floats(f)) for e, f in STATE_FLAGS]
    ctx.last_p_tool = b["p_world_tool"][-1].copy()
    every = ctx.config.scene_every_ticks
    mask = ticks % every == 0
    if not mask.any():
        return out
    ft, fk = t_s[mask], ticks[mask]
    if ctx.scene is not None:
        for link, (trans, quat) in ctx.scene.poses(b["q"][mask]).items():
            out.append(Poses(ctx.scene.entity(link), ft, fk, trans, quat))
    p = b["p_world_tool"][mask]  # (k, 3)
    f_world = np.stack(
        [
            quat_wxyz_to_matrix(quat) @ wrench[:3]
            for quat, wrench in zip(b["quat_world_tool"][mask], b["wrench_tool"][mask], strict=True)
        ]
    )  # (k, 3) force on the tool, world frame [N]
    out.append(Arrows("/world/tool/force", ft, fk, p, f_world * ctx.config.force_arrow_m_per_n))
    out.append(Points("/world/tool/point", ft, fk, p, color=TOOL_PATH, radius_m=0.005))
    path_every = max(every, round(ctx.config.path_every_s / ctx.config.dt_s))
    strips, st, sk = [], [], []
    for i in range(len(ft)):
        ctx.path.append(p[i])
        if len(ctx.path) > ctx.config.path_max_points:
            ctx.path = ctx.path[::-2][::-1]  # every other point, keeping the newest
        if fk[i] >= ctx.next_path_tick:
            ctx.next_path_tick = int(fk[i]) + path_every
            strips.append(np.array(ctx.path))
            st.append(ft[i])
            sk.append(fk[i])
    if strips:
        out.append(
            Strips("/world/tool/path", np.array(st), np.array(sk), tuple(strips), color=TOOL_PATH)
        )
    return out


# --------------------------------------------------------------------------- command


def map_command(msgs: Block | list[Command], ctx: MapContext) -> list:
    """The torque command the robot bridge receives."""
    b = as_block(msgs)
    return [Scalars("/command/tau", b["t_sim"], b["tick"], b["tau"])]


# --------------------------------------------------------------------------- telemetry

TELEMETRY_SCALARS = (
    ("/control/force/measured", "f_measured_n"),
    ("/control/force/target", "f_target_n"),
    ("/control/stiffness_scale", "stiffness_scale"),
    ("/control/k_trans", "k_trans_n_per_m"),
    ("/control/kp_force", "kp_force"),
    ("/control/friction_mu", "friction_mu"),
    ("/control/phase", "phase"),
    ("/loop/compute_us", "compute_us"),
)
TELEMETRY_VECTORS = (
    ("/control/n_target_world", "n_target_world", XYZ),
    ("/control/v_tool", "v_tool", TWIST),
    ("/control/wrench_tool", "wrench_tool", WRENCH),
    ("/control/p_ref_world", "p_ref_world", XYZ),
    ("/control/p_path_world", "p_path_world", XYZ),
    ("/control/pose_error", "pose_error", POSE_ERROR),
    ("/control/tau_computed", "tau_computed", JOINTS),
    ("/control/tau_applied", "tau_applied", JOINTS),
)


def map_telemetry(msgs: Block | list[Telemetry], ctx: MapContext) -> list:
    """Every Telemetry field; the mode as a state track with a marker at each transition."""
    b = as_block(msgs)
    t_s, ticks = b["t_sim"], b["tick"]
    out: list = [Scalars(e, t_s, ticks, b.floats(f)) for e, f in TELEMETRY_SCALARS]
    out += [Scalars(e, t_s, ticks, b[f]) for e, f, _ in TELEMETRY_VECTORS]
    changes = []
    last = ctx.last_mode
    for i, mode in enumerate(b["mode"]):
        if mode != last:
            changes.append(i)
            last = mode
    ctx.last_mode = last
    if changes:
        idx = np.array(changes)
        ct, ck = t_s[idx], ticks[idx]
        modes = tuple(b["mode"][i] for i in changes)
        out.append(States("/control/mode", ct, ck, modes))
        out.append(Scalars("/control/mode_marker", ct, ck, b.floats("stiffness_scale")[idx]))
        texts = tuple(f"controller mode: {m}" for m in modes)
        out.append(Texts("/control/mode_log", ct, ck, texts))
    ctx.last_f_target_n = float(b["f_target_n"][-1])
    mask = ticks % ctx.config.scene_every_ticks == 0
    if mask.any():
        out.append(
            Points(
                "/world/tool/reference",
                t_s[mask],
                ticks[mask],
                b["p_ref_world"][mask],
                color=(60, 200, 90),
                radius_m=0.004,
            )
        )
    return out


# --------------------------------------------------------------------------- score


def map_score(msgs: list[Score], ctx: MapContext) -> list:
    """The relative score (the sum rule the supervisor decides on, with the models' own
    references), the per-model scores; the window's force sample and its prediction.

    ``/predictor/force/*`` is the pressing force along the tool's z (−f_z of the tool-frame
    force: the tool's z points into the surface, the force is the environment's on the tool),
    the quantity of the paper's Fig. 7; ``/predictor/force_tool/*`` has all three axes.
    """
    t_s, ticks = _times(msgs, _tick_of)
    out: list = [Scalars("/predictor/score/relative", t_s, ticks, _relative_scores(msgs))]
    out.append(_series("/predictor/compute_us", t_s, ticks, msgs, "compute_us"))
    f_meas = -_column(msgs, "f_measured_tool")[:, 2]
    f_mean = -_column(msgs, "f_mean_tool")[:, 2]
    sigma = _column(msgs, "f_sigma_tool")[:, 2]
    for name, values in (
        ("measured", f_meas),
        ("mean", f_mean),
        ("upper_3sigma", f_mean + 3 * sigma),
        ("lower_3sigma", f_mean - 3 * sigma),
    ):
        out.append(Scalars(f"/predictor/force/{name}", t_s, ticks, values))
    for name, fld in (("measured", "f_measured_tool"), ("mean", "f_mean_tool")):
        out.append(_series(f"/predictor/force_tool/{name}", t_s, ticks, msgs, fld))
    out.append(_series("/predictor/force_tool/sigma", t_s, ticks, msgs, "f_sigma_tool"))
    # Per model: the set can change between scores (hot swap), so group by model name.
    rows: dict[str, dict[str, list]] = {}
    for i, m in enumerate(msgs):
        refs = m.references if m.references.size == len(m.models) else None
        for j, model in enumerate(m.models):
            r = rows.setdefault(model, {"i": [], "score": [], "weight": [], "ref": []})
            r["i"].append(i)
            r["score"].append(m.per_model[j])
            r["weight"].append(m.weights[j])
            r["ref"].append(refs[j] if refs is not None else math.nan)
    for model, r in rows.items():
        idx = np.array(r["i"])
        part = entity_part(model)
        if model not in ctx.models:
            ctx.models.add(model)
            out.append(SeriesStyle(f"/predictor/score/{part}", (model,)))
            out.append(SeriesStyle(f"/predictor/weight/{part}", (model,)))
        st, sk = t_s[idx], ticks[idx]
        out.append(Scalars(f"/predictor/score/{part}", st, sk, np.array(r["score"])))
        out.append(Scalars(f"/predictor/weight/{part}", st, sk, np.array(r["weight"])))
        refs = np.array(r["ref"])
        if np.isfinite(refs).any():
            out.append(Scalars(f"/predictor/reference/{part}", st, sk, refs))
    return out


# --------------------------------------------------------------------------- supervisor


def map_status(msgs: list[Status], ctx: MapContext) -> list:
    """The supervisor's decisions: abnormal score and its threshold, score, flags, causes."""
    t_s, ticks = _times(msgs, _tick_of)
    detecting = _column(msgs, "detecting")
    reference = np.where(detecting > 0, _column(msgs, "reference"), math.nan)
    out: list = [
        _series("/supervisor/abnormal_score", t_s, ticks, msgs, "abnormal_score"),
        _series("/supervisor/threshold", t_s, ticks, msgs, "threshold"),
        _series("/supervisor/score", t_s, ticks, msgs, "score"),
        Scalars("/supervisor/reference", t_s, ticks, reference),
        Scalars("/supervisor/detecting", t_s, ticks, detecting),
        _series("/supervisor/failsafe", t_s, ticks, msgs, "failsafe"),
    ]
    changes = []
    for i, m in enumerate(msgs):
        if m.cause != ctx.last_status_cause:
            changes.append(i)
            ctx.last_status_cause = m.cause
    if changes:
        idx = np.array(changes)
        out.append(
            Texts(
                "/supervisor/log",
                t_s[idx],
                ticks[idx],
                tuple(f"supervisor: {msgs[i].mode} ({msgs[i].cause})" for i in changes),
            )
        )
    return out


def map_mode(msgs: list[Mode], ctx: MapContext) -> list:
    """The mode the supervisor requests, as a state track from its effective tick."""
    ticks = np.array([m.effective_tick for m in msgs], dtype=np.int64)
    t_s = np.maximum(ticks * ctx.config.dt_s, [m.t_sim for m in msgs])
    states = tuple(m.mode for m in msgs)
    texts = tuple(f"mode request: {m.mode} from tick {m.effective_tick} ({m.cause})" for m in msgs)
    return [
        States("/supervisor/mode", t_s, ticks, states),
        Texts("/supervisor/log", t_s, ticks, texts),
    ]


# --------------------------------------------------------------------------- task, episode


def map_task(msgs: list[Task], ctx: MapContext) -> list:
    """The task as a document, and the surface and planned path it implies (statics)."""
    m = msgs[-1]
    rows = "\n".join(
        f"| {k} | {v} |"
        for k, v in (
            ("episode", m.episode),
            ("pattern", f"{m.pattern}, {m.size_m:g} m, {m.period_s:g} s per loop"),
            ("force", f"{m.force_n:g} N − {m.force_amplitude_n:g} N · sin(2πt / {m.period_s:g} s)"),
            ("settle", f"{m.settle_s:g} s"),
            ("anchor", np.round(m.anchor_world, 4).tolist()),
        )
    )
    doc = Document("/task", f"# Task\n\n| | |\n|---|---|\n{rows}\n")
    return [doc, *scene_statics(m, ctx.geometry)]


def map_episode(msgs: list[EpisodeEvent], ctx: MapContext) -> list:
    """Episode events: a text log, a state track per disturbance, markers, obstacles."""
    t_s, ticks = _times(msgs, _tick_of)
    out: list = []
    levels = {"disturbance_start": "WARN", "disturbance_onset": "WARN"}
    for i, m in enumerate(msgs):
        t, k = t_s[i : i + 1], ticks[i : i + 1]
        text = f"{m.event} {m.detail}".strip() + (f" (#{m.index})" if m.index >= 0 else "")
        out.append(Texts("/episode/events", t, k, (text,), levels.get(m.event, "INFO")))
        if m.index < 0:
            continue
        lane = f"/episode/disturbance/{m.index}"
        if m.event == "disturbance_start":
            out.append(States(lane, t, k, (m.detail,)))
        elif m.event == "disturbance_onset":
            out.append(States(lane, t, k, (f"{m.detail} acting",)))
        elif m.event == "disturbance_end":
            out.append(States(lane, t, k, ("",)))
        out.append(Scalars("/episode/marker", t, k, np.array([ctx.last_f_target_n])))
        obstacle = _obstacle(m, float(t[0]), ctx)
        if obstacle is not None:
            out.append(Boxes(f"/world/obstacles/{m.index}", t, k, (obstacle,)))
        elif m.event == "disturbance_end" and _is_obstacle(m, ctx):
            out.append(Boxes(f"/world/obstacles/{m.index}", t, k, (None,)))
    return out


def _is_obstacle(m: EpisodeEvent, ctx: MapContext) -> bool:
    s = ctx.scenario
    return s is not None and 0 <= m.index < len(s.disturbances) and m.detail in OBSTACLE_KINDS


def _obstacle(m: EpisodeEvent, t_s: float, ctx: MapContext):
    if m.event != "disturbance_start" or not _is_obstacle(m, ctx) or ctx.last_p_tool is None:
        return None
    dist = ctx.scenario.disturbances[m.index]
    tool = ctx.scene.robot.tool if ctx.scene is not None else ToolSpec()
    task = ctx.scenario.task
    return estimate_obstacle(dist, t_s, ctx.last_p_tool, ctx.geometry, task, tool)


OBSTACLE_KINDS = ("collision", "block")


# --------------------------------------------------------------------------- generic


def map_generic(msgs: list[Message], ctx: MapContext) -> list:
    """A registered type without its own mapping: numbers as series, text on change.

    Entities ``/<tag>/<field>``; ticks from a ``tick`` field, else ``round(t_sim / dt)``.
    Arrays whose length changes within a flush, and lists, are logged as text.
    """
    tag = msgs[0].TAG
    t_s, ticks = _times(msgs, _generic_tick(ctx.config.dt_s))
    out: list = []
    for f in dataclasses.fields(msgs[0]):
        name = f.name
        if name in _HEADER_FIELDS or name == "tick":
            continue
        values = [getattr(m, name) for m in msgs]
        entity = f"/{tag}/{name}"
        if isinstance(values[0], bool | int | float):
            out.append(Scalars(entity, t_s, ticks, np.array(values, dtype=float)))
        elif isinstance(values[0], np.ndarray) and len({v.shape for v in values}) == 1:
            out.append(Scalars(entity, t_s, ticks, np.stack(values)))
        else:
            texts = tuple(f"{name}: {_text(v)}" for v in values)
            out.append(Texts(entity, t_s, ticks, texts))
    ctx.generic_seen.add(tag)
    return out


def _text(value) -> str:
    if isinstance(value, np.ndarray):
        return str(np.round(value, 6).tolist())
    return str(value)


def _generic_tick(dt_s: float) -> Callable[[Message], int]:
    def tick(m: Message) -> int:
        t = getattr(m, "tick", None)
        return t if isinstance(t, int) else round(m.t_sim / dt_s)

    return tick


# --------------------------------------------------------------------------- the table


MAPPINGS: dict[str, Mapping] = {
    m.tag: m
    for m in (
        Mapping("state", map_state, monotonic=True),
        Mapping("command", map_command, monotonic=True),
        Mapping("telemetry", map_telemetry, monotonic=True),
        Mapping("score", map_score, monotonic=True),
        Mapping("status", map_status, key=_content),
        Mapping("mode", map_mode, key=_content),
        Mapping("task", map_task, key=_content),
        Mapping("episode", map_episode),
    )
}
"""The mapping of every message type with its own; processed in this order at each flush
(the state first: the episode's markers and obstacles use the newest force and tool position)."""


def mapping_for(tag: str) -> Mapping:
    """The mapping of a tag: its own, or the generic one for a registered type without one."""
    if tag in MAPPINGS:
        return MAPPINGS[tag]
    if tag not in MESSAGE_TYPES:
        raise KeyError(f"no message type {tag!r}")
    return Mapping(tag, map_generic)


def styles() -> list:
    """Names and colours of the series and state tracks with fixed entities (statics)."""
    out: list = [SeriesStyle(e, names) for e, _, names in (*STATE_VECTORS, *TELEMETRY_VECTORS)]
    out += [SeriesStyle(e, (f,)) for e, f in (*STATE_FLAGS, *TELEMETRY_SCALARS)]
    out += [
        SeriesStyle("/command/tau", JOINTS),
        SeriesStyle("/control/force/measured", ("measured (controller, 1 kHz)",), (MEASURED,)),
        SeriesStyle("/control/force/target", ("target",), (TARGET,), width=2.0),
        SeriesStyle("/control/stiffness_scale", ("stiffness scale",), (MEASURED,), width=2.0),
        SeriesStyle("/control/mode_marker", ("mode change",), (MARKER,), points=True),
        SeriesStyle("/episode/marker", ("disturbance event",), (DISTURBANCE,), points=True),
        SeriesStyle("/predictor/force/measured", ("measured (window)",), ((20, 20, 20),)),
        SeriesStyle("/predictor/force/mean", ("predicted mean",), (PREDICTED,), width=2.0),
        SeriesStyle("/predictor/force/upper_3sigma", ("mean + 3σ",), (BAND,)),
        SeriesStyle("/predictor/force/lower_3sigma", ("mean − 3σ",), (BAND,)),
        SeriesStyle("/predictor/force_tool/measured", XYZ),
        SeriesStyle("/predictor/force_tool/mean", XYZ),
        SeriesStyle("/predictor/force_tool/sigma", XYZ),
        SeriesStyle("/predictor/score/relative", ("sum rule",), (SCORE_SUM,), width=2.0),
        SeriesStyle("/supervisor/abnormal_score", ("abnormal score",), (MEASURED,), width=2.0),
        SeriesStyle("/supervisor/threshold", ("threshold",), (THRESHOLD,)),
    ]
    unique = {s.entity: s for s in out}  # a later, specific style replaces the plain one
    lanes = [
        StateStyle(lane, MODES, tuple(MODE_COLORS[m] for m in MODES))
        for lane in ("/control/mode", "/supervisor/mode")
    ]
    return [*unique.values(), *lanes]
