"""``comply eval``: run one episode with every service as a process and evaluate it.

The evaluating process hosts the Zenoh router itself and records ``state`` and ``telemetry``
from the first tick on; the services connect to it as they would to the embedded
router. After the episode the streams are decoded and turned into the metrics of DESIGN.md.
"""

from __future__ import annotations

import io
import json
import sys
import threading
from dataclasses import dataclass, field

import numpy as np

from common.keys import Keys
from common.messages import DecodeStats, State, Telemetry
from common.scenario import Scenario, load_scenario
from common.transport import open_session, router_config
from services.controller.force_impedance import task_spec_from_message
from services.launcher.launcher import LaunchPlan, free_port, run
from services.supervisor.evaluation import (
    EvalConfig,
    normal_mask,
    path_distance_m,
    percentiles,
    rms,
)
from services.supervisor.task import task_message


@dataclass
class Tap:
    """A router that also records every payload of the keys it is asked for."""

    keys: Keys
    port: int = field(default_factory=free_port)
    payloads: dict[str, list[bytes]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.session = open_session(router_config(f"tcp/127.0.0.1:{self.port}"))
        self._lock = threading.Lock()
        self._subs = []
        for name in ("state", "telemetry"):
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
) -> dict:
    """The evaluation dictionary of one episode from its decoded streams."""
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
        "false_alarms": None,  # no detector yet (supervisor issue)
        "events": [
            {
                "kind": d.kind,
                "at_s": d.at_s,
                "detected_s": None,
                "latency_ms": None,
                "compliant_s": None,
                "resumed_s": None,
            }
            for d in scenario.disturbances
        ],
        "stiffness_drop_ms": None,
        "resumed": None,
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
    """

    scenario: Scenario
    controller: str
    states: list[State]
    telemetry: list[Telemetry]
    summary: dict | None
    rejected_messages: int


def run_episode(
    scenario_path: str,
    controller: str = "adaptive",
    out=sys.stdout,
    robot: str = "panda",
    prefix: str = "comply",
    record_dir: str | None = None,
) -> tuple[int, EpisodeRecord | None]:
    """Run one episode with every service as a process; returns (exit code, record or None).

    record_dir: also run the recorder, writing ``<record_dir>/<scenario>/recording.rrd``.
    """
    scenario = load_scenario(scenario_path)
    keys = Keys(robot=robot, prefix=prefix)
    tap = Tap(keys)
    services = {
        "sim": ["--scenario", scenario_path, "--await", "controller,supervisor"],
        "controller": ["--controller", controller],
        "supervisor": ["--scenario", scenario_path],
    }
    if record_dir is not None:
        services["sim"][-1] += ",recorder"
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
    return 0, EpisodeRecord(scenario, controller, states, telemetry, summary, stats.total_rejected)


def run_eval(
    scenario_path: str,
    controller: str = "adaptive",
    out=sys.stdout,
    robot: str = "panda",
    prefix: str = "comply",
    record_dir: str | None = None,
) -> tuple[int, dict | None]:
    """Run and evaluate one episode; returns (exit code, evaluation or None).

    record_dir: also record the episode with the recorder (see :func:`run_episode`).
    """
    code, record = run_episode(
        scenario_path, controller, out=out, robot=robot, prefix=prefix, record_dir=record_dir
    )
    if record is None:
        return code, None
    result = evaluate(record.scenario, controller, record.states, record.telemetry, record.summary)
    result["rejected_messages"] = record.rejected_messages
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
    for e in result["events"]:
        det = "not detected (no detector yet)" if e["detected_s"] is None else f"{e['detected_s']}"
        rows.append((f"{e['kind']} at {e['at_s']:.1f} s", det))
    width = max(len(k) for k, _ in rows)
    print("\nevaluation", file=out)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}", file=out)


def main(args) -> int:
    """``comply eval``."""
    from common.errors import ComplyError

    try:
        load_scenario(args.scenario)
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    log = sys.stdout if args.verbose else io.StringIO()
    code, result = run_eval(args.scenario, args.controller, out=log, record_dir=args.record)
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
