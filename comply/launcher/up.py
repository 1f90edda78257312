"""``comply up``: start the services as processes over Zenoh and run one episode."""

from __future__ import annotations

import argparse
import json
import sys

from common.errors import ComplyError
from common.robot import scenario_robot
from common.scenario import load_scenario
from comply.config import load, service_args
from comply.launcher.detection import (
    CONTROLLERS,
    config_arg,
)
from comply.launcher.episode import telemetry_every
from comply.launcher.launcher import SERVICE_ORDER, LaunchPlan, run
from comply.paths import DEMO_SCENARIO, MODELS_DIR


def launch_args(p: argparse.ArgumentParser) -> None:
    """The options of ``comply up`` that say which services to start and how."""
    p.add_argument(
        "--services",
        default="sim,controller,supervisor",
        help="comma-separated services to start (default: sim,controller,supervisor)",
    )
    p.add_argument(
        "--controller",
        default="adaptive",
        choices=CONTROLLERS,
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


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``comply up``."""
    p.add_argument("--scenario", default=str(DEMO_SCENARIO), help="scenario TOML file")
    launch_args(p)
    config_arg(p)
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


def _parse_services(
    text: str, scenario: str, controller: str, models: str = "", score_every_ticks: int = 11
) -> dict[str, list[str]]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [n for n in names if n not in SERVICE_ORDER]
    if unknown:
        raise SystemExit(
            f"comply up: unknown service(s) {', '.join(unknown)}; "
            f"allowed: {', '.join(SERVICE_ORDER)}"
        )
    others = ",".join(n for n in names if n != "sim")
    args = {
        "sim": ["--scenario", scenario, "--await", others],
        "controller": ["--controller", controller],
        "supervisor": ["--scenario", scenario],
        "recorder": ["--scenario", scenario],
        "predictor": ["--models", models, "--models-dir", str(MODELS_DIR)],
    }
    if "sim" in names:  # the simulated arm is the scenario's: the models are built of it
        described = ["--description", str(scenario_robot(load_scenario(scenario)).source)]
        args["controller"] += described
        args["predictor"] += described
    if "predictor" in names:  # as comply eval: the decision barrier at every score's tick
        args["sim"] += ["--decision-every", str(score_every_ticks)]
        args["controller"] += ["--telemetry-every", str(telemetry_every(score_every_ticks))]
        args["predictor"] += ["--score-every-ticks", str(score_every_ticks)]
    return {n: args[n] for n in names}


def main(args: argparse.Namespace) -> int:
    """``comply up``: the services as processes, one episode, the sim's summary."""
    try:
        scenario = load_scenario(args.scenario)  # fail before any process starts
        every = load(args.config).predictor.score_every_ticks
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    del scenario  # validated; every service loads it itself
    if (args.viewer or args.connect) and "recorder" not in args.services.split(","):
        args.services += ",recorder"
    services = _parse_services(
        args.services, args.scenario, args.controller, args.models, score_every_ticks=every
    )
    for service_argv in services.values():
        service_argv += service_args(args.config)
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
