"""Robot descriptions: which arm, with which tool, and what its bridge does.

A description is a TOML file (``deploy/robots/NAME.toml`` for the shipped ones, or any path;
reference in ``docs/robots.md``) loaded into a frozen :class:`RobotDescription`: the arm's URDF
(a file of example-robot-data or a path), its joints in order, the link the tool is mounted on,
the links the tool replaces, the ready posture, the joints' reflected rotor inertia, the
simulated joint friction and the torque-rate limits, who compensates gravity, the wiping tool
(:class:`ToolSpec`) and whether the bridge's F/T wrench is compensated for the tool's weight
(:class:`FtSpec`). Position, velocity and torque limits are the URDF's. Pinocchio and MuJoCo are
both built from it (:mod:`common.robot`), so the sim's state and the controller's model agree by
construction.

Every key is checked (:mod:`common.config`); errors name the file and the key.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.config import check, from_dict, setting
from common.errors import ConfigError

ROBOTS_DIR = Path(__file__).resolve().parent.parent / "deploy" / "robots"
"""Where the shipped descriptions are (``panda.toml``, ...)."""
DEFAULT_ROBOT = "panda"
GRAVITY = ("controller", "bridge")
"""Who compensates gravity: ``controller``, ``Command.tau`` holds g(q); ``bridge``, the arm adds
g(q) itself and ``Command.tau`` is the rest."""
ERD_PREFIX = "example-robot-data:"
MAX_JOINTS = 12


@dataclass(frozen=True)
class ToolSpec:
    """Geometry and inertia of the wiping tool mounted on the flange: an F/T sensor housing
    (a cylinder), then a holder plate and a box sponge below it, axes parallel to the flange's.

    ft_mass_kg, ft_radius_m, ft_length_m: the sensor housing; its length is flange → the
        measuring frame [kg, m, m].
    holder_mass_kg, holder_size_m: the rigid holder plate (x, y, thickness) [kg, m].
    sponge_mass_kg, sponge_size_m: the sponge (x, y, thickness) [kg, m].

    The masses matter: the controller compensates their gravity through Pinocchio, and a
    compensated F/T wrench has the carried tool's static load removed.
    """

    ft_mass_kg: float = setting(0.25, ge=0, unit="kg")
    ft_radius_m: float = setting(0.035, gt=0, unit="m")
    ft_length_m: float = setting(0.03, gt=0, unit="m")
    holder_mass_kg: float = setting(0.12, ge=0, unit="kg")
    holder_size_m: tuple[float, ...] = setting((0.09, 0.07, 0.015), gt=0, unit="m")
    sponge_mass_kg: float = setting(0.03, ge=0, unit="kg")
    sponge_size_m: tuple[float, ...] = setting((0.09, 0.07, 0.03), gt=0, unit="m")

    def __post_init__(self) -> None:
        check(self)
        for name in ("holder_size_m", "sponge_size_m"):
            if len(getattr(self, name)) != 3:
                raise ConfigError(f"{name} = {list(getattr(self, name))}: expected 3 sizes [m]")
        if self.tool_mass_kg <= 0:
            raise ConfigError("holder_mass_kg + sponge_mass_kg must be > 0 (the carried tool)")

    @property
    def tool_length_m(self) -> float:
        """Distance from the F/T measuring frame to the sponge face [m]."""
        return self.holder_size_m[2] + self.sponge_size_m[2]

    @property
    def tool_mass_kg(self) -> float:
        """Mass below the F/T measuring frame [kg]: what the sensor carries."""
        return self.holder_mass_kg + self.sponge_mass_kg

    @property
    def tool_com_ft(self) -> np.ndarray:
        """Centre of mass of the carried tool in the measuring (``tool_body``) frame [m], (3,)."""
        z_holder = self.holder_size_m[2] / 2
        z_sponge = self.holder_size_m[2] + self.sponge_size_m[2] / 2
        z = (self.holder_mass_kg * z_holder + self.sponge_mass_kg * z_sponge) / self.tool_mass_kg
        return np.array([0.0, 0.0, z])


@dataclass(frozen=True)
class FtSpec:
    """The F/T sensor's report. Its measuring frame is the tool's mounting plane,
    ``ft_length_m`` along the flange's z; ``State.wrench_tool`` gives the environment's wrench
    on the tool at the tool point, in the tool frame (axes parallel to the flange's).

    compensated: the bridge removes the carried tool's static weight from the wrench (a
        calibrated sensor's gravity compensation); the project's sim does.
    """

    compensated: bool = setting(True)

    def __post_init__(self) -> None:
        check(self)


@dataclass(frozen=True)
class RobotDescription:
    """One arm with its tool (module docstring; keys in ``docs/robots.md``).

    name: the description's name (the shipped file's stem).
    urdf: the arm's URDF: ``example-robot-data:DIR/urdf/FILE.urdf`` (a file of the
        example-robot-data package) or a path, relative to the description's file.
    joints: the actuated joints in the order of every joint vector on the wire.
    flange: the link the tool is mounted on, z out of the flange.
    remove_links: links of the URDF the tool replaces (a gripper), removed with their joints.
    ready_rad: the ready posture, one value per joint [rad]: the inverse kinematics of the
        sim's start starts there, and a scenario may start in it.
    armature_kgm2: reflected rotor inertia per joint, added to both models [kg·m²].
    damping_nms_per_rad: viscous joint friction per joint, seen only by the sim's physics (the
        controller does not model it, as on a real arm) [N·m·s/rad].
    torque_rate_nm_per_s: the torque-rate limit per joint [N·m/s].
    gravity: who compensates gravity (``GRAVITY``).
    tool: the wiping tool; ft: the F/T sensor's report.
    source: the file it was read from (not a key).
    """

    name: str = setting()
    urdf: str = setting()
    joints: tuple[str, ...] = setting()
    flange: str = setting()
    ready_rad: tuple[float, ...] = setting()
    armature_kgm2: tuple[float, ...] = setting(ge=0, unit="kg·m²")
    damping_nms_per_rad: tuple[float, ...] = setting(ge=0, unit="N·m·s/rad")
    torque_rate_nm_per_s: tuple[float, ...] = setting(gt=0, unit="N·m/s")
    remove_links: tuple[str, ...] = setting(())
    gravity: str = setting("controller")
    tool: ToolSpec = setting(ToolSpec())
    ft: FtSpec = setting(FtSpec())
    source: Path = dataclasses.field(default=ROBOTS_DIR / "panda.toml", compare=False)

    def __post_init__(self) -> None:
        check(self)
        n = len(self.joints)
        if not 1 <= n <= MAX_JOINTS or len(set(self.joints)) != n:
            raise ConfigError(f"joints: expected 1 to {MAX_JOINTS} distinct joint names")
        for name in ("ready_rad", "armature_kgm2", "damping_nms_per_rad", "torque_rate_nm_per_s"):
            if len(getattr(self, name)) != n:
                raise ConfigError(
                    f"{name} has {len(getattr(self, name))} values: expected one per joint ({n})"
                )
        if self.gravity not in GRAVITY:
            raise ConfigError(f"gravity = {self.gravity!r}: expected one of {', '.join(GRAVITY)}")

    @property
    def dof(self) -> int:
        """The number of joints."""
        return len(self.joints)

    def urdf_path(self) -> Path:
        """The arm's URDF file (ConfigError if it is not there)."""
        if self.urdf.startswith(ERD_PREFIX):
            path = example_robot_data_dir() / self.urdf[len(ERD_PREFIX) :]
        else:
            path = (self.source.parent / self.urdf).resolve()
        if not path.is_file():
            raise ConfigError(f"{self.source}: urdf = {self.urdf!r}: no such file ({path})")
        return path


@dataclass(frozen=True)
class RobotConfig:
    """The ``[robot]`` table of ``comply.toml``: the robot a deployment serves.

    description: a shipped robot description (``panda``, ``ur5``; ``deploy/robots/``) or the
        path of a description file. The controller and the predictor build their model of the
        arm from it; in an episode the scenario's ``[robot] description`` takes its place.
    """

    description: str = setting(DEFAULT_ROBOT)

    def __post_init__(self) -> None:
        check(self)
        if not self.description:
            raise ConfigError("description: expected a robot description's name or path")


@functools.cache
def example_robot_data_dir() -> Path:
    """The ``robots`` folder of example-robot-data (its URDFs and meshes)."""
    import cmeel  # shipped with example-robot-data

    base = Path(cmeel.__file__).resolve().parent.parent
    found = base.glob("**/example-robot-data/robots")
    for c in (base / "cmeel.prefix/share/example-robot-data/robots", *found):
        if (c / "panda_description").is_dir():
            return c
    raise ConfigError(
        "example-robot-data's robots were not found; install example-robot-data (make setup does)"
    )


def shipped_descriptions() -> tuple[str, ...]:
    """The names of the shipped descriptions (``deploy/robots/*.toml``)."""
    return tuple(sorted(p.stem for p in ROBOTS_DIR.glob("*.toml")))


def description_path(name_or_path: str | os.PathLike[str]) -> Path:
    """The file of a shipped description's name (``panda``) or of a path."""
    text = os.fspath(name_or_path)
    if text and "/" not in text and not text.endswith(".toml"):
        path = ROBOTS_DIR / f"{text}.toml"
        if not path.is_file():
            raise ConfigError(
                f"robot description {text!r} is not shipped; shipped: "
                f"{', '.join(shipped_descriptions())} (or give a path to a .toml file)"
            )
        return path
    return Path(text)


@functools.cache
def _load(path: Path) -> RobotDescription:
    try:
        if not path.is_file():
            raise ConfigError(f"{path}: no such robot description file")
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read the robot description ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML ({e})") from None
    try:
        description = from_dict(RobotDescription, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    description = dataclasses.replace(description, source=path)
    description.urdf_path()  # the URDF is named in the error here, not at the first use
    return description


def load_description(name_or_path: str | os.PathLike[str] = DEFAULT_ROBOT) -> RobotDescription:
    """The description of a shipped name (``panda``) or a file path, checked; ConfigError
    naming the file and the key."""
    return _load(description_path(name_or_path).resolve())


__all__ = [
    "DEFAULT_ROBOT",
    "GRAVITY",
    "FtSpec",
    "RobotConfig",
    "RobotDescription",
    "ToolSpec",
    "description_path",
    "load_description",
    "shipped_descriptions",
]
