"""The predictor's configuration: :class:`PredictorConfig`, the ``[predictor]`` table of
``comply.toml`` (``--config FILE``); command-line options given explicitly override the file.
Errors name the key and what it accepts (:mod:`common.config`), e.g.
``predictor.score_every_ticks = 0: expected an integer in [1, 100000]``.
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass
from pathlib import Path

from common.config import check, load_table, setting, with_options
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
    nonfinite_log_every: a non-finite score is logged the
        first time and then once per this many.
    """

    models: tuple[str, ...] = setting(())
    models_dir: str = setting("models")
    score_every_ticks: int = setting(SCORE_EVERY_TICKS, ge=1, le=100_000)
    force_threshold_n: float = setting(5.0, gt=0, le=1000, unit="N")
    momentum_threshold_nm: float = setting(MOMENTUM_THRESHOLD_NM, gt=0, le=1000, unit="N·m")
    score_samples: int = setting(1, ge=0, le=10_000)
    weights: tuple[float, ...] | None = setting(None, ge=0, le=1e9)
    watch: bool = setting(False)
    watch_period_s: float = setting(2.0, gt=0, le=3600, unit="s")
    dt_s: float = setting(0.001, gt=0, le=0.1, unit="s")
    inbox_capacity: int = setting(4096, ge=16, le=1 << 20)
    max_fill_ticks: int = setting(100, ge=0, le=100_000)
    max_jump_ticks: int = setting(10_000, ge=1, le=1 << 40)
    max_lag_ticks: int = setting(100, ge=0, le=1_000_000)
    swap_timeout_s: float = setting(5.0, gt=0, le=600, unit="s")
    idle_swap_s: float = setting(0.05, gt=0, le=10, unit="s")
    nonfinite_log_every: int = setting(100, ge=1, le=1 << 30)

    def __post_init__(self) -> None:
        check(self)
        refs = tuple(check_ref(r, f"models[{i}]") for i, r in enumerate(self.models))
        if len(refs) > MAX_MODELS:
            raise ConfigError(f"models: {len(refs)} models, at most {MAX_MODELS}")
        names = [r.partition("@")[0] for r in refs]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(
                f"models: {', '.join(dup)} listed twice; the predictor serves one version per name"
            )
        if not self.models_dir:
            raise ConfigError("models_dir = '': expected a path")
        if self.weights is not None:
            if len(self.weights) != len(refs):
                raise ConfigError(
                    f"weights: {len(self.weights)} weights for {len(refs)} models; give one "
                    "per model, in the order of models"
                )
            if self.weights and sum(self.weights) <= 0:
                raise ConfigError("weights: all 0; at least one must be > 0")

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
    parser.add_argument(
        "--models",
        default=None,
        help="comma-separated models to serve, name or name@vN (default [predictor] models: none)",
    )
    parser.add_argument(
        "--models-dir",
        default=None,
        help="model repository (default [predictor] models_dir, models)",
    )
    parser.add_argument(
        "--score-every-ticks",
        type=int,
        default=None,
        help="score every Nth control tick (default [predictor] score_every_ticks, "
        f"{PredictorConfig.score_every_ticks})",
    )
    parser.add_argument(
        "--force-threshold-n",
        type=float,
        default=None,
        help="threshold of the force_threshold baseline on |F - F_d| (default [predictor] "
        f"force_threshold_n, {PredictorConfig.force_threshold_n:g} N)",
    )
    parser.add_argument(
        "--momentum-threshold-nm",
        type=float,
        default=None,
        help="threshold of the momentum baseline on a joint's external torque, the tool's "
        "wrench taken out (default [predictor] momentum_threshold_nm, "
        f"{MOMENTUM_THRESHOLD_NM:g} N·m)",
    )
    parser.add_argument(
        "--score-samples",
        type=int,
        default=None,
        help="newest samples of each window that are judged, 0 = the whole window (default "
        "[predictor] score_samples, 1)",
    )
    parser.add_argument(
        "--weights",
        default=None,
        help="comma-separated sum-rule weights (default [predictor] weights: uniform)",
    )
    parser.add_argument(
        "--watch",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="load newer versions of served models from the repository by themselves (default "
        "[predictor] watch, off)",
    )


def config_from_args(args: argparse.Namespace) -> PredictorConfig:
    """The config of ``comply predictor``: the ``--config`` file, then explicit options.

    Errors name the file (or the command line) and the key.
    """
    config = load_table(PredictorConfig, args.config, "predictor")
    weights = None
    if args.weights is not None:
        try:
            weights = tuple(float(x) for x in _split(args.weights))
        except ValueError:
            raise ConfigError(
                f"--weights {args.weights!r}: expected comma-separated numbers"
            ) from None
    return with_options(
        config,
        "predictor",
        source=f"{args.config} with the command-line options" if args.config else "command line",
        models=None if args.models is None else tuple(_split(args.models)),
        models_dir=args.models_dir,
        score_every_ticks=args.score_every_ticks,
        score_samples=getattr(args, "score_samples", None),
        force_threshold_n=getattr(args, "force_threshold_n", None),
        momentum_threshold_nm=getattr(args, "momentum_threshold_nm", None),
        weights=weights,
        watch=args.watch,
    )
