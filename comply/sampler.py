"""Scenarios drawn from an envelope of normal wiping, with or without disturbances.

An :class:`Envelope` gives, for every scenario key that varies, the range it is drawn from
(uniform; a range with ``lo == hi`` holds the value), and the shapes and patterns drawn from
(uniform). :func:`sample_scenarios` draws ``n`` scenarios from one seed: scenario ``i`` comes from
the ``i``-th child of ``numpy.random.SeedSequence(seed)``, so the first ``n`` files of a seed are
the same whatever ``n``, and each scenario carries its own ``seed`` for the episode's noise.

A wave is drawn until the radius of curvature of its troughs, λ² / (4π² A), is at least
``wave_min_radius_m`` (a wave that is sharper makes the rigid sponge bridge its troughs,
``docs/scenarios.md``). Disturbances (``disturbances = true``): ``count`` of them, each a kind
drawn from ``kinds`` (``drag`` a prescribed pull, ``hand_drag`` a hand, ``docs/scenarios.md``),
placed at random times after ``first_at_s``, each one starting at least ``gap_s`` after the end of
the one before and the last ending ``end_margin_s`` before the episode's end, so that the robot can
resume after each.

The envelope's TOML form (``comply sample --ranges FILE``, :func:`envelope_from_toml`) has the
keys of :class:`Envelope`; a range is ``[lo, hi]``, an unknown key or a value outside what a
scenario allows is an error naming the key (``ConfigError``). ``comply sample --print-envelope``
prints the defaults in that form.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from common.pattern import PATTERNS
from common.scenario import Scenario, scenario_from_dict
from common.surface import SHAPES

DISTURBANCE_KINDS = ("collision", "block", "drag", "hand_drag")
"""What the sampler places by default: ``drag`` is a prescribed pull on the tool, ``hand_drag``
a hand on it (``hand_stiffness_n_per_m > 0``)."""
SAMPLER_KINDS = (*DISTURBANCE_KINDS, "arm_push")
"""What ``kinds`` may name: also ``arm_push``, a prescribed push on one of the links
:data:`PUSH_LINKS` (a drag with ``body`` a link: the F/T sensor does not measure it)."""
PUSH_LINKS = ("link3", "link4", "link5", "link6")
"""The links an ``arm_push`` picks from: the elbow and the forearm, where a person bumps an arm."""

Range = tuple[float, float]


@dataclass(frozen=True)
class Envelope:
    """Where sampled scenarios lie. Every ``*_m``, ``*_s``, ``*_n``, ``*_deg`` key is a range
    ``(lo, hi)`` drawn uniformly; see the module's docstring for the rest."""

    duration_s: float = 40.0
    mode: str = "lockstep"
    shapes: tuple[str, ...] = SHAPES
    angle_deg: Range = (-25.0, 25.0)
    step_height_m: Range = (-0.03, 0.03)
    step_run_m: Range = (0.08, 0.08)
    radius_m: Range = (0.25, 0.8)
    amplitude_m: Range = (0.003, 0.015)
    wavelength_m: Range = (0.2, 0.6)
    wave_min_radius_m: float = 0.135
    friction: Range = (0.2, 1.0)
    patterns: tuple[str, ...] = PATTERNS
    size_m: Range = (0.06, 0.14)
    period_s: Range = (3.0, 8.0)
    force_n: Range = (5.0, 25.0)
    force_amplitude_share: Range = (0.0, 0.5)
    # Disturbances.
    count: tuple[int, int] = (1, 3)
    kinds: tuple[str, ...] = DISTURBANCE_KINDS
    first_at_s: float = 6.0
    gap_s: float = 6.0
    end_margin_s: float = 5.0
    disturbance_duration_s: Range = (1.5, 3.0)
    collision_size_m: Range = (0.03, 0.06)
    block_size_m: Range = (0.07, 0.12)
    lead_s: Range = (0.2, 0.4)
    drag_force_n: Range = (20.0, 40.0)
    drag_elevation_deg: Range = (20.0, 90.0)
    hand_stiffness_n_per_m: Range = (1000.0, 3000.0)
    hand_speed_m_s: Range = (0.1, 0.3)
    hand_travel_m: Range = (0.05, 0.15)
    ramp_s: float = 0.1

    def __post_init__(self) -> None:
        check_envelope(self)


_CHOICES = {"shapes": SHAPES, "patterns": PATTERNS, "kinds": SAMPLER_KINDS}
_FIELDS = {f.name: f for f in dataclasses.fields(Envelope)}


def _is_range(name: str) -> bool:
    return _FIELDS[name].type in ("Range", "tuple[int, int]")


def check_envelope(env: Envelope) -> None:
    """Raise ConfigError naming the first key that is not a valid envelope value; each range
    is also tried at both ends as a scenario, so a range beyond what a scenario allows fails
    here, naming the scenario key."""
    for name in _FIELDS:
        value = getattr(env, name)
        if name in _CHOICES:
            if (
                not isinstance(value, tuple)
                or not value
                or any(v not in _CHOICES[name] for v in value)
            ):
                raise ConfigError(
                    f"envelope: {name} = {value!r}: a non-empty list of {', '.join(_CHOICES[name])}"
                )
        elif _is_range(name):
            if (
                not isinstance(value, tuple)
                or len(value) != 2
                or not all(isinstance(v, int | float) and math.isfinite(v) for v in value)
                or value[0] > value[1]
            ):
                raise ConfigError(f"envelope: {name} = {value!r}: expected [lo, hi], lo ≤ hi")
        elif name == "mode":
            if value not in ("lockstep", "realtime"):
                raise ConfigError(f"envelope: mode = {value!r}: lockstep or realtime")
        elif not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
            raise ConfigError(f"envelope: {name} = {value!r}: expected a number ≥ 0")
    lo, hi = env.count
    if not (isinstance(lo, int) and isinstance(hi, int) and 0 <= lo):
        raise ConfigError(f"envelope: count = {list(env.count)!r}: whole numbers ≥ 0")
    least = env.first_at_s + hi * env.disturbance_duration_s[1] + (hi - 1) * env.gap_s
    if hi and least + env.end_margin_s > env.duration_s:
        raise ConfigError(
            f"envelope: {hi} disturbances of up to {env.disturbance_duration_s[1]:g} s, "
            f"{env.gap_s:g} s apart after {env.first_at_s:g} s and {env.end_margin_s:g} s before "
            f"the end need duration_s ≥ {least + env.end_margin_s:g} s, got {env.duration_s:g}"
        )
    if env.force_amplitude_share[1] > 1.0:
        raise ConfigError("envelope: force_amplitude_share must lie in [0, 1]")
    for end in (0, 1):  # both ends of every range must make a valid scenario
        pick = {name: getattr(env, name)[end] for name in _FIELDS if _is_range(name)}
        try:
            scenario_from_dict(_corner(env, pick), "envelope")
        except ConfigError as exc:
            raise ConfigError(
                f"envelope: a scenario at the {('low', 'high')[end]} ends: {exc}"
            ) from None


def _corner(env: Envelope, v: dict) -> dict:
    """A scenario dict with every range at the values of ``v`` (the validity check)."""
    surface = {
        "shape": "flat",
        "angle_deg": v["angle_deg"],
        "step_height_m": v["step_height_m"],
        "step_run_m": v["step_run_m"],
        "radius_m": v["radius_m"],
        "amplitude_m": v["amplitude_m"],
        "wavelength_m": v["wavelength_m"],
        "friction": v["friction"],
    }
    task = {
        "size_m": v["size_m"],
        "period_s": v["period_s"],
        "force_n": v["force_n"],
        "force_amplitude_n": v["force_n"] * v["force_amplitude_share"],
    }
    d = v["disturbance_duration_s"]
    disturbances = [
        {"kind": "collision", "at_s": 0.0, "duration_s": d, "size_m": v["collision_size_m"]},
        {"kind": "block", "at_s": 0.0, "duration_s": d, "size_m": v["block_size_m"]},
        {
            "kind": "drag",
            "at_s": 0.0,
            "duration_s": d,
            "force_n": v["drag_force_n"],
            "ramp_s": min(env.ramp_s, d / 2),
            "hand_stiffness_n_per_m": v["hand_stiffness_n_per_m"],
            "hand_speed_m_s": v["hand_speed_m_s"],
            "hand_travel_m": v["hand_travel_m"],
        },
    ]
    for x in disturbances[:2]:
        x["lead_s"] = v["lead_s"]
    return {
        "name": "envelope",
        "duration_s": env.duration_s,
        "mode": env.mode,
        "surface": surface,
        "task": task,
        "disturbances": disturbances,
    }


def envelope_from_toml(path: str | Path) -> Envelope:
    """The envelope of a TOML file: the defaults with the file's keys (ConfigError naming the
    file and the key on anything wrong)."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the envelope: {exc}") from None
    unknown = sorted(set(data) - set(_FIELDS))
    if unknown:
        raise ConfigError(
            f"{path}: {unknown[0]} is not an envelope key; allowed: {', '.join(_FIELDS)}"
        )
    values = {}
    for name, value in data.items():
        if isinstance(value, list):
            value = tuple(value)
        if isinstance(value, bool) or (not isinstance(value, tuple | int | float | str)):
            raise ConfigError(f"{path}: {name} = {value!r} has the wrong type")
        values[name] = value
    try:
        return Envelope(**values)
    except TypeError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def envelope_toml(env: Envelope) -> str:
    """The envelope as TOML (``--print-envelope``; ``envelope_from_toml`` reads it back)."""
    lines = []
    for name in _FIELDS:
        value = getattr(env, name)
        if isinstance(value, tuple):
            text = "[" + ", ".join(_toml_scalar(v) for v in value) + "]"
        else:
            text = _toml_scalar(value)
        lines.append(f"{name} = {text}")
    return "\n".join(lines) + "\n"


def _toml_scalar(v: object) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    return repr(float(v)) if isinstance(v, float) else str(v)


# --------------------------------------------------------------------------------- drawing


def _u(rng: np.random.Generator, r: Range) -> float:
    lo, hi = r
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def wave_min_radius(amplitude_m: float, wavelength_m: float) -> float:
    """Smallest radius of curvature [m] of z = A sin(2πx/λ): λ² / (4π² A) (inf for A = 0)."""
    if amplitude_m <= 0.0:
        return math.inf
    return wavelength_m**2 / (4.0 * math.pi**2 * amplitude_m)


def _surface(rng: np.random.Generator, env: Envelope) -> dict:
    shape = env.shapes[int(rng.integers(len(env.shapes)))]
    out: dict = {"shape": shape, "friction": round(_u(rng, env.friction), 3)}
    if shape == "slope":
        out["angle_deg"] = round(_u(rng, env.angle_deg), 2)
    elif shape == "step":
        out["step_height_m"] = round(_u(rng, env.step_height_m), 4)
        out["step_run_m"] = round(_u(rng, env.step_run_m), 4)
    elif shape == "half_circle":
        out["radius_m"] = round(_u(rng, env.radius_m), 3)
    elif shape == "wave":
        for _ in range(1000):
            a = round(_u(rng, env.amplitude_m), 4)
            lam = round(_u(rng, env.wavelength_m), 3)
            if wave_min_radius(a, lam) >= env.wave_min_radius_m:
                break
        else:
            raise ConfigError(
                f"envelope: no wave of amplitude_m {list(env.amplitude_m)} and wavelength_m "
                f"{list(env.wavelength_m)} has troughs of radius ≥ {env.wave_min_radius_m:g} m"
            )
        out["amplitude_m"], out["wavelength_m"] = a, lam
    return out


def _task(rng: np.random.Generator, env: Envelope) -> dict:
    force = round(_u(rng, env.force_n), 2)
    return {
        "pattern": env.patterns[int(rng.integers(len(env.patterns)))],
        "size_m": round(_u(rng, env.size_m), 3),
        "period_s": round(_u(rng, env.period_s), 2),
        "force_n": force,
        "force_amplitude_n": round(min(force * _u(rng, env.force_amplitude_share), force), 2),
    }


def _direction(rng: np.random.Generator, env: Envelope) -> list[float]:
    """A unit vector at an elevation drawn from ``drag_elevation_deg`` above the horizontal
    (90: straight up) and any azimuth."""
    elev = math.radians(_u(rng, env.drag_elevation_deg))
    az = float(rng.uniform(0.0, 2.0 * math.pi))
    return [
        round(math.cos(elev) * math.cos(az), 3),
        round(math.cos(elev) * math.sin(az), 3),
        round(math.sin(elev), 3),
    ]


def _disturbance(rng: np.random.Generator, env: Envelope, kind: str, at_s: float, dur: float):
    base = {"at_s": round(at_s, 3), "duration_s": round(dur, 3)}
    if kind == "collision":
        return {"kind": "collision", **base, "size_m": round(_u(rng, env.collision_size_m), 3),
                "lead_s": round(_u(rng, env.lead_s), 3)}  # fmt: skip
    if kind == "block":
        return {"kind": "block", **base, "size_m": round(_u(rng, env.block_size_m), 3),
                "lead_s": round(_u(rng, env.lead_s), 3)}  # fmt: skip
    drag = {
        "kind": "drag",
        **base,
        "force_n": round(_u(rng, env.drag_force_n), 1),
        "direction": _direction(rng, env),
        "ramp_s": min(env.ramp_s, round(dur / 2, 3)),
    }
    if kind == "arm_push":
        drag["body"] = PUSH_LINKS[int(rng.integers(len(PUSH_LINKS)))]
    if kind == "hand_drag":
        drag["hand_stiffness_n_per_m"] = round(_u(rng, env.hand_stiffness_n_per_m), 0)
        drag["hand_speed_m_s"] = round(_u(rng, env.hand_speed_m_s), 3)
        drag["hand_travel_m"] = round(_u(rng, env.hand_travel_m), 3)
    return drag


def _disturbances(rng: np.random.Generator, env: Envelope) -> list[dict]:
    n = int(rng.integers(env.count[0], env.count[1] + 1))
    if n == 0:
        return []
    kinds = [env.kinds[int(rng.integers(len(env.kinds)))] for _ in range(n)]
    durs = [_u(rng, env.disturbance_duration_s) for _ in range(n)]
    # The slack beyond the least room they need, shared out at random between the gaps.
    room = env.duration_s - env.end_margin_s - env.first_at_s
    slack = room - sum(durs) - (n - 1) * env.gap_s
    cuts = np.sort(rng.uniform(0.0, slack, size=n))
    out, t = [], env.first_at_s
    for i in range(n):
        start = t + (cuts[i] - (cuts[i - 1] if i else 0.0))
        out.append(_disturbance(rng, env, kinds[i], start, durs[i]))
        t = start + durs[i] + env.gap_s
    return out


def sample_scenario(
    seq: np.random.SeedSequence, env: Envelope, name: str, disturbances: bool
) -> Scenario:
    """One scenario drawn from ``seq`` (validated)."""
    rng = np.random.default_rng(seq)
    data = {
        "name": name,
        "duration_s": env.duration_s,
        "seed": int(rng.integers(0, 2**32)),
        "mode": env.mode,
        "surface": _surface(rng, env),
        "task": _task(rng, env),
        "disturbances": _disturbances(rng, env) if disturbances else [],
    }
    return scenario_from_dict(data, name)


def sample_scenarios(
    n: int, seed: int, env: Envelope | None = None, disturbances: bool = False
) -> list[Scenario]:
    """``n`` scenarios of ``seed`` (module docstring), named ``sample-s<seed>-<i>`` (with
    ``-d`` before the index when disturbed)."""
    env = env or Envelope()
    if n < 0:
        raise ConfigError(f"n must be ≥ 0, got {n}")
    if not 0 <= seed < 2**32:
        raise ConfigError(f"seed must be in [0, 2**32), got {seed}")
    tag = "d" if disturbances else "n"
    children = np.random.SeedSequence([seed, int(disturbances)]).spawn(n)
    return [
        sample_scenario(c, env, f"sample-s{seed}-{tag}{i:03d}", disturbances)
        for i, c in enumerate(children)
    ]
