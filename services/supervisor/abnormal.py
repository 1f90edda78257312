"""The abnormal score: the paper's time integral of the score, made not to drift.

The paper integrates the score (a log-likelihood of the force given the velocity window) over
time and goes adaptive when the integral drops below an empirical threshold (−1000 on its
scale). A plain integral of a log-likelihood drifts without bound in normal operation (its
sign and size depend on the model's units), so we integrate only the *deficit* of the score
below a reference calibrated on normal data, less a tolerance, and forget the past with a time
constant (the horizon):

    d_k = max(0, (r + o) − s_k)                deficit of score s_k below the reference r + o
    A_k = A_{k−1} · exp(−Δt_k / τ) − d_k · Δt_k   abnormal score, A ≤ 0  [log-likelihood · s]

The score s_k is the log-likelihood of the newest judged samples of the window (the
predictor's ``score_samples``, default 1: each force sample is counted once, when it arrives;
``docs/supervisor.md``), r a low quantile of held-out normal scores of the same statistic.

Why this form:
- In normal operation s_k ≥ r almost always, so A stays at 0 instead of drifting; rare small
  deficits decay away with τ.
- o (``reference_offset``, ≤ 0) is a tolerance beyond the calibrated reference: a model that
  predicts its training data to within hundredths of its σ floor has r barely below a perfect
  prediction; o = −½ lets a deviation of one σ floor on one axis (½ nat) pass.
- It keeps the paper's point of integrating: one short, mild dip adds only d·Δt and does not
  trigger; a sustained or a severe drop does. Because the score is a log-likelihood, a
  collision makes d large at once (a 10σ force costs ~50 nats per axis), so A crosses the
  threshold at the first abnormal score.
- The threshold θ < 0 is on a scale we calibrate: normal episodes give min A ≈ 0; θ is chosen
  with a wide margin below the lowest A seen on normal data (``comply replay``,
  docs/supervisor.md).

With several models, each is judged against its own reference before they are combined by the
sum rule (the "relative score", :func:`common.forcemodel.sumrule.relative_score`):

    s_k = log Σ_m (w_m / max w) · exp(ℓ_m − r_m)      ℓ_m: model m's score

and the deficit is measured from the tolerance: d_k = max(0, o − s_k). If any model of the
largest weight finds the window normal (ℓ_m ≥ r_m), then s_k ≥ 0 and there is no deficit —
the sum rule's "normal if any model says so" (paper, Fig. 5). Each model's likelihood is
divided by the likelihood it gives a normal window: models trained on different situations
have scales tens or hundreds of nats apart (a model of stiff wiping is sharp, a model of
recovery is broad), and a plain sum-rule score compared with the loosest model's reference
would hide a collision that the sharp model sees at once.
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

from common.config import check, setting
from common.schedule import SCORE_EVERY_TICKS


@dataclass(frozen=True)
class AbnormalConfig:
    """The abnormal score and its threshold: the ``[supervisor.detector]`` table.

    threshold: the supervisor goes adaptive when the abnormal score drops below this (< 0)
        [log-likelihood · s]. Calibrated on normal data (docs/supervisor.md).
    horizon_s: τ, the time constant with which past deficits are forgotten [s].
    reference: one normal-score reference r for every model, when the models carry none (or
        to override theirs) [log-likelihood]; None = each model's own (``Score.references``).
    reference_offset: o, the deficit is measured from this relative score instead of 0
        (negative = more tolerant; −½: a deviation of one σ floor on one axis is normal)
        [log-likelihood].
    score_every_ticks: the scoring period the threshold was calibrated for, in control ticks
        (:data:`common.schedule.SCORE_EVERY_TICKS`, the predictor's default). θ does not scale
        itself: one score of deficit d adds d · Δt, so at another period a single score needs
        another deficit to cross it; the supervisor warns once when the scores' ticks are
        another distance apart (:func:`period_warning`).
    """

    threshold: float = setting(-0.0033, lt=0)
    horizon_s: float = setting(1.0, gt=0, unit="s")
    reference: float | None = setting(None)
    reference_offset: float = setting(-0.5)
    score_every_ticks: int = setting(SCORE_EVERY_TICKS, ge=1, le=100_000)

    def __post_init__(self) -> None:
        check(self)


PERIOD_SCORES = 16
"""Scores whose spacing the supervisor measures (the first ones of a run, :func:`score_period`)."""


def score_period(ticks: Sequence[int]) -> int | None:
    """The median spacing of the score ticks ``ticks`` [ticks] (the median: a loaded machine
    skips scores); None without two distinct ticks."""
    gaps = [b - a for a, b in itertools.pairwise(ticks) if b > a]
    return round(statistics.median(gaps)) if gaps else None


def period_warning(every_ticks: int | None, config: AbnormalConfig) -> str:
    """A warning when scores every ``every_ticks`` ticks are more than a quarter off
    ``config.score_every_ticks``, the period θ was calibrated for; else (or None) ""."""
    calibrated = config.score_every_ticks
    if every_ticks is None or abs(every_ticks / calibrated - 1.0) <= 0.25:
        return ""
    return (
        f"scores come every {every_ticks} ticks, but threshold {config.threshold:g} was "
        f"calibrated for scores every {calibrated} (detector.score_every_ticks): one score's "
        f"deficit weighs {every_ticks / calibrated:.2g}× as much; calibrate the threshold for "
        "this schedule (comply replay --score-every-ticks, docs/supervisor.md) and set "
        "detector.score_every_ticks"
    )


class AbnormalScore:
    """A_k of the module docstring, updated one score at a time."""

    def __init__(self, config: AbnormalConfig) -> None:
        self.config = config
        self.value = 0.0
        self.deficit = 0.0
        self._t_s: float | None = None

    def reset(self, t_s: float | None = None) -> None:
        """Forget the past (entering a new mode); the next score integrates from ``t_s``."""
        self.value = 0.0
        self.deficit = 0.0
        self._t_s = t_s

    def update(self, score: float, reference: float, t_s: float) -> float:
        """Integrate the score ``score`` of time ``t_s`` [s] against ``reference``; returns A.

        The first score after a reset only sets the clock (Δt unknown); a score at a time
        not after the previous one is integrated with Δt = 0.
        """
        if not (math.isfinite(score) and math.isfinite(reference)):
            raise ValueError(f"non-finite score {score} or reference {reference}")
        self.deficit = max(0.0, reference - score)
        if self._t_s is None:
            self._t_s = t_s
            return self.value
        dt = max(t_s - self._t_s, 0.0)
        self._t_s = max(t_s, self._t_s)
        self.value = self.value * math.exp(-dt / self.config.horizon_s) - self.deficit * dt
        return self.value

    @property
    def abnormal(self) -> bool:
        """A is below the threshold."""
        return self.value < self.config.threshold
