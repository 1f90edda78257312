"""The lockstep bridge's decision barrier: which statuses it takes while it waits.

The bridge steps to tick k+1 before it waits for the decision on tick k and publishes state k+1
after it: a status is judged against the newest *published* state, not the simulated tick.
One peer-mode Zenoh session without a router (it delivers its own puts to its own subscribers).
"""

from __future__ import annotations

import logging

from common.keys import Keys
from common.messages import Reason, Status
from common.scenario import load_scenario
from services.sim.config import SimServiceConfig
from services.sim.service import SimService
from tests.support.paths import SCENARIOS

FLAT = SCENARIOS / "flat.toml"


def status(tick: int, detecting: bool = True) -> bytes:
    return Status(
        seq=tick,
        t_sim=tick * 0.001,
        t_wall=0.0,
        tick=tick,
        mode="normal",
        score=0.0,
        reference=0.0,
        abnormal_score=0.0,
        threshold=-1.0,
        detecting=detecting,
        failsafe=False,
    ).encode()


def test_a_status_is_judged_against_the_newest_published_state(session):
    keys = Keys(robot="decisions", prefix="test")
    config = SimServiceConfig(await_services=(), decision_every_ticks=11)
    sim = SimService(load_scenario(FLAT), session, keys, config, logging.getLogger("test"))
    try:
        sim.publish_state()  # tick 0
        sim.advance(None)  # simulated tick 1, not yet published
        assert sim.robot.tick == 1 and sim.published_tick == 0
        sim.take_statuses(status(1))  # a decision on a state nobody has seen
        assert sim.status_stats.rejected.get(Reason.FUTURE) == 1
        assert sim.decision_tick == -1 and not sim.decisions_live
        sim.take_statuses(status(0))
        assert sim.decision_tick == 0 and sim.decisions_live
        sim.publish_state()  # tick 1 published: now its decision is taken
        sim.take_statuses(status(1))
        assert sim.decision_tick == 1
        assert sim.status_stats.total_rejected == 1
    finally:
        sim.commands.close()
        sim.statuses.close()
