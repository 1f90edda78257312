"""Zenoh key expressions of the wire contract, built in one place.

Every service builds its keys from a :class:`Keys` instance; no key is written as a string
literal anywhere else. The layout is ``<prefix>/<robot>/...`` with defaults ``comply`` and
``panda`` (see ``docs/protocol.md``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from common.errors import ConfigError

_SEGMENT = re.compile(r"^[A-Za-z0-9_\-]+$")

SERVICES = ("sim", "controller", "predictor", "supervisor", "recorder")


def _check_segment(name: str, value: str) -> None:
    if not isinstance(value, str) or not _SEGMENT.match(value):
        raise ConfigError(
            f"{name} = {value!r} is not a valid key segment: use letters, digits, '_' or '-' "
            "(no '/', '*', '$', spaces)"
        )


@dataclass(frozen=True)
class Keys:
    """All key expressions for one robot.

    robot: robot name, one key segment (default ``panda``).
    prefix: top-level key segment shared by all comply traffic (default ``comply``).
    """

    robot: str = "panda"
    prefix: str = "comply"

    def __post_init__(self) -> None:
        _check_segment("robot", self.robot)
        _check_segment("prefix", self.prefix)

    @property
    def root(self) -> str:
        """``<prefix>/<robot>``: every key of this robot lies below it."""
        return f"{self.prefix}/{self.robot}"

    @property
    def all(self) -> str:
        """Wildcard matching every key of this robot."""
        return f"{self.root}/**"

    @property
    def observed(self) -> str:
        """Wildcard matching every key of this robot but the 1 kHz loop's own (``state`` and
        ``command``, one chunk below the root): what observers such as the recorder subscribe
        to; the loop's traffic reaches them in the bridge's logs (``state_log``,
        ``command_log``)."""
        return f"{self.root}/*/*/**"

    @property
    def state(self) -> str:
        """Robot bridge → controller, 1 kHz."""
        return f"{self.root}/state"

    @property
    def command(self) -> str:
        """Controller → robot bridge, one per state."""
        return f"{self.root}/command"

    @property
    def state_log(self) -> str:
        """Robot bridge → observers: the states it published, in batches."""
        return f"{self.root}/log/state"

    @property
    def command_log(self) -> str:
        """Robot bridge → observers: the commands it took, in batches."""
        return f"{self.root}/log/command"

    @property
    def telemetry(self) -> str:
        """Controller → predictor, recorder."""
        return f"{self.root}/control/telemetry"

    @property
    def mode(self) -> str:
        """Supervisor → controller, on change and periodically."""
        return f"{self.root}/control/mode"

    @property
    def task(self) -> str:
        """Supervisor → controller: the VMP and force profile of an episode."""
        return f"{self.root}/control/task"

    @property
    def score(self) -> str:
        """Predictor → supervisor."""
        return f"{self.root}/predictor/score"

    @property
    def models(self) -> str:
        """Queryable of the predictor: list / load / unload models."""
        return f"{self.root}/predictor/models"

    @property
    def status(self) -> str:
        """Supervisor → anyone."""
        return f"{self.root}/supervisor/status"

    @property
    def episode(self) -> str:
        """Robot bridge → anyone: episode start / end and disturbance events of the sim."""
        return f"{self.root}/sim/episode"

    def alive(self, service: str) -> str:
        """Liveliness token of one service (``sim``, ``controller``, ...)."""
        _check_segment("service", service)
        return f"{self.root}/alive/{service}"

    @property
    def alive_all(self) -> str:
        """Wildcard matching the liveliness token of every service."""
        return f"{self.root}/alive/*"

    def service_of_alive(self, key: str) -> str | None:
        """The service name of a liveliness key of this robot, or None for another key."""
        head = f"{self.root}/alive/"
        if key.startswith(head) and "/" not in key[len(head) :]:
            return key[len(head) :]
        return None
