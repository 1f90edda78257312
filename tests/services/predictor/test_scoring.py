"""The predictor's math without Zenoh: tick buffer, scoring schedule, model sets, hot-swap."""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch

from common.config import from_dict
from common.errors import ConfigError, MessageError, ModelError
from common.forcemodel.net import ForceNet, NetConfig
from common.forcemodel.repository import load_model, save_model
from common.forcemodel.sumrule import mixture_weights, mode_span
from common.forcemodel.windows import window_of_recent, windows_at
from common.messages import MODES, Telemetry
from services.predictor import hotswap
from services.predictor.buffer import MODE_COL, MOMENTUM_COLS, Push, TickBuffer
from services.predictor.config import PredictorConfig
from services.predictor.hotswap import ModelAdmin, load_served
from services.predictor.requests import ModelsRequest, parse_reply, parse_request
from services.predictor.scorer import (
    ModelSet,
    model_window,
    schedule_warning,
    served_model,
    warm_up,
)
from services.predictor.stream import ScoringStream
from tests.support.synthetic import synthetic_telemetry

DT_S = 0.001


# --------------------------------------------------------------------------- helpers

REFS = {"score_reference": -9.0, "score_reference_by_samples": [-2.0, -4.0, -6.5, -9.0]}


def make_net(window: int = 4, seed: int = 0, hidden: int = 8) -> ForceNet:
    """An untrained small net with a non-trivial normalisation (a valid model)."""
    torch.manual_seed(seed)
    net = ForceNet(NetConfig(hidden=hidden, layers=1, components=3, window=window))
    g = torch.Generator().manual_seed(seed)
    net.set_normalisation(
        torch.randn(200, 6, generator=g) * 0.05, torch.randn(200, 3, generator=g) * 3
    )
    return net.eval().requires_grad_(False)


def save(
    root: Path,
    name: str,
    window: int = 4,
    period_s: float = 0.002,
    seed: int = 0,
    metrics: dict | None = None,
) -> Path:
    return save_model(
        root,
        name,
        make_net(window, seed),
        sample_period_s=period_s,
        training={"what": "untrained, for tests"},
        metrics=metrics or {},
    )


def served(root: Path, name: str, **kw):
    return served_model(load_model(save(root, name, **kw)), DT_S)


def rows_of(ticks: np.ndarray) -> np.ndarray:
    """Deterministic per-tick rows (n, ROW_WIDTH) of a smooth motion and its force: v_tool,
    f_tool, then the force along the target (−f_z, as ``synthetic_telemetry``), 10 N, the
    mode normal, the friction estimate 0.5 (as ``synthetic_telemetry``) and a momentum residual
    of 0 (no observer runs)."""
    t = ticks[:, None] * DT_S
    v = 0.05 * np.sin(2 * np.pi * t * np.arange(1, 7) / 3.0)  # (n, 6)
    f = np.concatenate([np.sin(t), np.cos(t), -10 + np.sin(5 * t)], axis=1)  # (n, 3)
    ten, mode, mu = np.full_like(t, 10.0), np.zeros_like(t), np.full_like(t, 0.5)
    momentum = np.zeros((t.shape[0], MOMENTUM_COLS.stop - MOMENTUM_COLS.start))
    return np.concatenate([v, f, -f[:, 2:], ten, mode, mu, momentum], axis=1)


def telemetry(tick: int) -> Telemetry:
    """The telemetry of ``tick`` carrying its row of :func:`rows_of`."""
    row = rows_of(np.array([tick]))[0]
    return synthetic_telemetry(tick, row[:6], np.concatenate([row[6:9], np.zeros(3)]), dt_s=DT_S)


def feed_each(stream: ScoringStream, ticks) -> list:
    scores = []
    for k in ticks:
        scores += stream.feed([telemetry(int(k))])
    return scores


# --------------------------------------------------------------------------- buffer


def test_buffer_keeps_the_newest_consecutive_ticks():
    buf = TickBuffer(capacity=5, max_fill_ticks=3)
    rows = rows_of(np.arange(12))
    assert buf.push(0, rows[0]) is Push.RESET
    for k in range(1, 12):
        assert buf.push(k, rows[k]) is Push.APPENDED
    assert buf.count == 5 and buf.last_tick == 11
    np.testing.assert_array_equal(buf.recent(5), rows[7:12])
    np.testing.assert_array_equal(buf.recent(2), rows[10:12])
    with pytest.raises(ValueError):
        buf.recent(6)


def test_buffer_repeat_keeps_the_first_row():
    buf = TickBuffer(capacity=4, max_fill_ticks=3)
    rows = rows_of(np.arange(3))
    buf.push(0, rows[0])
    buf.push(1, rows[1])
    assert buf.push(1, rows[2]) is Push.DUPLICATE
    assert buf.duplicates == 1 and buf.count == 2
    np.testing.assert_array_equal(buf.recent(2), rows[:2])


def test_buffer_forward_fills_a_short_gap():
    buf = TickBuffer(capacity=8, max_fill_ticks=3)
    rows = rows_of(np.arange(10))
    buf.push(0, rows[0])
    buf.push(1, rows[1])
    assert buf.push(5, rows[5]) is Push.FILLED  # ticks 2, 3, 4 missing
    assert buf.filled == 3 and buf.count == 6 and buf.last_tick == 5
    np.testing.assert_array_equal(buf.recent(6), rows[[0, 1, 1, 1, 1, 5]])


def test_buffer_resets_on_a_long_gap_or_a_backwards_tick():
    buf = TickBuffer(capacity=8, max_fill_ticks=3)
    rows = rows_of(np.arange(30))
    for k in range(4):
        buf.push(k, rows[k])
    assert buf.push(8, rows[8]) is Push.RESET  # 4 missing > max_fill_ticks
    assert buf.count == 1 and buf.resets == 1
    buf.push(9, rows[9])
    assert buf.push(2, rows[2]) is Push.RESET  # a new episode
    assert buf.count == 1 and buf.resets == 2 and buf.last_tick == 2
    np.testing.assert_array_equal(buf.recent(1), rows[[2]])


def test_buffer_reserve_keeps_rows_across_the_wrap():
    buf = TickBuffer(capacity=4, max_fill_ticks=3)
    rows = rows_of(np.arange(20))
    for k in range(7):  # wrapped
        buf.push(k, rows[k])
    buf.reserve(10)
    assert buf.capacity == 10 and buf.count == 4
    for k in range(7, 13):
        buf.push(k, rows[k])
    np.testing.assert_array_equal(buf.recent(10), rows[3:13])


# --------------------------------------------------------------------------- model sets


def test_model_window_is_window_score_and_predict(tmp_path):
    m = served(tmp_path, "a", window=6)
    w = window_of_recent(rows_of(np.arange(12)), 6, 2)  # (6, 9)
    ll, mean, sigma = model_window(m.net, w[:, :6], w[:, 6:9])
    v = torch.tensor(w[None, :, :6], dtype=torch.float32)
    f = torch.tensor(w[None, :, 6:9], dtype=torch.float32)
    with torch.no_grad():
        want = float(m.net.window_score(v, f)[0])
        p_mean, p_std = m.net.predict(v)
    assert ll == pytest.approx(want, rel=1e-6, abs=1e-5)
    np.testing.assert_allclose(mean, p_mean[0, -1].numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(sigma, p_std[0, -1].numpy(), rtol=1e-6, atol=1e-6)


def test_judging_the_newest_samples_sums_their_log_likelihoods(tmp_path):
    m = served(tmp_path, "a", window=6)
    w = window_of_recent(rows_of(np.arange(12)), 6, 2)  # (6, 9)
    v = torch.tensor(w[None, :, :6], dtype=torch.float32)
    f = torch.tensor(w[None, :, 6:9], dtype=torch.float32)
    with torch.no_grad():
        steps = m.net.log_prob(v, f)[0].double().numpy()  # (6,)
    for k in (1, 2, 6):
        ll, _, _ = model_window(m.net, w[:, :6], w[:, 6:9], samples=k)
        assert ll == pytest.approx(steps[-k:].sum(), rel=1e-6, abs=1e-5)
    whole, _, _ = model_window(m.net, w[:, :6], w[:, 6:9], samples=0)
    assert whole == pytest.approx(steps.sum(), rel=1e-6, abs=1e-5)
    assert whole < model_window(m.net, w[:, :6], w[:, 6:9], samples=1)[0]  # fewer terms
    with pytest.raises(ModelError, match="samples = 7"):
        model_window(m.net, w[:, :6], w[:, 6:9], samples=7)


def test_a_served_model_takes_the_reference_of_its_judged_samples(tmp_path):
    table = [-2.0, -4.0, -6.5, -9.0]
    metrics = {"score_reference": -9.0, "score_reference_by_samples": table}
    path = save(tmp_path, "a", metrics=metrics)
    loaded = load_model(path)
    assert [served_model(loaded, DT_S, k).score_reference for k in (0, 1, 3, 4)] == [
        -9.0,
        -2.0,
        -6.5,
        -9.0,
    ]
    rows = rows_of(np.arange(100, 108))
    one = ModelSet((served_model(loaded, DT_S, 1),)).score(rows)
    all_ = ModelSet((served_model(loaded, DT_S, 0),)).score(rows)
    w = window_of_recent(rows, 4, 2)
    for scored, k in ((one, 1), (all_, 0)):  # the set scores with the model's judged samples
        assert scored.per_model[0] == model_window(loaded.net, w[:, :6], w[:, 6:9], samples=k)[0]
    assert one.per_model[0] != all_.per_model[0]
    with pytest.raises(ModelError, match="score_samples = 5"):
        served_model(loaded, DT_S, 5)
    # A model trained before the table: its whole-window reference only, so it cannot be
    # served judging fewer samples (a silent fallback would judge against the wrong scale).
    old = load_model(save(tmp_path, "b", metrics={"score_reference": -9.0}))
    assert served_model(old, DT_S, 0).score_reference == -9.0
    with pytest.raises(ModelError, match="none for score_samples = 1"):
        served_model(old, DT_S, 1)
    bad = load_model(save(tmp_path, "c", metrics={"score_reference_by_samples": [-1.0, -2.0]}))
    with pytest.raises(ModelError, match="list of 4 numbers"):
        served_model(bad, DT_S, 1)
    nan = load_model(
        save(tmp_path, "d", metrics={"score_reference_by_samples": [-1.0, float("nan"), 0, 0]})
    )
    with pytest.raises(ModelError, match=r"score_reference_by_samples\[1\]"):
        served_model(nan, DT_S, 2)
    assert served_model(load_model(save(tmp_path, "e")), DT_S, 1).score_reference is None


def test_a_scoring_period_longer_than_the_judged_samples_is_warned_about(tmp_path):
    # Samples of 10 ticks, the newest judged: scores every 10 ticks or closer judge every
    # tick of force; every 33 (30 Hz) leave 23 ticks of each period unjudged.
    loaded = load_model(save(tmp_path, "a", period_s=0.010, metrics=REFS))
    one = served_model(loaded, DT_S, 1)
    assert schedule_warning(one, 10) == "" and schedule_warning(one, 5) == ""
    warning = schedule_warning(one, 33)
    assert "23 of every 33 ticks of force are never judged" in warning and "a@v1" in warning
    assert schedule_warning(served_model(loaded, DT_S, 4), 33) == ""  # 40 ticks judged
    whole = served_model(loaded, DT_S, 0)  # the whole window: 4 samples, 40 ticks
    assert schedule_warning(whole, 40) == "" and "1 of every 41" in schedule_warning(whole, 41)


def test_one_model_set_scores_exactly_as_the_model(tmp_path):
    m = served(tmp_path, "a", window=5)
    rows = rows_of(np.arange(100, 110))  # L·S = 10
    s = ModelSet((m,)).score(rows)
    w = window_of_recent(rows, 5, 2)
    ll, mean, sigma = model_window(m.net, w[:, :6], w[:, 6:9])
    assert s.per_model[0] == ll
    np.testing.assert_array_equal(s.f_mean_tool, mean)
    np.testing.assert_allclose(s.f_sigma_tool, sigma, rtol=1e-12)
    np.testing.assert_array_equal(s.f_measured_tool, w[-1, 6:9])


def test_set_score_is_window_score_and_sum_rule(tmp_path):
    """Two models of different L and S: each sees its own window; the sum rule combines."""
    a = served(tmp_path, "a", window=4, period_s=0.003, seed=1)  # 12 ticks
    b = served(tmp_path, "b", window=6, period_s=0.002, seed=2)  # 12 ticks
    c = served(tmp_path, "c", window=3, period_s=0.005, seed=3)  # 15 ticks
    weights = (0.5, 0.3, 0.2)
    model_set = ModelSet((a, b, c), weights)
    x = rows_of(np.arange(500))
    end = 321
    s = model_set.score(x[end - 14 : end + 1])
    per = []
    preds = []
    for m in (a, b, c):
        w = windows_at(x, np.array([end]), m.window, m.stride_ticks)[0]  # (L, 9)
        v = torch.tensor(w[None, :, :6], dtype=torch.float32)
        f = torch.tensor(w[None, :, 6:9], dtype=torch.float32)
        with torch.no_grad():
            per.append(float(m.net.window_score(v, f)[0]))
            mean, std = m.net.predict(v)
        preds.append((mean[0, -1].double().numpy(), std[0, -1].double().numpy()))
    np.testing.assert_allclose(s.per_model, per, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(s.weights, weights)  # every model judges stiff wiping
    pi = mixture_weights(per, weights)
    mean = sum(p * mu for p, (mu, _) in zip(pi, preds, strict=True))
    var = sum(p * (sd**2 + mu**2) for p, (mu, sd) in zip(pi, preds, strict=True)) - mean**2
    np.testing.assert_allclose(s.f_mean_tool, mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(s.f_sigma_tool, np.sqrt(var), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(s.f_measured_tool, windows_at(x, np.array([end]), 4, 3)[0, -1, 6:9])


def test_a_recovery_model_does_not_judge_stiff_wiping(tmp_path):
    """A model of compliant / recovering data (modes adaptive, recovery) gets weight 0 in a
    window whose newest half is all normal; in a window whose newest half reaches into a
    recovery every model judges, the model of normal wiping (modes None) everywhere."""
    wipe = served(tmp_path, "a", seed=1)
    rec = dataclasses.replace(served(tmp_path, "b", seed=2), modes=("adaptive", "recovery"))
    model_set = ModelSet((wipe, rec))
    normal = rows_of(np.arange(100, 120))
    back = normal.copy()
    back[:-3, MODE_COL] = MODES.index("recovery")  # recovery → normal 3 ticks ago
    s_normal, s_back = model_set.score(normal), model_set.score(back)
    np.testing.assert_array_equal(s_normal.per_model, s_back.per_model)  # same v, f
    np.testing.assert_array_equal(s_normal.weights, [1.0, 0.0])
    np.testing.assert_array_equal(s_back.weights, [0.5, 0.5])
    assert model_set.need_ticks == 8 and mode_span(8) == 4
    older = normal.copy()
    older[:-4, MODE_COL] = MODES.index("recovery")  # only in the window's older half
    np.testing.assert_array_equal(model_set.score(older).weights, [1.0, 0.0])
    only_rec = ModelSet((rec,)).score(normal)  # nobody judges stiff wiping: rec does
    np.testing.assert_array_equal(only_rec.weights, [1.0])


def test_set_edits(tmp_path):
    a1 = served(tmp_path, "a")
    b = served(tmp_path, "b")
    a2 = served(tmp_path, "a", seed=5)  # a@v2
    s = ModelSet((a1, b), (3.0, 1.0))
    assert s.weights == (0.75, 0.25)
    r = s.with_model(a2)  # replaces a@v1 in place, keeps its weight
    assert r.refs == ("a@v2", "b@v1") and r.weights == (0.75, 0.25)
    c = served(tmp_path, "c")
    added = s.with_model(c)  # added with an average model's weight: ratios stay
    assert added.refs == ("a@v1", "b@v1", "c@v1")
    assert added.weights[0] / added.weights[1] == pytest.approx(3.0)
    assert sum(added.weights) == pytest.approx(1.0)
    assert s.without("a").refs == ("b@v1",) and s.without("a").weights == (1.0,)
    assert s.with_weights((1, 1)).weights == (0.5, 0.5)
    with pytest.raises(ModelError):
        ModelSet((a1, a2))  # one version per name
    with pytest.raises(ModelError):
        s.with_weights((1.0,))


def test_warm_up_rejects_a_non_finite_model(tmp_path):
    m = served(tmp_path, "a")
    warm_up(m, rows_of(np.arange(3)))  # fewer rows than L·S: padded, fine
    with torch.no_grad():
        m.net.head.bias[0] = float("nan")
    with pytest.raises(ModelError, match="non-finite"):
        warm_up(m)


# --------------------------------------------------------------------------- schedule


def stream_of(tmp_path, every=5, models=("a",), **kw) -> ScoringStream:
    config = PredictorConfig(score_every_ticks=every, models_dir=str(tmp_path), **kw)
    ms = ModelSet(tuple(served(tmp_path, n) for n in models))  # L·S = 8 ticks each
    return ScoringStream(config, ms)


def test_scores_every_due_tick_once_the_window_is_full(tmp_path):
    stream = stream_of(tmp_path)  # every 5 ticks, window 8 ticks
    scores = feed_each(stream, range(60))
    assert [s.tick for s in scores] == list(range(10, 60, 5))  # tick 5: only 6 ticks yet
    assert stream.counters.not_full == 2  # ticks 0 and 5
    assert [s.seq for s in scores] == list(range(len(scores)))
    s = scores[0]
    assert s.models == ("a@v1",) and s.t_sim == pytest.approx(0.010) and s.compute_us > 0
    # The same ticks again (a lockstep re-run) score bit-identically.
    again = feed_each(stream_of(tmp_path / "x"), range(60))
    assert [(s.tick, s.per_model.tolist()) for s in again] == [
        (s.tick, s.per_model.tolist()) for s in scores
    ]
    for s, a in zip(scores, again, strict=True):
        np.testing.assert_array_equal(a.f_mean_tool, s.f_mean_tool)
        np.testing.assert_array_equal(a.f_sigma_tool, s.f_sigma_tool)


def test_score_equals_the_set_on_the_buffered_window(tmp_path):
    stream = stream_of(tmp_path)
    scores = feed_each(stream, range(31))
    want = stream.model_set.score(rows_of(np.arange(23, 31)))
    assert scores[-1].tick == 30 and scores[-1].per_model.tolist() == want.per_model.tolist()


def test_score_carries_references_and_the_controller_state(tmp_path):
    config = PredictorConfig(score_every_ticks=5, models_dir=str(tmp_path))
    a = served(tmp_path, "a", metrics={"score_reference": -12.5})
    b = served(tmp_path, "b", metrics={"score_reference": -3})
    plain = served(tmp_path, "c")
    stream = ScoringStream(config, ModelSet((a, b)))
    msgs = [telemetry(k) for k in range(11)]
    msgs[10] = dataclasses.replace(msgs[10], mode="recovery", stiffness_scale=0.25)
    (score,) = stream.feed(msgs)
    assert score.references.tolist() == [-12.5, -3.0]
    assert score.controller_mode == "recovery" and score.stiffness_scale == 0.25
    stream = ScoringStream(config, ModelSet((a, plain)))
    (score,) = stream.feed([telemetry(k) for k in range(11)])
    assert score.references.size == 0  # not every model has one
    bad = save(tmp_path, "d", metrics={"score_reference": "high"})
    with pytest.raises(ModelError, match="score_reference"):
        served_model(load_model(bad), DT_S)


def test_repeats_do_not_score_twice(tmp_path):
    stream = stream_of(tmp_path)
    ticks = [k for k in range(40) for _ in (0, 1)]  # every tick twice
    scores = feed_each(stream, ticks)
    assert [s.tick for s in scores] == list(range(10, 40, 5))
    assert stream.buffer.duplicates == 40


def test_behind_scores_only_the_newest_due_tick(tmp_path):
    stream = stream_of(tmp_path, max_lag_ticks=12)
    feed_each(stream, range(20))
    scores = stream.feed([telemetry(k) for k in range(20, 47)])  # due 20, 25, ..., 45
    # 20, 25, 30 are more than 12 ticks older than 46: skipped; 35, 40, 45 are scored.
    assert [s.tick for s in scores] == [35, 40, 45]
    assert stream.counters.skipped_behind == 3
    assert [s.tick for s in feed_each(stream, range(47, 56))] == [50, 55]
    scores = stream.feed([telemetry(k) for k in range(56, 200)])
    assert [s.tick for s in scores] == [190, 195]
    assert stream.counters.skipped_behind == 3 + 26  # 60..185


def test_short_stall_costs_no_score(tmp_path):
    stream = stream_of(tmp_path)  # max_lag_ticks 100 (default)
    feed_each(stream, range(20))
    scores = stream.feed([telemetry(k) for k in range(20, 80)])
    assert [s.tick for s in scores] == list(range(20, 80, 5))
    assert stream.counters.skipped_behind == 0


def test_gaps_are_filled_and_counted_and_a_new_episode_restarts(tmp_path):
    stream = stream_of(tmp_path, max_fill_ticks=10)
    feed_each(stream, range(20))
    scores = feed_each(stream, [27, 28, 29, 30])  # 20..26 missing, due 20 and 25 in the gap
    # the gap's two due multiples score once, at the first tick received after them
    assert stream.buffer.filled == 7 and stream.counters.skipped_gap == 1
    assert [s.tick for s in scores] == [27, 30]
    # tick 27's window: 20..26 are copies of 19, then 27 itself
    want = stream.model_set.score(rows_of(np.array([19] * 7 + [27])))
    assert scores[0].per_model.tolist() == want.per_model.tolist()
    scores = feed_each(stream, range(0, 16))  # backwards: a new episode
    assert stream.buffer.resets == 1
    assert [s.tick for s in scores] == [10, 15]


def test_a_controller_answering_every_other_state_is_still_scored_every_period(tmp_path):
    # A realtime controller that falls behind sends telemetry for every second tick only: a due
    # multiple it skipped is scored at the next tick received, its window ending on real data.
    stream = stream_of(tmp_path)  # every 5 ticks, window 8 ticks
    odd = list(range(1, 80, 2))
    scores = feed_each(stream, odd)
    assert [s.tick for s in scores] == [11, 15, 21, 25, 31, 35, 41, 45, 51, 55, 61, 65, 71, 75]
    assert stream.counters.skipped_gap == 0 and stream.counters.not_full == 1  # tick 5
    # The window of tick 21 (ticks 14..21) ends with tick 21's row; each even tick is a copy
    # of the odd one before it.
    stream = stream_of(tmp_path / "x")
    got = feed_each(stream, [t for t in odd if t <= 21])[-1]
    want = stream.model_set.score(rows_of(np.array([13, 15, 15, 17, 17, 19, 19, 21])))
    assert got.tick == 21 and got.per_model.tolist() == want.per_model.tolist()


def test_empty_set_publishes_nothing(tmp_path):
    config = PredictorConfig(score_every_ticks=5, models_dir=str(tmp_path))
    stream = ScoringStream(config, ModelSet())
    assert feed_each(stream, range(30)) == []
    assert stream.counters.no_models == 6


def test_non_finite_score_is_not_published(tmp_path):
    stream = stream_of(tmp_path)
    feed_each(stream, range(12))
    with torch.no_grad():
        stream.model_set.models[0].net.head.bias[0] = float("inf")
    assert feed_each(stream, range(12, 30)) == []
    assert stream.counters.nonfinite == 3  # ticks 15, 20, 25


# --------------------------------------------------------------------------- swap


def test_swap_takes_effect_at_the_next_due_tick(tmp_path):
    stream = stream_of(tmp_path)
    before = feed_each(stream, range(23))
    b = served(tmp_path, "b")
    ticket = stream.offer(stream.model_set.with_model(b))
    assert not ticket.done.is_set()
    after = feed_each(stream, range(23, 40))
    assert ticket.applied and ticket.effective_tick == 25
    ticks = [s.tick for s in before + after]
    assert ticks == list(range(10, 40, 5))  # no due tick missing around the swap
    assert [s.models for s in after] == [("a@v1", "b@v1")] * 3
    assert stream.model_set.get("b").loaded_tick == 25
    assert stream.model_set.get("a").loaded_tick is None  # served from the start


def test_a_longer_window_swaps_when_it_is_full_and_nothing_is_missed(tmp_path):
    stream = stream_of(tmp_path)  # 8-tick windows
    feed_each(stream, range(12))
    long = served(tmp_path, "long", window=10, period_s=0.003)  # 30 ticks
    ticket = stream.offer(stream.model_set.with_model(long))
    scores = feed_each(stream, range(12, 60))
    assert [s.tick for s in scores] == list(range(15, 60, 5))
    swapped = [s.tick for s in scores if "long@v1" in s.models]
    # The buffer held ticks 4..11 when it grew; 30 consecutive ticks are there from tick 33.
    assert ticket.effective_tick == swapped[0] == 35


def test_idle_swap_has_no_tick(tmp_path):
    stream = stream_of(tmp_path)
    ticket = stream.offer(ModelSet())
    stream.on_idle()
    assert ticket.applied and ticket.effective_tick is None and not stream.model_set.models


# --------------------------------------------------------------------------- requests, admin


def test_requests_are_validated_strictly():
    ok = parse_request(ModelsRequest("load", ref="a@v2", weights=(1, 2)).encode())
    assert ok == ModelsRequest("load", "a@v2", (1.0, 2.0))
    assert parse_request(msgpack.packb({"v": 1, "op": "list"})).op == "list"
    bad = [
        (None, "no payload"),
        (b"\xc1", "invalid msgpack"),
        (msgpack.packb([1]), "map"),
        (msgpack.packb({"v": 2, "op": "list"}), "version"),
        (msgpack.packb({"v": 1, "op": "reload"}), "list, load, unload, weights"),
        (msgpack.packb({"v": 1, "op": "list", "force": True}), "allowed: v, op, ref, weights"),
        (msgpack.packb({"v": 1, "op": "load"}), "needs ref"),
        (msgpack.packb({"v": 1, "op": "unload", "ref": "a", "weights": [1]}), "takes no"),
        (msgpack.packb({"v": 1, "op": "load", "ref": "a/b"}), "name@vN"),
        (msgpack.packb({"v": 1, "op": "load", "ref": 5}), "ref = 5: expected 'name'"),
        (msgpack.packb({"v": 1, "op": "weights", "weights": "1,2"}), "expected a list"),
        (msgpack.packb({"v": 1, "op": 3}), "op 3 is not one of"),
        (msgpack.packb({"v": 1, "op": "weights", "weights": [1, -1]}), "negative"),
        (msgpack.packb({"v": 1, "op": "weights", "weights": [float("nan")]}), "finite"),
    ]
    for payload, text in bad:
        with pytest.raises(MessageError, match=text):
            parse_request(payload)


class Idler:
    """Stands in for the scoring loop of a stream no telemetry comes to: swaps at once."""

    def __init__(self, stream: ScoringStream) -> None:
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self.thread.start()

    def _run(self, stream):
        while not self._stop.is_set():
            stream.on_idle()
            time.sleep(0.002)

    def stop(self):
        self._stop.set()
        self.thread.join()


def test_admin_load_replace_unload_and_refuse(tmp_path, monkeypatch):
    save(tmp_path, "a")
    config = PredictorConfig(models=("a",), models_dir=str(tmp_path))
    stream = ScoringStream(config, ModelSet((load_served(config, "a", None),)))
    admin = ModelAdmin(config, stream)
    idler = Idler(stream)
    try:
        save(tmp_path, "a", seed=1)  # a@v2
        save(tmp_path, "b")
        r = parse_reply(admin.handle(ModelsRequest("load", ref="a@v2").encode()))
        assert r["ok"] and [m["ref"] for m in r["models"]] == ["a@v2"]
        # Its 2-tick samples, one judged, every 11 ticks (the default): loaded, with the warning.
        assert "9 of every 11 ticks of force are never judged" in r["warning"]
        assert r["available"] == {"a": ["v1", "v2"], "b": ["v1"]}
        r = parse_reply(admin.handle(ModelsRequest("load", ref="b").encode()))
        assert [m["ref"] for m in r["models"]] == ["a@v2", "b@v1"]
        assert [m["weight"] for m in r["models"]] == [0.5, 0.5]
        r = parse_reply(admin.handle(ModelsRequest("weights", weights=(3, 1)).encode()))
        assert [m["weight"] for m in r["models"]] == [0.75, 0.25]
        # The served version again ("a" is a@v2, the newest): nothing is loaded or changed.
        with monkeypatch.context() as mp:
            mp.setattr(hotswap, "load_served", lambda *a: pytest.fail("loaded again"))
            r = parse_reply(admin.handle(ModelsRequest("load", ref="a").encode()))
        assert r["ok"] and "a@v2 is already served" in r["warning"]
        assert r["effective_tick"] is None and [m["weight"] for m in r["models"]] == [0.75, 0.25]
        # A manifest naming another architecture than its tensors: refused, set unchanged.
        bad = save(tmp_path, "b", seed=2)  # b@v2
        manifest = json.loads((bad / "manifest.json").read_text())
        manifest["architecture"]["hidden"] = 16
        (bad / "manifest.json").write_text(json.dumps(manifest))
        r = parse_reply(admin.handle(ModelsRequest("load", ref="b@v2").encode()))
        assert not r["ok"] and "shape" in r["error"]
        assert [m["ref"] for m in r["models"]] == ["a@v2", "b@v1"]
        r = parse_reply(admin.handle(ModelsRequest("unload", ref="c").encode()))
        assert not r["ok"] and "not served" in r["error"]
        r = parse_reply(admin.handle(ModelsRequest("unload", ref="b").encode()))
        assert r["ok"] and [m["ref"] for m in r["models"]] == ["a@v2"] and not r["warning"]
        r = parse_reply(admin.handle(ModelsRequest("unload", ref="a@v2").encode()))
        assert r["ok"] and r["models"] == [] and "empty" in r["warning"]
        r = parse_reply(admin.handle(msgpack.packb({"v": 1, "op": "drop"})))
        assert not r["ok"] and "list, load, unload, weights" in r["error"]
        assert admin.counters.invalid == 1 and admin.counters.failed == 2
    finally:
        idler.stop()


def test_watch_loads_a_newer_version(tmp_path, caplog):
    save(tmp_path, "a")
    config = PredictorConfig(models=("a",), models_dir=str(tmp_path), watch=True)
    stream = ScoringStream(config, ModelSet((load_served(config, "a", None),)))
    admin = ModelAdmin(config, stream)
    idler = Idler(stream)
    try:
        assert admin.watch_once() == []
        save(tmp_path, "a", seed=1)
        assert admin.watch_once() == ["a@v2"]
        assert stream.model_set.refs == ("a@v2",)
        bad = save(tmp_path, "a", seed=2)
        (bad / "model.safetensors").write_bytes(b"")
        with caplog.at_level(logging.WARNING, logger="predictor"):
            assert admin.watch_once() == [] and admin.watch_once() == []
        tried = [r for r in caplog.records if r.getMessage().startswith("watch: a@v3 not loaded")]
        assert len(tried) == 1  # tried once, not again at the next look
        assert stream.model_set.refs == ("a@v2",)
    finally:
        idler.stop()


# --------------------------------------------------------------------------- config


def test_config_validation_names_the_key():
    assert PredictorConfig().score_every_ticks == 11
    assert PredictorConfig().score_period_s == pytest.approx(0.011)  # whole ticks
    assert PredictorConfig(score_every_ticks=33).score_period_s == pytest.approx(0.033)
    assert PredictorConfig(score_every_ticks=33).rate_hz == pytest.approx(1000 / 33)
    cases = [
        ({"score_every_ticks": 0}, "score_every_ticks"),
        ({"score_every_ticks": 2.5}, "score_every_ticks"),
        ({"models": ("a", "b"), "weights": (1.0,)}, "one per model"),
        ({"models": ("a", "a@v2")}, "one version per name"),
        ({"models": ("a b",)}, "name@vN"),
        ({"max_fill_ticks": -1}, "max_fill_ticks"),
        ({"watch": "yes"}, "watch"),
        ({"score_samples": -1}, r"score_samples = -1: expected an integer in \[0, 10000\]"),
        ({"score_samples": 1.5}, "score_samples"),
    ]
    for kw, text in cases:
        with pytest.raises(ConfigError, match=text):
            PredictorConfig(**kw)
    with pytest.raises(ConfigError, match=r"unknown key rate_hz; allowed .*score_every_ticks"):
        from_dict(PredictorConfig, {"rate_hz": 30})
    c = from_dict(
        PredictorConfig, {"models": ["a", "b@v2"], "weights": [1, 3], "score_every_ticks": 20}
    )
    assert c.models == ("a", "b@v2") and c.weights == (1.0, 3.0) and c.score_every_ticks == 20


def test_config_from_toml_and_command_line(tmp_path):
    import argparse

    from services.predictor.config import add_arguments, config_from_args

    path = tmp_path / "predictor.toml"
    path.write_text(
        '[predictor]\nmodels = ["a", "b@v2"]\nweights = [1, 1]\nscore_every_ticks = 50\n'
        "max_lag_ticks = 7\n"
    )
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    parser.add_argument("--config")  # every service's (common.process.add_common_arguments)
    c = config_from_args(parser.parse_args(["--config", str(path), "--score-every-ticks", "20"]))
    assert c.models == ("a", "b@v2") and c.score_every_ticks == 20 and c.max_lag_ticks == 7
    c = config_from_args(parser.parse_args(["--models", "x", "--watch"]))
    assert c.models == ("x",) and c.watch and c.weights is None and c.score_samples == 1
    assert config_from_args(parser.parse_args(["--score-samples", "0"])).score_samples == 0
    with_options = r"predictor.toml with the command-line options: predictor.weights"
    with pytest.raises(ConfigError, match=with_options):
        config_from_args(parser.parse_args(["--config", str(path), "--models", "a"]))
    for text, error in (
        ("[predictor]\nscore_every_ticks = -1\n", r"toml: predictor.score_every_ticks = -1"),
        ("[predictor]\nrate = 30\n", r"predictor.toml: unknown key predictor.rate"),
        (
            '[predictor]\nscore_every_ticks = "fast"\n',
            r"predictor.toml: predictor.score_every_ticks = 'fast': expected an integer",
        ),
        ("[predictor]\nscore_every_ticks = \n", r"predictor.toml: invalid TOML"),
        ("score_every_ticks = 11\n", r"top-level key 'score_every_ticks' is not allowed"),
    ):
        path.write_text(text)
        with pytest.raises(ConfigError, match=error):
            config_from_args(parser.parse_args(["--config", str(path)]))
    with pytest.raises(ConfigError, match="no such config file"):
        config_from_args(parser.parse_args(["--config", str(tmp_path / "none.toml")]))
    with pytest.raises(ConfigError, match=r"command line: predictor\.score_every_ticks"):
        config_from_args(parser.parse_args(["--score-every-ticks", "0"]))


# --- the force_threshold baseline --------------------------------------------------------------


def test_force_threshold_baseline_scores_the_force_error_against_its_threshold():
    from common.forcemodel.sumrule import relative_score
    from services.predictor.baseline import SAMPLE_TICKS

    config = PredictorConfig(models=("force_threshold",), force_threshold_n=5.0)
    m = load_served(config, "force_threshold", None)
    assert (m.ref, m.window, m.stride_ticks, m.score_reference) == (
        "force_threshold@builtin",
        1,
        SAMPLE_TICKS,
        -5.0,
    )
    # One 10-tick sample: scored every 33 ticks (30 Hz) it leaves 23 unjudged; every 10 none.
    assert "23 of every 33 ticks" in schedule_warning(m, 33) and not schedule_warning(m, 10)
    rows = rows_of(np.arange(100))
    rows[-SAMPLE_TICKS:, 9] = 10.0 + np.linspace(6.0, 8.0, SAMPLE_TICKS)  # measured 16…18 N
    s = ModelSet((m,)).score(rows)
    assert s.per_model.tolist() == pytest.approx([-7.0])  # mean error over the sample
    # The supervisor's relative score: threshold − |e| < 0, a deficit of 2 N.
    assert relative_score(s.per_model.tolist(), [m.score_reference], [1.0]) == pytest.approx(-2.0)
    rows[-SAMPLE_TICKS:, 9] = 10.0 - 4.0  # 4 N under the target: within the threshold
    s = ModelSet((m,)).score(rows)
    assert relative_score(s.per_model.tolist(), [m.score_reference], [1.0]) == pytest.approx(1.0)
    np.testing.assert_array_equal(s.f_mean_tool, rows[-SAMPLE_TICKS:, 6:9].mean(axis=0))
    np.testing.assert_array_equal(s.f_sigma_tool, np.zeros(3))


def test_force_threshold_baseline_config_is_validated():
    with pytest.raises(ConfigError, match="force_threshold_n"):
        PredictorConfig(force_threshold_n=0.0)
    with pytest.raises(ConfigError, match="force_threshold_n"):
        PredictorConfig(force_threshold_n=float("nan"))


def test_force_threshold_baseline_streams_scores_like_a_model():
    config = PredictorConfig(
        models=("force_threshold",), score_every_ticks=10, force_threshold_n=5.0
    )
    stream = ScoringStream(config, ModelSet((load_served(config, "force_threshold", None),)))
    scores = feed_each(stream, range(0, 41))
    assert [s.tick for s in scores] == [10, 20, 30, 40]
    assert all(s.models == ("force_threshold@builtin",) for s in scores)
    assert all(s.references.tolist() == [-5.0] for s in scores)


def test_the_services_timing_summary_is_strict_json_also_without_samples():
    from common.process import percentiles_us

    none = percentiles_us([])
    assert none == {"p50_us": None, "p99_us": None, "max_us": None}
    json.dumps(none, allow_nan=False)  # was NaN: not JSON for other readers of the line
    some = percentiles_us([0.001, 0.002, 0.003])
    assert some["p50_us"] == 2000.0 and some["max_us"] == 3000.0


def test_the_services_telemetry_rows_feed_like_the_messages(tmp_path):
    """telemetry_row of the decoded field values (the service's path) gives row_of's row to the
    bit, and a stream fed rows scores what a stream fed the messages scores."""
    from common.messages import decode_values
    from services.predictor.stream import TelemetryRow, row_of, telemetry_row

    msgs = [telemetry(k) for k in range(3)]
    for msg in msgs:
        r = telemetry_row(decode_values(Telemetry, msg.encode()))
        assert isinstance(r, TelemetryRow)
        assert r.row.tobytes() == row_of(msg).tobytes()
        assert (r.tick, r.t_sim, r.mode, r.stiffness_scale) == (
            msg.tick,
            msg.t_sim,
            msg.mode,
            msg.stiffness_scale,
        )
    by_msg = stream_of(tmp_path / "m").feed([telemetry(k) for k in range(40)])
    rows = [telemetry_row(decode_values(Telemetry, telemetry(k).encode())) for k in range(40)]
    by_row = stream_of(tmp_path / "r").feed(rows)
    assert len(by_row) == len(by_msg) > 0
    for a, b in zip(by_row, by_msg, strict=True):
        assert (a.tick, a.t_sim, a.per_model.tolist(), a.controller_mode) == (
            b.tick,
            b.t_sim,
            b.per_model.tolist(),
            b.controller_mode,
        )
        np.testing.assert_array_equal(a.f_mean_tool, b.f_mean_tool)
