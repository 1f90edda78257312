"""The ``momentum`` baseline served by the predictor: the observer on the telemetry's joint
state, the tool's wrench taken out, scored against its threshold (a MuJoCo arm, pushed)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.errors import ConfigError, ModelError
from common.scenario import scenario_from_dict
from services.predictor.baseline import MomentumThreshold
from services.predictor.config import PredictorConfig
from services.predictor.hotswap import load_served
from services.predictor.scorer import ModelSet
from services.predictor.stream import ScoringStream, telemetry_row
from services.sim.bridge import SimRobot
from tests.support.synthetic import synthetic_telemetry

FREE = {"name": "momentum", "duration_s": 5.0, "surface": {"center_m": [0.5, 0.0, 0.0]}}
"""The arm holds 2 cm over a table 20 cm lower than usual: nothing touches it."""
PUSH_N = np.array([0.0, 15.0, 10.0])


def _telemetry(push_body: str | None, ticks: int = 300, gap_at: int | None = None):
    """Telemetry of an arm held by a joint PD, ``push_body`` pushed with ``PUSH_N`` from tick
    150 on; the state's q, dq, tau_measured and wrench in each message. ``gap_at``: that tick's
    message is left out."""
    sim = SimRobot(scenario_from_dict(FREE))
    m, d = sim.model, sim.data
    body = None if push_body is None else m.body(push_body).id
    q0 = sim.state().q
    out = []
    for k in range(ticks):
        s = sim.state()
        if k != gap_at:
            tel = synthetic_telemetry(k, np.zeros(6), s.wrench_tool)
            out.append(dataclasses.replace(tel, q=s.q, dq=s.dq, tau_measured=s.tau_measured))
        if body is not None and k >= 150:
            d.xfrc_applied[body, :3] = PUSH_N
        sim.step(d.qfrc_bias[sim.dof_index] + 200.0 * (q0 - s.q) - 20.0 * s.dq)
    return out


def _scores(telemetry, threshold_nm: float = 1.0, as_rows: bool = False):
    config = PredictorConfig(
        models=("momentum",), score_every_ticks=10, momentum_threshold_nm=threshold_nm
    )
    model = load_served(config, "momentum", None)
    stream = ScoringStream(config, ModelSet((model,)))
    scores = []
    for tel in telemetry:
        msg = telemetry_row(_values(tel)) if as_rows else tel
        scores += stream.feed([msg])
    return stream, {s.tick: float(s.per_model[0]) for s in scores}


def _values(tel):
    from common.messages import Telemetry, decode_values

    return decode_values(Telemetry, tel.encode())


def test_a_push_on_a_link_crosses_the_threshold_and_one_on_the_tool_does_not():
    _, link = _scores(_telemetry("panda_link4"))
    before = [v for t, v in link.items() if t < 150]
    after = [v for t, v in link.items() if t >= 200]
    assert before and all(v > -0.2 for v in before), before  # ℓ = −max |r| [N·m]
    assert after and all(v < -1.0 for v in after), after  # the push's joint torques
    stream, tool = _scores(_telemetry("tool_body"))
    # Measured by the F/T and taken out; left: the tool's own inertia as the step push
    # accelerates it (the sensor reads the push less m·a), under 0.3 N·m.
    assert all(v > -0.5 for v in tool.values()), tool
    assert stream.model_set.refs == ("momentum@builtin",)
    assert stream.model_set.references == (-1.0,)


def test_the_service_rows_carry_the_same_joint_state_as_the_messages():
    tel = _telemetry("panda_link4")
    _, from_messages = _scores(tel)
    _, from_rows = _scores(tel, as_rows=True)
    assert from_rows == pytest.approx(from_messages, abs=1e-12)


def test_a_missing_tick_starts_the_observer_again():
    stream, scores = _scores(_telemetry("panda_link4", gap_at=220))
    assert stream.momentum.restarts == 2  # the first tick and the gap
    # Restarted at 221 with residual 0: 10 ms later not yet the whole push, then again it.
    assert scores[230] > scores[290] + 2.0 and scores[290] < -4.0, scores


def test_no_observer_runs_without_a_momentum_model():
    config = PredictorConfig(models=("force_threshold",), score_every_ticks=10)
    stream = ScoringStream(config, ModelSet((load_served(config, "force_threshold", None),)))
    stream.feed(_telemetry(None, ticks=30))
    assert stream.momentum is None


def test_the_momentum_threshold_is_validated():
    with pytest.raises(ConfigError, match="momentum_threshold_nm"):
        PredictorConfig(momentum_threshold_nm=0.0)
    with pytest.raises(ModelError, match="N·m must be a number > 0"):
        MomentumThreshold(float("inf"))


@pytest.mark.parametrize("body", ["link4", "tool"])
def test_a_scenario_drag_on_a_link_is_what_the_baseline_sees(body):
    """A scenario's drag with ``body`` a link pushes that link (the F/T sensor does not measure
    it, the observer does); the same drag on the tool is in the sensor's wrench."""
    drag = {"kind": "drag", "at_s": 0.1, "duration_s": 0.4, "force_n": 20.0,
            "direction": [0.0, 1.0, 0.0], "ramp_s": 0.05, "body": body}  # fmt: skip
    sim = SimRobot(scenario_from_dict({**FREE, "disturbances": [drag]}))
    d = sim.data
    q0 = sim.state().q
    telemetry, wrench = [], []
    for k in range(400):
        s = sim.state()
        tel = synthetic_telemetry(k, np.zeros(6), s.wrench_tool)
        telemetry.append(dataclasses.replace(tel, q=s.q, dq=s.dq, tau_measured=s.tau_measured))
        wrench.append(np.linalg.norm(s.wrench_tool[:3]))
        sim.step(d.qfrc_bias[sim.dof_index] + 200.0 * (q0 - s.q) - 20.0 * s.dq)
    _, scores = _scores(telemetry)
    during = [v for t, v in scores.items() if 200 <= t < 450]
    if body == "tool":
        assert max(wrench[200:]) > 15.0  # the sensor reads the drag
        assert min(during) > -0.5, during
    else:
        assert max(wrench[50:]) < 1.0  # nothing at the tool (after the first settling ticks)
        assert max(during) < -1.0, during
