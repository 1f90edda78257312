"""The built-in baselines the Bi-GRU models are compared with: ``force_threshold`` (an anomaly
when |F − F_d| exceeds a threshold) and ``momentum`` (De Luca's momentum observer on the joint
state, the tool's measured wrench taken out, over a threshold).

No learning, one number each. Each is served by the predictor as a built-in model, so
everything downstream — the ``Score`` message, the supervisor's relative score and abnormal
score, hot-swap, the recorder — treats it like a trained model.

``force_threshold``:

- the ref ``force_threshold`` (version ``builtin``) in the predictor's ``models``; its threshold
  is the predictor's ``force_threshold_n`` (``--force-threshold-n``, default 5 N);
- one sample per window, the mean of the force error e = f_measured − f_target along the
  target direction over the newest :data:`SAMPLE_TICKS` ticks (10 ms: the 1 kHz sensor noise
  averaged, a collision seen at once); scored every 11 ticks (the default 90.909 Hz) that
  leaves 1 of every 11 ticks unjudged, and the predictor says so (``scorer.schedule_warning``);
- its "log-likelihood" ℓ = −|e| [N] and its reference r = −threshold, so the supervisor's
  relative score ℓ − r = threshold − |e| has a deficit exactly when |e| exceeds the threshold,
  and the abnormal score integrates the excess [N·s]. Its scale is newtons, not nats: run it
  with an abnormal-score threshold near 0 (``comply eval --detector force_threshold`` uses
  :data:`SUPERVISOR_THRESHOLD`: any excess above 0.1 N held for one 10-ms score triggers, and
  no tolerance beyond the threshold, :data:`SUPERVISOR_REFERENCE_OFFSET`).
- it predicts nothing: the "predicted" mean is the measured force and σ is 0.

``momentum`` (the detector industrial arms run beside their controller):

- the ref ``momentum`` (version ``builtin``); its threshold is the predictor's
  ``momentum_threshold_nm`` (``--momentum-threshold-nm``);
- the predictor runs :class:`services.predictor.observer.MomentumObserver` on every telemetry
  tick's joint state (``q``, ``dq``, ``tau_measured``: the answered State's) and takes the
  joint torques of the measured tool wrench out of its residual
  (:mod:`services.predictor.momentum`): what acts on the arm elsewhere than at the F/T
  sensor, a link hitting something or a hand on the arm; the tool's own contacts (the
  surface, an obstacle met by the sponge, a hand on the tool) are in the wrench and not in the
  score. One sample per window: the mean of that
  residual over the newest :data:`SAMPLE_TICKS` ticks;
- ℓ = −max_j |r_j| [N·m] (the largest joint's), r = −threshold, so the relative score has a
  deficit exactly when a joint's residual exceeds the threshold; the supervisor is run as for
  ``force_threshold`` (:data:`SUPERVISOR_THRESHOLD`, no tolerance beyond the threshold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.errors import ModelError

NAME = "force_threshold"
SAMPLE_TICKS = 10
SUPERVISOR_THRESHOLD = -1e-3
"""Abnormal-score threshold [N·s] for this baseline: about 0.1 N of excess over one score (every
11 ticks, the default rate)."""
SUPERVISOR_REFERENCE_OFFSET = 0.0
"""The supervisor's tolerance for this baseline [N]: none, the threshold is the tolerance."""


@dataclass(frozen=True)
class ForceThreshold:
    """The baseline's "network": scores a window of buffer rows (see the module docstring).

    threshold_n: |F − F_d| above this is abnormal [N].
    """

    threshold_n: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.threshold_n) and self.threshold_n > 0):
            raise ModelError(f"{NAME}: threshold {self.threshold_n!r} N must be a number > 0")

    @property
    def reference(self) -> float:
        """r = −threshold [N]."""
        return -self.threshold_n

    def window(
        self, f_tool: np.ndarray, f_measured_n: float, f_target_n: float
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """(ℓ, μ, σ) of one window: ℓ = −|f_measured − f_target| [N]; μ = f_tool (3,), σ = 0."""
        mean = np.asarray(f_tool, dtype=float).copy()
        return -abs(float(f_measured_n) - float(f_target_n)), mean, np.zeros(3)


@dataclass(frozen=True)
class MomentumThreshold:
    """The ``momentum`` baseline's "network" (see the module docstring).

    threshold_nm: a joint's external torque (the tool's wrench taken out) above this is
        abnormal [N·m].
    """

    threshold_nm: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.threshold_nm) and self.threshold_nm > 0):
            raise ModelError(
                f"{MOMENTUM}: threshold {self.threshold_nm!r} N·m must be a number > 0"
            )

    @property
    def reference(self) -> float:
        """r = −threshold [N·m]."""
        return -self.threshold_nm

    def window(
        self, residual_nm: np.ndarray, f_tool: np.ndarray
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """(ℓ, μ, σ) of one window: ℓ = −max_j |residual_j| [N·m]; μ = f_tool (3,), σ = 0."""
        mean = np.asarray(f_tool, dtype=float).copy()
        return -float(np.max(np.abs(residual_nm))), mean, np.zeros(3)


VERSION = "builtin"
MOMENTUM = "momentum"
NAMES = (NAME, MOMENTUM)
"""The built-in models' names."""


def baseline_name(ref: str) -> str | None:
    """The built-in model ``ref`` names (with or without ``@builtin``), or None."""
    name, _, version = ref.partition("@")
    if name in NAMES and version in ("", VERSION):
        return name
    return None


def is_baseline(ref: str) -> bool:
    """``ref`` names a built-in baseline (``force_threshold`` or ``momentum``, or with its
    version)."""
    return baseline_name(ref) is not None
