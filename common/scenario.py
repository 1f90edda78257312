"""Scenario files: what one episode wipes, how hard, for how long, and what goes wrong.

A scenario is a TOML file (public format, reference in ``docs/scenarios.md``) loaded into frozen
dataclasses. Every key is declared once, as a dataclass field built by :func:`_key`, with its
default, allowed range or values and a one-line meaning; validation, the error messages and the
reference tables of the docs (:func:`format_reference`) all read that one declaration.

Validation runs in ``__post_init__``, so a ``Surface`` or ``Task`` built in code is checked the
same way as one read from a file. Errors are :class:`ScenarioError`, one at a time (the first
found), naming the file and the dotted key::

    deploy/x.toml: [surface].shape = 'cube' is not allowed; allowed: flat, slope, step, ...
"""

# No `from __future__ import annotations`: the checks dispatch on the real field types.
import json
import math
import numbers
import os
import sys
import tomllib
import typing
import unicodedata
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import IO, Any, ClassVar

import numpy as np

from common import messages as wire
from common.errors import ConfigError
from common.pattern import PATTERNS
from common.surface import SHAPES

MODES = ("lockstep", "realtime")
VEC3 = tuple[float, float, float]

# A disturbance may end this much after the episode (float round-off of at_s + duration_s) [s].
_END_TOLERANCE_S = 1e-9
# Below this norm a drag direction has no usable direction.
_MIN_DIRECTION_NORM = 1e-9


class ScenarioError(ConfigError):
    """A scenario is unreadable, has an unknown or missing key, a wrong type or a bad value.

    problem: the message after the key, e.g. ``" must be a number, got str 'long'"``.
    key: dotted key of the offending value (``"[task].force_n"``), empty for whole-file problems.
    source: the file path, ``"<dict>"``, or the class name for a dataclass built in code.
    """

    def __init__(self, problem: str, key: str = "", source: str = "") -> None:
        self.problem, self.key, self.source = problem, key, source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{key}{problem}")

    def located(self, source: str, prefix: str = "") -> "ScenarioError":
        """The same error seen from ``source``, with the enclosing table in front of the key."""
        return ScenarioError(self.problem, prefix + self.key, source)


# --- Key declarations -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class KeySpec:
    """What one scenario key accepts.

    doc: meaning of the key, with units where the name does not carry them.
    lo, hi: bounds, a number, a per-coordinate tuple for vectors, or the name of a sibling key
        whose value is the bound (``force_amplitude_n <= force_n``); None for unbounded.
    lo_open, hi_open: the bound itself is excluded.
    choices: the allowed strings of an enumeration.
    unit_vector: a vector normalised on load (its norm must be non-zero).
    default_text: how the docs show a default that is computed (``name``).
    folder_name: a string that names folders and files (``name``): :func:`_as_folder_name`.
    """

    doc: str
    lo: float | VEC3 | str | None = None
    hi: float | VEC3 | str | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] = ()
    unit_vector: bool = False
    default_text: str | None = None
    folder_name: bool = False


def _key(
    default: Any = MISSING,
    *,
    doc: str,
    lo: float | VEC3 | str | None = None,
    hi: float | VEC3 | str | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    choices: tuple[str, ...] = (),
    unit_vector: bool = False,
    default_text: str | None = None,
    folder_name: bool = False,
) -> Any:
    """A dataclass field that is also a scenario key; no ``default`` makes the key required."""
    spec = KeySpec(doc, lo, hi, lo_open, hi_open, choices, unit_vector, default_text, folder_name)
    return field(default=default, metadata={"spec": spec})


def _specs(cls: type) -> list[tuple[str, Any, KeySpec]]:
    """(name, type, spec) of the scenario keys of a dataclass, in declaration order."""
    return [(f.name, f.type, f.metadata["spec"]) for f in fields(cls) if "spec" in f.metadata]


def key_names(cls: type) -> tuple[str, ...]:
    """The scenario keys a section dataclass accepts, in declaration order."""
    return tuple(name for name, _, _ in _specs(cls))


# --- Value checks -----------------------------------------------------------------------------


def _show(value: object) -> str:
    try:
        text = repr(value)
    except ValueError:  # an int too long to convert to text
        return "<too large to show>"
    return text if len(text) <= 60 else text[:57] + "..."


def _got(value: object) -> str:
    return f"got {type(value).__name__} {_show(value)}"


def _num(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _as_float(key: str, value: object) -> float:
    # bool is an int subclass; `true` for a force is a mistake, never 1.0.
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ScenarioError(f" must be a number, {_got(value)}", key)
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise ScenarioError(f" must be finite, {_got(value)}", key)
    return number


def _as_int(key: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ScenarioError(f" must be an integer, {_got(value)}", key)
    return int(value)


def _as_choice(key: str, value: object, spec: KeySpec) -> str:
    if not isinstance(value, str):
        allowed = f"; allowed: {', '.join(spec.choices)}" if spec.choices else ""
        raise ScenarioError(f" must be a string, {_got(value)}{allowed}", key)
    if spec.choices and value not in spec.choices:
        raise ScenarioError(
            f" = {_show(value)} is not allowed; allowed: {', '.join(spec.choices)}", key
        )
    if not spec.choices and not value:
        raise ScenarioError(" must be a non-empty string", key)
    return _as_folder_name(key, value) if spec.folder_name else value


def _wire_max_len(message: type, field_name: str) -> int:
    """The length limit [characters] of string field ``field_name`` of a wire message class
    (its ``Str(max_len=...)`` in ``common/messages.py``)."""
    hint = typing.get_type_hints(message, include_extras=True)[field_name]
    (spec,) = [m for m in getattr(hint, "__metadata__", ()) if isinstance(m, wire.Str)]
    return spec.max_len


NAME_MAX_CHARS = min(
    _wire_max_len(wire.EpisodeEvent, "scenario"), _wire_max_len(wire.Task, "episode")
)
"""Longest scenario name [characters]: the name travels as ``EpisodeEvent.scenario`` and
``Task.episode``, and a longer one could not be sent (the supervisor would fail at start-up)."""

NAME_MAX_BYTES = 200
"""Longest scenario name in UTF-8 [bytes]: it names folders and files (``runs/<name>/``,
``<name>-s<seed>.parquet``), at most 255 bytes on Linux file systems, with room for suffixes."""

_NAME_RULE = (
    "a scenario name names folders (runs/<name>/), so it must not contain '/', '\\' or "
    "control characters, nor start with '.'"
)


def _char_text(c: str) -> str:
    return repr(c) if c.isprintable() else f"U+{ord(c):04X}"


def _as_folder_name(key: str, value: str) -> str:
    """``value`` if it can go on the wire as the episode's name and name a folder."""
    if len(value) > NAME_MAX_CHARS:
        raise ScenarioError(
            f" = {_show(value)} is {len(value)} characters long; at most {NAME_MAX_CHARS} "
            "allowed (the wire limit of EpisodeEvent.scenario and Task.episode)",
            key,
        )
    for i, c in enumerate(value):
        # Cc: C0 controls (NUL, tab, newline, ...), DEL and C1; Cs: a lone surrogate, which
        # is no UTF-8 at all.
        if c in "/\\" or unicodedata.category(c) in ("Cc", "Cs"):
            raise ScenarioError(
                f" = {_show(value)} contains {_char_text(c)} at position {i}; {_NAME_RULE}", key
            )
    if value.startswith("."):
        raise ScenarioError(f" = {_show(value)} starts with '.'; {_NAME_RULE}", key)
    size = len(value.encode("utf-8"))
    if size > NAME_MAX_BYTES:
        raise ScenarioError(
            f" = {_show(value)} is {size} bytes long in UTF-8; at most {NAME_MAX_BYTES} allowed "
            "(it names folders and files)",
            key,
        )
    return value


def _bound(obj: object, bound: float | str | None) -> tuple[float | None, str]:
    """A bound's value and how messages show it (a sibling key shows its name and value)."""
    if isinstance(bound, str):
        value = getattr(obj, bound)
        return value, f"{bound} ({_num(value)})"
    return bound, "" if bound is None else _num(bound)


def _range_text(lo: float | str | None, hi: float | str | None, spec: KeySpec) -> str:
    """The allowed range as the docs and the messages show it: ``[0, 40]``, ``> 0``, ``any``."""
    lo_text = lo if isinstance(lo, str) else None if lo is None else _num(lo)
    hi_text = hi if isinstance(hi, str) else None if hi is None else _num(hi)
    if lo_text is not None and hi_text is not None:
        return f"{'(' if spec.lo_open else '['}{lo_text}, {hi_text}{')' if spec.hi_open else ']'}"
    if lo_text is not None:
        return f"{'>' if spec.lo_open else '>='} {lo_text}"
    if hi_text is not None:
        return f"{'<' if spec.hi_open else '<='} {hi_text}"
    return "any"


def _in_range(
    obj: object,
    key: str,
    value: float,
    spec: KeySpec,
    lo: float | str | None,
    hi: float | str | None,
) -> float:
    (lo_value, lo_text), (hi_value, hi_text) = _bound(obj, lo), _bound(obj, hi)
    if lo_value is not None and (value < lo_value or (spec.lo_open and value == lo_value)):
        need = f"{'>' if spec.lo_open else '>='} {lo_text}"
    elif hi_value is not None and (value > hi_value or (spec.hi_open and value == hi_value)):
        need = f"{'<' if spec.hi_open else '<='} {hi_text}"
    else:
        return value
    both = f"; allowed: {_range_text(lo, hi, spec)}" if lo is not None and hi is not None else ""
    raise ScenarioError(f" = {_show(value)} is out of range: must be {need}{both}", key)


def _as_vector(obj: object, key: str, value: object, spec: KeySpec) -> VEC3:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise ScenarioError(f" must be a list of 3 numbers, {_got(value)}", key)
    lo = spec.lo if isinstance(spec.lo, tuple) else (spec.lo,) * 3
    hi = spec.hi if isinstance(spec.hi, tuple) else (spec.hi,) * 3
    vector = tuple(
        _in_range(obj, f"{key}[{i}]", _as_float(f"{key}[{i}]", x), spec, lo[i], hi[i])
        for i, x in enumerate(value)
    )
    if spec.unit_vector:
        norm = math.hypot(*vector)
        if norm < _MIN_DIRECTION_NORM:
            raise ScenarioError(f" = {_show(value)} must have a non-zero norm", key)
        # Leave a vector that is already unit alone, so a saved scenario reloads bit-identical.
        if abs(norm - 1.0) > 1e-12:
            vector = tuple(x / norm for x in vector)
    return vector  # (3,)


JOINTS = tuple[float, ...]
"""The type of a scenario key holding one number per joint."""
_MAX_JOINTS = 12


def _as_joints(obj: object, key: str, value: object, spec: KeySpec) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) > _MAX_JOINTS:
        raise ScenarioError(f" must be a list of at most {_MAX_JOINTS} numbers, {_got(value)}", key)
    return tuple(
        _in_range(obj, f"{key}[{i}]", _as_float(f"{key}[{i}]", x), spec, spec.lo, spec.hi)
        for i, x in enumerate(value)
    )


def _checked(obj: object, key: str, kind: Any, value: object, spec: KeySpec) -> object:
    if kind == JOINTS:
        return _as_joints(obj, key, value, spec)
    if kind is float:
        return _in_range(obj, key, _as_float(key, value), spec, spec.lo, spec.hi)
    if kind is int:
        return _in_range(obj, key, _as_int(key, value), spec, spec.lo, spec.hi)
    if kind is str:
        return _as_choice(key, value, spec)
    return _as_vector(obj, key, value, spec)


def _validate(obj: object) -> None:
    """Check every key of a section dataclass in declaration order; store the converted values."""
    for name, kind, spec in _specs(type(obj)):
        try:
            value = _checked(obj, name, kind, getattr(obj, name), spec)
        except ScenarioError as error:
            raise error.located(type(obj).__name__) from None
        object.__setattr__(obj, name, value)  # int -> float, list -> tuple, unit direction


# --- Sections ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Surface:
    """The surface being wiped. Keys of other shapes are accepted and ignored."""

    shape: str = _key("flat", choices=SHAPES, doc="Geometry of the surface under the wiping area.")
    angle_deg: float = _key(
        15.0,
        lo=-30.0,
        hi=30.0,
        doc="`slope`: tilt about the world y axis, positive raises the surface towards +x; the "
        "wiping area's center stays put.",
    )
    step_height_m: float = _key(
        0.02,
        lo=-0.05,
        hi=0.05,
        doc="`step`: height of a step across the wiping area, perpendicular to world x at the "
        "center: the side towards +x is higher by step_height_m (the paper's threshold).",
    )
    step_run_m: float = _key(
        0.08,
        lo=0.0,
        hi=0.2,
        doc="`step`: horizontal length of the riser, centred on the step's line; it rises along "
        "half a cosine, tangent to both treads. 0: a vertical riser, a wall for the rigid sponge.",
    )
    radius_m: float = _key(
        0.25,
        lo=0.1,
        hi=1.0,
        doc="`half_circle`: radius of a concave half-cylinder whose axis is along world y; "
        "center_m is the bottom of the trough.",
    )
    amplitude_m: float = _key(
        0.01,
        lo=0.0,
        hi=0.05,
        doc="`wave`: amplitude of a sine wave along world x, "
        "z = amplitude_m·sin(2π(x − center x)/wavelength_m).",
    )
    wavelength_m: float = _key(
        0.3,
        lo=0.05,
        hi=2.0,
        doc="`wave`: wavelength of the sine wave along world x. With the default amplitude the "
        "troughs' radius of curvature (23 cm) exceeds the sponge's (13.5 cm), so the rigid sponge "
        "can follow the surface; sharper waves are allowed but make it bridge the troughs.",
    )
    friction: float = _key(
        0.5, lo=0.05, hi=2.0, doc="Sliding friction coefficient between tool and surface."
    )
    center_m: tuple[float, float, float] = _key(
        (0.5, 0.0, 0.2),
        lo=(-1.0, -1.0, 0.0),
        hi=(1.0, 1.0, 0.8),
        doc="World position of the wiping area's center, on the surface; the path is centred here.",
    )

    def __post_init__(self) -> None:
        _validate(self)


@dataclass(frozen=True, slots=True, kw_only=True)
class Task:
    """The wiping motion and the normal force to hold while wiping."""

    pattern: str = _key(
        "circle", choices=PATTERNS, doc="Path in the surface's tangent plane, repeated."
    )
    size_m: float = _key(
        0.10,
        lo=0.01,
        hi=0.3,
        doc="Circle diameter, line length, figure8 width or zigzag width.",
    )
    period_s: float = _key(4.0, lo=0.5, hi=60.0, doc="Time for one loop of the pattern.")
    force_n: float = _key(
        10.0, lo=0.0, hi=40.0, doc="Mean target normal force the tool presses with."
    )
    force_amplitude_n: float = _key(
        0.0,
        lo=0.0,
        hi="force_n",
        doc="Amplitude of the sine force profile: F(t) = force_n − force_amplitude_n·"
        "sin(2πt/period_s), never negative. 0 holds a constant force.",
    )

    def __post_init__(self) -> None:
        _validate(self)

    def target_force_n(self, t_s: float) -> float:
        """Target normal force [N] at time ``t_s`` [s] since the episode start."""
        return self.force_n - self.force_amplitude_n * math.sin(2.0 * math.pi * t_s / self.period_s)


_LEAD_S_DOC = "The object appears where the path will be lead_s after at_s."


@dataclass(frozen=True, slots=True, kw_only=True)
class Disturbance:
    """Something that goes wrong during the episode, active on [at_s, at_s + duration_s).

    Use a subclass, one per ``kind``; the base class holds the keys every kind has.
    """

    kind: ClassVar[str] = ""

    at_s: float = _key(
        lo=0.0,
        doc="Start time since the episode start; must be < the episode's duration_s.",
    )
    duration_s: float = _key(
        2.0,
        lo=0.0,
        lo_open=True,
        doc="How long the disturbance lasts; at_s + duration_s must be <= the episode's "
        "duration_s.",
    )

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def end_s(self) -> float:
        """Time [s] since the episode start at which the disturbance is over."""
        return self.at_s + self.duration_s

    def active(self, t_s: float) -> bool:
        """Whether the disturbance acts at time ``t_s`` [s]: at_s <= t_s < end_s."""
        return self.at_s <= t_s < self.end_s


@dataclass(frozen=True, slots=True, kw_only=True)
class Collision(Disturbance):
    """An object (a box) appears on the path ahead of the tool."""

    kind: ClassVar[str] = "collision"

    size_m: float = _key(0.04, lo=0.01, hi=0.15, doc="Edge length of the box.")
    lead_s: float = _key(0.3, lo=0.0, hi=10.0, doc=_LEAD_S_DOC)


@dataclass(frozen=True, slots=True, kw_only=True)
class Block(Disturbance):
    """A hand-like obstacle occupies the wiping area."""

    kind: ClassVar[str] = "block"

    size_m: float = _key(0.09, lo=0.04, hi=0.2, doc="Palm width of the hand.")
    lead_s: float = _key(0.3, lo=0.0, hi=10.0, doc=_LEAD_S_DOC)


DRAG_BODIES = ("tool", "link2", "link3", "link4", "link5", "link6", "link7")
"""Where a drag's force acts: the tool (below the F/T sensor: it measures the drag) or one of
the arm's links (``panda_link<i>``, at its centre of mass: the sensor does not)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Drag(Disturbance):
    """An external force pulls the arm (at the tool, or at a link) away from the path."""

    kind: ClassVar[str] = "drag"

    force_n: float = _key(
        30.0, lo=0.0, hi=200.0, lo_open=True, doc="Peak magnitude of the external force."
    )
    direction: tuple[float, float, float] = _key(
        (0.0, 0.0, 1.0),
        unit_vector=True,
        doc="Direction of the force in the world frame; any non-zero vector, normalised on load.",
    )
    ramp_s: float = _key(
        0.1,
        lo=0.0,
        hi=2.0,
        doc="Rise and fall time of the force (linear ramps); at most half of duration_s.",
    )
    hand_stiffness_n_per_m: float = _key(
        0.0,
        lo=0.0,
        hi=1e5,
        doc="0: the force is prescribed (force_n along direction, with the ramps). > 0: a hand "
        "grabs the tool where it is at at_s and moves hand_travel_m along direction at "
        "hand_speed_m_s, pulling with this stiffness times its lead over the tool, at most "
        "force_n (ramped): the interaction force then depends on how much the arm yields.",
    )
    hand_speed_m_s: float = _key(
        0.2, lo=0.0, hi=2.0, doc="Speed of the hand along direction (hand_stiffness_n_per_m > 0)."
    )
    hand_travel_m: float = _key(
        0.1,
        lo=0.0,
        hi=1.0,
        doc="How far the hand moves from the grip before it holds still "
        "(hand_stiffness_n_per_m > 0).",
    )
    body: str = _key(
        "tool",
        choices=DRAG_BODIES,
        doc="Where the force acts: the tool (the F/T sensor measures it) or an arm link "
        "(link2-link7, at its centre of mass: a person bumping the elbow; the sensor does not "
        "measure it). A hand's grip is then on that link.",
    )

    def __post_init__(self) -> None:
        _validate(self)
        # Longer ramps would overlap and the force would never reach force_n.
        if 2.0 * self.ramp_s > self.duration_s:
            raise ScenarioError(
                f" = {_show(self.ramp_s)} is out of range: must be <= duration_s / 2 "
                f"({_num(self.duration_s / 2.0)})",
                "ramp_s",
                "Drag",
            )

    def magnitude_n(self, t_s: float) -> float:
        """Force magnitude [N] at ``t_s`` [s]: 0 outside the window, linear ramps, flat top."""
        if not self.active(t_s):
            return 0.0
        if self.ramp_s == 0.0:
            return self.force_n
        rise = (t_s - self.at_s) / self.ramp_s
        fall = (self.end_s - t_s) / self.ramp_s
        return self.force_n * min(1.0, rise, fall)

    def force_at(self, t_s: float, grab_world, p_tool_world):
        """The drag's force on the tool [N] (3,) at ``t_s`` [s], world frame.

        grab_world: where the tool was at ``at_s`` (the hand's grip) [m] (3,);
        p_tool_world: where it is now [m] (3,). Prescribed (``hand_stiffness_n_per_m = 0``):
        ``magnitude_n`` along ``direction``. A hand: k·(grip + direction·s − p) with
        s = min(v·(t − at_s), travel), its magnitude at most ``magnitude_n`` (the ramps let go
        of it smoothly at the end).
        """
        d = np.asarray(self.direction, dtype=float)
        cap = self.magnitude_n(t_s)
        if self.hand_stiffness_n_per_m == 0.0:
            return cap * d
        s = min(self.hand_speed_m_s * (t_s - self.at_s), self.hand_travel_m)
        hand = np.asarray(grab_world, float) + d * s
        f = self.hand_stiffness_n_per_m * (hand - np.asarray(p_tool_world, float))
        norm = float(np.linalg.norm(f))
        return f if norm <= cap else f * (cap / norm)


@dataclass(frozen=True, slots=True, kw_only=True)
class LoseContact(Disturbance):
    """The surface drops away under the tool, then comes back."""

    kind: ClassVar[str] = "lose_contact"

    drop_m: float = _key(
        0.05, lo=0.0, hi=0.3, lo_open=True, doc="How far the surface drops along -z."
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class FrictionChange(Disturbance):
    """The surface's friction coefficient jumps, then returns to [surface].friction."""

    kind: ClassVar[str] = "friction"

    friction: float = _key(
        1.5, lo=0.05, hi=2.0, doc="Sliding friction coefficient while the disturbance is active."
    )


DISTURBANCE_TYPES: dict[str, type[Disturbance]] = {
    cls.kind: cls for cls in (Collision, Block, Drag, LoseContact, FrictionChange)
}
DISTURBANCE_KINDS = tuple(DISTURBANCE_TYPES)


ROBOT_STARTS = ("path", "ready", "joints")


@dataclass(frozen=True, slots=True, kw_only=True)
class Robot:
    """The simulated arm and its start. The table is optional; a scenario file written by the
    project has it only when it differs from the default."""

    description: str = _key(
        "panda",
        doc="The simulated arm: a shipped robot description (`panda`; `deploy/robots/`) or the "
        "path of a description file, relative to the scenario's folder (`docs/robots.md`).",
    )
    start: str = _key(
        "path",
        choices=ROBOT_STARTS,
        doc="Where the arm starts: `path`, the sponge 2 mm above the pattern's first point (the "
        "inverse kinematics of that pose from the ready posture); `ready`, the arm's ready "
        "posture (`common.robot.Q_READY`); `joints`, the joint positions `start_joints_rad`. "
        "Away from the path the controller plans its approach first (`docs/controller.md`).",
    )
    start_joints_rad: tuple[float, ...] = _key(
        (),
        lo=-2.0 * math.pi,
        hi=2.0 * math.pi,
        doc='`start = "joints"`: the joint positions at the start, one per joint of the arm, '
        "each within its joint's limits (checked by the sim) [rad].",
    )

    def __post_init__(self) -> None:
        _validate(self)
        if self.start == "joints" and not self.start_joints_rad:
            raise ScenarioError(
                ' is missing: start = "joints" needs the joint positions',
                "start_joints_rad",
                "Robot",
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class Scenario:
    """One episode: surface, task, disturbances, length and how time runs."""

    name: str = _key(
        "unnamed",
        doc="Name of the scenario, used to label runs and logs; it names the run's folder "
        "(`runs/<name>/`) and travels in messages.",
        default_text="file stem",
        folder_name=True,
    )
    duration_s: float = _key(
        30.0, lo=0.0, hi=3600.0, lo_open=True, doc="Length of the episode (simulated time)."
    )
    seed: int = _key(
        0,
        lo=0,
        hi=2**32 - 1,
        doc="Seed of every random draw, so an episode can be repeated (fits every RNG's API).",
    )
    mode: str = _key(
        "lockstep",
        choices=MODES,
        doc="`lockstep`: the sim waits for every service each tick (reproducible, as fast as "
        "the machine allows); `realtime`: the sim runs on the wall clock.",
    )
    surface: Surface = field(default_factory=Surface)
    task: Task = field(default_factory=Task)
    robot: Robot = field(default_factory=Robot)
    # In file order, so error messages and logs can refer to disturbances[i].
    disturbances: tuple[Disturbance, ...] = ()
    # Where the scenario came from, for messages only: not part of its identity.
    source: str = field(default="<dict>", compare=False)

    def __post_init__(self) -> None:
        _validate(self)
        for name, cls in (("surface", Surface), ("task", Task), ("robot", Robot)):
            if not isinstance(getattr(self, name), cls):
                raise ScenarioError(
                    f" must be a {cls.__name__}, {_got(getattr(self, name))}", name, "Scenario"
                )
        if not isinstance(self.disturbances, list | tuple):
            raise ScenarioError(
                f" must be a tuple, {_got(self.disturbances)}", "disturbances", "Scenario"
            )
        object.__setattr__(self, "disturbances", tuple(self.disturbances))
        for i, disturbance in enumerate(self.disturbances):
            self._check_disturbance(f"disturbances[{i}].", disturbance)

    def _check_disturbance(self, prefix: str, disturbance: object) -> None:
        if not isinstance(disturbance, Disturbance) or not disturbance.kind:
            raise ScenarioError(
                f" must be one of {', '.join(c.__name__ for c in DISTURBANCE_TYPES.values())}, "
                f"{_got(disturbance)}",
                prefix[:-1],
                "Scenario",
            )
        episode = f"the episode's duration_s ({_num(self.duration_s)})"
        if disturbance.at_s >= self.duration_s:
            raise ScenarioError(
                f" = {_show(disturbance.at_s)} is out of range: must be < {episode}",
                prefix + "at_s",
                "Scenario",
            )
        if disturbance.end_s > self.duration_s + _END_TOLERANCE_S:
            raise ScenarioError(
                f" = {_show(disturbance.duration_s)} is out of range: at_s + duration_s = "
                f"{_num(disturbance.end_s)} must be <= {episode}",
                prefix + "duration_s",
                "Scenario",
            )


# --- Loading ----------------------------------------------------------------------------------

_TABLES = ("surface", "task", "robot", "disturbances")


def _check_keys(table: dict, allowed: tuple[str, ...], prefix: str, what: str = "") -> None:
    for key in table:
        if key not in allowed:
            raise ScenarioError(
                f" is not a known key{what}; allowed keys: {', '.join(allowed)}", f"{prefix}{key}"
            )


def _table(data: dict, key: str, label: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ScenarioError(f" must be a table ({label}), {_got(value)}", key)
    return value


def _build(cls: type, values: dict, prefix: str) -> Any:
    try:
        return cls(**values)
    except ScenarioError as error:
        raise error.located("", prefix) from None


def _disturbance(entry: object, prefix: str) -> Disturbance:
    if not isinstance(entry, dict):
        raise ScenarioError(f" must be a table ([[disturbances]]), {_got(entry)}", prefix[:-1])
    if "kind" not in entry:
        raise ScenarioError(
            f" is missing; allowed: {', '.join(DISTURBANCE_KINDS)}", prefix + "kind"
        )
    kind = _as_choice(prefix + "kind", entry["kind"], KeySpec("", choices=DISTURBANCE_KINDS))
    cls = DISTURBANCE_TYPES[kind]
    values = {k: v for k, v in entry.items() if k != "kind"}
    _check_keys(values, ("kind", *key_names(cls)), prefix, f" for kind {kind!r}")
    if "at_s" not in values:
        raise ScenarioError(
            " is missing: every disturbance needs a start time (>= 0)", prefix + "at_s"
        )
    return _build(cls, values, prefix)


def _scenario(data: object, source: str) -> Scenario:
    if not isinstance(data, dict):
        raise ScenarioError(f"the top level must be a table, {_got(data)}")
    _check_keys(data, (*key_names(Scenario), *_TABLES), "")
    surface = _table(data, "surface", "[surface]")
    task = _table(data, "task", "[task]")
    robot = _table(data, "robot", "[robot]")
    _check_keys(surface, key_names(Surface), "[surface].")
    _check_keys(task, key_names(Task), "[task].")
    _check_keys(robot, key_names(Robot), "[robot].")
    entries = data.get("disturbances", [])
    if not isinstance(entries, list | tuple):
        raise ScenarioError(
            f" must be an array of tables ([[disturbances]]), {_got(entries)}", "disturbances"
        )
    scalars = {k: v for k, v in data.items() if k not in _TABLES}
    if "name" not in scalars and source != "<dict>":
        scalars["name"] = Path(source).stem
    return _build(
        Scenario,
        {
            **scalars,
            "surface": _build(Surface, surface, "[surface]."),
            "task": _build(Task, task, "[task]."),
            "robot": _build(Robot, robot, "[robot]."),
            "disturbances": tuple(
                _disturbance(entry, f"disturbances[{i}].") for i, entry in enumerate(entries)
            ),
            "source": source,
        },
        "",
    )


def scenario_from_dict(data: dict, source: str = "<dict>") -> Scenario:
    """Validate a parsed scenario (the TOML document as a dict) into a :class:`Scenario`.

    source: where ``data`` came from, shown in error messages; a file path also gives the
        default ``name`` (its stem).
    Raises ScenarioError for the first problem found.
    """
    try:
        return _scenario(data, source)
    except ScenarioError as error:
        raise error.located(source) from None


def load_scenario(path: str | os.PathLike[str]) -> Scenario:
    """Read and validate the scenario file at ``path``.

    Raises ScenarioError (and nothing else) if the file is missing, unreadable, not valid TOML
    or not a valid scenario.
    """
    if not isinstance(path, str | os.PathLike):
        raise ScenarioError(f"scenario path must be a str or a path, {_got(path)}")
    source = os.fspath(path)
    try:
        with open(source, "rb") as file:
            data = tomllib.load(file)
    except FileNotFoundError:
        raise ScenarioError("file not found", source=str(source)) from None
    except OSError as error:
        raise ScenarioError(f"cannot read file: {error.strerror or error}", source=source) from None
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"invalid TOML: {error}", source=source) from None
    except (ValueError, RecursionError) as error:  # not UTF-8, NUL in path, absurdly deep nesting
        raise ScenarioError(f"cannot parse file: {error}", source=source) from None
    return scenario_from_dict(data, source)


def scenario_to_dict(scenario: Scenario) -> dict:
    """The scenario as plain dicts, lists, str, int and float (TOML- and msgpack-ready).

    ``scenario_from_dict(scenario_to_dict(s)) == s`` holds exactly. The ``robot`` table is
    there only when it differs from the default.
    """

    def section(obj: object) -> dict:
        return {
            name: list(value) if isinstance(value, tuple) else value
            for name in key_names(type(obj))
            for value in (getattr(obj, name),)
        }

    robot = {"robot": section(scenario.robot)} if scenario.robot != Robot() else {}
    return {
        **section(scenario),
        "surface": section(scenario.surface),
        "task": section(scenario.task),
        **robot,
        "disturbances": [{"kind": d.kind, **section(d)} for d in scenario.disturbances],
    }


def toml_value(value: object) -> str:
    """One TOML value: bool, int, finite float, string, array or inline table."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ScenarioError(f"cannot write the non-finite value {value} as TOML")
        return repr(value)
    if isinstance(value, str):
        # A JSON string is a TOML basic string once DEL, which JSON leaves bare, is escaped
        # (ensure_ascii would write characters beyond U+FFFF as surrogate pairs TOML rejects).
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise ScenarioError(f"cannot write {type(value).__name__} as TOML")


def scenario_toml(data: dict) -> str:
    """TOML text of a scenario dict (``scenario_to_dict``), one top-level key per line, tables
    inline (``surface = {...}``, ``disturbances = [{...}, ...]``). Loading it gives back the
    same scenario."""
    return "".join(f"{k} = {toml_value(v)}\n" for k, v in data.items())


def scenario_file_text(scenario: Scenario, comment: str = "") -> str:
    """A scenario file as a person writes one (``docs/scenarios.md``): the top-level keys, then
    ``[surface]``, ``[task]`` and one ``[[disturbances]]`` table each, every key given; after
    ``comment`` lines (``# ...``) if any. ``load_scenario`` of it gives back ``scenario``."""
    data = scenario_to_dict(scenario)
    lines = [f"# {line}" if line else "#" for line in comment.splitlines()]
    lines += [f"{k} = {toml_value(v)}" for k, v in data.items() if not isinstance(v, dict | list)]
    for table in ("surface", "task", "robot"):
        if table in data:
            lines += ["", f"[{table}]"]
            lines += [f"{k} = {toml_value(v)}" for k, v in data[table].items()]
    for d in data["disturbances"]:
        lines += ["", "[[disturbances]]"] + [f"{k} = {toml_value(v)}" for k, v in d.items()]
    return "\n".join(lines) + "\n"


def validate_files(paths: list[str], out: IO[str] = sys.stdout, err: IO[str] = sys.stderr) -> int:
    """Check scenario files: ``ok   <path>`` to ``out`` per valid file, the error to ``err``.

    Returns 0 if every file is valid, 1 otherwise (also when ``paths`` is empty).
    """
    if not paths:
        print("no scenario files given", file=err)
        return 1
    status = 0
    for path in paths:
        try:
            load_scenario(path)
        except ScenarioError as error:
            print(error, file=err)
            status = 1
        else:
            print(f"ok   {path}", file=out)
    return status


# --- Reference tables for docs/scenarios.md ---------------------------------------------------


def _type_text(kind: Any, spec: KeySpec) -> str:
    if kind is float:
        return "float"
    if kind is int:
        return "int"
    if kind is str:
        return "string"
    if kind == JOINTS:
        return "[float, ...]"
    return "[float, float, float]"


def _default_text(default: object, spec: KeySpec) -> str:
    if spec.default_text is not None:
        return spec.default_text
    if default is MISSING:
        return "**required**"
    if isinstance(default, str):
        return f'`"{default}"`'
    if isinstance(default, tuple):
        return f"`[{', '.join(repr(x) for x in default)}]`"
    return f"`{default!r}`"


def _allowed_text(kind: Any, spec: KeySpec) -> str:
    if spec.choices:
        return ", ".join(f"`{c}`" for c in spec.choices)
    if kind is str and spec.folder_name:
        return (
            f"non-empty, at most {NAME_MAX_CHARS} characters and {NAME_MAX_BYTES} bytes (UTF-8); "
            "no `/`, `\\` or control characters; not starting with `.`"
        )
    if kind is str:
        return "non-empty"
    if isinstance(spec.lo, tuple) or isinstance(spec.hi, tuple):
        lo = spec.lo if isinstance(spec.lo, tuple) else (spec.lo,) * 3
        hi = spec.hi if isinstance(spec.hi, tuple) else (spec.hi,) * 3
        return ", ".join(
            f"{axis} {_range_text(lo[i], hi[i], spec)}" for i, axis in enumerate("xyz")
        )
    if spec.unit_vector:
        return f"finite, norm >= {_num(_MIN_DIRECTION_NORM)}"
    return _range_text(spec.lo, spec.hi, spec)


def _reference_table(
    cls: type, skip: tuple[str, ...] = (), first_rows: tuple[str, ...] = ()
) -> str:
    defaults = {f.name: f.default for f in fields(cls)}
    rows = ["| key | type | default | allowed | meaning |", "|---|---|---|---|---|", *first_rows]
    for name, kind, spec in _specs(cls):
        if name in skip:
            continue
        rows.append(
            f"| `{name}` | {_type_text(kind, spec)} | {_default_text(defaults[name], spec)} | "
            f"{_allowed_text(kind, spec)} | {spec.doc} |"
        )
    return "\n".join(rows)


def format_reference() -> str:
    """The key tables of ``docs/scenarios.md``, generated from the declarations above.

    A test checks the docs contain this text; regenerate with
    ``python -c "from common.scenario import format_reference; print(format_reference())"``.
    """
    common = key_names(Disturbance)
    kind_row = (
        "| `kind` | string | **required** | "
        f"{', '.join(f'`{k}`' for k in DISTURBANCE_KINDS)} | Which disturbance this is. |"
    )
    parts = [
        "### Top level\n\n" + _reference_table(Scenario),
        "### `[surface]`\n\n" + _reference_table(Surface),
        "### `[task]`\n\n" + _reference_table(Task),
        "### `[robot]`\n\n" + _reference_table(Robot),
        "### `[[disturbances]]`: keys of every kind\n\n"
        + _reference_table(Disturbance, first_rows=(kind_row,)),
    ]
    for kind, cls in DISTURBANCE_TYPES.items():
        parts.append(
            f'### `kind = "{kind}"`\n\n{cls.__doc__.strip()}\n\n' + _reference_table(cls, common)
        )
    return "\n\n".join(parts) + "\n"
