"""Episode metrics of DESIGN.md ("Evaluation output"), computed from recorded streams.

Pure functions over arrays: they know nothing of Zenoh. Definitions:
- normal phases: from ``warmup_s`` (settling and the first approach) on, outside every
  disturbance window extended by ``after_disturbance_s`` (the recovery), and, where telemetry
  says so, in mode ``normal``.
- force_rmse_n: RMS of (measured − target) force along the target direction (telemetry).
- path_rmse_m: RMS distance of the tool point from the pattern's path, measured in the task
  plane (the normal direction belongs to the force task); nearest point of the closed path.
- peak_contact_force_n: largest |f| of the F/T wrench over the whole episode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.config import check, setting
from common.messages import TELEMETRY_LIMITS
from common.pattern import pattern_uv


@dataclass(frozen=True)
class EvalConfig:
    """Windows of the evaluation.

    warmup_s: time from the episode start excluded from normal phases [s].
    wiping_warmup_s: ... and time from the start of the pattern (its phase leaving 0, after a
        planned approach and the settling) [s]; at the default start the same moment.
    after_disturbance_s: time after a disturbance's end still excluded [s].
    path_samples: points on the closed path for the nearest-point distance.
    detect_after_s: a switch to adaptive up to this long after a disturbance's end still
        counts as its detection [s] (a lost contact is noticed when the surface comes back).
    """

    warmup_s: float = setting(2.0, ge=0, unit="s")
    wiping_warmup_s: float = setting(1.0, ge=0, unit="s")
    after_disturbance_s: float = setting(5.0, ge=0, unit="s")
    path_samples: int = setting(2000, ge=16, le=1_000_000)
    detect_after_s: float = setting(0.5, ge=0, unit="s")

    def __post_init__(self) -> None:
        check(self)


def normal_mask(
    t_s: np.ndarray,
    disturbances,
    config: EvalConfig = EvalConfig(),
    modes: np.ndarray | None = None,
    wiping_start_s: float | None = None,
) -> np.ndarray:
    """Boolean mask (N,) of the samples at times ``t_s`` (N,) that lie in normal phases;
    ``wiping_start_s``: when the pattern started (None: not known, ``warmup_s`` alone)."""
    t = np.asarray(t_s, dtype=float)
    mask = t >= config.warmup_s
    if wiping_start_s is not None:
        mask &= t >= wiping_start_s + config.wiping_warmup_s
    for d in disturbances:
        mask &= ~((t >= d.at_s) & (t < d.end_s + config.after_disturbance_s))
    if modes is not None:
        mask &= np.asarray(modes) == "normal"
    return mask


def rms(x: np.ndarray) -> float | None:
    """Root mean square, or None for no samples."""
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def path_distance_m(
    p_world: np.ndarray,
    task,
    anchor_world: np.ndarray,
    R_world_task: np.ndarray,
    samples: int = 2000,
) -> np.ndarray:
    """In-plane distance (N,) [m] of points ``p_world`` (N, 3) from the task's closed path."""
    phase = np.linspace(0.0, 2.0 * np.pi, samples, endpoint=False)
    uv_path = pattern_uv(task.pattern, task.size_m, phase)  # (S, 2)
    rel = np.asarray(p_world, dtype=float) - anchor_world  # (N, 3)
    uv = rel @ R_world_task[:, :2]  # (N, 2): coordinates in the task plane
    out = np.empty(len(uv))
    for i in range(0, len(uv), 2048):  # chunks keep the (n, S, 2) temporary small
        d = uv[i : i + 2048, None, :] - uv_path[None, :, :]
        out[i : i + 2048] = np.sqrt((d * d).sum(axis=-1)).min(axis=1)
    return out


def percentiles(values: np.ndarray) -> dict[str, float | None]:
    """p50 / p99 / max of ``values``."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(v, 50)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
    }


COMPLIANT_SCALE = 0.02  # stiffness ≤ 2 % of max counts as compliant (paper, Fig. 7)
FULL_SCALE = 0.999  # stiffness back at max


@dataclass(frozen=True)
class ModeSwitch:
    """The controller entering ``mode`` at telemetry time ``t_s`` [s]."""

    t_s: float
    mode: str


def mode_switches(t_s: np.ndarray, modes: np.ndarray) -> list[ModeSwitch]:
    """Where the controller's applied mode (telemetry, (N,)) changes; the first sample's mode
    counts as a switch only if it is not ``normal``."""
    out = []
    prev = "normal"
    for t, m in zip(np.asarray(t_s, dtype=float), modes, strict=True):
        if m != prev:
            out.append(ModeSwitch(float(t), str(m)))
            prev = m
    return out


def _first(
    t_s: np.ndarray, mask: np.ndarray, after_s: float, before_s: float = math.inf
) -> float | None:
    idx = np.flatnonzero(mask & (t_s >= after_s) & (t_s < before_s))
    return float(t_s[idx[0]]) if idx.size else None


def add_interaction(events: list[dict], drags: list[dict] | None) -> None:
    """Put the sim's drag figures (its ``EPISODE`` summary's ``drags``) into the drag events:
    ``interaction_force_n`` (mean force of the drag on the tool over its window),
    ``peak_interaction_force_n`` and ``max_displacement_m`` (how far the tool went from where
    it was grabbed); None where the summary has none (a sim on another host)."""
    by_index = {d["index"]: d for d in drags or []}
    for i, e in enumerate(events):
        if e["kind"] != "drag":
            continue
        d = by_index.get(i, {})
        e["interaction_force_n"] = d.get("mean_force_n")
        e["peak_interaction_force_n"] = d.get("peak_force_n")
        e["max_displacement_m"] = d.get("max_displacement_m")


def disturbance_events(
    disturbances,
    onsets_s: dict[int, float],
    t_s: np.ndarray,
    modes: np.ndarray,
    stiffness_scale: np.ndarray,
    config: EvalConfig = EvalConfig(),
    contact: np.ndarray | None = None,
) -> dict:
    """Events, false alarms and recovery of one episode, from the controller's telemetry.

    disturbances: the scenario's list; onsets_s: index → time it first acted on the robot (the
    sim's ``disturbance_onset``; falls back to ``at_s``); t_s, modes, stiffness_scale (N,):
    telemetry time, applied mode and adaptation factor; contact (N,): whether the sponge
    touched the surface at each of those ticks (``State.contact``; None: not known).

    - detected_s: first switch to ``adaptive`` in [at_s, end_s + detect_after_s); latency_ms
      from the onset.
    - compliant_s: first time from detection on with stiffness ≤ 2 % of max.
    - resumed_s: first time from the disturbance's end on in mode ``normal`` at full
      stiffness and, if ``contact`` is given, with the sponge on the surface — wiping again,
      not stiff in the air — before the next disturbance starts (None: not resumed in
      between).
    - false alarms: switches to ``adaptive`` outside every [at_s, end_s + after_disturbance_s)
      (the controller's applied mode; :func:`decision_false_alarms` counts the supervisor's
      decisions, whatever the controller did with them).
    - compliant_without_cause_s: telemetry time outside those windows, after ``warmup_s``,
      with the stiffness below full: how long the robot was softer than it had cause to be.
    """
    t = np.asarray(t_s, dtype=float)
    modes = np.asarray(modes)
    scale = np.asarray(stiffness_scale, dtype=float)
    wiping = np.ones(t.shape, dtype=bool) if contact is None else np.asarray(contact, dtype=bool)
    if wiping.shape != t.shape:
        raise ValueError(f"contact has {wiping.shape} samples for {t.shape} telemetry times")
    to_adaptive = [s.t_s for s in mode_switches(t, modes) if s.mode == "adaptive"]
    events = []
    for i, d in enumerate(disturbances):
        onset = onsets_s.get(i)
        hits = [x for x in to_adaptive if d.at_s <= x < d.end_s + config.detect_after_s]
        detected = hits[0] if hits else None
        ref = onset if onset is not None else d.at_s
        compliant = None if detected is None else _first(t, scale <= COMPLIANT_SCALE, detected)
        later = [x.at_s for x in disturbances if x.at_s >= d.end_s]
        resumed = _first(
            t,
            (modes == "normal") & (scale >= FULL_SCALE) & wiping,
            d.end_s,
            min(later, default=math.inf),
        )
        events.append(
            {
                "kind": d.kind,
                "at_s": d.at_s,
                "onset_s": onset,
                "end_s": d.end_s,
                "detected_s": detected,
                "latency_ms": None if detected is None else round((detected - ref) * 1e3, 1),
                "compliant_s": compliant,
                "stiffness_drop_ms": None
                if compliant is None
                else round((compliant - detected) * 1e3, 1),
                "resumed_s": resumed,
            }
        )
    false = [x for x in to_adaptive if not _in_disturbance(x, disturbances, config)]
    drops = [e["stiffness_drop_ms"] for e in events if e["stiffness_drop_ms"] is not None]
    resumed = bool(len(t) and modes[-1] == "normal" and scale[-1] >= FULL_SCALE)
    return {
        "events": events,
        "false_alarms": len(false),
        "false_alarm_s": [round(x, 3) for x in false],
        "compliant_without_cause_s": compliant_without_cause_s(t, scale, disturbances, config),
        "stiffness_drop_ms": float(np.median(drops)) if drops else None,
        "resumed": resumed,
    }


def _in_disturbance(t_s: float, disturbances, config: EvalConfig) -> bool:
    """``t_s`` lies in a disturbance's window extended by the recovery,
    [at_s, end_s + after_disturbance_s)."""
    return any(d.at_s <= t_s < d.end_s + config.after_disturbance_s for d in disturbances)


def acted(event: dict) -> bool:
    """The disturbance of an evaluated event (:func:`disturbance_events`) acted on the robot:
    an obstacle that the tool never touched (no onset: the pattern turned before reaching it)
    did not, and is neither a detection nor a miss."""
    return event.get("onset_s") is not None or event["kind"] not in ("collision", "block")


def decision_false_alarms(
    switches: list[ModeSwitch], disturbances, config: EvalConfig = EvalConfig()
) -> list[float]:
    """The times [s] of the supervisor's switches to ``adaptive`` (its ``Mode`` transitions,
    in order) outside every disturbance's window extended by the recovery: the detector's
    false alarms, whether or not the controller applied them (a fixed-gain controller ignores
    modes)."""
    return [
        s.t_s
        for s in switches
        if s.mode == "adaptive" and not _in_disturbance(s.t_s, disturbances, config)
    ]


def false_alarm_origins(
    switches: list[ModeSwitch], disturbances, config: EvalConfig = EvalConfig()
) -> list[str]:
    """The mode each of :func:`decision_false_alarms`' switches left, in the same order:
    ``normal`` (the detector stopped stiff wiping) or ``recovery`` (it interrupted a return to
    stiffness). The first switch leaves ``normal``."""
    out, prev = [], "normal"
    for s in switches:
        if s.mode == "adaptive" and not _in_disturbance(s.t_s, disturbances, config):
            out.append(prev)
        prev = s.mode
    return out


def compliant_without_cause_s(
    t_s: np.ndarray, stiffness_scale: np.ndarray, disturbances, config: EvalConfig = EvalConfig()
) -> float:
    """Telemetry time [s] after ``warmup_s`` and outside every disturbance's window extended
    by the recovery during which the stiffness was below full (``FULL_SCALE``); each sample
    counts the interval to the next one (the last none)."""
    t = np.asarray(t_s, dtype=float)
    if t.size < 2:
        return 0.0
    soft = np.asarray(stiffness_scale, dtype=float)[:-1] < FULL_SCALE
    outside = normal_mask(t[:-1], disturbances, config)
    return round(float(np.sum(np.diff(t)[soft & outside])), 3)


def limit_ticks(limits: np.ndarray) -> dict[str, int]:
    """Per joint limit (``TELEMETRY_LIMITS``), the ticks it acted on, from the telemetry's
    ``limits`` bits (N,)."""
    bits = np.asarray(limits, dtype=np.int64)
    return {name: int(np.count_nonzero(bits & bit)) for name, bit in TELEMETRY_LIMITS.items()}
