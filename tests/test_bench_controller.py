"""bench_controller's side-by-side mode: REF's controller loaded beside the current one."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from bench import bench_controller

REPO = Path(__file__).resolve().parent.parent


def _is_git_checkout() -> bool:
    try:
        subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "HEAD"], check=True, capture_output=True
        )
    except (OSError, subprocess.CalledProcessError):
        return False
    return True


@pytest.mark.skipif(not _is_git_checkout(), reason="needs the git repository")
def test_the_controller_of_head_is_loaded_apart_and_steps_alike(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_controller, "WARMUP_TICKS", 300)
    baseline = bench_controller.load_baseline("HEAD", tmp_path)
    fi, *_ = baseline
    assert fi.__name__.startswith(bench_controller.BASELINE_PACKAGE)
    assert fi.ForceImpedanceController is not bench_controller.ForceImpedanceController
    # Its own modules import each other from the package, not from the working tree: else the
    # comparison would time the current rules and helpers under REF's name.
    own = ("services.controller", "common.spatial", "common.messages")
    imported = {
        name: obj.__module__
        for name, obj in vars(fi).items()
        if isinstance(getattr(obj, "__module__", None), str) and callable(obj)
    }
    assert not {n: m for n, m in imported.items() if m.startswith(own)}
    assert any(m.startswith(bench_controller.BASELINE_PACKAGE + ".") for m in imported.values())
    service = baseline[2]  # REF's service speaks REF's codec (it decodes with REF's State;
    # it encodes with REF's Command, or with REF's wire.py, which is built from that codec)
    assert service.State.__module__ == bench_controller.BASELINE_PACKAGE + ".messages"
    rows = bench_controller.run(1500, surfaces=("flat",), baseline=baseline)
    # HEAD's controller modules are the working tree's unless they were edited since the last
    # commit; then the comparison still runs, and says whether the torques moved.
    dirty = subprocess.run(
        [
            "git",
            "-C",
            str(REPO),
            "diff",
            "--quiet",
            "HEAD",
            "--",
            "services/controller",
            "common/spatial.py",
        ],
    ).returncode
    if not dirty:
        assert rows["identical"] == {"flat": True}
    assert rows["flat normal"]["n"] == 500 and rows["flat normal"]["ratio_p50"] > 0
    # REF's controller service (with REF's message codec) answers the same states beside the
    # current one, each command its lane's torque.
    tick = rows["tick"]["flat"]
    assert tick["handle_identical"] and tick["ref_handle_identical"]
    assert tick["ref_handle"]["n"] == tick["handle"]["n"] == 1500


@pytest.mark.skipif(not _is_git_checkout(), reason="needs the git repository")
def test_a_config_of_the_current_controller_is_timed_against_ref_s_defaults(tmp_path, monkeypatch):
    # The feed-forward on in the current lane only: the same states, torques that differ.
    monkeypatch.setattr(bench_controller, "WARMUP_TICKS", 1500)
    baseline = bench_controller.load_baseline("HEAD", tmp_path)
    config = bench_controller.ControllerConfig(feedforward_inertia=1.0, feedforward_friction=1.0)
    rows = bench_controller.run(1500, surfaces=("flat",), baseline=baseline, config=config)
    assert rows["identical"] == {"flat": False}
    assert rows["flat normal"]["ratio_p50"] > 0


def test_an_unknown_ref_is_named_in_the_error(tmp_path):
    with pytest.raises(SystemExit, match="no-such-ref"):
        bench_controller.load_baseline("no-such-ref", tmp_path)


def test_the_service_s_tick_is_timed_beside_the_lean_floor(monkeypatch):
    # ControllerService.handle on the states the in-process controller steps on: its command is
    # that controller's torque to the bit, and both it and the floor are timed on every state.
    monkeypatch.setattr(bench_controller, "WARMUP_TICKS", 300)
    rows = bench_controller.run(1500, surfaces=("flat",))
    tick = rows["tick"]["flat"]
    assert tick["handle_identical"]
    assert tick["handle"]["n"] == tick["floor"]["n"] == 1500
    assert tick["handle_ratio_p50"] > 1.0  # the floor is a part of what handle does
    assert "ref_handle" not in tick
    assert rows["flat normal"]["n"] == 500
