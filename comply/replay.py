"""The detector replayed on recorded episodes: calibrate the threshold, measure latency offline.

A dataset collected without detection (``comply collect ... --detector none``) is what the stiff
robot did; until the detector's first alarm the closed loop would have done exactly the same, so
replaying the predictor's scoring and the supervisor's abnormal score on it gives, without
running the robot again:

- on normal episodes, the lowest abnormal score A reached — the calibration of the threshold θ
  (our scale is not the paper's −1000) — and the false alarms a given θ would raise;
- on episodes with disturbances, when each disturbance would have been detected, measured from
  its onset (``onsets_s`` in the dataset's metadata) as ``comply eval`` measures it.

Scoring follows the predictor exactly on a dataset with every tick (lockstep): a window at every
tick with ``tick % every_ticks == 0`` whose history is complete
(:func:`common.forcemodel.windows.windows_at`, the one window definition; a live predictor
missing a multiple's telemetry scores the next tick instead, ``services.predictor.stream``),
each model's window log-likelihood, and the supervisor's relative score
(:func:`common.forcemodel.sumrule.relative_score`). The abnormal score is the supervisor's
(:class:`services.supervisor.abnormal.AbnormalScore`). Only normal mode is replayed: an alarm is
counted and A starts again from 0, as the mode machine does at a transition, but the data after
an alarm is what the *stiff* robot did, not what the compliant one would have done.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from common.errors import ComplyError
from common.forcemodel.repository import load_model, resolve
from common.forcemodel.sumrule import relative_score
from comply.evaluation import EvalConfig
from comply.training.dataset import read_dataset, window_ends
from comply.training.evaluate import judging_weights, models_on_windows, window_span
from services.predictor.config import SHIPPED_MODELS, PredictorConfig
from services.supervisor.abnormal import (
    AbnormalConfig,
    AbnormalScore,
    period_warning,
)
from services.supervisor.config import SupervisorConfig


@dataclass(frozen=True)
class ScoreTrace:
    """The predictor's scores of one dataset, as the supervisor judges them.

    t_s: sim time of each scored tick (B,); relative: the relative score
    (``sumrule.relative_score``) of the models' window log-likelihoods there (B,).
    """

    t_s: np.ndarray
    relative: np.ndarray


def score_trace(
    models, dataset, *, every_ticks: int, weights=None, reference=None, samples: int = 0
) -> ScoreTrace:
    """Scores of ``models`` (``LoadedModel`` list) at every scoring tick of ``dataset``.

    samples: the newest samples of each window that are judged (the predictor's
        ``score_samples``; 0: the whole window).
    reference: one reference for every model instead of their calibrated ones
        (``ModelInfo.score_reference``; needed if one has none).
    """
    if every_ticks < 1:
        raise ComplyError(f"every_ticks = {every_ticks}: expected an int ≥ 1")
    _, span = window_span(models, dataset.dt_s)
    ends = window_ends(dataset, span=span, hop_ticks=every_ticks)  # the predictor's due ticks
    ll = models_on_windows(models, dataset, ends, samples)[0]  # (B, M)
    w = judging_weights(models, dataset, ends, weights)  # the predictor's weights, (B, M)
    if reference is None:
        refs = [m.info.score_reference(samples) for m in models]
        if any(r is None for r in refs):
            missing = [m.info.ref for m, r in zip(models, refs, strict=True) if r is None]
            raise ComplyError(
                f"{', '.join(missing)}: no normal-score reference for score_samples = "
                f"{samples} in the manifest; give --reference"
            )
    else:
        refs = [reference] * len(models)
    rel = np.array([relative_score(r, refs, list(wk)) for r, wk in zip(ll, w, strict=True)])
    return ScoreTrace(dataset.column("t_s")[ends], rel)


@dataclass(frozen=True)
class Replay:
    """The abnormal score over one trace: the alarms [s] and the lowest A reached outside every
    disturbance window (the normal part; A restarts from 0 after each alarm)."""

    alarms_s: list[float]
    min_normal: float


def replay_trace(
    trace: ScoreTrace,
    detector: AbnormalConfig,
    *,
    ignore_before_s: float = 3.0,
    windows_s: list[tuple[float, float]] = (),
) -> Replay:
    """Run the abnormal score over ``trace``; an alarm resets it. ``windows_s``: (start, end)
    of every disturbance window, excluded from ``min_normal``."""
    a = AbnormalScore(detector)
    alarms: list[float] = []
    lowest = 0.0
    for t, s in zip(trace.t_s, trace.relative, strict=True):
        if t < ignore_before_s:
            a.reset(float(t))
            continue
        value = a.update(float(s), detector.reference_offset, float(t))
        if not any(lo <= t < hi for lo, hi in windows_s):
            lowest = min(lowest, value)
        if a.abnormal:
            alarms.append(float(t))
            a.reset(float(t))
    return Replay(alarms, lowest)


def replay_dataset(
    models,
    dataset,
    detector: AbnormalConfig,
    *,
    every_ticks: int,
    weights=None,
    samples: int = 0,
    ignore_before_s: float = 3.0,
    eval_config: EvalConfig = EvalConfig(),
) -> dict:
    """Detections, latencies and false alarms the detector would have had on ``dataset``."""
    trace = score_trace(
        models,
        dataset,
        every_ticks=every_ticks,
        weights=weights,
        reference=detector.reference,
        samples=samples,
    )
    dists = dataset.meta.get("scenario", {}).get("disturbances", [])
    onsets = {int(k): float(v) for k, v in (dataset.meta.get("onsets_s") or {}).items()}
    windows = [
        (d["at_s"], d["at_s"] + d["duration_s"] + eval_config.after_disturbance_s) for d in dists
    ]
    rep = replay_trace(trace, detector, ignore_before_s=ignore_before_s, windows_s=windows)
    events = []
    for i, d in enumerate(dists):
        end = d["at_s"] + d["duration_s"]
        hits = [t for t in rep.alarms_s if d["at_s"] <= t < end + eval_config.detect_after_s]
        ref = onsets.get(i, d["at_s"])
        events.append(
            {
                "kind": d["kind"],
                "at_s": d["at_s"],
                "onset_s": onsets.get(i),
                "detected_s": hits[0] if hits else None,
                "latency_ms": round((hits[0] - ref) * 1e3, 1) if hits else None,
            }
        )
    false_alarms = [t for t in rep.alarms_s if not any(lo <= t < hi for lo, hi in windows)]
    return {
        "dataset": Path(dataset.name).name,
        "scenario": dataset.meta.get("scenario_name"),
        "seed": dataset.meta.get("seed"),
        "scores": int(trace.t_s.size),
        "events": events,
        "false_alarms": len(false_alarms),
        "false_alarm_s": false_alarms,
        "min_normal_abnormal_score": rep.min_normal,
        "normal_s": float(_normal_seconds(trace.t_s, windows, ignore_before_s)),
    }


def _normal_seconds(t_s: np.ndarray, windows, ignore_before_s: float) -> float:
    if t_s.size < 2:
        return 0.0
    dt = float(np.median(np.diff(t_s)))
    keep = t_s >= ignore_before_s
    for lo, hi in windows:
        keep &= ~((t_s >= lo) & (t_s < hi))
    return float(keep.sum()) * dt


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("datasets", nargs="+", help="episode dataset files (.parquet)")
    p.add_argument("--models", default=SHIPPED_MODELS, help="name or name@version, comma-separated")
    p.add_argument("--models-dir", default="models", help="the model repository")
    p.add_argument(
        "--score-every-ticks",
        type=int,
        default=None,
        help="score every Nth control tick (default: the predictor's)",
    )
    p.add_argument(
        "--score-samples",
        type=int,
        default=None,
        help="newest samples of each window judged, 0 = whole window (default: predictor's)",
    )
    p.add_argument("--threshold", type=float, default=None, help="θ (default: supervisor's)")
    p.add_argument("--horizon-s", type=float, default=None, help="τ (default: supervisor's)")
    p.add_argument(
        "--reference-offset", type=float, default=None, help="deficit measured from this"
    )
    p.add_argument(
        "--reference",
        type=float,
        default=None,
        help="one normal-score reference for every model instead of their calibrated ones",
    )
    p.add_argument("--json", default=None, help="write the report here")


def main(args: argparse.Namespace) -> int:
    """``comply replay``: a bad model, dataset or option is an error message and exit 2."""
    try:
        return _main(args)
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _main(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    sup = SupervisorConfig()
    overrides = {
        k: v
        for k, v in (
            ("threshold", args.threshold),
            ("horizon_s", args.horizon_s),
            ("reference_offset", args.reference_offset),
            ("reference", args.reference),
        )
        if v is not None
    }
    detector = dataclasses.replace(sup.detector, **overrides)
    pred = PredictorConfig(
        **{
            k: v
            for k, v in (
                ("score_every_ticks", args.score_every_ticks),
                ("score_samples", args.score_samples),
            )
            if v is not None
        }
    )
    if args.threshold is None:  # a threshold given is taken as calibrated for this rate
        warning = period_warning(pred.score_every_ticks, detector)
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
    refs = [r.strip() for r in args.models.split(",") if r.strip()]
    models = [load_model(resolve(Path(args.models_dir), r)) for r in refs]
    reports = []
    for path in args.datasets:
        rep = replay_dataset(
            models,
            read_dataset(path),
            detector,
            every_ticks=pred.score_every_ticks,
            samples=pred.score_samples,
            ignore_before_s=sup.modes.ignore_before_s,
        )
        reports.append(rep)
        lat = ", ".join(
            f"{e['kind']} " + ("missed" if e["latency_ms"] is None else f"{e['latency_ms']:.0f} ms")
            for e in rep["events"]
        )
        print(
            f"{rep['dataset']}: {rep['false_alarms']} false alarms in {rep['normal_s']:.0f} s "
            f"normal, min A {rep['min_normal_abnormal_score']:.3g}" + (f"; {lat}" if lat else "")
        )
    result = {
        "models": [m.info.ref for m in models],
        "rate_hz": pred.rate_hz,
        "score_samples": pred.score_samples,
        "detector": detector.__dict__,
        "datasets": reports,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    worst = min((r["min_normal_abnormal_score"] for r in reports), default=0.0)
    print(f"lowest normal A over all files: {worst:.3g} (threshold {detector.threshold:g})")
    return 0 if math.isfinite(worst) else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
