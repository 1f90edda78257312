"""The online friction regression (services/controller/friction.py)."""

import numpy as np
import pytest

from services.controller.friction import FrictionEstimator, sliding_force


def sliding_samples(mu: float, n: int, seed: int = 0) -> list[tuple[float, float, float]]:
    """(normal force, tangential force magnitude, speed) of a sponge sliding with friction μ."""
    rng = np.random.default_rng(seed)
    f_n = rng.uniform(3.0, 15.0, n)
    f_t = mu * f_n + 0.05 * rng.standard_normal(n)
    return list(zip(f_n, f_t, rng.uniform(0.01, 0.1, n), strict=True))


def test_friction_estimate_converges_to_the_true_mu():
    est = FrictionEstimator()
    for sample in sliding_samples(0.45, 5000):
        mu = est.update(*sample)
    assert mu == pytest.approx(0.45, abs=3e-3)
    # Forgetting: it follows a change of surface within a few memory lengths (1 s each).
    for sample in sliding_samples(0.2, 5000, seed=1):
        mu = est.update(*sample)
    assert mu == pytest.approx(0.2, abs=5e-3)


def test_friction_force_is_full_from_the_slip_speed_and_linear_below_it():
    est = FrictionEstimator(mu_init=0.5, min_speed_m_s=0.02)
    assert est.force(10.0, 0.05) == pytest.approx(5.0)
    assert est.force(10.0, 0.02) == pytest.approx(5.0)
    assert est.force(10.0, 0.01) == pytest.approx(2.5)
    assert est.force(10.0, 0.0) == 0.0
    coulomb = FrictionEstimator(mu_init=0.5, min_speed_m_s=0.0)
    assert coulomb.force(10.0, 1e-6) == pytest.approx(5.0)


def test_friction_estimate_ignores_samples_without_pressing_or_sliding():
    est = FrictionEstimator()
    mu0 = est.mu
    assert mu0 == est.mu_init
    for f_n, f_t, speed in [(1.0, 5.0, 0.05), (0.0, 3.0, 0.1), (10.0, 8.0, 0.001), (10.0, 8.0, 0)]:
        assert est.update(f_n, f_t, speed) == mu0
    for sample in sliding_samples(0.6, 3000):
        est.update(*sample)
    mu = est.mu
    assert est.update(1.5, 100.0, 0.05) == mu  # below min_normal_n
    assert est.update(20.0, 100.0, 0.0) == mu  # sticking, not sliding


def test_the_sliding_force_is_mu_n_along_the_velocity_and_fades_below_the_slip_speed():
    est = FrictionEstimator(mu_init=0.5, min_speed_m_s=0.02)
    v = [0.03, -0.04, 0.0]  # 50 mm/s: above the slip speed
    np.testing.assert_allclose(sliding_force(est, 10.0, v), 0.5 * 10.0 * np.array(v) / 0.05)
    slow = sliding_force(est, 10.0, [x * 0.1 for x in v])  # 5 mm/s: a quarter of μN
    assert np.linalg.norm(slow) == pytest.approx(0.25 * 0.5 * 10.0)
    assert sliding_force(est, 10.0, [0.0, 0.0, 0.0]) == [0.0, 0.0, 0.0]
