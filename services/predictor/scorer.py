"""A set of served force models and how it scores one window (no Zenoh, no threads).

A :class:`ModelSet` is immutable: a hot-swap builds a new set beside the served one and the
scoring loop replaces its reference at a tick boundary (``services/predictor/stream.py``).
Scoring one window, for each model m of the set:

- its window (L_m, ROW_WIDTH) from the newest L_m·S_m ticks of the buffer
  (:func:`common.forcemodel.windows.window_of_recent`, the one window definition);
- ℓ_m = Σ log p_m(f_t | V) over the window's judged samples, the newest ``score_samples``
  (the predictor's config; 0: all L, the paper's window score) (``ForceNet.window_score``)
  [log N⁻³];
- the predicted mean μ_m and σ_m of the newest sample (``ForceNet.predict``) [N].

The predictor serves each network as its ONNX graph in ONNX Runtime
(``common.forcemodel.onnxnet.OnnxForceNet``: the GRU over the window, the MDN head on the
judged samples only, the mixture's log-likelihood in closed form in float64 numpy); a
:class:`ServedModel` whose ``net`` is the torch ``ForceNet`` scores the same window with torch
(:func:`torch_model_window`, the path before ONNX Runtime; the bench compares the two and a
test keeps them equal to 1e-6).

Then the weights of the models that judge the controller modes of the window's newest half
(``sumrule.weights_in_mode``, ``mode_span``: a model judges the modes it was trained in), and the
models' newest-sample predictions mixed by their posterior weight
π = ``mixture_weights(ℓ, w)``: mean Σ π_m μ_m and total variance Σ π_m (σ_m² + μ_m²) − mean².
The network runs once per model and window: log-likelihood, mean and σ all come from that one
mixture (``model_window``; a test keeps it equal to ``window_score`` and ``predict``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from common.errors import ModelError
from common.forcemodel.net import ForceNet, judged_score
from common.forcemodel.onnxnet import OnnxForceNet
from common.forcemodel.repository import OUTPUT_FEATURES, LoadedModel
from common.forcemodel.sumrule import (
    mixture_weights,
    mode_span,
    normalised_weights,
    weights_in_mode,
)
from common.forcemodel.windows import sample_ticks, window_of_recent
from common.messages import MODES
from services.predictor.baseline import ForceThreshold, MomentumThreshold
from services.predictor.buffer import (
    E_COLS,
    F_COLS,
    INPUT_COLUMNS,
    MODE_COL,
    MOMENTUM_COLS,
    ROW_WIDTH,
)
from services.predictor.config import MAX_MODELS


@dataclass(frozen=True)
class ServedModel:
    """One model as the predictor serves it.

    name, version: where it lives in the repository (``ref`` = ``name@version``).
    net: the network: its ONNX Runtime graph as the predictor serves it (``OnnxForceNet``),
        or the torch ``ForceNet`` (eval mode, gradients off; the torch path), or the built-in
        ``force_threshold`` baseline (``services/predictor/baseline.py``).
    window: L, samples per window.
    stride_ticks: S, control ticks per sample (its sample period / dt).
    sample_period_s: the manifest's sample period [s].
    loaded_tick: the due tick from which it served; None until its set took effect, and for
        a model that took effect while no telemetry came (at start-up or idle).
    score_reference: the calibrated normal score of the manifest for ``score_samples``
        (``ModelInfo.score_reference`` [log N⁻³]), None if it has none; sent in
        ``Score.references`` when every model of the set has one.
    input_cols: the buffer-row columns of the model's inputs, in its manifest's order
        (``buffer.INPUT_COLUMNS``: the twist 0–5, the commanded force 10, the friction estimate 12).
    modes: the controller modes in which it judges (``ModelInfo.modes``); None: every mode.
    score_samples: the newest samples of its window that are judged (0: all).
    """

    name: str
    version: str
    net: OnnxForceNet | ForceNet | ForceThreshold | MomentumThreshold
    window: int
    stride_ticks: int
    sample_period_s: float
    loaded_tick: int | None = None
    score_reference: float | None = None
    input_cols: tuple[int, ...] = tuple(range(6))
    modes: tuple[str, ...] | None = None
    score_samples: int = 0

    @property
    def ref(self) -> str:
        """``name@version``."""
        return f"{self.name}@{self.version}"

    @property
    def need_ticks(self) -> int:
        """Ticks of history one window takes, L·S."""
        return self.window * self.stride_ticks


def served_model(loaded: LoadedModel, dt_s: float, score_samples: int = 0) -> ServedModel:
    """A loaded, validated model checked against what the predictor feeds it; served by its
    ONNX Runtime graph if it was loaded with one (``load_model(..., runtime=True)``), else by
    the torch network.

    score_samples: the newest samples of each window that are judged (0: the whole window).
    Raises ModelError if the model's inputs / outputs are not the telemetry's tool-frame twist
    and force, its sample period is not a whole number of ticks of ``dt_s`` [s], its window is
    shorter than ``score_samples``, or it has a reference for the whole window but none for
    ``score_samples`` (a model trained before references per judged-samples count were kept).
    """
    info = loaded.info
    if not set(info.inputs) <= set(INPUT_COLUMNS) or info.outputs != OUTPUT_FEATURES:
        raise ModelError(
            f"{info.ref}: inputs {list(info.inputs)} / outputs {list(info.outputs)}; the "
            f"predictor feeds components of {list(INPUT_COLUMNS)} (v_tool, f_target_n, "
            f"friction_mu) and "
            f"predicts {list(OUTPUT_FEATURES)} (wrench_tool[:3])"
        )
    stride = sample_ticks(info.sample_period_s, dt_s)
    reference = info.score_reference(score_samples)
    if reference is None and info.score_reference(0) is not None:
        raise ModelError(
            f"{info.ref}: its manifest has a normal-score reference for the whole window but "
            f"none for score_samples = {score_samples} (metrics.score_reference_by_samples); "
            "retrain it, or serve it with score_samples = 0"
        )
    return ServedModel(
        name=info.name,
        version=info.version,
        net=loaded.runtime if loaded.runtime is not None else loaded.net,
        window=info.config.window,
        stride_ticks=stride,
        sample_period_s=info.sample_period_s,
        score_reference=reference,
        input_cols=tuple(INPUT_COLUMNS[c] for c in info.inputs),
        modes=info.modes,
        score_samples=score_samples,
    )


def schedule_warning(model: ServedModel, every_ticks: int) -> str:
    """What a scoring period of ``every_ticks`` ticks leaves unjudged of ``model``'s force
    ("" if nothing).

    A score judges the newest k samples of its window (``score_samples``; 0: all L), the force
    of the last k·S ticks (S: the model's sample period in ticks). Scores at most k·S ticks
    apart judge every tick (closer ones judge sliding means, each weighted by the time between
    scores); further apart, the ticks in between reach no judged sample, and a short
    disturbance can fall there (e.g. the ``force_threshold`` baseline, one 10-tick sample,
    scored every 33 ticks at 30 Hz leaves 23 of them).
    """
    k = model.score_samples or model.window
    covered = k * model.stride_ticks
    if every_ticks <= covered:
        return ""
    return (
        f"{model.ref}: scores come every {every_ticks} ticks but judge only the newest "
        f"{covered} ({k} sample(s) of {model.stride_ticks} ticks): {every_ticks - covered} of "
        f"every {every_ticks} ticks of force are never judged; score every "
        f"{model.stride_ticks} ticks (score_every_ticks) or judge more samples (score_samples)"
    )


def model_window(
    net: OnnxForceNet | ForceNet, v_tool: np.ndarray, f_tool: np.ndarray, samples: int = 0
) -> tuple[float, np.ndarray, np.ndarray]:
    """One model on one window: (ℓ, μ, σ), as :func:`torch_model_window` defines them; by
    ONNX Runtime for an ``OnnxForceNet`` (``OnnxForceNet.window``), by torch for a
    ``ForceNet``."""
    if isinstance(net, OnnxForceNet):
        return net.window(v_tool, f_tool, samples)
    return torch_model_window(net, v_tool, f_tool, samples)


def torch_model_window(
    net: ForceNet, v_tool: np.ndarray, f_tool: np.ndarray, samples: int = 0
) -> tuple[float, np.ndarray, np.ndarray]:
    """One model on one window with torch: (ℓ, μ, σ) with one forward pass of the network.

    v_tool: the window's twist samples (L, 6) [m/s, rad/s]; f_tool: force samples (L, 3) [N].
    Returns the score Σ_t log p(f_t | V) over the newest ``samples`` steps (0: all)
    [log N⁻³] (``net.window_score``)
    and the predicted mean and standard deviation of the newest sample (3,) [N]
    (``net.predict``), in float64. A network whose output is not finite gives NaN.
    """
    v = torch.from_numpy(np.ascontiguousarray(v_tool, dtype=np.float32))[None]  # (1, L, 6)
    f = torch.from_numpy(np.ascontiguousarray(f_tool, dtype=np.float32))[None]  # (1, L, 3)
    with torch.inference_mode():  # no autograd bookkeeping at all
        try:
            mix = net.mixture(v)
        except ValueError:  # torch.distributions refuses non-finite parameters
            nan = np.full(3, np.nan)
            return math.nan, nan, nan.copy()
        # The physical-unit conversions of ForceNet.log_prob and ForceNet.predict.
        log_p = mix.log_prob((f - net.out_mean) / net.out_std) - torch.log(net.out_std).sum()
        log_p = log_p + net.scale_correction(v)
        mean = mix.mean[0, -1] * net.out_std + net.out_mean  # (3,)
        sigma = mix.variance[0, -1].sqrt() * net.out_std  # (3,)
    score = float(judged_score(log_p[0], samples))
    return score, mean.double().numpy(), sigma.double().numpy()


@dataclass(frozen=True)
class SetScore:
    """A set's score of one window.

    per_model: each model's score, the log-likelihood of its window's judged samples
        [log N⁻³]  # (n,)
    f_measured_tool: newest window sample of the measured force, at the first model's sample
        period [N]  # (3,)
    f_mean_tool, f_sigma_tool: mixed predicted mean and σ of the newest sample [N]  # (3,)
    weights: the sum-rule weights this window was judged with: the set's, 0 for the models
        that do not judge its controller modes, renormalised  # (n,)
    """

    per_model: np.ndarray
    f_measured_tool: np.ndarray
    f_mean_tool: np.ndarray
    f_sigma_tool: np.ndarray
    weights: np.ndarray

    @property
    def finite(self) -> bool:
        """True if every number is finite (only finite scores are published)."""
        return bool(
            np.all(np.isfinite(self.per_model))
            and np.all(np.isfinite(self.f_measured_tool))
            and np.all(np.isfinite(self.f_mean_tool))
            and np.all(np.isfinite(self.f_sigma_tool))
        )


@dataclass(frozen=True)
class ModelSet:
    """The models served together and their sum-rule weights (normalised to sum 1).

    models: at most 16, one per name, in a fixed order (the order of the score messages).
    weights: one per model, normalised on construction; empty for the empty set.
    """

    models: tuple[ServedModel, ...] = ()
    weights: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if len(self.models) > MAX_MODELS:
            raise ModelError(f"a set holds at most {MAX_MODELS} models, got {len(self.models)}")
        names = [m.name for m in self.models]
        if len(set(names)) != len(names):
            raise ModelError(f"one version per name in a set, got {', '.join(self.refs)}")
        if not self.models:
            if self.weights:
                raise ModelError("weights given for an empty set")
            return
        w = normalised_weights(list(self.weights) if self.weights else None, len(self.models))
        object.__setattr__(self, "weights", tuple(float(x) for x in w))

    @property
    def refs(self) -> tuple[str, ...]:
        """``name@version`` of every model, in order."""
        return tuple(m.ref for m in self.models)

    @property
    def references(self) -> tuple[float, ...]:
        """Every model's ``score_reference``, or () if any model has none."""
        refs = tuple(m.score_reference for m in self.models)
        return () if any(r is None for r in refs) else refs

    @property
    def need_ticks(self) -> int:
        """Ticks of history the set needs, max L·S (0 for the empty set)."""
        return max((m.need_ticks for m in self.models), default=0)

    def __len__(self) -> int:
        return len(self.models)

    def get(self, name: str) -> ServedModel | None:
        """The served model of ``name``, or None."""
        return next((m for m in self.models if m.name == name), None)

    def score(self, rows: np.ndarray) -> SetScore:
        """Score the newest window of every model; rows (≥ need_ticks, ROW_WIDTH), oldest first.

        rows: the newest ticks of the buffer (``buffer.ROW_WIDTH`` columns per tick). The
        controller modes of the newest ``sumrule.mode_span(need_ticks)`` rows (half the
        longest window) decide which models judge.
        """
        if not self.models:
            raise ModelError("the empty set scores nothing")
        if rows.ndim != 2 or rows.shape[1] != ROW_WIDTH or rows.shape[0] < self.need_ticks:
            raise ValueError(f"expected ≥ {self.need_ticks} rows of {ROW_WIDTH}, got {rows.shape}")
        n = len(self.models)
        per_model = np.empty(n)
        means = np.empty((n, 3))
        sigmas = np.empty((n, 3))
        f_newest = None
        for i, m in enumerate(self.models):
            window = window_of_recent(rows[-m.need_ticks :], m.window, m.stride_ticks)  # (L, 11)
            if isinstance(m.net, ForceThreshold):
                f_measured, f_target = window[-1, E_COLS]
                per_model[i], means[i], sigmas[i] = m.net.window(
                    window[-1, F_COLS], f_measured, f_target
                )
            elif isinstance(m.net, MomentumThreshold):
                per_model[i], means[i], sigmas[i] = m.net.window(
                    window[-1, MOMENTUM_COLS], window[-1, F_COLS]
                )
            else:
                v = window[:, list(m.input_cols)]
                per_model[i], means[i], sigmas[i] = model_window(
                    m.net, v, window[:, F_COLS], m.score_samples
                )
            if f_newest is None:
                f_newest = window[-1, F_COLS]
        codes = np.unique(rows[-mode_span(self.need_ticks) :, MODE_COL]).astype(int)
        w = weights_in_mode(self.weights, [m.modes for m in self.models], [MODES[c] for c in codes])
        f_mean, f_sigma = mix_predictions(per_model, w, means, sigmas)
        return SetScore(per_model, f_newest, f_mean, f_sigma, w)

    # -- new sets from this one (hot-swap) ------------------------------------------------------

    def with_model(self, model: ServedModel, weights: Sequence[float] | None = None) -> ModelSet:
        """This set with ``model`` added, or replacing the served version of its name.

        A replacement keeps its place and its weight. An added model goes last with the weight
        of an average model of this set (1/n before normalising), so the ratios of the others
        stay. ``weights`` (one per model of the new set, in its order) overrides both.
        """
        models = list(self.models)
        raw = list(self.weights)
        at = next((i for i, m in enumerate(models) if m.name == model.name), None)
        if at is None:
            models.append(model)
            raw.append(1.0 / len(self.models) if self.models else 1.0)
        else:
            models[at] = model
        return ModelSet(tuple(models), tuple(weights) if weights is not None else tuple(raw))

    def without(self, name: str) -> ModelSet:
        """This set without the model of ``name`` (the others' weights renormalised)."""
        keep = [i for i, m in enumerate(self.models) if m.name != name]
        return ModelSet(tuple(self.models[i] for i in keep), tuple(self.weights[i] for i in keep))

    def with_weights(self, weights: Sequence[float]) -> ModelSet:
        """The same models with new weights, one per model in order."""
        return ModelSet(self.models, tuple(weights))

    def took_effect(self, previous: ModelSet, tick: int | None) -> ModelSet:
        """The set with ``loaded_tick = tick`` on every model ``previous`` did not serve."""
        served = {m.ref: m.loaded_tick for m in previous.models}
        models = tuple(
            dataclasses.replace(m, loaded_tick=served.get(m.ref, tick)) for m in self.models
        )
        return ModelSet(models, self.weights)


def mix_predictions(
    per_model: np.ndarray, weights: Sequence[float], means: np.ndarray, sigmas: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mixture mean and σ of the models' newest-sample predictions, (3,) each [N].

    per_model: the models' scores (n,); means, sigmas: (n, 3). Each model is weighted by
    its posterior π_m ∝ w_m p_m(F | V); the variance is the total variance of the mixture.
    """
    pi = mixture_weights(per_model, weights)  # (n,)
    mean = pi @ means  # (3,)
    second = pi @ (sigmas**2 + means**2)  # (3,)
    return mean, np.sqrt(np.maximum(second - mean**2, 0.0))


def warm_up(model: ServedModel, rows: np.ndarray | None = None) -> None:
    """Score ``model`` alone on a zero window and on ``rows`` (the current real ticks, if any).

    rows: the newest ticks (n, ROW_WIDTH), oldest first; with fewer than L·S the oldest is
    repeated.
    Raises ModelError if an output is not finite: such a model is never served.
    """
    need = model.need_ticks
    trials = [("a zero window", np.zeros((need, ROW_WIDTH)))]
    if rows is not None and rows.shape[0] > 0:
        if rows.shape[0] < need:
            rows = np.concatenate([np.repeat(rows[:1], need - rows.shape[0], axis=0), rows])
        trials.append(("the current window", rows[-need:]))
    alone = ModelSet((model,))
    for what, trial in trials:
        result = alone.score(trial)
        if not result.finite:
            raise ModelError(
                f"{model.ref}: non-finite output on {what} (log-likelihood {result.per_model[0]})"
            )
