"""How an episode detects anomalies: :class:`Detection`, and the command-line options that
choose it and the configuration file (``eval``, ``demo``, ``collect``, ``learn``,
``robustness``, ``up``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from common.errors import ConfigError
from common.forcemodel.repository import resolve
from comply.config import load
from services.predictor.config import SHIPPED_MODELS, PredictorConfig

CONTROLLERS = ("hold", "adaptive", "fixed_stiff", "fixed_compliant")
"""The control laws of the controller service (``comply controller --controller``)."""

DETECTORS = ("bigru", "force_threshold", "momentum", "none")
"""``bigru``: the predictor with Bi-GRU + MDN models and the supervisor's abnormal score;
``force_threshold``: the baseline, |F − F_d| over a threshold (``services/predictor/baseline.py``)
through the same predictor and supervisor; ``momentum``: the baseline of a momentum observer's
residual, the tool's wrench taken out, over a threshold (the same); ``none``: no predictor, the
supervisor keeps ``normal`` (controller-only runs)."""

BASELINES = ("force_threshold", "momentum")
"""The detectors that are one of the predictor's built-in models."""


@dataclass(frozen=True)
class Detection:
    """How an episode detects anomalies.

    detector: one of :data:`DETECTORS`.
    models: the predictor's models, ``name`` or ``name@version``, comma-separated.
    models_dir: the model repository.
    score_every_ticks: the predictor's scoring period in control ticks; the lockstep sim waits
        for a decision at the same ticks.
    score_samples: the predictor's judged samples per window (the newest k; 0: all).
    threshold: the supervisor's abnormal-score threshold (None: its config's; for
        ``force_threshold`` the baseline's ``SUPERVISOR_THRESHOLD``). A threshold given here
        is taken as calibrated for ``score_every_ticks`` (the supervisor's own).
    force_threshold_n: the ``force_threshold`` baseline's threshold on |F − F_d| [N].
    momentum_threshold_nm: the ``momentum`` baseline's threshold on a joint's residual [N·m].
    """

    detector: str = "bigru"
    models: str = SHIPPED_MODELS
    models_dir: str = "models"
    score_every_ticks: int = PredictorConfig.score_every_ticks
    score_samples: int = PredictorConfig.score_samples
    threshold: float | None = None
    force_threshold_n: float = PredictorConfig.force_threshold_n
    momentum_threshold_nm: float = PredictorConfig.momentum_threshold_nm

    def __post_init__(self) -> None:
        if self.detector not in DETECTORS:
            raise ConfigError(
                f"detector {self.detector!r} is not allowed; allowed: {', '.join(DETECTORS)}"
            )
        PredictorConfig(  # validates
            score_every_ticks=self.score_every_ticks, score_samples=self.score_samples
        )

    @property
    def rate_hz(self) -> float:
        """The predictor's scoring rate [Hz]."""
        return PredictorConfig(score_every_ticks=self.score_every_ticks).rate_hz


NO_DETECTION = Detection(detector="none")
DEFAULT_DETECTION = Detection()
"""What ``comply eval`` and ``comply demo`` use unless told otherwise: the shipped models."""


def check_models(detection: Detection) -> None:
    """Fail before any process starts if a model of ``detection`` is not in the repository."""
    if detection.detector != "bigru":
        return
    for ref in detection.models.split(","):
        resolve(Path(detection.models_dir), ref.strip())


def config_arg(p: argparse.ArgumentParser) -> None:
    """``--config`` (up, eval, demo, collect, learn, robustness): the ``comply.toml`` every
    service of the episode reads."""
    p.add_argument(
        "--config",
        default=None,
        metavar="TOML",
        help="configuration of every service (comply.toml, docs/configuration.md; default: the "
        "built-in defaults, which the repository's comply.toml lists); the options here "
        "override its keys",
    )


def detection_args(p: argparse.ArgumentParser, default_detector: str | None = None) -> None:
    """Options choosing how an episode detects anomalies (eval, demo, collect)."""
    d = DEFAULT_DETECTION
    detector = default_detector or d.detector
    p.add_argument(
        "--detector",
        default=detector,
        choices=DETECTORS,
        help=(
            "bigru: the Bi-GRU models; force_threshold: the |F - F_d| baseline; momentum: "
            "the momentum-observer baseline (joint torques from the joint state, the tool's "
            f"wrench taken out); none: no detection (default {detector})"
        ),
    )
    p.add_argument(
        "--models",
        default=d.models,
        help=f"the predictor's models, name[@version],... (default {d.models})",
    )
    p.add_argument(
        "--models-dir",
        default=None,
        help=f"model repository (default [predictor] models_dir, {d.models_dir})",
    )
    p.add_argument(
        "--score-every-ticks",
        type=int,
        default=None,
        help="score every Nth control tick (default [predictor] score_every_ticks, "
        f"{d.score_every_ticks}; the paper's 30 Hz: 33)",
    )
    p.add_argument(
        "--score-samples",
        type=int,
        default=None,
        help="newest samples of each window the models judge, 0 = the whole window (the "
        f"paper's window score) (default [predictor] score_samples, {d.score_samples})",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="abnormal-score threshold, calibrated for --score-every-ticks (default: "
        "[supervisor.detector] threshold, calibrated for its score_every_ticks)",
    )
    p.add_argument(
        "--force-threshold-n",
        type=float,
        default=None,
        help="threshold of --detector force_threshold [N] (default [predictor] "
        f"force_threshold_n, {d.force_threshold_n:g})",
    )
    p.add_argument(
        "--momentum-threshold-nm",
        type=float,
        default=None,
        help="threshold of --detector momentum on a joint's external torque [N·m] (default "
        f"[predictor] momentum_threshold_nm, {d.momentum_threshold_nm:g})",
    )


def predictor_options(args: argparse.Namespace, *names: str) -> dict:
    """The options ``names`` of parsed arguments (each named as its ``[predictor]`` key), each
    one not given taken from the ``--config`` file's ``[predictor]`` table (or its default);
    ConfigError naming the file and key of a bad config."""
    predictor = load(getattr(args, "config", None)).predictor
    values = {name: getattr(args, name) for name in names}
    return {k: getattr(predictor, k) if v is None else v for k, v in values.items()}


def detection_from_args(args: argparse.Namespace) -> Detection:
    """The :class:`Detection` of parsed ``detection_args``, the options not given from the
    ``--config`` file (:func:`predictor_options`)."""
    return Detection(
        detector=args.detector,
        models=args.models,
        threshold=args.threshold,
        **predictor_options(
            args,
            "models_dir",
            "score_every_ticks",
            "score_samples",
            "force_threshold_n",
            "momentum_threshold_nm",
        ),
    )
