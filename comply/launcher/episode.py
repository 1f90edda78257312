"""``comply eval``: run one episode with every service as a process and evaluate it.

The sim hosts the run's Zenoh router (``comply sim --host-router``, the run's credentials and access
control); the evaluating process connects to it first and records ``state``, ``telemetry``,
``score``, ``status``, ``mode`` and the sim's episode events from the first tick on; the other
services connect to it as they would to the embedded router. With a detector the predictor scores
the telemetry with the given models and the supervisor switches modes; in lockstep the sim waits for
each decision. Each payload is decoded as it arrives into the compact columns of ``streams.py``
(memory taken when the episode starts, not growing with it), checked against the episode's clock;
after the episode those are turned into the metrics (``docs/supervisor.md``).

Its outputs are checked before any service starts (``outputs.py``). An episode cut short — a
service that exits, SIGINT or SIGTERM — is still evaluated up to where it ran, marked
``"complete": false`` with the reason; the exit codes are :data:`EXIT_REFUSED` and the others
below (``docs/eval.md``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import signal
import sys
import tempfile
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.auth import RunCredentials, load_credentials
from common.errors import ComplyError
from common.keys import Keys
from common.messages import BATCH_MAX_ROWS, InvalidMessage, batch_rows
from common.process import (
    ENV_CPUS,
    ENV_RT_CPUS,
    check_cpus_env,
    lockstep_cpus_env,
    off_the_1khz_path,
    rt_priority_from_env,
)
from common.robot import scenario_robot
from common.scenario import (
    Scenario,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
    scenario_toml,
)
from common.task_spec import task_spec_from_message
from common.transport import embedded_config, free_port, open_session, router_config
from comply.config import load, service_args
from comply.evaluation import (
    EvalConfig,
    ModeSwitch,
    add_interaction,
    decision_false_alarms,
    disturbance_events,
    false_alarm_origins,
    limit_ticks,
    normal_mask,
    path_distance_m,
    percentiles,
    rms,
)
from comply.launcher.detection import (
    BASELINES,
    CONTROLLERS,
    NO_DETECTION,
    Detection,
    check_models,
    config_arg,
    detection_args,
    detection_from_args,
)
from comply.launcher.launcher import Launcher, LaunchPlan
from comply.launcher.outputs import check_outputs, recording_status
from comply.launcher.progress import EpisodeProgress
from comply.launcher.streams import (
    EpisodeStreams,
    ScoreSummary,
    StateColumns,
    StatusSummary,
    TelemetryColumns,
    Transition,
    tick_period_s,
)
from services.predictor.baseline import SUPERVISOR_REFERENCE_OFFSET, SUPERVISOR_THRESHOLD
from services.recorder.recording_id import run_dir
from services.supervisor.task import task_message

RECORDED = ("state", "telemetry", "score", "status", "mode", "episode")
"""The streams an evaluation records, each from the key of its name (a ``Keys`` attribute) but
the states, which come in the bridge's log (:data:`RECORDED_KEYS`)."""

RECORDED_KEYS = {name: name for name in RECORDED} | {"state": "state_log"}
"""Stream → the ``Keys`` attribute of its key."""


@dataclass
class Tap:
    """A router that also records what arrives on the keys an evaluation records (:data:`RECORDED`);
    with ``host=False`` a client of the router on ``port`` instead (``comply eval``: the sim
    hosts it), connected by :meth:`connect`.

    streams: decodes each payload on arrival and keeps only what the evaluation needs
        (:class:`~comply.launcher.streams.EpisodeStreams`; ``comply eval``).
    payloads: without ``streams``, every payload by stream name, a batch as its rows (for
        tests that look at the raw streams of a short episode; this grows with the episode).
    """

    keys: Keys
    port: int = field(default_factory=free_port)
    payloads: dict[str, list[bytes]] = field(default_factory=dict)
    streams: EpisodeStreams | None = None
    auth: RunCredentials | None = field(default_factory=RunCredentials.create)
    host: bool = True

    def __post_init__(self) -> None:
        self.session = None
        self._subs = []
        if self.host:
            self.session = open_session(
                router_config(f"tcp/127.0.0.1:{self.port}", self.auth, self.keys.prefix)
            )
            self._subscribe()

    def connect(self) -> None:
        """Connect to the router on ``port`` (as the recorder's role: it only listens) and
        subscribe."""
        credentials = (
            None if self.auth is None else load_credentials(self.auth.role_file("recorder"))
        )
        self.session = open_session(embedded_config(f"tcp/127.0.0.1:{self.port}", credentials))
        self._subscribe()

    def _subscribe(self) -> None:
        for name in RECORDED:
            key = getattr(self.keys, RECORDED_KEYS[name])
            # Zenoh runs each callback on a thread of its own (not the router's): the
            # evaluation's decoding is not the 1 kHz path, whatever this process's priority.
            callback = off_the_1khz_path(self._callback(name))
            self._subs.append(self.session.declare_subscriber(key, callback))

    def _callback(self, name: str):
        if self.streams is not None:
            return self.streams.adder(name)
        store = self.payloads.setdefault(name, [])

        def callback(sample) -> None:
            payload = sample.payload.to_bytes()
            try:
                store.extend(batch_rows(payload))
            except InvalidMessage:  # a batch that is not well-formed: kept as it came
                store.append(payload)

        return callback

    def close(self) -> None:
        """Stop recording and close the router (or the session to it)."""
        for s in self._subs:
            s.undeclare()
        if self.session is not None:
            self.session.close()
        if self.auth is not None:
            self.auth.remove()


def evaluate(
    scenario,
    controller: str,
    states: StateColumns,
    telemetry: TelemetryColumns,
    episode_summary: dict | None,
    config: EvalConfig = EvalConfig(),
    onsets_s: dict[int, float] | None = None,
) -> dict:
    """The evaluation dictionary of one episode from its decoded streams.

    states, telemetry: one per tick (any number of ticks: an episode cut short has fewer, and
    none at all is evaluated too); episode_summary: the sim's ``EPISODE`` line, or None.
    onsets_s: disturbance index → sim time it first acted on the robot (the sim's
    ``disturbance_onset`` events); detection latencies are measured from it.
    """
    spec = task_spec_from_message(task_message(scenario, 0))
    t_state = states.t_sim
    p_tool = states.p_world_tool
    t_tel = telemetry.t_sim
    modes = telemetry.mode
    f_err = telemetry.f_error_n
    compute_us = telemetry.compute_us

    wiping = telemetry.wiping_start_s
    tel_mask = normal_mask(t_tel, scenario.disturbances, config, modes, wiping)
    state_modes = telemetry.mode_at(states.tick)  # "normal" where the tick has no telemetry
    state_mask = normal_mask(t_state, scenario.disturbances, config, state_modes, wiping)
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
    for key in ("command_age", "command_sent_after", "command_taken_after", "first_command_wait_s"):
        if key in summary:  # the sim's (realtime: ages, and how long after its state each came)
            loop[key] = summary[key]
    if "commands_late" in summary:
        loop["commands_late"] = summary["commands_late"]
    # A tick whose state was not recorded does not count as wiping; without any state
    # (nothing recorded) contact is not known and not required.
    contact, _ = states.contact_at(telemetry.tick)
    events = disturbance_events(
        scenario.disturbances,
        onsets_s or {},
        t_tel,
        modes,
        telemetry.stiffness_scale,
        config,
        contact if len(states) else None,
    )
    add_interaction(events["events"], summary.get("drags"))
    speed = states.joint_speed_shares()
    return {
        "scenario": scenario.name,
        "seed": scenario.seed,
        "mode": scenario.mode,
        "duration_s": scenario.duration_s,
        "controller": controller,
        "force_rmse_n": rms(f_err[tel_mask]),
        "path_rmse_m": rms(path_d),
        "peak_contact_force_n": states.peak_force_n,
        "joint_speed_share_max": float(np.max(speed)) if speed.size else None,
        "joint_speed_over_limit_ticks": int(np.sum(speed > 1.0)),
        "limit_ticks": limit_ticks(telemetry.limits),
        "wiping_start_s": wiping,
        "contact_share_normal": float(np.mean(states.contact[state_mask]))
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
    """What was kept of one episode run over Zenoh (``streams.py``: decoded on arrival).

    scenario: the scenario the services ran (as loaded from the path they were given).
    controller: the controller service's control law.
    states, telemetry: the first state / telemetry of each tick, in tick order, as columns.
    summary: the sim's ``EPISODE`` summary line, parsed, or None if it printed none.
    rejected_messages: payloads not used: failed to decode, or beyond the episode's clock.
    scores, statuses: what the evaluation uses of the predictor's scores and the supervisor's
        decisions; transitions: the supervisor's mode changes, in arrival order; onsets:
        disturbance index → sim time of its ``disturbance_onset``.
    detection: how anomalies were detected.
    complete: the episode ran to its end (the sim exited with 0, nothing else died, no signal);
        incomplete_reason: why not (None when complete).
    recording: with the recorder, ``{"ok", "path", "error"}`` (:func:`recording_status`);
        None without.
    """

    scenario: Scenario
    controller: str
    states: StateColumns
    telemetry: TelemetryColumns
    summary: dict | None
    rejected_messages: int
    scores: ScoreSummary = field(default_factory=ScoreSummary)
    statuses: StatusSummary = field(default_factory=StatusSummary)
    transitions: list[Transition] = field(default_factory=list)
    onsets: dict[int, float] = field(default_factory=dict)
    detection: Detection = NO_DETECTION
    complete: bool = True
    incomplete_reason: str | None = None
    recording: dict | None = None

    def onsets_s(self) -> dict[int, float]:
        """Disturbance index → sim time of its ``disturbance_onset``."""
        return dict(self.onsets)

    @classmethod
    def from_streams(
        cls, streams: EpisodeStreams, scenario: Scenario, controller: str, **kw
    ) -> EpisodeRecord:
        """The record of what ``streams`` kept; ``kw``: the other fields (summary, ...)."""
        return cls(
            scenario,
            controller,
            streams.states(),
            streams.telemetry(),
            kw.pop("summary", None),
            streams.rejected,
            scores=streams.scores(),
            statuses=streams.statuses(),
            transitions=streams.transitions(),
            onsets=streams.onsets_s(),
            **kw,
        )


def _also_await(services: dict[str, list[str]], name: str) -> None:
    """Make the sim wait for service ``name``'s liveliness before its first tick."""
    sim = services["sim"]
    i = sim.index("--await") + 1
    sim[i] = f"{sim[i]},{name}"


def telemetry_every(score_every_ticks: int) -> int:
    """The controller's telemetry batch for a predictor that scores every ``score_every_ticks``
    ticks: that period, or its largest divisor a batch can hold (``BATCH_MAX_ROWS``), so that
    every due tick's telemetry goes out with the command of that tick."""
    return max(
        n
        for n in range(1, min(score_every_ticks, BATCH_MAX_ROWS) + 1)
        if score_every_ticks % n == 0
    )


def episode_services(
    scenario_path: str,
    controller: str,
    detection: Detection,
    config_file: str | None = None,
    realtime: bool = False,
) -> dict[str, list[str]]:
    """The services of one episode (without the recorder) with their arguments.

    config_file: the configuration file (``comply.toml``) every service reads its table of;
    None: their defaults. The options derived from ``detection`` override its keys.
    realtime: the scenario runs in realtime: the sim does not wait for the supervisor's
    decisions (no ``--decision-every``).
    """
    services = {
        "sim": ["--scenario", scenario_path, "--await", "controller,supervisor"],
        "controller": ["--controller", controller],
        "supervisor": ["--scenario", scenario_path],
    }
    for args in services.values():
        args += service_args(config_file)
    robot = scenario_robot(load_scenario(scenario_path))  # the scenario's arm, for every model
    described = ["--description", str(robot.source)]
    services["controller"] += described
    if detection.detector in ("bigru", *BASELINES):
        _also_await(services, "predictor")
        if not realtime:
            services["sim"] += ["--decision-every", str(detection.score_every_ticks)]
        every = detection.score_every_ticks
        services["controller"] += ["--telemetry-every", str(telemetry_every(every))]
        baseline = detection.detector in BASELINES
        services["predictor"] = [
            "--models",
            detection.detector if baseline else detection.models,
            "--models-dir",
            detection.models_dir,
            "--score-every-ticks",
            str(detection.score_every_ticks),
            "--score-samples",
            str(detection.score_samples),
            "--force-threshold-n",
            repr(detection.force_threshold_n),
            "--momentum-threshold-nm",
            repr(detection.momentum_threshold_nm),
        ]
        threshold = detection.threshold
        if baseline:
            if threshold is None:
                threshold = SUPERVISOR_THRESHOLD
            services["supervisor"] += ["--reference-offset", repr(SUPERVISOR_REFERENCE_OFFSET)]
        if threshold is not None:
            services["supervisor"] += ["--threshold", repr(threshold)]
        if detection.threshold is not None:  # given for this schedule: no warning of another
            services["supervisor"] += ["--score-every-ticks", str(detection.score_every_ticks)]
    if "predictor" in services:
        services["predictor"] += service_args(config_file) + described
    return services


EXIT_REFUSED = 2
"""``comply eval`` refused before starting anything: a bad scenario, config, model or output."""
EXIT_INCOMPLETE = 3
"""The episode did not run to its end: a service exited (or did not start); the evaluation of
what ran is printed and written, ``"complete": false``."""
EXIT_RECORDING = 4
"""The episode ran to its end, but the recorder did not write it (``"recording"``)."""
EXIT_JSON = 5
"""The ``--json`` file could not be written after all (the evaluation is still printed)."""
# SIGINT / SIGTERM to ``comply eval``: 128 + the signal's number (130 / 143), the evaluation of
# what ran printed and written, ``"complete": false``.

STOP_GRACE_S = 5.0
"""After the episode each service has this long to exit on SIGINT before SIGTERM [s]."""
RECORDER_CLOSE_S = 60.0
"""The same with the recorder: closing a long recording (its footer, the joined file) takes
longer, and it is one of the outputs asked for (a 10-minute one was killed after 5 s) [s]."""


class Interrupts:
    """SIGINT and SIGTERM while an episode runs: the first one stops it, none kills the process.

    Within :meth:`armed` (the episode) the first signal raises KeyboardInterrupt in the main
    thread, so the episode stops and what ran is evaluated; any other signal (while the
    services are stopped, the evaluation computed and written) is only noted. The handlers are
    installed by ``with Interrupts()`` (in the main thread only; elsewhere it does nothing).
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._armed = False
        self._saved: dict[int, object] = {}

    def __enter__(self) -> Interrupts:
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._saved[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._saved.items():
            signal.signal(s, handler)
        self._saved.clear()

    def _handle(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
        if self._armed:
            self._armed = False
            raise KeyboardInterrupt

    @contextmanager
    def armed(self):
        """The episode: the first signal (or one that came already) stops it."""
        if self.signum is not None:
            raise KeyboardInterrupt
        self._armed = True
        try:
            yield
        finally:
            self._armed = False


def _when(t_s: float | None) -> str:
    return "before the first tick" if t_s is None else f"at t_sim {t_s:.3f} s"


def _exited(launcher: Launcher) -> tuple[str, int] | None:
    """The first service (in the launcher's order, as ``Launcher.wait``) that exited, unless it
    is the sim ending the episode with 0."""
    for c in launcher.children:
        code = c.proc.poll()
        if code is not None and not (c.name == "sim" and code == 0):
            return c.name, code
    return None


def scenario_in_mode(scenario: Scenario, mode: str, folder: Path) -> Path:
    """A copy of ``scenario`` with ``mode`` (``lockstep`` / ``realtime``) as a TOML file in
    ``folder`` (named after the scenario), for every service to load alike; the copy loads back
    as the same scenario but for its mode."""
    data = scenario_to_dict(scenario)
    data["mode"] = mode
    wanted = scenario_from_dict(data)  # a ScenarioError naming the key for a bad mode
    path = folder / f"{scenario.name}.toml"
    path.write_text(scenario_toml(data), encoding="utf-8")
    if load_scenario(path) != dataclasses.replace(scenario, mode=wanted.mode):
        raise ComplyError(f"{path}: the {mode} copy of {scenario.source} does not load back")
    return path


def cut_scenario(path: Path, duration_s: float | None, folder: Path) -> Path:
    """The scenario at ``path``, cut to ``duration_s`` [s] (None: as it is; disturbances that
    would not end within it dropped), written into ``folder``."""
    if duration_s is None:
        return path
    data = scenario_to_dict(load_scenario(path))
    data["duration_s"] = float(duration_s)
    data["disturbances"] = [
        d for d in data["disturbances"] if d["at_s"] + d["duration_s"] <= duration_s
    ]
    scenario_from_dict(data)  # a ScenarioError naming the key if the cut is not a scenario
    out = folder / f"{data['name']}.toml"
    out.write_text(scenario_toml(data), encoding="utf-8")
    return out


def run_episode(
    scenario_path: str,
    controller: str = "adaptive",
    out=sys.stdout,
    robot: str = "panda",
    prefix: str = "comply",
    record_dir: str | None = None,
    detection: Detection = NO_DETECTION,
    config_file: str | None = None,
    dataset: bool = False,
    interrupts: Interrupts | None = None,
    auth: RunCredentials | None = None,
    port: int = 0,
    mode: str | None = None,
    cpu_layout: bool = True,
    progress=None,
) -> tuple[int, EpisodeRecord]:
    """Run one episode with every service as a process; returns (exit code, record).

    The record is there whether or not the episode ran to its end: exit code 0 and
    ``record.complete`` when it did; :data:`EXIT_INCOMPLETE` when a service exited early or
    did not start, 128 + the signal's number on SIGINT / SIGTERM (see :class:`Interrupts`),
    with ``record.incomplete_reason`` saying which, and the streams up to there.

    record_dir: also run the recorder, writing ``<record_dir>/<scenario>/recording.rrd``;
        ``record.recording`` says whether it did (:func:`outputs.recording_status`).
    detection: the predictor's models and rate, or :data:`NO_DETECTION`.
    config_file: the configuration file of every service (:func:`episode_services`).
    dataset: also keep what ``comply collect``'s datasets need (``collect.episode_dataset``).
    interrupts: the caller's :class:`Interrupts` (entered); None: its own, for this episode.
    auth: the run's credentials, which the router this process hosts admits (None: fresh ones,
        deleted at the end); a caller that passes them can let a tool join the run.
    port: the loopback port of that router (0: a free one).
    mode: run the scenario in this mode (``lockstep`` / ``realtime``) instead of its own: every
        service loads a copy of it with that mode (:func:`scenario_in_mode`); None: its own.
    cpu_layout: a lockstep episode gets :func:`lockstep_cpus_env`'s layout when no CPUs were
        chosen; False: it runs unpinned (episodes run side by side would all put their tick's
        chain on the same CPU).
    progress: a file to show the episode's progress bar and events on
        (:class:`~comply.launcher.progress.EpisodeProgress`); None: nothing shown.
    """
    scenario = load_scenario(scenario_path)
    load(config_file)
    rt_priority_from_env()  # a ConfigError naming it, before anything starts
    check_cpus_env()
    keys = Keys(robot=robot, prefix=prefix)
    with contextlib.ExitStack() as stack:
        if mode is not None and mode != scenario.mode:
            folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="comply-mode-")))
            scenario_path = str(scenario_in_mode(scenario, mode, folder))
            scenario = load_scenario(scenario_path)
        services = episode_services(
            scenario_path,
            controller,
            detection,
            config_file,
            realtime=scenario.mode == "realtime",
        )
        if record_dir is not None:
            _also_await(services, "recorder")
            services["recorder"] = ["--scenario", scenario_path, "--out", record_dir]
            services["recorder"] += service_args(config_file)
        if interrupts is None:
            interrupts = stack.enter_context(Interrupts())
        streams = EpisodeStreams(scenario, dataset=dataset)  # its columns: taken now
        # The sim hosts the router (its threads on the sim's CPUs, at its priority): the 1 kHz
        # path crosses one socket each way. This process is a client that records.
        tap = Tap(
            keys,
            port=port or free_port(),
            streams=streams,
            auth=auth or RunCredentials.create(),
            host=False,
        )
        # Lockstep, unless the CPUs were chosen: the tick's chain on one CPU, the rest apart.
        layout = lockstep_cpus_env() if scenario.mode == "lockstep" and cpu_layout else {}
        plan = LaunchPlan(
            services=services,
            robot=robot,
            prefix=prefix,
            port=tap.port,
            start_router=False,
            router_in_sim=True,
            auth=tap.auth,
            env=layout,
        )
        launcher = Launcher(plan, out)
        if layout:
            launcher._print(
                f"[launcher] lockstep: sim (with the router) and controller on CPU "
                f"{layout[ENV_RT_CPUS]}, the other services on CPU {layout[ENV_CPUS]} "
                f"(${ENV_RT_CPUS} / ${ENV_CPUS} choose otherwise)"
            )
        code, reason = 0, None
        try:
            try:
                with interrupts.armed(), contextlib.ExitStack() as shown:
                    launcher.start(on_bus=tap.connect)
                    if progress is not None:
                        shown.enter_context(
                            EpisodeProgress(streams, scenario.name, scenario.disturbances, progress)
                        )
                    code = launcher.wait("sim")
                if code != 0:
                    exited = _exited(launcher)
                    code = EXIT_INCOMPLETE
                    if exited is None:  # the sim, hosting the router, is up: its episode aborted
                        reason = f"sim aborted the episode {_when(streams.t_reached_s)}"
                    else:
                        name, exit_code = exited
                        reason = f"{name} exited with code {exit_code} {_when(streams.t_reached_s)}"
            except KeyboardInterrupt:
                launcher._print("[launcher] interrupted, stopping services")
                sig = interrupts.signum or signal.SIGINT
                code = 128 + sig
                reason = f"interrupted by {signal.Signals(sig).name} {_when(streams.t_reached_s)}"
            except ComplyError as exc:
                launcher._print(f"[launcher] error: {exc}")
                code = EXIT_INCOMPLETE
                reason = f"{exc} ({_when(streams.t_reached_s)})"
            finally:
                launcher.stop(RECORDER_CLOSE_S if record_dir is not None else STOP_GRACE_S)
        finally:
            tap.close()
    summary = None
    for line in launcher.lines_of("sim"):
        if line.startswith("EPISODE "):
            try:
                summary = json.loads(line[len("EPISODE ") :])
            except ValueError:
                pass
    recording = None
    if record_dir is not None:
        recorder = next((c for c in launcher.children if c.name == "recorder"), None)
        recording = recording_status(
            launcher.lines_of("recorder"),
            str(run_dir(record_dir, scenario.name) / "recording.rrd"),
            None if recorder is None else recorder.proc.poll(),
        )
    record = EpisodeRecord.from_streams(
        streams,
        scenario,
        controller,
        summary=summary,
        detection=detection,
        complete=reason is None,
        incomplete_reason=reason,
        recording=recording,
    )
    return code, record


def normal_relative_scores(record: EpisodeRecord, config: EvalConfig) -> dict | None:
    """Quantiles of the relative score (the supervisor's, before its tolerance ``o``) of the
    scores after the warm-up and outside every disturbance and its recovery: how close normal
    wiping came to the threshold; None without such scores."""
    sc = record.scores
    if not sc.ticks.size:
        return None
    t = sc.ticks * tick_period_s()
    keep = normal_mask(
        t, record.scenario.disturbances, config, wiping_start_s=record.telemetry.wiping_start_s
    )
    rel = sc.relative[keep]
    if not rel.size:
        return None
    q = np.quantile(rel, [0.0, 0.001, 0.01, 0.5])
    return {
        "n": int(rel.size),
        **{k: round(float(v), 4) for k, v in zip(("min", "p001", "p01", "p50"), q, strict=True)},
    }


def evaluate_record(record: EpisodeRecord, config: EvalConfig = EvalConfig()) -> dict:
    """The evaluation of a recorded episode: the metrics of ``docs/supervisor.md`` plus the
    detection's, whether it is complete (and why not), and the recording's state when there was
    a recorder."""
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
    # False alarms are the supervisor's decisions, whatever the controller did with them (a
    # fixed-gain controller applies none); what the controller applied is kept beside them.
    dt_s = tick_period_s()
    decided = [
        ModeSwitch(m.effective_tick * dt_s, m.mode)
        for m in sorted(record.transitions, key=lambda m: m.effective_tick)
    ]
    false = decision_false_alarms(decided, record.scenario.disturbances, config)
    result["applied_false_alarms"] = result["false_alarms"]
    result["applied_false_alarm_s"] = result["false_alarm_s"]
    result["false_alarms"] = len(false)
    result["false_alarm_s"] = [round(x, 3) for x in false]
    result["false_alarm_from"] = false_alarm_origins(decided, record.scenario.disturbances, config)
    d = record.detection
    result["detector"] = d.detector
    result["models"] = list(record.scores.models)
    if d.detector != "none":
        result["predictor"] = {
            "rate_hz": round(d.rate_hz, 3),
            "score_samples": d.score_samples,
            "scores": record.scores.count,
            "compute_us": percentiles(record.scores.compute_us),
            "relative_score_normal": normal_relative_scores(record, config),
        }
        st = record.statuses
        thresholds = sorted(st.thresholds)
        result["threshold"] = thresholds[0] if len(thresholds) == 1 else thresholds
        result["failsafe_decisions"] = st.failsafe
        a = st.min_abnormal_score
        result["min_abnormal_score"] = None if a is None else float(a)
        result["transitions"] = [
            {"t_s": round(m.effective_tick * dt_s, 3), "mode": m.mode, "cause": m.cause}
            for m in record.transitions
        ]
    if record.recording is not None:
        result["recording"] = record.recording
    return {"complete": record.complete, "incomplete_reason": record.incomplete_reason, **result}


def run_eval(
    scenario_path: str,
    controller: str = "adaptive",
    out=sys.stdout,
    robot: str = "panda",
    prefix: str = "comply",
    record_dir: str | None = None,
    detection: Detection = NO_DETECTION,
    config_file: str | None = None,
    interrupts: Interrupts | None = None,
    mode: str | None = None,
    cpu_layout: bool = True,
    progress=None,
) -> tuple[int, dict]:
    """Run and evaluate one episode; returns (exit code, evaluation).

    The evaluation is there even when the episode was cut short (``"complete": false``); exit
    code 0, or :func:`run_episode`'s, or :data:`EXIT_RECORDING` for a complete episode whose
    recording failed.
    record_dir: also record the episode with the recorder (see :func:`run_episode`).
    config_file: the configuration file of every service; the evaluation names it
        (``controller_config``).
    mode: the scenario's mode, or another (:func:`run_episode`).
    cpu_layout: False: unpinned (:func:`run_episode`).
    progress: where to show the progress bar and events (:func:`run_episode`).
    """
    code, record = run_episode(
        scenario_path,
        controller,
        out=out,
        robot=robot,
        prefix=prefix,
        record_dir=record_dir,
        detection=detection,
        config_file=config_file,
        interrupts=interrupts,
        mode=mode,
        cpu_layout=cpu_layout,
        progress=progress,
    )
    result = evaluate_record(record)
    result["controller_config"] = config_file  # the file every service read (the key is older)
    if code == 0 and record.recording is not None and not record.recording["ok"]:
        code = EXIT_RECORDING
    return code, result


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
            "fastest joint",
            f"{num(result.get('joint_speed_share_max'), '.0%')} of its velocity limit, "
            f"{result.get('joint_speed_over_limit_ticks', 0)} ticks over",
        ),
        (
            "controller compute p50/p99",
            f"{num(compute['p50'], '.0f')} / {num(compute['p99'], '.0f')} µs",
        ),
        ("realtime factor", num(result["realtime_factor"], ".2f")),
    ]
    loop = result["loop"]
    period = loop.get("period_us")
    if period is not None:
        rows.append(
            (
                "loop period p50/p99/max",
                f"{num(period['p50_us'], '.0f')} / {num(period['p99_us'], '.0f')} / "
                f"{num(period['max_us'], '.0f')} µs, {period.get('over_2ms')} over 2 ms",
            )
        )
    ages = loop.get("command_age")
    if ages is not None and result["mode"] == "realtime":
        share = ages["no_fresh_share"]
        rows.append(
            (
                "ticks without a fresh command",
                f"{num(None if share is None else 100 * share, '.2f')} % (age > "
                f"{ages['fresh_max_age']} tick or none; held {loop.get('held_ticks')})",
            )
        )
        rows.append(
            (
                "command age p50/p99/max",
                f"{num(ages['p50_ticks'], 'd')} / {num(ages['p99_ticks'], 'd')} / "
                f"{num(ages['max_ticks'], 'd')} ticks",
            )
        )
    sent = loop.get("command_sent_after")
    if sent is not None:
        rows.append(
            (
                "state → command p50/p99",
                f"{num(sent['p50_us'], '.0f')} / {num(sent['p99_us'], '.0f')} µs",
            )
        )
    if result.get("detector", "none") != "none":
        rows.append(("models", ", ".join(result["models"]) or "—"))
        applied = result.get("applied_false_alarms")
        rows.append(
            (
                "false alarms",
                f"{result['false_alarms']} (the supervisor's; the controller applied {applied})",
            )
        )
        rows.append(
            ("compliant without cause", f"{num(result.get('compliant_without_cause_s'), '.2f')} s")
        )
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
    if not result.get("complete", True):
        rows.insert(0, ("INCOMPLETE", str(result.get("incomplete_reason"))))
    recording = result.get("recording")
    if recording is not None:
        rows.append(
            (
                "recording",
                f"{recording['path']}"
                + ("" if recording["ok"] else f" FAILED: {recording['error']}"),
            )
        )
    width = max(len(k) for k, _ in rows)
    print("\nevaluation", file=out)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}", file=out)


def _tail(text: str, lines: int = 40) -> str:
    return "\n".join(text.splitlines()[-lines:])


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``comply eval``."""
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument(
        "--controller",
        default="adaptive",
        choices=CONTROLLERS,
    )
    config_arg(p)
    p.add_argument("--json", default=None, help="also write the evaluation to this file")
    p.add_argument("--verbose", action="store_true", help="stream the services' logs")
    p.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default=None,
        help="run the scenario in this mode instead of its own (every service loads a copy "
        "with it)",
    )
    p.add_argument(
        "--record",
        default=None,
        metavar="DIR",
        help="also record the episode into DIR/<scenario>/recording.rrd (the recorder service)",
    )
    detection_args(p)


def main(args) -> int:
    """``comply eval``: exit 0, or :data:`EXIT_REFUSED` (nothing started),
    :data:`EXIT_INCOMPLETE`, 130 / 143 (SIGINT / SIGTERM), :data:`EXIT_RECORDING`,
    :data:`EXIT_JSON`; all but the first two print (and write) the evaluation."""
    try:
        scenario = load_scenario(args.scenario)
        check_outputs(args.json, args.record, scenario.name)
        rt_priority_from_env()  # $COMPLY_RT_PRIORITY, read again by the router and the services
        check_cpus_env()  # and their CPUs
        detection = detection_from_args(args)  # the config file checked with it
        check_models(detection)
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if "no model" in str(exc):
            print(
                "hint: train the models (see models/README.md) or pass --detector none",
                file=sys.stderr,
            )
        return EXIT_REFUSED
    log = sys.stdout if args.verbose else io.StringIO()
    with Interrupts() as interrupts:  # from here on a signal ends the episode, not the process
        code, result = run_eval(
            args.scenario,
            args.controller,
            out=log,
            record_dir=args.record,
            detection=detection,
            config_file=args.config,
            interrupts=interrupts,
            mode=getattr(args, "mode", None),
            progress=None if args.verbose else sys.stderr,
        )
        text = json.dumps(result, indent=2)
        if not result["complete"] and not args.verbose:
            print(_tail(log.getvalue()), file=sys.stderr)
        if args.json:
            try:
                Path(args.json).write_text(text + "\n")
            except OSError as exc:
                print(f"error: --json {args.json}: not written: {exc}", file=sys.stderr)
                code = code or EXIT_JSON
        print(text, flush=True)
        if not result["complete"]:
            print(f"error: incomplete episode: {result['incomplete_reason']}", file=sys.stderr)
        recording = result.get("recording")
        if recording is not None and not recording["ok"]:
            print(
                f"error: recording {recording['path']} failed: {recording['error']}",
                file=sys.stderr,
            )
    return code
