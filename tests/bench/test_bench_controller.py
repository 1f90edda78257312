"""bench_controller: the controller service's tick timed beside the lean floor on the same
states."""

from __future__ import annotations

from bench import bench_controller
from services.controller.config import ControllerConfig


def test_the_service_s_tick_is_timed_beside_the_lean_floor(monkeypatch):
    # ControllerService.handle on the states the in-process controller steps on: its command is
    # that controller's torque to the bit, and both it and the floor are timed on every state.
    monkeypatch.setattr(bench_controller, "WARMUP_TICKS", 300)
    rows = bench_controller.run(1500, surfaces=("flat",))
    tick = rows["tick"]["flat"]
    assert tick["handle_identical"]
    assert tick["handle"]["n"] == tick["floor"]["n"] == 1500
    assert tick["handle_ratio_p50"] > 1.0  # the floor is a part of what handle does
    assert rows["flat normal"]["n"] == 500


def test_a_config_is_what_both_the_law_and_the_service_run(monkeypatch):
    # The pattern's feed-forward on: the service, given the same config, still answers each
    # state with the in-process law's torque to the bit.
    monkeypatch.setattr(bench_controller, "WARMUP_TICKS", 300)
    config = ControllerConfig(feedforward_inertia=1.0, feedforward_friction=1.0)
    rows = bench_controller.run(1500, surfaces=("flat",), config=config)
    assert rows["tick"]["flat"]["handle_identical"]
