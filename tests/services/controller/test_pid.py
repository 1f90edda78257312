"""The PID velocity sources' controller (services/controller/pid.py): against closed forms, and
its list and scalar paths against the array one to the bit."""

import numpy as np
import pytest

from services.controller.pid import PID

DT_S = 0.001


def test_pid_proportional():
    pid = PID(kp=2.5, dim=3)
    np.testing.assert_allclose(pid.update(np.array([1.0, -2.0, 0.4]), DT_S), [2.5, -5.0, 1.0])


def test_pid_integral_of_a_constant_is_a_ramp():
    pid = PID(kp=0.0, ki=0.5)
    for n in range(1, 201):
        out = pid.update(np.array([2.0]), 0.01)
        # ∫ 2 dt over n steps of 0.01 s (the integral includes the current sample).
        assert out[0] == pytest.approx(0.5 * 2.0 * n * 0.01, rel=1e-12)


def test_pid_filtered_derivative_of_a_ramp_converges_to_its_slope():
    tau_s, slope = 0.01, 3.0
    pid = PID(kp=0.0, kd=1.0, derivative_tau_s=tau_s)
    a = DT_S / (tau_s + DT_S)
    outs = [pid.update(np.array([slope * n * DT_S]), DT_S)[0] for n in range(200)]
    # No history on the first sample; then a first-order filter of the constant raw slope.
    expected = [slope * (1.0 - (1.0 - a) ** n) for n in range(200)]
    np.testing.assert_allclose(outs, expected, rtol=1e-9, atol=1e-12)
    assert outs[-1] == pytest.approx(slope, rel=1e-6)  # 200 ms = 20 τ


def test_pid_scale_multiplies_the_output_and_the_integral_keeps_accumulating():
    full, half = PID(1.0, 2.0, 0.1, dim=2), PID(1.0, 2.0, 0.1, dim=2)
    rng = np.random.default_rng(0)
    for _ in range(50):
        e = rng.standard_normal(2)
        np.testing.assert_allclose(
            half.update(e, DT_S, 0.3), 0.3 * full.update(e, DT_S), rtol=1e-12
        )
    # Scale 0: no output, but the integral still integrates (a ramp-down does not freeze it).
    before = full.integral.copy()
    np.testing.assert_array_equal(full.update(np.array([1.0, -1.0]), DT_S, 0.0), [0.0, 0.0])
    np.testing.assert_allclose(full.integral, before + np.array([DT_S, -DT_S]))


def test_pid_integral_is_clamped_per_component():
    pid = PID(kp=0.0, ki=2.0, dim=2, integral_limit=0.5)
    for _ in range(1000):
        out = pid.update(np.array([10.0, -10.0]), DT_S)
    np.testing.assert_allclose(pid.integral, [0.5, -0.5])
    np.testing.assert_allclose(out, [1.0, -1.0])
    # No wind-up: the error reversing moves the integral off the bound at once.
    pid.update(np.array([-10.0, 10.0]), DT_S)
    np.testing.assert_allclose(pid.integral, [0.49, -0.49])


def test_pid_output_norm_is_clamped_keeping_its_direction():
    pid = PID(kp=1.0, dim=3, output_limit=1.0)
    np.testing.assert_allclose(pid.update(np.array([3.0, 4.0, 0.0]), DT_S), [0.6, 0.8, 0.0])
    np.testing.assert_allclose(pid.update(np.array([0.3, 0.4, 0.0]), DT_S), [0.3, 0.4, 0.0])


def test_pid_rejects_an_error_of_the_wrong_size():
    with pytest.raises(ValueError, match="2 components, expected 3"):
        PID(kp=1.0, dim=3).update(np.zeros(2), DT_S)


def test_pid_reset_forgets_the_integral_and_the_derivative():
    used, fresh = PID(1.0, 1.0, 0.5), PID(1.0, 1.0, 0.5)
    for n in range(100):
        used.update(np.array([np.sin(0.1 * n)]), DT_S)
    used.reset()
    for n in range(20):
        e = np.array([0.2 * n])
        np.testing.assert_array_equal(used.update(e, DT_S), fresh.update(e, DT_S))


@pytest.mark.parametrize("dim, limit", [(1, 0.0), (1, 0.15), (2, 0.5), (3, 1.0)])
def test_the_list_and_scalar_paths_are_the_array_path_to_the_bit(dim, limit):
    kw = dict(kp=0.7, ki=0.3, kd=0.01, dim=dim, integral_limit=0.05, output_limit=limit)
    arrays, lists, scalar = PID(**kw), PID(**kw), PID(**kw)
    rng = np.random.default_rng(dim)
    for n in range(500):
        e = rng.standard_normal(dim)
        scale, integrate = rng.uniform(0.0, 1.0), bool(n % 7)
        out = arrays.update(e, DT_S, scale, integrate)
        assert out.tolist() == lists.update_list(e.tolist(), DT_S, scale, integrate)
        if dim == 1:
            assert [scalar.update1(float(e[0]), DT_S, scale, integrate)] == out.tolist()
