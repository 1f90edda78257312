"""The sum rule: several models' window log-likelihoods combined into one score.

The paper combines the models by the sum rule of probability, p(F | V) = Σ_m w_m p_m(F | V): a
window that any one model finds probable is probable, so a model trained on recovery data keeps
the robot from getting stuck in recovery (paper, Fig. 5). The detector decides on
:func:`relative_score`, the sum rule over each model's likelihood relative to the likelihood it
gives a normal window (its calibrated reference): models trained on different situations have
scales tens of nats apart, and a plain mixture compared with one reference would hide what the
sharp model sees. The supervisor, ``comply replay``, ``comply model-eval`` and the recorder all
use this one function. :func:`mixture_log_likelihood` is the plain mixture's density, an offline
metric (the NLL of ``comply model-eval``). Each model judges only the controller modes it was
trained in (:func:`weights_in_mode`), seen over the newest :data:`MODE_SHARE` of the set's window
span (:func:`mode_span`).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence

import numpy as np

from common.errors import ConfigError, ModelError

MODE_SHARE = 0.5
"""Share of a set's window span, newest ticks first, whose controller modes decide which models
judge a window (:func:`mode_span`). The whole window (1.0) let the recovery model judge for a
whole window (0.66 s) after every return to normal, and what it finds normal — a tool in the
air — was missed there (a surface drop 0.43 s after a resumption seen after 225 ms instead of
27); the judged sample alone let the model of stiff wiping judge a window holding the landing
that ended the recovery, and it found that abnormal (a false alarm 33 ms after ``flat_drag``'s
resumption). Half the window: 27 ms for the drop, no false alarm after the drag, every shipped
disturbance scenario the same (CHANGELOG.md, 2026-12-22)."""


def mode_span(span_ticks: int) -> int:
    """The newest ticks (≥ 1) of a window span of ``span_ticks`` whose modes decide who judges."""
    return max(1, math.ceil(MODE_SHARE * span_ticks))


def normalised_weights(weights: Sequence[float] | None, n: int) -> np.ndarray:
    """Weights (n,) summing to 1; None → uniform. Negative or non-finite weights are errors."""
    if n < 1:
        raise ModelError("the sum rule needs at least one model")
    if weights is None:
        return np.full(n, 1.0 / n)
    w = np.asarray(weights, dtype=float)
    if w.shape != (n,):
        raise ModelError(f"{w.size} weights given for {n} models")
    if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ModelError(f"weights must be finite, ≥ 0 and not all 0; got {w.tolist()}")
    return w / w.sum()


def weights_in_mode(
    weights: Sequence[float],
    model_modes: Sequence[Collection[str] | None],
    window_modes: Collection[str],
) -> np.ndarray:
    """The weights (n,) of the models that judge a window whose ticks were taken in the
    controller modes ``window_modes``.

    A model judges a window with a tick in one of its modes (``model_modes[m]``,
    :data:`common.forcemodel.repository.SELECTION_MODES` of its training selection; None: every
    window). So in stiff wiping (every tick normal) a model trained on compliant and
    recovering data does not judge: it is broad and accepted what the model of stiff wiping
    rightly finds abnormal (it made a collision's detection 240 ms late instead of 9 ms);
    in a window that reaches into adaptive or recovery every model judges.
    The others get weight 0; if no model judges, every model does. The result is
    renormalised to sum 1.
    """
    w = np.asarray(weights, dtype=float)
    if len(model_modes) != w.size:
        raise ModelError(f"{len(model_modes)} mode lists for {w.size} weights")
    have = set(window_modes)
    judges = np.array(
        [modes is None or bool(have & set(modes)) for modes in model_modes], dtype=bool
    )
    gated = np.where(judges, w, 0.0)
    if gated.sum() <= 0:
        return normalised_weights(list(w), w.size)
    return gated / gated.sum()


def relative_score(
    log_likelihoods: Sequence[float], references: Sequence[float], weights: Sequence[float]
) -> float:
    """s = log Σ_m (w_m / max w) · exp(ℓ_m − r_m): the sum rule over the models' likelihoods,
    each relative to its normal reference (module docstring). ≥ 0 when a model of the largest
    weight is at or above its reference."""
    n = len(log_likelihoods)
    if not n or len(references) != n or len(weights) != n:
        raise ConfigError(
            f"{n} scores, {len(references)} references and {len(weights)} weights: one each "
            "per model"
        )
    w_max = max(weights)
    if not (math.isfinite(w_max) and w_max > 0):
        raise ConfigError(f"weights {list(weights)}: need a finite weight > 0")
    terms = [
        math.log(w / w_max) + ll - r
        for ll, r, w in zip(log_likelihoods, references, weights, strict=True)
        if w > 0
    ]
    top = max(terms)
    if not math.isfinite(top):
        return top
    return top + math.log(sum(math.exp(t - top) for t in terms))


def mixture_log_likelihood(
    log_likelihoods: Sequence[float], weights: Sequence[float] | None = None
) -> float:
    """log Σ_m w_m exp(ℓ_m), the mixture's log-density, computed stably (logsumexp); weights as
    :func:`normalised_weights`.

    A model with weight 0 does not contribute; if every ℓ is −inf the result is −inf.
    """
    ll = np.asarray(log_likelihoods, dtype=float)
    w = normalised_weights(weights, ll.size)
    if ll.size == 1:
        return float(ll[0])  # exactly the model's own score, no log(1) rounding
    with np.errstate(divide="ignore"):
        a = ll + np.log(w)
    top = np.max(a)
    if not math.isfinite(top):
        return float(top)
    return float(top + math.log(np.sum(np.exp(a - top))))


def mixture_weights(log_likelihoods: Sequence[float], weights: Sequence[float] | None = None):
    """Posterior weight of each model given the window, (n,): w_m p_m / Σ w p.

    Used to combine the models' predicted force mean and σ into the band the recorder plots.
    """
    ll = np.asarray(log_likelihoods, dtype=float)
    w = normalised_weights(weights, ll.size)
    with np.errstate(divide="ignore"):
        a = ll + np.log(w)
    top = np.max(a)
    if not math.isfinite(top):
        return w
    e = np.exp(a - top)
    return e / e.sum()
