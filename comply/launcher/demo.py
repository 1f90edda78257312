"""``comply demo``: the demo episode, every service its own process over Zenoh, recorded, then
evaluated."""

from __future__ import annotations

import argparse
import io
import json
import sys

from common.errors import ComplyError
from common.process import check_cpus_env, rt_priority_from_env
from comply.launcher.detection import (
    CONTROLLERS,
    check_models,
    config_arg,
    detection_args,
    detection_from_args,
)
from comply.launcher.episode import print_evaluation, run_eval
from comply.launcher.outputs import check_record_dir
from comply.paths import DEMO_SCENARIO, REPO, RUNS_DIR


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``comply demo``."""
    p.add_argument(
        "--controller",
        default="adaptive",
        choices=CONTROLLERS,
    )
    p.add_argument("--robot", default="panda")
    p.add_argument("--prefix", default="comply")
    config_arg(p)
    p.add_argument("--no-record", action="store_true", help="do not record runs/demo/recording.rrd")
    p.add_argument(
        "--verbose",
        action="store_true",
        help="stream the services' logs instead of the progress bar and the events",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="run the demo in realtime: the sim keeps the wall clock at 1 kHz and never waits",
    )
    detection_args(p)


def main(args: argparse.Namespace) -> int:
    """The demo episode over Zenoh, its logs streamed, then its evaluation."""
    try:
        detection = detection_from_args(args)  # the config file checked with it
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        check_models(detection)
    except ComplyError as exc:
        print(f"error: {exc}\nhint: see models/README.md, or --detector none", file=sys.stderr)
        return 2
    try:
        rt_priority_from_env()  # $COMPLY_RT_PRIORITY, read again by the router and the services
        check_cpus_env()  # and their CPUs

        check_record_dir(RUNS_DIR, "demo")  # the evaluation goes there, and the recording
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    what = {
        "bigru": f"models {detection.models} every {detection.score_every_ticks} ticks",
        "force_threshold": f"the force_threshold baseline ({detection.force_threshold_n:g} N)",
        "momentum": f"the momentum baseline ({detection.momentum_threshold_nm:g} N·m)",
    }.get(detection.detector, "no detector")
    print(
        f"comply demo: {DEMO_SCENARIO.relative_to(REPO)} with the {args.controller} controller, "
        f"{what}{', in realtime' if args.realtime else ''}; every service is its own process "
        "over Zenoh"
    )
    record_dir = None if args.no_record else str(RUNS_DIR)
    code, result = run_eval(
        str(DEMO_SCENARIO),
        args.controller,
        out=sys.stdout if args.verbose else io.StringIO(),
        progress=None if args.verbose else sys.stdout,
        robot=args.robot,
        prefix=args.prefix,
        record_dir=record_dir,
        detection=detection,
        config_file=args.config,
        mode="realtime" if args.realtime else None,
    )
    # Written and printed also when the episode was cut short ("complete": false; exit codes
    # as comply eval's).
    out = RUNS_DIR / "demo" / "evaluation.json"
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
