"""The predictor's configuration: one frozen dataclass, from command-line arguments or TOML.

Every key is a field of :class:`PredictorConfig`. A TOML file (``--config FILE``) holds the same
keys at top level and is read by :func:`common.config.load_toml` (it must be valid on its own);
command-line options given explicitly override the file. Validation runs in
``__post_init__`` and raises :class:`~common.errors.ConfigError` naming the key and what it
accepts, e.g. ``predictor.score_every_ticks = 0: expected an integer in [1, 100000]``.
"""

from __future__ import annotations

import argparse
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from common.config import load_toml
from common.errors import ConfigError
from common.schedule import SCORE_EVERY_TICKS

MAX_MODELS = 16
"""Most models in one set (the ``Score`` message carries at most 16)."""
SHIPPED_MODELS = "wipe,recovery"
"""The detection set ``comply eval``, ``demo``, ``learn``'s rounds and ``replay`` use unless told
otherwise: the newest version of each shipped name (``models/README.md``). The predictor itself
serves nothing unless given ``models``."""

_REF = re.compile(r"^[A-Za-z0-9_\-]{1,64}(@v[1-9][0-9]{0,5})?$")


def check_ref(ref: object, key: str = "ref") -> str:
    """A model reference ``name`` or ``name@vN``; ConfigError naming ``key`` otherwise."""
    if not isinstance(ref, str) or not _REF.match(ref):
        raise ConfigError(
            f"{key} = {ref!r}: expected 'name' or 'name@vN' (name: 1–64 letters, digits, "
            "'_' or '-'; N: a version number)"
        )
    return ref


def _number(key: str, value: object, lo: float, hi: float, unit: str, lo_open: bool) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if ok:
        value = float(value)
        ok = math.isfinite(value) and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        bracket = "(" if lo_open else "["
        raise ConfigError(
            f"predictor.{key} = {value!r}: expected a number in {bracket}{lo:g}, {hi:g}] {unit}"
        )
    return value


def _integer(key: str, value: object, lo: int, hi: int) -> int:
    if type(value) is not int or not lo <= value <= hi:
        raise ConfigError(f"predictor.{key} = {value!r}: expected an int in [{lo}, {hi}]")
    return value


MOMENTUM_THRESHOLD_NM = 1.0
"""Default threshold of the ``momentum`` baseline [N·m]: 7 times the largest residual of normal
wiping in the sim (0.14 N·m over four sampled episodes, ``comply robustness --n 4 --seed 7
--only normal --detector momentum --momentum-threshold-nm 100``: 100 less the lowest relative
score). A real arm's joint friction and model errors are larger: calibrate
it the same way there."""


@dataclass(frozen=True)
class PredictorConfig:
    """What the predictor serves and how often it scores.

    models: model references served from the start, ``name`` (newest version) or
        ``name@vN``, at most 16, one per name. Empty: serve nothing until a ``load`` request
        (no score is published meanwhile). ``force_threshold`` and ``momentum`` are the
        built-in baselines (``services/predictor/baseline.py``), not files of the repository.
    force_threshold_n: the ``force_threshold`` baseline's threshold on |F − F_d| [N].
    momentum_threshold_nm: the ``momentum`` baseline's threshold on a joint's external torque
        (the tool's wrench taken out) [N·m].
    models_dir: the model repository ``<dir>/<name>/<version>/``.
    score_every_ticks: the scoring period in control ticks
        (:data:`common.schedule.SCORE_EVERY_TICKS`, 11; the paper's 30 Hz is 33): the predictor
        scores every telemetry tick with ``tick % score_every_ticks == 0``, so lockstep runs
        score the same ticks every time; the supervisor's threshold is calibrated for it
        (``docs/supervisor.md``).
    score_samples: the newest samples of each model's window whose log-likelihood is the score
        (the network always sees the whole window); 0 = all L, the paper's window score. Each
        model's reference must be calibrated for it (``metrics.score_reference_by_samples``).
        Default 1: each force sample is judged once, when it arrives (``docs/supervisor.md``).
    weights: sum-rule weight per model, in the order of ``models`` (normalised to sum 1);
        None = uniform.
    watch: poll ``models_dir`` and load a newer version of a served name by itself.
    watch_period_s: how often the watch looks [s].
    dt_s: the control tick the telemetry comes at [s]; model sample periods must be whole
        multiples of it.
    inbox_capacity: telemetry messages that can wait for the loop (45 s of the controller's
        batches of 11 ticks, 4 s of single telemetries at 1 kHz): windows need every tick, so
        a model load that holds the loop back must not lose any.
    max_fill_ticks: a gap of up to this many missing ticks is forward-filled; a longer one
        starts a new window history (the buffer is reset).
    max_jump_ticks: a telemetry tick this many ticks past the newest one accepted is refused
        as from the future (counted); a tick that goes back starts a new history as before.
    max_lag_ticks: the loop is *behind* when the newest waiting telemetry is more than this
        many ticks past a due tick; such a due tick is skipped (counted) unless it is the
        newest due one. Within the lag every due tick is scored, so a short stall (a model
        load, a busy machine) costs no score.
    swap_timeout_s: a ``load`` / ``unload`` / ``weights`` request fails if its set has not
        taken effect this long after it was handed to the loop [s].
    idle_swap_s: with no telemetry for this long [s] a waiting set is swapped in at once (there
        is no tick boundary to wait for).
    poll_s: not read by the service any more: its loop blocks in ``Inbox.recv`` until telemetry
        comes. ``bench/bench_scoring.py`` still models the former polling loop with it (a sleep
        of this long between two looks at the inbox) [s].
    nonfinite_log_every: a non-finite score is logged the
        first time and then once per this many.
    """

    models: tuple[str, ...] = ()
    models_dir: str = "models"
    score_every_ticks: int = SCORE_EVERY_TICKS
    force_threshold_n: float = 5.0
    momentum_threshold_nm: float = MOMENTUM_THRESHOLD_NM
    score_samples: int = 1
    weights: tuple[float, ...] | None = None
    watch: bool = False
    watch_period_s: float = 2.0
    dt_s: float = 0.001
    inbox_capacity: int = 4096
    max_fill_ticks: int = 100
    max_jump_ticks: int = 10_000
    max_lag_ticks: int = 100
    swap_timeout_s: float = 5.0
    idle_swap_s: float = 0.05
    poll_s: float = 0.0002
    nonfinite_log_every: int = 100

    def __post_init__(self) -> None:
        if not isinstance(self.models, tuple | list):
            raise ConfigError(f"predictor.models = {self.models!r}: expected a list of refs")
        refs = tuple(check_ref(r, "predictor.models[]") for r in self.models)
        object.__setattr__(self, "models", refs)
        if len(refs) > MAX_MODELS:
            raise ConfigError(f"predictor.models: {len(refs)} models, at most {MAX_MODELS}")
        names = [r.partition("@")[0] for r in refs]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(
                f"predictor.models: {', '.join(dup)} listed twice; the predictor serves one "
                "version per name"
            )
        if not isinstance(self.models_dir, str | Path) or not str(self.models_dir):
            raise ConfigError(f"predictor.models_dir = {self.models_dir!r}: expected a path")
        object.__setattr__(self, "models_dir", str(self.models_dir))
        _number("dt_s", self.dt_s, 0.0, 0.1, "s", lo_open=True)
        _integer("score_every_ticks", self.score_every_ticks, 1, 100_000)
        _number("force_threshold_n", self.force_threshold_n, 0.0, 1000.0, "N", lo_open=True)
        _number(
            "momentum_threshold_nm", self.momentum_threshold_nm, 0.0, 1000.0, "N·m", lo_open=True
        )
        _integer("score_samples", self.score_samples, 0, 10_000)
        if self.weights is not None:
            if not isinstance(self.weights, tuple | list):
                raise ConfigError(f"predictor.weights = {self.weights!r}: expected a list")
            w = tuple(_number("weights[]", x, 0.0, 1e9, "", lo_open=False) for x in self.weights)
            if len(w) != len(refs):
                raise ConfigError(
                    f"predictor.weights: {len(w)} weights for {len(refs)} models; give one "
                    "per model, in the order of models"
                )
            if w and sum(w) <= 0:
                raise ConfigError("predictor.weights: all 0; at least one must be > 0")
            object.__setattr__(self, "weights", w)
        if type(self.watch) is not bool:
            raise ConfigError(f"predictor.watch = {self.watch!r}: expected true or false")
        _number("watch_period_s", self.watch_period_s, 0.0, 3600.0, "s", lo_open=True)
        _integer("inbox_capacity", self.inbox_capacity, 16, 1 << 20)
        _integer("max_fill_ticks", self.max_fill_ticks, 0, 100_000)
        _integer("max_lag_ticks", self.max_lag_ticks, 0, 1_000_000)
        _integer("max_jump_ticks", self.max_jump_ticks, 1, 1 << 40)
        _number("swap_timeout_s", self.swap_timeout_s, 0.0, 600.0, "s", lo_open=True)
        _number("idle_swap_s", self.idle_swap_s, 0.0, 10.0, "s", lo_open=True)
        _number("poll_s", self.poll_s, 0.0, 0.01, "s", lo_open=True)
        _integer("nonfinite_log_every", self.nonfinite_log_every, 1, 1 << 30)

    @property
    def rate_hz(self) -> float:
        """The scoring rate [Hz], 1 / (``score_every_ticks`` · ``dt_s``)."""
        return 1.0 / (self.score_every_ticks * self.dt_s)

    @property
    def score_period_s(self) -> float:
        """The time between two scores [s]: whole ticks, 0.011 s by default."""
        return self.score_every_ticks * self.dt_s

    @property
    def models_path(self) -> Path:
        """``models_dir`` as a path."""
        return Path(self.models_dir)


def _split(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``comply predictor`` (each overrides the same key of ``--config``)."""
    parser.add_argument("--config", default=None, help="predictor TOML file (keys: see docs)")
    parser.add_argument(
        "--models",
        default=None,
        help="comma-separated models to serve, name or name@vN (default: none)",
    )
    parser.add_argument("--models-dir", default=None, help="model repository (default models)")
    parser.add_argument(
        "--score-every-ticks",
        type=int,
        default=None,
        help=f"score every Nth control tick (default {PredictorConfig.score_every_ticks})",
    )
    parser.add_argument(
        "--force-threshold-n",
        type=float,
        default=None,
        help="threshold of the force_threshold baseline on |F - F_d| (default 5 N)",
    )
    parser.add_argument(
        "--momentum-threshold-nm",
        type=float,
        default=None,
        help="threshold of the momentum baseline on a joint's external torque, the tool's "
        f"wrench taken out (default {MOMENTUM_THRESHOLD_NM:g} N·m)",
    )
    parser.add_argument(
        "--score-samples",
        type=int,
        default=None,
        help="newest samples of each window that are judged, 0 = the whole window (default 1)",
    )
    parser.add_argument(
        "--weights", default=None, help="comma-separated sum-rule weights (default uniform)"
    )
    parser.add_argument(
        "--watch",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="load newer versions of served models from the repository by themselves",
    )


def config_from_args(args: argparse.Namespace) -> PredictorConfig:
    """The config of ``comply predictor``: the ``--config`` file, then explicit options.

    Errors name the file (or the command line) and the key.
    """
    config = load_toml(PredictorConfig, args.config) if args.config else PredictorConfig()
    overrides: dict[str, Any] = {}
    if args.models is not None:
        overrides["models"] = tuple(_split(args.models))
    if args.models_dir is not None:
        overrides["models_dir"] = args.models_dir
    if args.score_every_ticks is not None:
        overrides["score_every_ticks"] = args.score_every_ticks
    if getattr(args, "score_samples", None) is not None:
        overrides["score_samples"] = args.score_samples
    if getattr(args, "force_threshold_n", None) is not None:
        overrides["force_threshold_n"] = args.force_threshold_n
    if getattr(args, "momentum_threshold_nm", None) is not None:
        overrides["momentum_threshold_nm"] = args.momentum_threshold_nm
    if args.weights is not None:
        try:
            overrides["weights"] = tuple(float(x) for x in _split(args.weights))
        except ValueError:
            raise ConfigError(
                f"--weights {args.weights!r}: expected comma-separated numbers"
            ) from None
    if args.watch is not None:
        overrides["watch"] = args.watch
    if not overrides:
        return config
    source = f"{args.config} with the command-line options" if args.config else "command line"
    try:
        return replace(config, **overrides)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
