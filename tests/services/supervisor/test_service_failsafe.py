"""The supervisor's fail-safe over a real Zenoh router (issue 5, deliverable 4).

Scores that stop for longer than the deadline, and a predictor whose liveliness token vanishes,
both put the robot in adaptive (compliant) mode with the reason in the published mode; judging
resumes only when scores come from a live predictor again.
"""

from __future__ import annotations

import logging
import time

import pytest

from common.keys import Keys
from common.messages import Mode, Score
from common.transport import declare_alive, embedded_config, free_port, open_session, router_config
from services.supervisor.config import SupervisorConfig
from services.supervisor.service import Supervisor

KEYS = Keys(robot="failsafe_test")
DEADLINE_S = 0.2


def _score(tick: int) -> bytes:
    """A normal score of one model (well above its reference) at ``tick``, 5 s into an episode."""
    return Score(
        seq=tick,
        t_sim=tick * 1e-3,
        t_wall=time.time(),
        tick=tick,
        models=("wipe@v7",),
        weights=[1.0],
        per_model=[-5.0],
        f_measured_tool=[0.0, 0.0, -10.0],
        f_mean_tool=[0.0, 0.0, -10.0],
        f_sigma_tool=[1.0, 1.0, 1.0],
        compute_us=1.0,
        references=[-6.0],
    ).encode()


def _until(cond, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.fixture
def net():
    """(supervisor, predictor session, score publisher, published modes) on a router of their
    own."""
    port = free_port()
    router = open_session(router_config(f"tcp/127.0.0.1:{port}"))
    sup_session = open_session(embedded_config(f"tcp/127.0.0.1:{port}"))
    pred_session = open_session(embedded_config(f"tcp/127.0.0.1:{port}"))
    modes: list[Mode] = []
    sub = pred_session.declare_subscriber(
        KEYS.mode, lambda s: modes.append(Mode.decode(s.payload.to_bytes()))
    )
    config = SupervisorConfig(score_deadline_s=DEADLINE_S)
    sup = Supervisor(config, sup_session, KEYS, logging.getLogger("failsafe_test"))
    pub = pred_session.declare_publisher(KEYS.score)
    try:
        yield sup, pred_session, pub, modes
    finally:
        sup.close()
        sub.undeclare()
        for s in (pred_session, sup_session, router):
            s.close()


def _deliver(sup: Supervisor, pub, tick: int) -> None:
    """Publish one score and let the supervisor judge it."""
    pub.put(_score(tick))
    payload = sup.scores.recv(5.0)
    assert payload is not None, "the score did not arrive"
    sup.on_score(payload)


def _live_predictor(sup: Supervisor, pred_session, pub):
    """Declare the predictor alive and let it deliver its first score; returns its token."""
    token = declare_alive(pred_session, KEYS, "predictor")
    assert _until(lambda: sup.predictor_alive), "the supervisor never saw the predictor"
    _deliver(sup, pub, 5000)
    return token


def _failsafe_mode(modes: list[Mode], why: str) -> bool:
    return any(m.mode == "adaptive" and m.cause == f"fail-safe: {why}" for m in modes)


def test_scores_that_stop_past_the_deadline_hold_the_robot_compliant(net):
    sup, pred_session, pub, modes = net
    token = _live_predictor(sup, pred_session, pub)
    sup.check_failsafe()
    assert not sup.failsafe and sup.machine.mode == "normal"  # within the deadline

    time.sleep(2 * DEADLINE_S)
    sup.check_failsafe()
    why = f"no score for {DEADLINE_S:g} s"
    assert sup.failsafe and sup.machine.mode == "adaptive"
    assert sup.cause == f"fail-safe: {why}"
    assert _until(lambda: _failsafe_mode(modes, why)), "no fail-safe mode was published"

    _deliver(sup, pub, 5033)  # the live predictor scores again
    assert not sup.failsafe and sup.cause == "scores are back"
    token.undeclare()


def test_a_vanished_predictor_holds_the_robot_compliant_until_it_is_back(net):
    sup, pred_session, pub, modes = net
    token = _live_predictor(sup, pred_session, pub)

    token.undeclare()
    assert _until(lambda: not sup.predictor_alive), "the token's removal never arrived"
    sup.check_failsafe()
    why = "predictor's liveliness token vanished"
    assert sup.failsafe and sup.machine.mode == "adaptive"
    assert _until(lambda: _failsafe_mode(modes, why)), "no fail-safe mode was published"

    _deliver(sup, pub, 5033)  # scores without a token (a flapping link) do not end it
    assert sup.failsafe and sup.machine.mode == "adaptive"

    token = declare_alive(pred_session, KEYS, "predictor")
    assert _until(lambda: sup.predictor_alive)
    _deliver(sup, pub, 5066)
    assert not sup.failsafe
    token.undeclare()


@pytest.mark.parametrize(("every_ticks", "warned"), [(11, False), (33, True)])
def test_the_supervisor_warns_once_of_scores_at_another_period_than_its_threshold(
    net, caplog, every_ticks, warned
):
    sup, _, _, _ = net
    with caplog.at_level(logging.WARNING, logger="failsafe_test"):
        for k in range(40):  # judged directly: the period check needs no transport
            sup.on_score(_score(5000 + k * every_ticks))
    notes = [r.getMessage() for r in caplog.records if "calibrated for scores" in r.getMessage()]
    assert len(notes) == int(warned), notes
    if warned:
        assert "every 33 ticks" in notes[0] and "every 11 " in notes[0]
    assert sup.machine.mode == "normal"  # a warning, not a decision
