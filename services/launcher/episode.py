"""``comply eval``: run one episode with every service as a process and evaluate it.

The evaluating process hosts the Zenoh router itself and records ``state``, ``telemetry``,
``score``, ``status``, ``mode`` and the sim's episode events from the first tick on; the
services connect to it as they would to the embedded router. With a detector the predictor
scores the telemetry with the given models and the supervisor switches modes; in lockstep the
sim waits for each decision. After the episode the streams are decoded and turned into the
metrics of DESIGN.md.
"""

from __future__ import annotations

import io
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.keys import Keys
from common.messages import DecodeStats, EpisodeEvent, Mode, Score, State, Status, Telemetry
from common.scenario import Scenario, load_scenario
from common.transport import open_session, router_config
from services.controller.force_impedance import task_spec_from_message
from services.launcher.launcher import LaunchPlan, free_port, run
from services.predictor.config import SHIPPED_MODELS, PredictorConfig
from services.supervisor.evaluation import (
    EvalConfig,
    add_interaction,
    disturbance_events,
    normal_mask,
    path_distance_m,
    percentiles,
    rms,
)
from services.supervisor.task import task_message

RECORDED = ("state", "telemetry", "score", "status", "mode", "episode")
"""The keys (``Keys`` attributes) an evaluation records."""

DETECTORS = ("bigru", "force_threshold", "none")
"""``bigru``: the predictor with Bi-GRU + MDN models and the supervisor's abnormal score;
``force_threshold``: the baseline, |F − F_d| over a threshold (``services/predictor/baseline.py``)
through the same predictor and supervisor; ``none``: no predictor, the supervisor keeps
``normal`` (controller-only runs)."""


@dataclass(frozen=True)
class Detection:
    """How an episode detects anomalies.

    detector: one of :data:`DETECTORS`.
    models: the predictor's models, ``name`` or ``name@version``, comma-separated.
    models_dir: the model repository.
    rate_hz: the predictor's scoring rate [Hz]; the lockstep sim waits for a decision every
        ``round(1000 / rate_hz)`` ticks.
    score_samples: the predictor's judged samples per window (the newest k; 0: all).
    threshold: the supervisor's abnormal-score threshold (None: its config's; for
        ``force_threshold`` the baseline's ``SUPERVISOR_THRESHOLD``). A threshold given here
        is taken as calibrated for ``rate_hz`` (the supervisor's ``score_period_s``).
    force_threshold_n: the ``force_threshold`` baseline's threshold on |F − F_d| [N].
    supervisor_config: a supervisor config TOML (``comply supervisor --config``); None: its
        defaults.
    """

    detector: str = "bigru"
    models: str = SHIPPED_MODELS
    models_dir: str = "models"
    rate_hz: float = PredictorConfig.rate_hz
    score_samples: int = PredictorConfig.score_samples
    threshold: float | None = None
    force_threshold_n: float = 5.0
    supervisor_config: str | None = None

    def __post_init__(self) -> None:
        from common.errors import ConfigError

        if self.detector not in DETECTORS:
            raise ConfigError(
                f"detector {self.detector!r} is not allowed; allowed: {', '.join(DETECTORS)}"
            )
        PredictorConfig(rate_hz=self.rate_hz, score_samples=self.score_samples)  # validates

    @property
    def every_ticks(self) -> int:
        """Scoring / decision period in control ticks: the predictor's own, so the sim waits
        at exactly the ticks it scores."""
        return PredictorConfig(rate_hz=self.rate_hz).score_every_ticks

    @property
    def score_period_s(self) -> float:
        """The predictor's time between two scores [s]."""
        return PredictorConfig(rate_hz=self.rate_hz).score_period_s


NO_DETECTION = Detection(detector="none")
DEFAULT_DETECTION = Detection()
"""What ``comply eval`` and ``comply demo`` use unless told otherwise: the shipped models."""


def check_models(detection: Detection) -> None:
    """Fail before any process starts if a model of ``detection`` is not in the repository."""
    from pathlib import Path

    from common.forcemodel.repository import resolve

    if detection.detector != "bigru":
        return
    for ref in detection.models.split(","):
        resolve(Path(detection.models_dir), ref.strip())


@dataclass
class Tap:
    """A router that also records every payload of the keys it is asked for."""

    keys: Keys
    port: int = field(default_factory=free_port)
    payloads: dict[str, list[bytes]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.session = open_session(router_config(f"tcp/127.0.0.1:{self.port}"))
        self._subs = []
        for name in RECORDED:
            self.payloads[name] = []
            key = getattr(self.keys, name)
            self._subs.append(self.session.declare_subscriber(key, self._append(name)))

    def _append(self, name: str):
        store = self.payloads[name]

        def callback(sample) -> None:
            store.append(sample.payload.to_bytes())

        return callback

    def close(self) -> None:
        """Stop recording and close the router."""
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _first_per_tick(messages):
    """One message per tick: the lockstep bridge repeats a state until it is answered."""
    seen, out = set(), []
    for m in messages:
        if m.tick not in seen:
            seen.add(m.tick)
            out.append(m)
    return out


def evaluate(
    scenario,
    controller: str,
    states,
    telemetry,
    episode_summary: dict | None,
    config: EvalConfig = EvalConfig(),
    onsets_s: dict[int, float] | None = None,
) -> dict:
    """The evaluation dictionary of one episode from its decoded streams.

    onsets_s: disturbance index → sim time it first acted on the robot (the sim's
    ``disturbance_onset`` events); detection latencies are measured from it.
    """
    spec = task_spec_from_message(task_message(scenario, 0))
    t_state = np.array([s.t_sim for s in states])
    p_tool = np.array([s.p_world_tool for s in states]).reshape(-1, 3)
    f_contact = np.array([np.linalg.norm(s.wrench_tool[:3]) for s in states])
    t_tel = np.array([m.t_sim for m in telemetry])
    modes = np.array([m.mode for m in telemetry])
    f_err = np.array([m.f_measured_n - m.f_target_n for m in telemetry])
    compute_us = np.array([m.compute_us for m in telemetry])

    tel_mask = normal_mask(t_tel, scenario.disturbances, config, modes)
    mode_at_state = dict(zip((m.tick for m in telemetry), modes, strict=True))
    state_modes = np.array([mode_at_state.get(s.tick, "normal") for s in states])
    state_mask = normal_mask(t_state, scenario.disturbances, config, state_modes)
    path_d = path_distance_m(
        p_tool[state_mask], scenario.task, spec.anchor_world, spec.R_world_task, config.path_samples
    )
    summary = episode_summary or {}
    loop = {
        "mode": scenario.mode,
        "compute_us": percentiles(compute_us),
        "compute_over_1ms": int(np.sum(compute_us > 1000.0)),
    }
    if "period" in summary:
        loop["period_us"] = summary["period"]
        loop["held_ticks"] = summary.get("held_ticks")
    contact_at = {s.tick: bool(s.contact) for s in states}
    events = disturbance_events(
        scenario.disturbances,
        onsets_s or {},
        t_tel,
        modes,
        np.array([m.stiffness_scale for m in telemetry]),
        config,
        # A tick whose state was not recorded does not count as wiping; without any state
        # (nothing recorded) contact is not known and not required.
        np.array([contact_at.get(m.tick, False) for m in telemetry]) if states else None,
    )
    add_interaction(events["events"], summary.get("drags"))
    return {
        "scenario": scenario.name,
        "seed": scenario.seed,
        "mode": scenario.mode,
        "duration_s": scenario.duration_s,
        "controller": controller,
        "force_rmse_n": rms(f_err[tel_mask]),
        "path_rmse_m": rms(path_d),
        "peak_contact_force_n": float(f_contact.max()) if f_contact.size else None,
        "contact_share_normal": float(
            np.mean([s.contact for s, m in zip(states, state_mask, strict=True) if m])
        )
        if state_mask.any()
        else None,
        **events,
        "loop": loop,
        "realtime_factor": summary.get("realtime_factor"),
        "samples": {
            "states": len(states),
            "telemetry": len(telemetry),
            "ticks": summary.get("ticks"),
        },
        "models": [],
    }


@dataclass(frozen=True)
class EpisodeRecord:
    """The decoded streams of one episode run over Zenoh.

    scenario: the scenario the services ran (as loaded from the path they were given).
    controller: the controller service's control law.
    states: one :class:`State` per tick, in arrival order (the first copy of each tick).
    telemetry: one :class:`Telemetry` per tick, likewise.
    summary: the sim's ``EPISODE`` summary line, parsed, or None if it printed none.
    rejected_messages: recorded payloads that failed to decode.
    scores, statuses, modes, episode_events: the predictor's scores, the supervisor's
        decisions and modes, the sim's episode events, in arrival order.
    detection: how anomalies were detected.
    """

    scenario: Scenario
    controller: str
    states: list[State]
    telemetry: list[Telemetry]
    summary: dict | None
    rejected_messages: int
    scores: list[Score] = field(default_factory=list)
    statuses: list[Status] = field(default_factory=list)
    modes: list[Mode] = field(default_factory=list)
    episode_events: list[EpisodeEvent] = field(default_factory=list)
    detection: Detection = NO_DETECTION

    def onsets_s(self) -> dict[int, float]:
        """Disturbance index → sim time of its ``disturbance_onset``."""
        return {e.index: e.t_sim for e in self.episode_events if e.event == "disturbance_onset"}


def _also_await(services: dict[str, list[str]], name: str) -> None:
    """Make the sim wait for service ``name``'s liveliness before its first tick."""
    sim = services["sim"]
    i = sim.index("--await") + 1
    sim[i] = f"{sim[i]},{name}"


def check_controller_config(path: str | None):
    """The :class:`ControllerConfig` of TOML ``path`` (None: the defaults), or a ConfigError
    naming the file and key (checked before any service starts, so a typo does not surface as
    a controller that exits)."""
    from common.config import load_toml
    from services.controller.force_impedance import ControllerConfig

    return ControllerConfig() if path is None else load_toml(ControllerConfig, path)


def controller_config_args(path: str | None) -> list[str]:
    """The controller service's arguments for config TOML ``path`` ([] for None): the path made
    absolute, so the service need not share our working directory."""
    return [] if path is None else ["--config", str(Path(path).resolve())]


def episode_services(
    scenario_path: str,
    controller: str,
    detection: Detection,
    controller_config: str | None = None,
) -> dict[str, list[str]]:
    """The services of one episode (without the recorder) with their arguments.

    controller_config: a control-law config TOML (``comply controller --config``); None: its
    defaults.
    """
    services = {
        "sim": ["--scenario", scenario_path, "--await", "controller,supervisor"],
        "controller": ["--controller", controller],
        "supervisor": ["--scenario", scenario_path],
    }
    services["controller"] += controller_config_args(controller_config)
    if detection.detector in ("bigru", "force_threshold"):
        _also_await(services, "predictor")
        services["sim"] += ["--decision-every", str(detection.every_ticks)]
        baseline = detection.detector == "force_threshold"
        services["predictor"] = [
            "--models",
            "force_threshold" if baseline else detection.models,
            "--models-dir",
            detection.models_dir,
            "--rate-hz",
            repr(detection.rate_hz),
            "--score-samples",
            str(detection.score_samples),
            "--force-threshold-n",
            repr(detection.force_threshold_n),
        ]
        threshold = detection.threshold
        if baseline:
            from services.predictor.baseline import (
                SUPERVISOR_REFERENCE_OFFSET,
                SUPERVISOR_THRESHOLD,
            )

            if threshold is None:
                threshold = SUPERVISOR_THRESHOLD
            services["supervisor"] += ["--reference-offset", repr(SUPERVISOR_REFERENCE_OFFSET)]
        if threshold is not None:
            services["supervisor"] += ["--threshold", repr(threshold)]
        if detection.threshold is not None:  # given for this rate: no warning of another period
            services["supervisor"] += ["--score-period-s", repr(detection.score_period_s)]
    if detection.supervisor_config is not None:
        services["supervisor"] += ["--config", detection.supervisor_config]
    return services


def run_episode(
    scenario_path: str,
    controller: str = "adaptive",
    out=sys.stdout,
    robot: str = "panda",
    prefix: str = "comply",
    record_dir: str | None = None,
    detection: Detection = NO_DETECTION,
    controller_config: str | None = None,
) -> tuple[int, EpisodeRecord | None]:
    """Run one episode with every service as a process; returns (exit code, record or None).

    record_dir: also run the recorder, writing ``<record_dir>/<scenario>/recording.rrd``.
    detection: the predictor's models and rate, or :data:`NO_DETECTION`.
    controller_config: the controller's config TOML (:func:`episode_services`).
    """
    scenario = load_scenario(scenario_path)
    check_controller_config(controller_config)
    keys = Keys(robot=robot, prefix=prefix)
    tap = Tap(keys)
    services = episode_services(scenario_path, controller, detection, controller_config)
    if record_dir is not None:
        _also_await(services, "recorder")
        services["recorder"] = ["--scenario", scenario_path, "--out", record_dir]
    plan = LaunchPlan(
        services=services,
        robot=robot,
        prefix=prefix,
        port=tap.port,
        start_router=False,
    )
    try:
        code, launcher = run(plan, out=out)
    finally:
        tap.close()
    if code != 0:
        return code, None
    summary = None
    for line in launcher.lines_of("sim"):
        if line.startswith("EPISODE "):
            summary = json.loads(line[len("EPISODE ") :])
    stats = DecodeStats()
    states = _first_per_tick(
        m for p in tap.payloads["state"] if (m := stats.decode(State, p)) is not None
    )
    telemetry = _first_per_tick(
        m for p in tap.payloads["telemetry"] if (m := stats.decode(Telemetry, p)) is not None
    )

    def decoded(name, cls):
        return [m for p in tap.payloads[name] if (m := stats.decode(cls, p)) is not None]

    return 0, EpisodeRecord(
        scenario,
        controller,
        states,
        telemetry,
        summary,
        stats.total_rejected,
        scores=decoded("score", Score),
        statuses=decoded("status", Status),
        modes=decoded("mode", Mode),
        episode_events=decoded("episode", EpisodeEvent),
        detection=detection,
    )


def evaluate_record(record: EpisodeRecord, config: EvalConfig = EvalConfig()) -> dict:
    """The evaluation of a recorded episode: DESIGN.md's metrics plus the detection's."""
    result = evaluate(
        record.scenario,
        record.controller,
        record.states,
        record.telemetry,
        record.summary,
        config,
        onsets_s=record.onsets_s(),
    )
    result["rejected_messages"] = record.rejected_messages
    d = record.detection
    result["detector"] = d.detector
    result["models"] = sorted({m for s in record.scores for m in s.models})
    if d.detector != "none":
        compute = np.array([s.compute_us for s in record.scores])
        result["predictor"] = {
            "rate_hz": d.rate_hz,
            "score_samples": d.score_samples,
            "scores": len(record.scores),
            "compute_us": percentiles(compute),
        }
        thresholds = sorted({st.threshold for st in record.statuses})
        result["threshold"] = thresholds[0] if len(thresholds) == 1 else thresholds
        result["failsafe_decisions"] = sum(st.failsafe for st in record.statuses)
        a = [st.abnormal_score for st in record.statuses if st.detecting]
        result["min_abnormal_score"] = float(min(a)) if a else None
        result["transitions"] = [
            {"t_s": round(m.effective_tick * 1e-3, 3), "mode": m.mode, "cause": m.cause}
            for prev, m in zip([None, *record.modes], record.modes, strict=False)
            if prev is None or m.mode != prev.mode
        ]
    return result


def run_eval(
    scenario_path: str,
    controller: str = "adaptive",
    out=sys.stdout,
    robot: str = "panda",
    prefix: str = "comply",
    record_dir: str | None = None,
    detection: Detection = NO_DETECTION,
    controller_config: str | None = None,
) -> tuple[int, dict | None]:
    """Run and evaluate one episode; returns (exit code, evaluation or None).

    record_dir: also record the episode with the recorder (see :func:`run_episode`).
    controller_config: the controller's config TOML; the evaluation names it.
    """
    code, record = run_episode(
        scenario_path,
        controller,
        out=out,
        robot=robot,
        prefix=prefix,
        record_dir=record_dir,
        detection=detection,
        controller_config=controller_config,
    )
    if record is None:
        return code, None
    result = evaluate_record(record)
    result["controller_config"] = controller_config
    return 0, result


def print_evaluation(result: dict, out=sys.stdout) -> None:
    """The evaluation as a short human-readable table."""

    def num(v, fmt):
        return "—" if v is None else format(v, fmt)

    compute = result["loop"]["compute_us"]
    rows = [
        ("scenario", f"{result['scenario']} (seed {result['seed']}, {result['mode']})"),
        ("controller", result["controller"]),
        ("force RMSE, normal phases", f"{num(result['force_rmse_n'], '.3f')} N"),
        (
            "path RMSE, normal phases",
            f"{num(None if result['path_rmse_m'] is None else result['path_rmse_m'] * 1e3, '.2f')}"
            " mm",
        ),
        ("peak contact force", f"{num(result['peak_contact_force_n'], '.1f')} N"),
        (
            "controller compute p50/p99",
            f"{num(compute['p50'], '.0f')} / {num(compute['p99'], '.0f')} µs",
        ),
        ("realtime factor", num(result["realtime_factor"], ".2f")),
    ]
    if result.get("detector", "none") != "none":
        rows.append(("models", ", ".join(result["models"]) or "—"))
        rows.append(("false alarms", str(result["false_alarms"])))
        rows.append(("stiffness drop (median)", f"{num(result['stiffness_drop_ms'], '.0f')} ms"))
        rows.append(("resumed at the end", str(result["resumed"])))
    for e in result["events"]:
        if e["detected_s"] is None:
            det = "not detected" if result.get("detector", "none") != "none" else "no detector"
        else:
            det = (
                f"detected {e['detected_s']:.3f} s, {num(e['latency_ms'], '.0f')} ms after "
                f"onset; compliant after {num(e['stiffness_drop_ms'], '.0f')} ms; resumed "
                + ("—" if e["resumed_s"] is None else f"{e['resumed_s']:.2f} s")
            )
        rows.append((f"{e['kind']} at {e['at_s']:.1f} s", det))
        if e.get("interaction_force_n") is not None:
            rows.append(
                (
                    "  pulled with",
                    f"{e['interaction_force_n']:.1f} N mean, "
                    f"{e['peak_interaction_force_n']:.1f} N peak",
                )
            )
    width = max(len(k) for k, _ in rows)
    print("\nevaluation", file=out)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}", file=out)


def main(args) -> int:
    """``comply eval``."""
    from common.errors import ComplyError
    from services.cli import detection_from_args

    try:
        load_scenario(args.scenario)
        check_controller_config(args.controller_config)
        detection = detection_from_args(args)
        check_models(detection)
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if "no model" in str(exc):
            print(
                "hint: train the models (see models/README.md) or pass --detector none",
                file=sys.stderr,
            )
        return 2
    log = sys.stdout if args.verbose else io.StringIO()
    code, result = run_eval(
        args.scenario,
        args.controller,
        out=log,
        record_dir=args.record,
        detection=detection,
        controller_config=args.controller_config,
    )
    if result is None:
        if not args.verbose:
            print(log.getvalue(), file=sys.stderr)
        return code
    text = json.dumps(result, indent=2)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    print(text)
    return 0
