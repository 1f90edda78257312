"""The sim as the run's router (``comply sim --host-router``): how the launcher starts, waits
for and stops it. The whole path runs in every ``comply eval`` test."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest

from comply.launcher.launcher import Child, Launcher, LaunchPlan, _episode_line


class _Proc:
    def __init__(self, code=None) -> None:
        self.code = code
        self.pid = 0

    def poll(self):
        return self.code


def _launcher(*children: Child, in_sim: bool = True) -> Launcher:
    launcher = Launcher(
        LaunchPlan(services={}, start_router=False, router_in_sim=in_sim), io.StringIO()
    )
    launcher.children.extend(children)
    return launcher


def test_the_episode_ends_at_the_sims_line_while_it_keeps_the_router_up():
    sim = Child("sim", _Proc(), lines=["log", 'EPISODE {"ticks": 10, "completed": true}'])
    assert _launcher(sim, Child("controller", _Proc())).wait("sim") == 0
    aborted = Child("sim", _Proc(), lines=['EPISODE {"completed": false}'])
    assert _launcher(aborted).wait("sim") == 1
    broken = Child("sim", _Proc(), lines=["EPISODE {not json"])
    assert _launcher(broken).wait("sim") == 1  # a line that does not parse: not completed
    # the same rule with the router elsewhere: the sim's line ends the episode, its exit after
    ending = Child("sim", _Proc(), lines=['EPISODE {"completed": true}'])
    assert _launcher(ending, in_sim=False).wait("sim") == 0


def test_a_service_that_dies_ends_the_wait_before_the_sims_line():
    sim = Child("sim", _Proc(), lines=[])
    assert _launcher(sim, Child("controller", _Proc(code=-9))).wait("sim") == -9
    assert _launcher(Child("sim", _Proc(code=-9))).wait("sim") == -9


def test_the_newest_episode_line_counts():
    assert _episode_line(['EPISODE {"completed": false}', 'EPISODE {"completed": true}']) == {
        "completed": True
    }
    assert _episode_line(["EPISODE", "nothing"]) is None


def test_the_sim_cannot_host_beside_another_router():
    with pytest.raises(ValueError, match="router_in_sim"):
        Launcher(LaunchPlan(services={}, start_router=True, router_in_sim=True), io.StringIO())


def test_auth_without_host_router_is_refused():
    out = subprocess.run(
        [sys.executable, "-m", "services", "sim", "--scenario", "deploy/scenarios/flat.toml",
         "--auth", "/nonexistent"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert "--auth is for --host-router" in out.stderr
