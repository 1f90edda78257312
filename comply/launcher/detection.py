"""How an episode detects anomalies and which control-law config it runs: :class:`Detection`,
and the command-line options that choose both (``eval``, ``demo``, ``collect``, ``learn``,
``robustness``, ``up``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from common.config import load_toml
from common.errors import ConfigError
from common.forcemodel.repository import resolve
from services.controller.config import ControllerConfig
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
    supervisor_config: a supervisor config TOML (``comply supervisor --config``); None: its
        defaults.
    """

    detector: str = "bigru"
    models: str = SHIPPED_MODELS
    models_dir: str = "models"
    score_every_ticks: int = PredictorConfig.score_every_ticks
    score_samples: int = PredictorConfig.score_samples
    threshold: float | None = None
    force_threshold_n: float = PredictorConfig.force_threshold_n
    momentum_threshold_nm: float = PredictorConfig.momentum_threshold_nm
    supervisor_config: str | None = None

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


def check_controller_config(path: str | None):
    """The :class:`ControllerConfig` of TOML ``path`` (None: the defaults), or a ConfigError
    naming the file and key (checked before any service starts, so a typo does not surface as
    a controller that exits)."""
    return ControllerConfig() if path is None else load_toml(ControllerConfig, path)


def controller_config_args(path: str | None) -> list[str]:
    """The controller service's arguments for config TOML ``path`` ([] for None): the path made
    absolute, so the service need not share our working directory."""
    return [] if path is None else ["--config", str(Path(path).resolve())]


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
        "--models-dir", default=d.models_dir, help=f"model repository (default {d.models_dir})"
    )
    p.add_argument(
        "--score-every-ticks",
        type=int,
        default=d.score_every_ticks,
        help=f"score every Nth control tick (default {d.score_every_ticks}; the paper's 30 Hz: 33)",
    )
    p.add_argument(
        "--score-samples",
        type=int,
        default=d.score_samples,
        help="newest samples of each window the models judge, 0 = the whole window (the "
        f"paper's window score) (default {d.score_samples})",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="abnormal-score threshold, calibrated for --score-every-ticks (default: the "
        "supervisor's config, calibrated for the default schedule)",
    )
    p.add_argument(
        "--force-threshold-n",
        type=float,
        default=d.force_threshold_n,
        help=f"threshold of --detector force_threshold [N] (default {d.force_threshold_n:g})",
    )
    p.add_argument(
        "--momentum-threshold-nm",
        type=float,
        default=d.momentum_threshold_nm,
        help="threshold of --detector momentum on a joint's external torque [N·m] (default "
        f"{d.momentum_threshold_nm:g})",
    )
    p.add_argument(
        "--supervisor-config",
        default=None,
        help="supervisor config TOML ([detector] threshold, reference_offset, ...; [modes] ...)",
    )


def controller_config_arg(p: argparse.ArgumentParser) -> None:
    """``--controller-config`` (up, eval, demo, collect, learn): passed to the controller
    service."""
    p.add_argument(
        "--controller-config",
        default=None,
        metavar="TOML",
        help="control-law config of the controller service (ControllerConfig keys, e.g. "
        "feedforward_inertia = 1.0; default: built in, docs/controller.md)",
    )


def detection_from_args(args: argparse.Namespace):
    """The :class:`Detection` of parsed ``detection_args``."""
    return Detection(
        detector=args.detector,
        models=args.models,
        models_dir=args.models_dir,
        score_every_ticks=args.score_every_ticks,
        score_samples=args.score_samples,
        threshold=args.threshold,
        force_threshold_n=args.force_threshold_n,
        momentum_threshold_nm=args.momentum_threshold_nm,
        supervisor_config=args.supervisor_config,
    )
