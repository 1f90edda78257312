"""The golden episode: the lockstep evaluation of ``tests/golden/collision.toml`` with the
defaults (adaptive controller, shipped models) is identical to the one recorded in
``tests/golden/collision.json``, every field but the measured compute times and the realtime
factor (:data:`TIMED`).

A change that moves a figure of the evaluation fails here. When the move is intended, record
the file again and commit it with the change that moved it::

    comply eval tests/golden/collision.toml --json tests/golden/collision.json
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.support.paths import GOLDEN

TIMED = {
    (): ("realtime_factor",),
    ("loop",): ("compute_us", "compute_over_1ms"),
    ("predictor",): ("compute_us",),
}
"""The fields that measure this machine's speed, by the path of the object that holds them."""


def _untimed(evaluation: dict) -> dict:
    out = json.loads(json.dumps(evaluation))
    for path, keys in TIMED.items():
        node = out
        for part in path:
            node = node[part]
        for key in keys:
            node.pop(key)
    return out


@pytest.mark.processes
def test_the_golden_episode_evaluates_as_recorded(tmp_path):
    out = tmp_path / "eval.json"
    proc = subprocess.run(
        [sys.executable, "-m", "comply", "eval", str(GOLDEN / "collision.toml"),
         "--json", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    got = _untimed(json.loads(out.read_text()))
    want = _untimed(json.loads((GOLDEN / "collision.json").read_text()))
    changed = sorted(k for k in want.keys() | got.keys() if want.get(k) != got.get(k))
    assert not changed, f"fields changed: {changed}"
    assert got == want


def test_the_timed_fields_are_the_only_ones_left_out():
    recorded = json.loads((GOLDEN / "collision.json").read_text())
    kept = _untimed(recorded)
    assert kept["events"][0]["latency_ms"] is not None  # the collision was seen
    assert set(recorded) - set(kept) == {"realtime_factor"}
    assert set(recorded["loop"]) - set(kept["loop"]) == {"compute_us", "compute_over_1ms"}


@pytest.mark.processes
def test_the_shipped_config_file_gives_the_golden_episode_and_a_changed_key_reaches_its_service(
    tmp_path,
):
    # The shipped comply.toml is the defaults: the same evaluation. A threshold no score can
    # cross, set in the file's [supervisor.detector], reaches the supervisor process: nothing
    # is detected, and the evaluation names the file.
    from comply.config import SHIPPED

    lenient = tmp_path / "lenient.toml"
    lenient.write_text(
        SHIPPED.read_text().replace("threshold = -0.0033\n", "threshold = -1000000.0\n")
    )
    want = _untimed(json.loads((GOLDEN / "collision.json").read_text()))
    for config in (SHIPPED, lenient):
        out = tmp_path / f"{config.stem}.json"
        proc = subprocess.run(
            [sys.executable, "-m", "comply", "eval", str(GOLDEN / "collision.toml"),
             "--config", str(config), "--json", str(out)],
            capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        got = _untimed(json.loads(out.read_text()))
        assert got["controller_config"] == str(config)
        if config == SHIPPED:
            assert got | {"controller_config": None} == want
        else:
            assert [t["mode"] for t in got["transitions"]] == ["normal"]  # the start alone
            assert got["false_alarms"] == 0
            assert got["events"][0]["latency_ms"] is None  # the collision went unseen
