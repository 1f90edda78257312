"""The ``comply`` command line: one subcommand per user task and per service process."""

from __future__ import annotations

import argparse
import importlib
import sys

from services import SERVICE_MODULES

COMMANDS = {
    "validate": ("comply.validate", "check scenario files; exit 1 naming the first bad key"),
    "config": (
        "comply.config",
        "print comply.toml checked, or its defaults (docs/configuration.md)",
    ),
    "up": ("comply.launcher.up", "start the services as processes and run one episode"),
    "eval": ("comply.launcher.episode", "run one episode over Zenoh and print its evaluation"),
    "demo": ("comply.launcher.demo", "the main job: the demo episode, recorded and evaluated"),
    "collect": (
        "comply.launcher.collect",
        "run episodes over Zenoh and save their telemetry as Parquet datasets",
    ),
    "train": ("comply.training.train", "train a force predictive model on datasets"),
    "model-eval": (
        "comply.training.evaluate",
        "offline metrics of force models on datasets (NLL, coverage, AUC)",
    ),
    "replay": (
        "comply.replay",
        "replay the detector on recorded datasets: latencies, false alarms, calibration",
    ),
    "learn": (
        "comply.launcher.learn",
        "the paper's learning procedure: normal data → model 1, adaptive rounds, more models",
    ),
    "sample": (
        "comply.launcher.sample",
        "scenario files drawn from the envelope of normal wiping (docs/scenarios.md)",
    ),
    "robustness": (
        "comply.launcher.robustness",
        "sampled normal and disturbed episodes, evaluated, in one table (docs/eval.md)",
    ),
    "report": ("comply.launcher.report", "markdown table of `comply eval` JSON files"),
    "results": ("comply.results", "run the episodes behind docs/results.md and write it"),
    "models": (
        "comply.models_client",
        "list, load or unload the running predictor's models (hot-swap)",
    ),
    "view": ("services.recorder.viewer", "open a recording in the Rerun viewer (--web: browser)"),
    "plot": ("comply.plot", "PNG figures of a recording's panels (RUN/plots/)"),
    "recover": (
        "services.recorder.segments",
        "join a killed recorder's segments into RUN/recording.rrd",
    ),
    "sim": (SERVICE_MODULES["sim"], "run the simulator / robot bridge alone"),
    "controller": (SERVICE_MODULES["controller"], "run the controller service alone"),
    "supervisor": (SERVICE_MODULES["supervisor"], "run the supervisor alone (task and mode)"),
    "predictor": (
        SERVICE_MODULES["predictor"],
        "run the predictor alone (force models → scores, models queryable)",
    ),
    "recorder": (
        SERVICE_MODULES["recorder"],
        "run the recorder alone (comply/** into runs/<episode>/recording.rrd)",
    ),
    "router": (SERVICE_MODULES["router"], "run the embedded Zenoh router"),
}
"""Each subcommand: the module with its ``add_arguments(parser)`` and ``main(args)``, and its
one-line help."""


def command_module(name: str):
    """The module of subcommand ``name``, imported when that subcommand runs: lazy for start-up
    time, as the modules pull torch, MuJoCo, Pinocchio or Rerun, and ``comply --help`` (or a
    typo) must not wait for them."""
    return importlib.import_module(COMMANDS[name][0])


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of ``comply``; only subcommand ``command`` (if any) gets its options,
    from its own module."""
    parser = argparse.ArgumentParser(prog="comply", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, text) in COMMANDS.items():
        p = sub.add_parser(name, help=text, description=text)
        if name == command:
            command_module(name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``comply`` console script."""
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command).parse_args(argv)
    return int(command_module(args.command).main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
