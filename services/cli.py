"""The ``comply`` command line: one subcommand per service and per user task."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEMO_SCENARIO = REPO / "deploy" / "scenarios" / "demo.toml"


SERVICE_MODULES = {
    "sim": "services.sim.service",
    "controller": "services.controller.service",
    "supervisor": "services.supervisor.service",
    "predictor": "services.predictor.service",
    "recorder": "services.recorder.service",
    "router": "services.router",
}
"""Each service process's module (``add_arguments`` and ``main``)."""


def _service(name: str):
    """The module of a service process (imported lazily: each pulls heavy dependencies)."""
    import importlib

    return importlib.import_module(SERVICE_MODULES[name])


def _validate(args: argparse.Namespace) -> int:
    from common.scenario import validate_files

    return validate_files(args.files)


def _parse_services(
    text: str, scenario: str, controller: str, models: str = ""
) -> dict[str, list[str]]:
    from services.launcher.launcher import SERVICE_ORDER

    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [n for n in names if n not in SERVICE_ORDER]
    if unknown:
        raise SystemExit(
            f"comply up: unknown service(s) {', '.join(unknown)}; "
            f"allowed: {', '.join(SERVICE_ORDER)}"
        )
    built = {"sim", "controller", "supervisor", "predictor", "recorder"}
    missing = [n for n in names if n not in built]
    if missing:
        raise SystemExit(f"comply up: service(s) {', '.join(missing)} are not built yet")
    others = ",".join(n for n in names if n != "sim")
    args = {
        "sim": ["--scenario", scenario, "--await", others],
        "controller": ["--controller", controller],
        "supervisor": ["--scenario", scenario],
        "recorder": ["--scenario", scenario],
        "predictor": ["--models", models, "--models-dir", str(REPO / "models")],
    }
    return {n: args[n] for n in names}


def _up(args: argparse.Namespace) -> int:
    from common.errors import ComplyError
    from common.scenario import load_scenario
    from services.launcher.episode import check_controller_config, controller_config_args
    from services.launcher.launcher import LaunchPlan, run

    try:
        scenario = load_scenario(args.scenario)  # fail before any process starts
        check_controller_config(args.controller_config)
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    del scenario  # validated; every service loads it itself
    if (args.viewer or args.connect) and "recorder" not in args.services.split(","):
        args.services += ",recorder"
    services = _parse_services(args.services, args.scenario, args.controller, args.models)
    if args.controller_config is not None:
        if "controller" not in services:
            print(
                "error: --controller-config is for the controller service, which --services "
                f"does not start ({args.services})",
                file=sys.stderr,
            )
            return 2
        services["controller"] += controller_config_args(args.controller_config)
    if args.viewer and "recorder" in services:
        services["recorder"] += ["--spawn"]
    elif args.connect and "recorder" in services:
        services["recorder"] += ["--connect", args.connect]
    plan = LaunchPlan(
        services=services,
        robot=args.robot,
        prefix=args.prefix,
        zenoh_config=args.zenoh_config,
        port=args.port,
    )
    code, launcher = run(plan)
    for line in launcher.lines_of("sim"):
        if line.startswith("EPISODE "):
            summary = json.loads(line[len("EPISODE ") :])
            print("\nepisode summary")
            for k, v in summary.items():
                print(f"  {k:<24} {v}")
    return code


def _demo(args: argparse.Namespace) -> int:
    """The demo episode over Zenoh, its logs streamed, then its evaluation."""
    from common.errors import ComplyError
    from services.launcher.episode import (
        check_controller_config,
        check_models,
        print_evaluation,
        run_eval,
    )

    detection = detection_from_args(args)
    try:
        check_models(detection)
    except ComplyError as exc:
        print(f"error: {exc}\nhint: see models/README.md, or --detector none", file=sys.stderr)
        return 2
    try:
        check_controller_config(args.controller_config)
        from services.common_loop import check_cpus_env, rt_priority_from_env
        from services.launcher.outputs import check_record_dir

        rt_priority_from_env()  # $COMPLY_RT_PRIORITY, read again by the router and the services
        check_cpus_env()  # and their CPUs

        check_record_dir(REPO / "runs", "demo")  # the evaluation goes there, and the recording
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    what = {
        "bigru": f"models {detection.models} at {detection.rate_hz:g} Hz",
        "force_threshold": f"the force_threshold baseline ({detection.force_threshold_n:g} N)",
        "momentum": f"the momentum baseline ({detection.momentum_threshold_nm:g} N·m)",
    }.get(detection.detector, "no detector")
    print(
        f"comply demo: {DEMO_SCENARIO.relative_to(REPO)} with the {args.controller} controller, "
        f"{what}{', in realtime' if args.realtime else ''}; every service is its own process "
        "over Zenoh"
    )
    record_dir = None if args.no_record else str(REPO / "runs")
    code, result = run_eval(
        str(DEMO_SCENARIO),
        args.controller,
        robot=args.robot,
        prefix=args.prefix,
        record_dir=record_dir,
        detection=detection,
        controller_config=args.controller_config,
        mode="realtime" if args.realtime else None,
    )
    # Written and printed also when the episode was cut short ("complete": false; exit codes
    # as comply eval's).
    out = REPO / "runs" / "demo" / "evaluation.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print_evaluation(result)
    print(f"\nevaluation written to {out.relative_to(REPO)}")
    if not result["complete"]:
        print(f"error: incomplete episode: {result['incomplete_reason']}", file=sys.stderr)
    recording = result.get("recording")
    if recording is not None and recording["ok"]:
        print("recording written to runs/demo/recording.rrd: `comply view demo [--web]`")
    elif recording is not None:
        print(f"error: recording failed: {recording['error']}", file=sys.stderr)
    return code


def _eval(args: argparse.Namespace) -> int:
    from services.launcher.episode import main as eval_main

    return eval_main(args)


def _collect(args: argparse.Namespace) -> int:
    from services.launcher.collect import main as collect_main

    return collect_main(args)


def _train(args: argparse.Namespace) -> int:
    from common.forcemodel.train import main as train_main

    return train_main(args)


def _model_eval(args: argparse.Namespace) -> int:
    from common.forcemodel.evaluate import main as model_eval_main

    return model_eval_main(args)


def detection_args(p: argparse.ArgumentParser, default_detector: str | None = None) -> None:
    """Options choosing how an episode detects anomalies (eval, demo, collect)."""
    from services.launcher.episode import DEFAULT_DETECTION, DETECTORS

    d = DEFAULT_DETECTION
    detector = default_detector or d.detector
    p.add_argument(
        "--detector",
        default=detector,
        choices=DETECTORS,
        help=(
            "bigru: the Bi-GRU models; force_threshold: the |F - F_d| baseline; momentum: "
            "the momentum-observer baseline (joint torques from the joint state, the tool's "
            f"wrench taken out); none: no detection (default {detector})"
        ),
    )
    p.add_argument(
        "--models",
        default=d.models,
        help=f"the predictor's models, name[@version],... (default {d.models})",
    )
    p.add_argument(
        "--models-dir", default=d.models_dir, help=f"model repository (default {d.models_dir})"
    )
    p.add_argument(
        "--rate-hz", type=float, default=d.rate_hz, help=f"scoring rate (default {d.rate_hz:g})"
    )
    p.add_argument(
        "--score-samples",
        type=int,
        default=d.score_samples,
        help="newest samples of each window the models judge, 0 = the whole window (the "
        f"paper's window score) (default {d.score_samples})",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="abnormal-score threshold, calibrated for --rate-hz (default: the supervisor's "
        "config, calibrated for the default rate)",
    )
    p.add_argument(
        "--force-threshold-n",
        type=float,
        default=d.force_threshold_n,
        help=f"threshold of --detector force_threshold [N] (default {d.force_threshold_n:g})",
    )
    p.add_argument(
        "--momentum-threshold-nm",
        type=float,
        default=d.momentum_threshold_nm,
        help="threshold of --detector momentum on a joint's external torque [N·m] (default "
        f"{d.momentum_threshold_nm:g})",
    )
    p.add_argument(
        "--supervisor-config",
        default=None,
        help="supervisor config TOML ([detector] threshold, reference_offset, ...; [modes] ...)",
    )


def controller_config_arg(p: argparse.ArgumentParser) -> None:
    """``--controller-config`` (up, eval, demo, collect, learn): passed to the controller
    service."""
    p.add_argument(
        "--controller-config",
        default=None,
        metavar="TOML",
        help="control-law config of the controller service (ControllerConfig keys, e.g. "
        "feedforward_inertia = 1.0; default: built in, docs/controller.md)",
    )


def detection_from_args(args: argparse.Namespace):
    """The :class:`~services.launcher.episode.Detection` of parsed ``detection_args``."""
    from services.launcher.episode import Detection

    return Detection(
        detector=args.detector,
        models=args.models,
        models_dir=args.models_dir,
        rate_hz=args.rate_hz,
        score_samples=args.score_samples,
        threshold=args.threshold,
        force_threshold_n=args.force_threshold_n,
        momentum_threshold_nm=args.momentum_threshold_nm,
        supervisor_config=args.supervisor_config,
    )


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of ``comply``.

    command: the subcommand about to be parsed (None: all). A service's subcommand gets its
    arguments only when it is the one parsed: they live in the service's module, and importing
    them all (the controller's compiled kernels, torch, MuJoCo) would load every service's
    libraries into every ``comply`` process.
    """
    parser = argparse.ArgumentParser(prog="comply", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("validate", help="check scenario files; exit 1 naming the first bad key")
    p.add_argument("files", nargs="*", help="scenario TOML files")
    p.set_defaults(func=_validate)

    def launch_args(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--services",
            default="sim,controller,supervisor",
            help="comma-separated services to start (default: sim,controller,supervisor)",
        )
        p.add_argument(
            "--controller",
            default="adaptive",
            choices=("hold", "adaptive", "fixed_stiff", "fixed_compliant"),
            help="control law of the controller service (default adaptive)",
        )
        p.add_argument("--robot", default="panda")
        p.add_argument("--prefix", default="comply")
        p.add_argument(
            "--zenoh-config",
            default=None,
            help="Zenoh config for every service instead of the embedded router",
        )
        p.add_argument(
            "--port",
            type=int,
            default=0,
            help="loopback port of the embedded router (default: a free one)",
        )
        p.add_argument(
            "--models",
            default="",
            help="models the predictor serves when --services has it: name or name@vN, "
            "comma-separated, from models/ (default: none until `comply models load`)",
        )

    p = sub.add_parser("up", help="start the services as processes and run one episode")
    p.add_argument("--scenario", default=str(DEMO_SCENARIO), help="scenario TOML file")
    launch_args(p)
    controller_config_arg(p)
    p.add_argument(
        "--viewer",
        action="store_true",
        help="also run the recorder and watch live in a native Rerun viewer it starts",
    )
    p.add_argument(
        "--connect",
        default=None,
        metavar="URL",
        help="also run the recorder and stream to this Rerun viewer "
        "(e.g. rerun+http://127.0.0.1:9876/proxy)",
    )
    p.set_defaults(func=_up)

    p = sub.add_parser("eval", help="run one episode over Zenoh and print its evaluation (JSON)")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument(
        "--controller",
        default="adaptive",
        choices=("hold", "adaptive", "fixed_stiff", "fixed_compliant"),
    )
    controller_config_arg(p)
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
    p.set_defaults(func=_eval)

    p = sub.add_parser(
        "collect", help="run episodes over Zenoh and save their telemetry as Parquet datasets"
    )
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    p.add_argument("--out", required=True, help="directory for <scenario>-s<seed>.parquet")
    p.add_argument(
        "--controller",
        default="fixed_stiff",
        choices=("hold", "adaptive", "fixed_stiff", "fixed_compliant"),
        help="control law (default fixed_stiff: the paper collects normal data stiffly)",
    )
    controller_config_arg(p)
    p.add_argument(
        "--seed", type=int, default=None, help="seed of the first episode (default: scenario's)"
    )
    p.add_argument("--robot", default="panda")
    p.add_argument("--prefix", default="comply")
    p.add_argument("--verbose", action="store_true", help="stream the services' logs")
    detection_args(p, default_detector="none")
    p.set_defaults(func=_collect)

    p = sub.add_parser("train", help="train a force predictive model on datasets")
    __import__("common.forcemodel.train", fromlist=["add_arguments"]).add_arguments(p)
    p.set_defaults(func=_train)

    p = sub.add_parser(
        "model-eval", help="offline metrics of force models on datasets (NLL, coverage, AUC)"
    )
    __import__("common.forcemodel.evaluate", fromlist=["add_arguments"]).add_arguments(p)
    p.set_defaults(func=_model_eval)

    p = sub.add_parser(
        "replay",
        help="replay the detector on recorded datasets: latencies, false alarms, calibration",
    )
    __import__("services.supervisor.replay", fromlist=["add_arguments"]).add_arguments(p)
    p.set_defaults(
        func=lambda a: __import__("services.supervisor.replay", fromlist=["main"]).main(a)
    )

    p = sub.add_parser(
        "learn",
        help="the paper's learning procedure: normal data → model 1, adaptive rounds, more models",
    )
    __import__("services.launcher.learn", fromlist=["add_arguments"]).add_arguments(p)
    p.set_defaults(func=lambda a: __import__("services.launcher.learn", fromlist=["main"]).main(a))

    p = sub.add_parser(
        "sample", help="scenario files drawn from the envelope of normal wiping (docs/scenarios.md)"
    )
    __import__("services.launcher.sample", fromlist=["add_arguments"]).add_arguments(p)
    p.set_defaults(func=lambda a: __import__("services.launcher.sample", fromlist=["main"]).main(a))

    p = sub.add_parser(
        "robustness",
        help="sampled normal and disturbed episodes, evaluated, in one table (docs/eval.md)",
    )
    __import__("services.launcher.robustness", fromlist=["add_arguments"]).add_arguments(p)
    detection_args(p)
    p.set_defaults(
        func=lambda a: __import__("services.launcher.robustness", fromlist=["main"]).main(
            a, detection_from_args(a)
        )
    )

    p = sub.add_parser("report", help="markdown table of `comply eval` JSON files")
    p.add_argument("files", nargs="+", help="evaluation JSON files")
    p.set_defaults(func=lambda a: __import__("services.launcher.report", fromlist=["main"]).main(a))

    p = sub.add_parser("demo", help="the main job: the demo episode with every built service")
    p.add_argument(
        "--controller",
        default="adaptive",
        choices=("hold", "adaptive", "fixed_stiff", "fixed_compliant"),
    )
    p.add_argument("--robot", default="panda")
    p.add_argument("--prefix", default="comply")
    controller_config_arg(p)
    p.add_argument("--no-record", action="store_true", help="do not record runs/demo/recording.rrd")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="run the demo in realtime: the sim keeps the wall clock at 1 kHz and never waits",
    )
    detection_args(p)
    p.set_defaults(func=_demo)

    p = sub.add_parser(
        "models", help="list, load or unload the running predictor's models (hot-swap)"
    )
    __import__("services.predictor.client", fromlist=["add_arguments"]).add_arguments(p)
    p.set_defaults(
        func=lambda a: __import__("services.predictor.client", fromlist=["main"]).main(a)
    )

    p = sub.add_parser("view", help="open a recording in the Rerun viewer (--web: browser)")
    __import__("services.recorder.viewer", fromlist=["add_arguments"]).add_arguments(p)
    p.set_defaults(func=lambda a: __import__("services.recorder.viewer", fromlist=["main"]).main(a))

    p = sub.add_parser("plot", help="PNG figures of a recording's panels (RUN/plots/)")
    __import__("services.recorder.plot", fromlist=["add_arguments"]).add_arguments(p)
    p.set_defaults(func=lambda a: __import__("services.recorder.plot", fromlist=["main"]).main(a))

    p = sub.add_parser("recover", help="join a killed recorder's segments into RUN/recording.rrd")
    __import__("services.recorder.segments", fromlist=["add_arguments"]).add_arguments(p)
    p.set_defaults(
        func=lambda a: __import__("services.recorder.segments", fromlist=["main"]).main(a)
    )

    for name, text in (
        ("sim", "run the simulator / robot bridge alone"),
        ("controller", "run the controller service alone"),
        ("supervisor", "run the supervisor alone (task and mode)"),
        ("predictor", "run the predictor alone (force models → scores, models queryable)"),
        ("recorder", "run the recorder alone (comply/** into runs/<episode>/recording.rrd)"),
        ("router", "run the embedded Zenoh router"),
    ):
        p = sub.add_parser(name, help=text)
        if command is None or command == name:
            _service(name).add_arguments(p)
        p.set_defaults(func=lambda a, n=name: _service(n).main(a))
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``comply`` console script."""
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command).parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
