"""common.samples: percentiles of a long stream in bounded memory."""

from __future__ import annotations

import numpy as np

from common.samples import Durations, Reservoir


def test_durations_exact_while_the_stream_fits():
    d = Durations(size=1000, chunk=7)
    xs = np.linspace(0.0, 0.004, 500)
    for x in xs:
        d.append(float(x))
    p = d.percentiles_us()
    assert len(d) == 500
    assert p["p50_us"] == round(float(np.percentile(xs * 1e6, 50)), 1)
    assert p["p99_us"] == round(float(np.percentile(xs * 1e6, 99)), 1)
    assert p["max_us"] == 4000.0
    assert d.over == int(np.sum(xs > 0.002))


def test_durations_memory_is_bounded_and_count_and_max_stay_exact():
    rng = np.random.default_rng(3)
    d = Durations(size=2000, chunk=100)
    xs = rng.exponential(0.001, 50_000)
    xs[31_337] = 0.5  # one stall
    for x in xs:
        d.append(float(x))
    assert len(d) == 50_000
    assert d.kept < 2000 + 100
    p = d.percentiles_us()
    assert p["max_us"] == 500000.0
    assert d.over == int(np.sum(xs > 0.002))
    true_p50 = np.percentile(xs, 50) * 1e6
    assert abs(p["p50_us"] - true_p50) < 0.1 * true_p50  # a 2000-value uniform sample


def test_durations_empty_is_none_not_nan():
    assert Durations().percentiles_us() == {"p50_us": None, "p99_us": None, "max_us": None}


def test_reservoir_keeps_a_uniform_sample():
    r = Reservoir(1000, seed=1)
    for start in range(0, 100_000, 333):
        r.add(np.arange(start, min(start + 333, 100_000), dtype=float))
    s = r.sample()
    assert r.n == 100_000 and s.size == 1000 and r.max == 99_999
    assert abs(np.median(s) - 50_000) < 5_000
