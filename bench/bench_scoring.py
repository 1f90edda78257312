"""Scoring bench: what one predictor score costs, and how fast it can score beside a 1 kHz loop.

Run: ``.venv/bin/python -m bench.bench_scoring [--quick] [--iterations N] [--duration S]
[--part 1|2] [--path onnx|torch]``.

Models: untrained default-size nets (Bi-GRU hidden 64, 2 layers, K = 5 components, L = 20,
sample period 33 ms → 660 ticks of history), saved with ``repository.save_model`` (weights and
ONNX graph) and loaded with ``load_model`` as the predictor does, judged on the predictor's
default ``score_samples`` (1). Two scoring paths of the same saved models:
  onnx      what the predictor serves: the ONNX graph in ONNX Runtime (one intra-op and one
            inter-op thread; the MDN head on the judged sample only) and the mixture's
            log-likelihood in closed form in numpy (``load_model(..., runtime=True)``);
  torch     the torch network on one thread (``torch.set_num_threads(1)``), the head on every
            step, the log-likelihood by ``torch.distributions`` (the predictor's path before).
Weights do not change the cost of a forward pass.

Part 1, latency per scoring step, for sets of 1, 2, 4 and 8 models on both paths, interleaved
in blocks:
  score     ``ModelSet.score`` on the newest 660 ticks: every model's window
            (``window_of_recent``), one network pass per model (log-likelihood, mean, σ), the
            sum rule and the mixed prediction; what the ``Score.compute_us`` field reports.
            Wall time, and the thread's CPU time (``time.thread_time_ns``), which time spent
            preempted by other processes does not inflate.
  due tick  ``ScoringStream.feed`` of one due telemetry tick: buffer push, the copy of the
            recent ticks, ``score``, building the ``Score`` message, plus ``Score.encode``.

Part 2, the highest sustainable scoring rate beside a running 1 kHz loop. This process runs
the bare 1 kHz pacing loop of the sim (``bench_loop_jitter.floor_periods``, 1 ns timer slack
as the services) and measures its period, first alone and then while a second process runs
the predictor's scoring loop (``--path``, default onnx): telemetry payloads of consecutive
ticks, pre-encoded, become due
at 1 kHz of wall time; the loop takes every payload that is due, decodes it
(``DecodeStats.decode(Telemetry, ...)``) and feeds it to a ``ScoringStream`` at the rate under
test, as the service's loop does minus Zenoh. A rate is *sustained* when at most 1 % of its
due ticks were skipped (``skipped_behind``, ``max_lag_ticks`` 100) over the run. Floor runs
alternate with the predictor runs so load changes hit both. The scoring loop sleeps
:data:`POLL_S` (200 µs) between looks at the payloads due (the service blocks in ``Inbox.recv``
until telemetry comes; without Zenoh there is nothing to wake it); one more run at 30 Hz polls
every 20 µs to show what a tighter poll costs the loop beside it.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from bench.bench_loop_jitter import floor_periods
from bench.osutil import spawn
from bench.stats import OtherLoad, load_average, percentiles_us
from common.forcemodel.net import ForceNet, NetConfig
from common.forcemodel.repository import load_model, save_model
from common.messages import DecodeStats, Telemetry
from services.predictor.config import PredictorConfig
from services.predictor.scorer import ModelSet, served_model
from services.predictor.stream import ScoringStream
from tests.support.synthetic import synthetic_telemetry

DT_S = 0.001
SAMPLE_PERIOD_S = 0.033
SET_SIZES = (1, 2, 4, 8)
PATHS = ("torch", "onnx")
RATES_HZ = (30, 100, 200, 300, 500)
POLL_S = 0.0002
"""The scoring loop's sleep between two looks at the payloads due [s]."""
FAST_POLL_S = 20e-6  # the tighter poll of the one comparison run
# A rate is sustained if at most this share of its due ticks was skipped. Not 0: one stall of
# the VM longer than max_lag_ticks (100 ms) skips due ticks at any rate.
SUSTAINED_SKIP_SHARE = 0.01


def default_models(root: Path, n: int, path: str = "onnx") -> ModelSet:
    """``n`` untrained default-size models, saved and loaded through the repository, served
    by ``path`` ("onnx": ONNX Runtime, as the predictor; "torch": the torch network), judged
    on the predictor's default ``score_samples``."""
    samples = PredictorConfig().score_samples
    models = []
    for i in range(n):
        d = root / f"m{i}" / "v1"
        if not d.exists():
            torch.manual_seed(i)
            net = ForceNet(NetConfig())
            save_model(root, f"m{i}", net, sample_period_s=SAMPLE_PERIOD_S, training={}, metrics={})
        loaded = load_model(d, runtime=path == "onnx")
        models.append(served_model(loaded, DT_S, samples))
    return ModelSet(tuple(models))


def telemetry(tick: int) -> Telemetry:
    """A synthetic telemetry message of one tick (a circle at 10 N)."""
    t = tick * DT_S
    v = np.array([0.08 * np.cos(t), 0.08 * np.sin(t), 0.0, 0.0, 0.0, 0.1])
    f = np.array([0.5 * np.sin(t), 0.5 * np.cos(t), -10.0 + 0.3 * np.sin(7 * t), 0, 0, 0])
    return synthetic_telemetry(tick, v, f, dt_s=DT_S)


# --------------------------------------------------------------------------- part 1


def latency(iterations: int, blocks: int) -> dict[tuple[str, int], dict[str, dict]]:
    """Part 1: per path and set size, ``score`` and ``due tick`` samples [ns] → percentiles,
    and the largest difference of the two paths' scores [relative]."""
    torch.set_num_threads(1)
    keys = [(p, n) for n in SET_SIZES for p in PATHS]
    samples: dict[tuple[str, int], dict[str, list[int]]] = {
        key: {"score": [], "score_cpu": [], "due": []} for key in keys
    }
    with tempfile.TemporaryDirectory(prefix="bench-scoring-") as tmp:
        sets = {(p, n): default_models(Path(tmp), n, p) for p, n in keys}
    every = 11
    streams = {}
    for key, s in sets.items():
        stream = ScoringStream(PredictorConfig(score_every_ticks=every), s)
        stream.feed([telemetry(k) for k in range(s.need_ticks)])  # a full window
        streams[key] = stream
    rows = streams[keys[-1]].buffer.recent(sets[keys[-1]].need_ticks)
    rel = {}
    for n in SET_SIZES:
        a, b = sets["torch", n].score(rows), sets["onnx", n].score(rows)
        diff = np.abs(a.per_model - b.per_model)
        rel[n] = float(np.max(diff / np.abs(a.per_model)))
    per_block = max(1, iterations // blocks)
    gc.disable()
    try:
        for _ in range(blocks):
            for key in keys:
                stream, model_set = streams[key], sets[key]
                rows = stream.buffer.recent(model_set.need_ticks)
                for _ in range(3):  # warm up after the other sets ran
                    model_set.score(rows)
                for _ in range(per_block):
                    c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
                    model_set.score(rows)
                    samples[key]["score"].append(time.perf_counter_ns() - t0)
                    samples[key]["score_cpu"].append(time.thread_time_ns() - c0)
                for _ in range(per_block):
                    tick = stream.buffer.last_tick + 1
                    due = tick + (-tick) % every
                    stream.feed([telemetry(k) for k in range(tick, due)])  # not due: untimed
                    msg = telemetry(due)
                    t0 = time.perf_counter_ns()
                    for score in stream.feed([msg]):
                        score.encode()
                    samples[key]["due"].append(time.perf_counter_ns() - t0)
    finally:
        gc.enable()
    out = {key: {k: percentiles_us(v) for k, v in d.items()} for key, d in samples.items()}
    for (p, n), r in out.items():
        r["rel_diff"] = rel[n] if p == "onnx" else 0.0
    return out


# --------------------------------------------------------------------------- part 2


def scorer_child(
    rate_hz: float, n_models: int, duration_s: float, poll_s: float, path: str = "onnx"
) -> dict:
    """The predictor's loop on wall-clock-paced telemetry for ``duration_s`` [s] (a child)."""
    from common.process import LOOP_TIMER_SLACK_NS, set_timer_slack_ns

    set_timer_slack_ns(LOOP_TIMER_SLACK_NS)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="bench-scoring-") as tmp:
        model_set = default_models(Path(tmp), n_models, path)
    every = max(1, round(1.0 / (rate_hz * DT_S)))  # RATES_HZ as whole ticks
    stream = ScoringStream(PredictorConfig(score_every_ticks=every), model_set)
    n_ticks = round(duration_s / DT_S)
    warm = model_set.need_ticks
    payloads = [telemetry(k).encode() for k in range(warm + n_ticks)]
    stats = DecodeStats()
    stream.feed([stats.decode(Telemetry, p) for p in payloads[:warm]])
    rows = stream.buffer.recent(model_set.need_ticks)
    for _ in range(5):  # first passes allocate
        model_set.score(rows)
    gc.collect()
    gc.freeze()  # the pre-encoded payloads are the bench's, not the service's: never scan them
    start, skipped0 = stream.counters.published, stream.counters.skipped_behind
    timed0 = len(stream.compute_s)  # one per window scored, published or not
    print("ready", flush=True)
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    next_tick = warm
    max_lag = 0
    while next_tick < len(payloads):
        due = min(len(payloads), warm + int((time.perf_counter() - t0) / DT_S) + 1)
        if due <= next_tick:
            time.sleep(poll_s)  # between looks at the payloads due
            continue
        max_lag = max(max_lag, due - next_tick)
        batch = [stats.decode(Telemetry, p) for p in payloads[next_tick:due]]
        next_tick = due
        for score in stream.feed(batch):
            score.encode()
    wall = time.perf_counter() - t0
    c = stream.counters
    return {
        "rate_hz": rate_hz,
        "poll_us": poll_s * 1e6,
        "models": n_models,
        "published": c.published - start,
        "due": sum(1 for k in range(warm, warm + n_ticks) if k % stream.every == 0),
        "skipped_behind": c.skipped_behind - skipped0,
        "max_batch": max_lag,
        "cpu_share": (time.process_time() - cpu0) / wall,
        "score": percentiles_us(np.asarray(stream.compute_s)[timed0:] * 1e9),
    }


def _beside(rate: float, n: int, poll_s: float, duration_s: float, path: str) -> dict:
    """One scoring child at ``rate`` [Hz] with ``n`` models, and the 1 kHz loop beside it."""
    child = spawn(
        [
            *("-m", "bench.bench_scoring", "--child"),
            f"{rate},{n},{duration_s + 1.0},{poll_s},{path}",
        ]
    )
    line = child.stdout.readline()  # "ready" once its models are loaded
    if line.strip() != "ready":
        child.kill()
        raise RuntimeError(f"scoring child failed: {line!r}")
    time.sleep(0.5)  # inside the child's run, past its start
    periods = floor_periods(round(duration_s / DT_S), slack_ns=1)
    out, _ = child.communicate(timeout=120)
    result = json.loads(out.strip().splitlines()[-1])
    result["loop"] = {**percentiles_us(periods * 1e9), "over_2ms": int(np.sum(periods > 0.002))}
    return result


def beside_loop(duration_s: float, model_counts: tuple[int, ...], path: str = "onnx") -> dict:
    """Part 2: the 1 kHz floor alone and beside the scoring loop at every rate.

    Also one run at 30 Hz with one model polling every 20 µs (the 1 kHz services' poll)
    instead of :data:`POLL_S`, for what the poll costs the loop beside it.
    """
    n_ticks = round(duration_s / DT_S)
    poll_s = POLL_S
    floors = [floor_periods(n_ticks, slack_ns=1)]
    runs = []
    for n in model_counts:
        for rate in RATES_HZ:
            runs.append(_beside(rate, n, poll_s, duration_s, path))
        floors.append(floor_periods(n_ticks, slack_ns=1))
    runs.append(_beside(30.0, 1, FAST_POLL_S, duration_s, path))
    floors.append(floor_periods(n_ticks, slack_ns=1))
    alone = np.concatenate(floors)
    return {
        "floor": {**percentiles_us(alone * 1e9), "over_2ms": int(np.sum(alone > 0.002))},
        "runs": runs,
    }


# --------------------------------------------------------------------------- output


def format_latency(rows: dict[tuple[str, int], dict[str, dict]]) -> str:
    """Part 1 as a table: per set size, the torch path's row and then ONNX Runtime's, its
    speed-up on the score p50 and the largest relative difference of its scores."""
    lines = [
        f"{'models':>6} {'path':>5} {'score p50':>10} {'p99':>9} {'CPU p50':>8} {'p99':>7} "
        f"{'due tick p50':>13} {'p99':>9} {'n':>6} {'speed-up':>8} {'max rel diff':>12}"
    ]
    for (p, n), r in rows.items():
        s, c, d = r["score"], r["score_cpu"], r["due"]
        speed = rows["torch", n]["score"]["p50_us"] / s["p50_us"]
        lines.append(
            f"{n:>6} {p:>5} {s['p50_us']:>10.0f} {s['p99_us']:>9.0f} {c['p50_us']:>8.0f} "
            f"{c['p99_us']:>7.0f} {d['p50_us']:>13.0f} {d['p99_us']:>9.0f} {s['n']:>6} "
            f"{speed:>7.2f}× {r['rel_diff']:>12.1e}"
        )
    return "\n".join(lines)


def format_beside(result: dict) -> str:
    """Part 2 as a table."""
    f = result["floor"]
    lines = [
        f"1 kHz loop alone: period p50 {f['p50_us']:.1f} µs, p99 {f['p99_us']:.1f} µs, "
        f"max {f['max_us']:.0f} µs, {f['over_2ms']} of {f['n']} over 2 ms",
        f"{'models':>6} {'rate':>5} {'poll':>5} {'scores':>11} {'skipped':>7} {'max batch':>9} "
        f"{'CPU':>5} {'score p50':>9} {'p99':>7} | {'loop p50':>8} {'p99':>7} {'>2 ms':>6}",
    ]
    for r in result["runs"]:
        loop, s = r["loop"], r["score"]
        lines.append(
            f"{r['models']:>6} {r['rate_hz']:>5.0f} {r['poll_us']:>5.0f} "
            f"{r['published']:>5}/{r['due']:<5} "
            f"{r['skipped_behind']:>7} {r['max_batch']:>9} {r['cpu_share']:>5.0%} "
            f"{s['p50_us']:>9.0f} {s['p99_us']:>7.0f} | {loop['p50_us']:>8.1f} "
            f"{loop['p99_us']:>7.1f} {loop['over_2ms']:>6}"
        )
    sustained: dict[int, float] = {}
    for r in result["runs"]:
        if r["skipped_behind"] <= SUSTAINED_SKIP_SHARE * r["due"]:
            sustained[r["models"]] = max(sustained.get(r["models"], 0), r["rate_hz"])
    lines.append(
        f"highest sustained rate (at most {SUSTAINED_SKIP_SHARE:.0%} of due ticks skipped): "
        + (", ".join(f"{n} model(s) {v:.0f} Hz" for n, v in sorted(sustained.items())) or "none")
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run")
    parser.add_argument("--iterations", type=int, default=None, help="scores per set (part 1)")
    parser.add_argument("--duration", type=float, default=None, help="seconds per run (part 2)")
    parser.add_argument(
        "--part", choices=("1", "2", "both"), default="both", help="run part 1, part 2 or both"
    )
    parser.add_argument(
        "--path",
        choices=PATHS,
        default="onnx",
        help="scoring path of part 2 (default onnx, the predictor's)",
    )
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)  # rate,models,s,poll,p
    args = parser.parse_args(argv)
    if args.child:
        rate, n, duration, poll, path = args.child.split(",")
        result = scorer_child(float(rate), int(n), float(duration), float(poll), path)
        print(json.dumps(result), flush=True)
        return
    iterations = args.iterations or (300 if args.quick else 2000)
    duration_s = args.duration or (3.0 if args.quick else 10.0)
    print(
        f"bench_scoring: {iterations} scores per set, {duration_s:g} s per rate beside the "
        f"1 kHz loop, torch {torch.__version__} on 1 thread, onnxruntime {ort.__version__} on "
        f"1 intra-op thread, pid {os.getpid()}, "
        f"load average {load_average()}",
        flush=True,
    )
    load = OtherLoad().start()
    if args.part in ("1", "both"):
        print("\npart 1: one scoring step [µs]", flush=True)
        print(format_latency(latency(iterations, blocks=5)), flush=True)
    if args.part in ("2", "both"):
        print(f"\npart 2: scoring beside a 1 kHz loop ({args.path})", flush=True)
        print(format_beside(beside_loop(duration_s, (1, 2), args.path)), flush=True)
    print(load.text())


if __name__ == "__main__":
    sys.exit(main())
