"""Offline metrics of force models on episode datasets: ``comply model-eval``.

For each dataset, windows end every ``hop_ticks`` ticks (on the tick grid of
``dataset.window_ends``); a window spans L·S consecutive ticks of the model with the longest
span, and every model scores the window of its own L and S ending at the same tick.

- normal window: every tick of its span is ``normal`` (with ``normal_scope="before"`` also:
  it ends before the dataset's first disturbance starts).
- positive window of disturbance kind k: its newest tick lies inside a disturbance of kind k
  (``disturbance`` column == k, i.e. t ∈ [at_s, at_s + duration_s)); older ticks of the span
  may precede the disturbance. Windows ending in the recovery after a disturbance are neither
  normal nor positive and are not used.

Metrics:
- ``nll_per_step``: mean over normal windows of −log p per window step [nats; the density of
  the 3-D force in N⁻³], per model (``ForceNet.log_prob``) and for the sum rule
  (−combined window score / L, when all models have the same L).
- ``coverage_3sigma``: share of normal windows whose newest measured force sample lies within
  mean ± 3σ of the prediction (``ForceNet.predict``), per axis fx, fy, fz, and ``all`` for the
  three at once. The sum rule's prediction mixes the models with their posterior weights
  (``sumrule.mixture_weights``): mean Σπμ, variance Σπ(σ² + μ²) − mean².
- ``z_rms``: per model and axis, the RMS of (f − mean) / σ over the same samples: 1 for a
  calibrated Gaussian, below 1 when σ is wider than the errors.
- ``sigma_p50_n``: per model and axis, the median predicted σ of those samples [N].
- ``auc``: per disturbance kind, the ROC AUC of the detector's window score
  (``sumrule.relative_score`` with the models' references; the mixture's log-likelihood,
  ``sumrule.mixture_log_likelihood``, for a model without one) separating normal windows
  (negatives) from positive windows:
  the probability that a random positive window scores lower than a random normal one, ties
  counting one half (rank formula, average ranks for ties). 1 is perfect, 0.5 is chance.
- ``worst`` (``worst`` > 0): per model, the normal windows whose newest sample is farthest
  from the prediction (largest Σ z² over the axes), with their time, pattern phase, error
  f − mean [N] and z per axis: where a model's normal spread comes from.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from common.errors import ComplyError
from common.forcemodel.net import judged_score
from common.forcemodel.repository import load_model, resolve
from common.forcemodel.sumrule import (
    mixture_log_likelihood,
    mixture_weights,
    mode_span,
    normalised_weights,
    relative_score,
    weights_in_mode,
)
from common.forcemodel.windows import sample_ticks
from comply.training.dataset import cut_windows, eligible_ends, read_dataset, window_ends

AXES = ("fx", "fy", "fz")


def coverage_3sigma(mean: np.ndarray, std: np.ndarray, f: np.ndarray) -> dict[str, float | None]:
    """Share of samples with |f − mean| ≤ 3σ, per axis and jointly; all (B, 3) [N]."""
    if f.shape[0] == 0:
        return {**dict.fromkeys(AXES), "all": None}
    inside = np.abs(f - mean) <= 3.0 * std  # (B, 3)
    out: dict[str, float | None] = {a: float(inside[:, i].mean()) for i, a in enumerate(AXES)}
    out["all"] = float(inside.all(axis=1).mean())
    return out


def standardised_rms(mean: np.ndarray, std: np.ndarray, f: np.ndarray) -> dict[str, float | None]:
    """RMS of (f − mean) / σ per axis; all (B, 3). 1 for a calibrated Gaussian, < 1 when σ is
    wider than the errors (under-confident), > 1 when narrower."""
    if f.shape[0] == 0:
        return dict.fromkeys(AXES)
    z = (f - mean) / std  # (B, 3)
    return {a: float(np.sqrt(np.mean(z[:, i] ** 2))) for i, a in enumerate(AXES)}


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``x`` (n,), tied values sharing the mean of their ranks."""
    x = np.asarray(x, dtype=float)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    # Start index of each run of equal values in the sorted order.
    starts = np.flatnonzero(np.r_[True, xs[1:] != xs[:-1]])
    counts = np.diff(np.r_[starts, xs.size])
    mean_rank = starts + (counts + 1) / 2.0  # 1-based mean rank of each run
    ranks = np.empty(x.size)
    ranks[order] = np.repeat(mean_rank, counts)
    return ranks


def roc_auc(positive: np.ndarray, negative: np.ndarray) -> float | None:
    """P(a random positive value > a random negative value) + ½ P(equal); None if either is
    empty. Mann–Whitney: (R₊ − n₊(n₊ + 1)/2) / (n₊ n₋), R₊ the sum of the positives' ranks."""
    pos, neg = np.asarray(positive, float), np.asarray(negative, float)
    if pos.size == 0 or neg.size == 0:
        return None
    ranks = average_ranks(np.concatenate([pos, neg]))
    r_pos = ranks[: pos.size].sum()
    return float((r_pos - pos.size * (pos.size + 1) / 2.0) / (pos.size * neg.size))


def window_log_probs(net, w, batch: int = 2048) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each window's per-step log p(f_t | V) (B, L) [log N⁻³] and the predicted mean and σ of
    its newest force sample (B, D) [N], float64; ``w``: a
    :class:`~comply.training.dataset.Windows`.

    One pass of the network per batch: ``ForceNet.log_prob`` and ``ForceNet.predict`` would
    each run it, so this applies their physical-unit conversions to one ``ForceNet.mixture``, as
    the predictor's ``scorer.model_window`` does for a single window (a test keeps them equal).
    """
    d, length = net.config.output_dim, net.config.window
    steps, means, stds = [np.zeros((0, length))], [np.zeros((0, d))], [np.zeros((0, d))]
    with torch.no_grad():
        for i in range(0, len(w), batch):
            v, f = torch.from_numpy(w.v[i : i + batch]), torch.from_numpy(w.f[i : i + batch])
            mix = net.mixture(v)
            log_p = mix.log_prob((f - net.out_mean) / net.out_std) - torch.log(net.out_std).sum()
            log_p = log_p + net.scale_correction(v)
            steps.append(log_p.double().numpy())
            means.append((mix.mean[:, -1] * net.out_std + net.out_mean).double().numpy())
            stds.append((mix.variance[:, -1].sqrt() * net.out_std).double().numpy())
    return np.concatenate(steps), np.concatenate(means), np.concatenate(stds)


def window_outputs(
    net, w, batch: int = 2048, samples: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each window's score (B,) — Σ log p(f_t | V) over its judged steps, the newest
    ``samples`` (0: all, the paper's window score; ``net.judged_score``) [log N⁻³] — and the
    predicted mean and σ of its newest force sample (B, D) [N] (:func:`window_log_probs`)."""
    steps, means, stds = window_log_probs(net, w, batch)
    return judged_score(steps, samples), means, stds


def window_span(models, dt_s: float) -> tuple[list[int], int]:
    """Each model's sample period in ticks, and the ticks of history the longest window needs."""
    strides = [sample_ticks(m.info.sample_period_s, dt_s) for m in models]
    span = max(m.info.config.window * s for m, s in zip(models, strides, strict=True))
    return strides, span


def models_on_windows(models, dataset, ends: np.ndarray, samples: int = 0):
    """Every model (``LoadedModel`` list) on the windows of ``dataset`` ending at rows ``ends``:
    scores (B, M) — log-likelihoods of the newest ``samples`` of each window, 0: the whole
    window —, predicted mean and σ of the newest sample (B, M, 3) and each model's newest
    measured force sample (a list of (B, 3), at its own sample period)."""
    strides, _ = window_span(models, dataset.dt_s)
    per_model, means, stds, f_new = [], [], [], []
    for m, stride in zip(models, strides, strict=True):
        w = cut_windows(dataset, ends, m.info.config.window, stride, inputs=m.info.inputs)
        sc, mu, sd = window_outputs(m.net, w, samples=samples)
        per_model.append(sc)
        means.append(mu)
        stds.append(sd)
        f_new.append(w.f[:, -1].astype(np.float64))
    return np.stack(per_model, axis=1), np.stack(means, axis=1), np.stack(stds, axis=1), f_new


def judging_weights(models, dataset, ends: np.ndarray, weights=None) -> np.ndarray:
    """The sum-rule weights (B, M) of each window ending at rows ``ends``, as the predictor
    applies them: ``sumrule.weights_in_mode`` over the controller modes of the newest
    ``sumrule.mode_span`` of the ticks the set's longest window spans."""
    _, span = window_span(models, dataset.dt_s)
    span = mode_span(span)
    w = normalised_weights(weights, len(models))
    model_modes = [m.info.modes for m in models]
    modes = np.asarray(dataset.column("mode"))
    return np.array(
        [weights_in_mode(w, model_modes, set(modes[e - span + 1 : e + 1])) for e in ends]
    ).reshape(len(ends), len(models))


NORMAL_SCOPES = ("all", "before")


def worst_samples(t_s, phase, mean, std, f, count: int) -> list[dict]:
    """The ``count`` samples of largest Σ z² (z = (f − mean) / σ per axis); all (B,) or (B, 3)."""
    z = (f - mean) / std
    order = np.argsort(-(z**2).sum(axis=1))[:count]
    return [
        {
            "t_s": round(float(t_s[i]), 3),
            "phase": round(float(phase[i]), 3),
            "error_n": [round(float(x), 2) for x in f[i] - mean[i]],
            "z": [round(float(x), 2) for x in z[i]],
        }
        for i in order
    ]


def score_dataset(
    models,
    dataset,
    *,
    hop_ticks: int = 10,
    weights=None,
    normal_scope: str = "all",
    worst: int = 0,
) -> dict:
    """Metrics of ``models`` (``LoadedModel`` list) on one dataset, as the module docstring.

    normal_scope: "all" — every normal window; "before" — only normal windows that end before
        the dataset's first disturbance starts (the state before anything happened).
    """
    if normal_scope not in NORMAL_SCOPES:
        raise ComplyError(f"normal_scope {normal_scope!r}: allowed {', '.join(NORMAL_SCOPES)}")

    strides, span = window_span(models, dataset.dt_s)
    lengths = [m.info.config.window for m in models]
    normal = dataset.column("normal")
    starts = [d["at_s"] for d in dataset.meta.get("scenario", {}).get("disturbances", [])]
    if normal_scope == "before" and starts:
        normal = normal & (dataset.column("t_s") < min(starts))
    dist = dataset.column("disturbance")
    kinds = sorted(set(dist.tolist()) - {""})
    ends = window_ends(dataset, span=span, hop_ticks=hop_ticks)
    is_normal = eligible_ends(dataset.column("tick"), normal, span)[ends]
    use = is_normal | (dist[ends] != "")  # normal, or positive for some kind
    ends, is_normal = ends[use], is_normal[use]
    is_pos = {k: dist[ends] == k for k in kinds}
    refs = [m.info.ref for m in models]
    ll, mu, sd, f_new = models_on_windows(models, dataset, ends)  # newest: each model's own S
    w = judging_weights(models, dataset, ends, weights)  # (B, M), as the predictor's
    combined = np.array(
        [mixture_log_likelihood(row, wk) for row, wk in zip(ll, w, strict=True)]
    )  # (B,) the mixture's log-density
    model_refs = [m.info.score_reference() for m in models]
    judged = (
        np.array([relative_score(row, model_refs, wk) for row, wk in zip(ll, w, strict=True)])
        if all(r is not None for r in model_refs)
        else combined
    )  # (B,) what the detector decides on
    post = np.array([mixture_weights(row, wk) for row, wk in zip(ll, w, strict=True)]).reshape(
        ll.shape
    )  # (B, M)
    mix_mean = np.einsum("bm,bmd->bd", post, mu)
    mix_var = np.einsum("bm,bmd->bd", post, sd**2 + mu**2) - mix_mean**2
    mix_std = np.sqrt(np.maximum(mix_var, 0.0))

    nll: dict[str, float | None] = {}
    cov: dict[str, dict] = {}
    z_rms: dict[str, dict] = {}
    sigma: dict[str, dict] = {}
    n_norm = int(is_normal.sum())
    for j, (ref, L) in enumerate(zip(refs, lengths, strict=True)):
        nll[ref] = float(-ll[is_normal, j].mean() / L) if n_norm else None
        cov[ref] = coverage_3sigma(mu[is_normal, j], sd[is_normal, j], f_new[j][is_normal])
        z_rms[ref] = standardised_rms(mu[is_normal, j], sd[is_normal, j], f_new[j][is_normal])
        sigma[ref] = {
            a: float(np.median(sd[is_normal, j, i])) if n_norm else None for i, a in enumerate(AXES)
        }
    if len(models) > 1:
        nll["combined"] = (
            float(-combined[is_normal].mean() / lengths[0])
            if n_norm and len(set(lengths)) == 1
            else None
        )
        # Mixing predictions needs one newest sample: the same sample period for every model.
        cov["combined"] = (
            coverage_3sigma(mix_mean[is_normal], mix_std[is_normal], f_new[0][is_normal])
            if len(set(strides)) == 1
            else dict.fromkeys((*AXES, "all"))
        )
    auc = {k: roc_auc(-judged[is_pos[k]], -judged[is_normal]) for k in kinds}
    return {
        "dataset": Path(dataset.name).name,
        "scenario": dataset.meta["scenario_name"],
        "seed": dataset.meta["seed"],
        "normal_scope": normal_scope,
        "windows": {"normal": n_norm, **{k: int(is_pos[k].sum()) for k in kinds}},
        "nll_per_step": nll,
        "coverage_3sigma": cov,
        "z_rms": z_rms,
        "sigma_p50_n": sigma,
        "auc": auc,
        "score_normal": _quantiles(combined[is_normal]),
        "score_disturbance": {k: _quantiles(combined[is_pos[k]]) for k in kinds},
        "worst": {
            ref: worst_samples(
                dataset.column("t_s")[ends][is_normal],
                dataset.column("phase")[ends][is_normal],
                mu[is_normal, j],
                sd[is_normal, j],
                f_new[j][is_normal],
                worst,
            )
            for j, ref in enumerate(refs)
        }
        if worst > 0
        else {},
    }


def _quantiles(x: np.ndarray) -> dict[str, float | None]:
    if x.size == 0:
        return {"p1": None, "p50": None, "p99": None}
    p1, p50, p99 = np.percentile(x, [1, 50, 99])
    return {"p1": float(p1), "p50": float(p50), "p99": float(p99)}


def evaluate_models(
    refs: list[str],
    dataset_paths: list[str],
    *,
    models_dir: str | Path = "models",
    hop_ticks: int = 10,
    threads: int = 1,
    normal_scope: str = "all",
    worst: int = 0,
) -> dict:
    """Load ``refs`` (``name`` or ``name@version``) and score every dataset file."""

    torch.set_num_threads(threads)
    models = [load_model(resolve(Path(models_dir), r)) for r in refs]
    results = [
        score_dataset(
            models, read_dataset(p), hop_ticks=hop_ticks, normal_scope=normal_scope, worst=worst
        )
        for p in dataset_paths
    ]
    return {
        "models": [m.info.ref for m in models],
        "hop_ticks": hop_ticks,
        "normal_scope": normal_scope,
        "datasets": results,
    }


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.2f} %"


def print_table(report: dict, out=None) -> None:
    """A markdown table: one row per dataset, the sum rule's (or the single model's) figures."""
    out = out or sys.stdout
    key = "combined" if len(report["models"]) > 1 else report["models"][0]
    print(
        f"models {', '.join(report['models'])}, hop {report['hop_ticks']} ticks, normal windows: "
        f"{report['normal_scope']}\n",
        file=out,
    )
    print(
        "| dataset | normal windows | NLL/step | 3σ fx | 3σ fy | 3σ fz | 3σ all "
        "| z RMS fx / fy / fz | AUC |",
        file=out,
    )
    print("|---|---|---|---|---|---|---|---|---|", file=out)
    for r in report["datasets"]:
        c = r["coverage_3sigma"][key]
        n = r["nll_per_step"].get(key)
        zs = r["z_rms"].get(key, {})
        z = " / ".join("—" if zs.get(a) is None else f"{zs[a]:.2f}" for a in AXES) if zs else "—"
        auc = ", ".join(f"{k} {v:.3f}" for k, v in r["auc"].items() if v is not None) or "—"
        print(
            f"| {r['dataset']} | {r['windows']['normal']} | "
            f"{'—' if n is None else f'{n:.3f}'} | {_pct(c['fx'])} | {_pct(c['fy'])} | "
            f"{_pct(c['fz'])} | {_pct(c['all'])} | {z} | {auc} |",
            file=out,
        )
    for r in report["datasets"]:
        for ref, rows in r.get("worst", {}).items():
            print(f"\n{r['dataset']}, {ref}: normal samples farthest from the prediction", file=out)
            for w in rows:
                err = " ".join(f"{x:+.2f}" for x in w["error_n"])
                z = " ".join(f"{x:+.2f}" for x in w["z"])
                print(
                    f"  t {w['t_s']:7.3f} s  phase {w['phase']:6.3f}  f − mean [{err}] N  z [{z}]",
                    file=out,
                )


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``comply model-eval``."""
    p.add_argument("models", help="comma-separated models: name (newest) or name@version")
    p.add_argument("datasets", nargs="+", help="dataset Parquet files (comply collect)")
    p.add_argument("--models-dir", default="models", help="model repository (default models)")
    p.add_argument("--hop-ticks", type=int, default=10, help="ticks between window ends")
    p.add_argument(
        "--normal-scope",
        choices=NORMAL_SCOPES,
        default="all",
        help="normal windows to use: all (default) or only those before the first disturbance",
    )
    p.add_argument(
        "--worst",
        type=int,
        default=0,
        help="also list this many normal samples farthest from each model's prediction",
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--json", default=None, help="also write the full report to this file")


def main(args: argparse.Namespace) -> int:
    """``comply model-eval``."""
    refs = [r.strip() for r in args.models.split(",") if r.strip()]
    try:
        if not refs:
            raise ComplyError("no model given")
        if args.hop_ticks < 1:
            raise ComplyError(f"--hop-ticks {args.hop_ticks}: expected an int ≥ 1")
        if args.worst < 0:
            raise ComplyError(f"--worst {args.worst}: expected an int ≥ 0")
        report = evaluate_models(
            refs,
            args.datasets,
            models_dir=args.models_dir,
            hop_ticks=args.hop_ticks,
            threads=args.threads,
            normal_scope=args.normal_scope,
            worst=args.worst,
        )
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    print_table(report)
    return 0
