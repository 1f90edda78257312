"""``comply.toml``, the one configuration file of a deployment: :class:`ComplyConfig`, and
``comply config``, which prints it (checked) or writes the defaults.

The robot — ``[robot]`` (its description, read by the controller and the predictor) — and a
table per service — ``[sim]``, ``[controller]`` (with ``[controller.timing]``),
``[predictor]``, ``[supervisor]`` (with ``[supervisor.detector]``, ``[supervisor.modes]``),
``[recorder]`` (with ``[recorder.mapping]``) — each the config class documented in that
service's package (:data:`SOURCES`). Every service reads its own table (``--config FILE``);
the ``comply`` commands that start services check the whole file first and hand it to each.
A table or key the file leaves out keeps its default.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path

import tomli_w

from common.config import load_table, read_tables, to_toml_values
from common.errors import ConfigError
from common.robot import configured_robot
from common.robot_description import RobotConfig
from services.controller.config import ControllerConfig, TimingConfig, load_config
from services.predictor.config import PredictorConfig
from services.recorder.config import RecorderConfig
from services.sim.config import SimServiceConfig
from services.supervisor.config import SupervisorConfig

SHIPPED = Path(__file__).resolve().parent.parent / "comply.toml"
"""The repository's ``comply.toml``: every key at its default (``comply config --defaults``)."""

SOURCES = {
    "robot": "common/robot_description.py RobotConfig (docs/robots.md)",
    "sim": "services/sim/config.py SimServiceConfig",
    "controller": "services/controller/config.py ControllerConfig (docs/controller.md)",
    "controller.timing": "services/controller/config.py TimingConfig",
    "predictor": "services/predictor/config.py PredictorConfig",
    "supervisor": "services/supervisor/config.py SupervisorConfig (docs/supervisor.md)",
    "supervisor.detector": "services/supervisor/abnormal.py AbnormalConfig",
    "supervisor.modes": "services/supervisor/modes.py ModeConfig",
    "recorder": "services/recorder/config.py RecorderConfig",
    "recorder.mapping": "services/recorder/config.py MappingConfig",
}
"""Where the keys of each table are defined and documented."""


@dataclass(frozen=True)
class ComplyConfig:
    """Every service's table of ``comply.toml``."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    sim: SimServiceConfig = field(default_factory=SimServiceConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    controller_timing: TimingConfig = field(default_factory=TimingConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)


def load(path: str | Path | None) -> ComplyConfig:
    """Every table of config file ``path`` (all defaults for None), each checked as its service
    checks it; ConfigError naming the file and the first wrong key."""
    if path is None:
        return ComplyConfig()
    read_tables(path)  # a missing file or a foreign table named before any table's keys
    controller, timing = load_config(path)
    return ComplyConfig(
        robot=load_robot(path),
        sim=load_table(SimServiceConfig, path, "sim"),
        controller=controller,
        controller_timing=timing,
        predictor=load_table(PredictorConfig, path, "predictor"),
        supervisor=load_table(SupervisorConfig, path, "supervisor"),
        recorder=load_table(RecorderConfig, path, "recorder"),
    )


def load_robot(path: str | Path | None) -> RobotConfig:
    """The ``[robot]`` table of config file ``path``, its description loaded and checked (a
    shipped name or a path, an arm the wire carries; ConfigError naming the file and the
    key)."""
    configured_robot(path)
    return load_table(RobotConfig, path, "robot")


def service_args(path: str | Path | None) -> list[str]:
    """A service's arguments for config file ``path`` ([] for None): the path made absolute, so
    the service need not share our working directory."""
    return [] if path is None else ["--config", str(Path(path).resolve())]


def _table_text(path: str, config: object, extra: object | None = None) -> list[str]:
    """The lines of table ``[path]`` for ``config`` (its sub-tables after it), headed by where
    its keys are documented; its unset keys named in a comment."""
    values = to_toml_values(config)
    scalars = {k: v for k, v in values.items() if not isinstance(v, dict)}
    unset = [f.name for f in fields(config) if getattr(config, f.name) is None]
    body = _ONE_LINE_ARRAY.sub(
        lambda m: (
            "[" + ", ".join(x.strip().rstrip(",") for x in m[1].split("\n") if x.strip()) + "]"
        ),
        tomli_w.dumps(scalars),
    )
    lines = ["", f"# keys: {SOURCES[path]}", f"[{path}]", body.rstrip("\n")]
    if unset:
        lines.append(f"# unset by default: {', '.join(unset)}")
    subs = [(f"{path}.{k}", getattr(config, k)) for k, v in values.items() if isinstance(v, dict)]
    if extra is not None:
        subs.append((f"{path}.timing", extra))
    for sub_path, sub in subs:
        lines += _table_text(sub_path, sub)
    return lines


_ONE_LINE_ARRAY = re.compile(r"\[\n((?:    .*,\n)*)\]")


def render(config: ComplyConfig) -> str:
    """``config`` as the text of a ``comply.toml``: every key, each table headed by where its
    keys are documented."""
    out = [
        "# comply.toml: the configuration of every service, a table each (docs/configuration.md).",
        "# Written by `comply config --defaults`: every key at its default. A key or table left",
        "# out keeps its default; `comply config --config FILE` checks a file.",
    ]
    out += _table_text("robot", config.robot)
    out += _table_text("sim", config.sim)
    out += _table_text("controller", config.controller, extra=config.controller_timing)
    out += _table_text("predictor", config.predictor)
    out += _table_text("supervisor", config.supervisor)
    out += _table_text("recorder", config.recorder)
    return "\n".join(out) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply config``."""
    parser.add_argument(
        "--config",
        default=None,
        metavar="TOML",
        help="the file to check and print with every key it leaves out at its default",
    )
    parser.add_argument(
        "--defaults",
        action="store_true",
        help="print the built-in defaults (the text of the repository's comply.toml)",
    )
    parser.add_argument("--out", default=None, help="write the text to this file, not stdout")


def main(args: argparse.Namespace) -> int:
    """Print (or write) the configuration; exit 2 naming the first wrong key of the file."""
    if args.defaults and args.config:
        print("comply config: --defaults or --config, not both", file=sys.stderr)
        return 2
    try:
        text = render(load(None if args.defaults else args.config))
    except ConfigError as exc:
        print(f"comply config: {exc}", file=sys.stderr)
        return 2
    if args.out is None:
        sys.stdout.write(text)
        return 0
    try:
        Path(args.out).write_text(text)
    except OSError as exc:
        print(f"comply config: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 2
    return 0
