"""Three hosts on one machine: an episode across Zenoh routers, a cut cable, a hot-swap.

Network namespaces joined through a bridge (:class:`tests.support.netns.Testbed`),
one router per namespace from the committed ``deploy/zenoh/<host>/router.json5`` (TLS with
client certificates, access control), every service with its committed client config:

  robot     sim (lockstep) + controller
  compute   predictor (wipe@v7 at start)
  operator  supervisor + recorder, the test's tap, and ``comply models`` with the supervisor's
            identity

The test loads recovery@v6 into the predictor from the operator host through the models
queryable, runs a short episode with a collision, checks that the collision is detected across
the hosts, then pulls the compute host's cable: the supervisor must go fail-safe and the
controller become compliant within the routers' lease plus 1.5 s of wall time (far inside the
sim's 10 s decision time-out: the compliance comes with the fail-safe status, not with the
time-out), and the controller is compliant from the first tick simulated after the cut; with
the cable back, the scores come back and the controller leaves the compliant mode. Per-hop
latencies of the episode (receive wall time against the sender's ``t_wall``, one clock) are
printed.

Needs root and iproute2 (skips otherwise, saying which). ``COMPLY_TESTBED_ROUTER_LOG=zenoh=debug``
keeps the routers' logs in the test's tmp dir (``logs/router-<host>.log``); the cut's wall time
is printed to match them.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common.messages import (
    DecodeStats,
    EpisodeEvent,
    Mode,
    Score,
    State,
    Status,
    Telemetry,
    batch_rows,
)
from common.scenario import load_scenario
from comply.launcher.detection import Detection
from comply.launcher.episode import RECORDED, EpisodeRecord, evaluate_record
from comply.launcher.streams import EpisodeStreams
from services.sim.config import SimServiceConfig
from tests.support.netns import LineReader, Testbed, stop_process, unavailable
from tests.support.paths import REPO

pytestmark = pytest.mark.processes
WHY = unavailable()

# The defaults of docs/scenarios.md: lockstep, seed 0, flat table, a 10-cm circle every 4 s at
# 10 N, a 4-cm box placed 0.3 s ahead of the tool.
SCENARIO = """
name = "multihost"
duration_s = 11.0
[[disturbances]]
kind = "collision"
at_s = 3.2
duration_s = 1.0
"""
DETECTION = Detection(detector="bigru", models="wipe@v7,recovery@v6", score_every_ticks=33)
CUT_AFTER_TICK = 5000  # the collision is over (4.2 s) and judged
DECISION_TIMEOUT_S = SimServiceConfig().decision_timeout_s
LEASE_S = 2.0  # transport/link/tx/lease of deploy/zenoh/*/router.json5
CUT_SLACK_S = 1.5
"""After the cut, fail-safe and compliance within LEASE_S + CUT_SLACK_S [s] of wall time: the
routers drop the compute host after the lease (the kernel after 3/4 of it: ``comply router``'s
TCP user timeout), the predictor's liveliness token vanishes, the supervisor's fail-safe status
reaches the robot host."""
DEADLINE_S = 4.0
"""The operator's supervisor deadline on silent scores in lockstep [s] (its config below: the
default, 30 s, is for one loaded machine): a second way to the fail-safe, should the token
linger."""
# The predictor scores at 30 Hz here, so the supervisor's threshold is the one for 30 Hz.
SUPERVISOR_CONFIG = (
    f"[supervisor]\nlockstep_score_deadline_s = {DEADLINE_S}\n"
    "[supervisor.detector]\nthreshold = -0.01\nscore_every_ticks = 33\n"
)
SHUTDOWN_GRACE_S = 20.0  # SIGINT → exit, before SIGTERM


class Waiter:
    """The tap's JSON lines, consumed in order, with the ones already seen kept."""

    def __init__(self, reader: LineReader) -> None:
        self.reader = reader
        self.events: list[dict] = []

    def last(self, key: str):
        """The latest value of ``key`` among the lines seen, or None."""
        return next((e[key] for e in reversed(self.events) if key in e), None)

    def until(self, pred, timeout_s: float, what: str) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            ev = self.reader.next_json(max(0.0, deadline - time.monotonic()))
            if ev is None:
                break
            self.events.append(ev)
            if pred(ev):
                return ev
        tail = "\n".join(json.dumps(e) for e in self.events[-15:])
        raise AssertionError(f"no {what} within {timeout_s:g} s; the tap's last lines:\n{tail}")


def _models(tmp: Path) -> Path:
    out = tmp / "models"
    for ref in ("wipe/v7", "recovery/v6"):
        shutil.copytree(REPO / "models" / ref, out / ref)
    return out


def _record(dump: Path, scenario_path: Path) -> tuple[EpisodeRecord, dict[str, list]]:
    """The tap's recording as an EpisodeRecord (as ``comply eval`` keeps it), and the decoded
    messages with their receive wall times per key."""
    raw = msgpack.unpackb(dump.read_bytes(), raw=False)
    stats = DecodeStats()

    def decoded(name, cls):
        payloads = [(w, r) for w, p in raw[name] for r in batch_rows(p)]  # a batch: its rows
        return [(w, m) for w, p in payloads if (m := stats.decode(cls, p)) is not None]

    rows = {
        "state": decoded("state", State),
        "telemetry": decoded("telemetry", Telemetry),
        "score": decoded("score", Score),
        "status": decoded("status", Status),
        "mode": decoded("mode", Mode),
        "episode": decoded("episode", EpisodeEvent),
    }
    scenario = load_scenario(scenario_path)
    streams = EpisodeStreams(scenario)
    for name in RECORDED:
        for _, p in raw[name]:
            streams.add(name, p)
    record = EpisodeRecord.from_streams(streams, scenario, "adaptive", detection=DETECTION)
    return record, rows


def _hops_ms(rows: dict[str, list]) -> dict[str, tuple[float, float, int]]:
    """p50 / p99 [ms] and count of each hop, from the senders' t_wall to the next stage."""
    by_tick = {
        name: {m.tick: (w, m.t_wall) for w, m in rows[name]} for name in ("telemetry", "score")
    }
    hops = {
        # receive time at the operator host against the sender's clock (one machine, one clock)
        "state: robot → operator": [w - m.t_wall for w, m in rows["state"]],
        "telemetry: robot → operator": [w - m.t_wall for w, m in rows["telemetry"]],
        "score: compute → operator": [w - m.t_wall for w, m in rows["score"]],
        # one stage to the next: the hop plus the receiver's work
        "telemetry (robot) → score (compute), incl. scoring": [
            m.t_wall - by_tick["telemetry"][m.tick][1]
            for _, m in rows["score"]
            if m.tick in by_tick["telemetry"]
        ],
        "score (compute) → status (operator), incl. decision": [
            m.t_wall - by_tick["score"][m.tick][1]
            for _, m in rows["status"]
            if m.tick in by_tick["score"] and m.detecting
        ],
    }
    return {
        k: (float(np.percentile(v, 50)) * 1e3, float(np.percentile(v, 99)) * 1e3, len(v))
        for k, v in hops.items()
        if v
    }


@pytest.mark.skipif(WHY is not None, reason=f"multi-host testbed: {WHY}")
def test_episode_across_hosts_survives_a_cut_cable(tmp_path):
    scenario = tmp_path / "multihost.toml"
    scenario.write_text(SCENARIO)
    models = _models(tmp_path)
    dump = tmp_path / "tap.msgpack"
    sup_config = tmp_path / "supervisor.toml"
    sup_config.write_text(SUPERVISOR_CONFIG)
    with Testbed(tmp_path) as tb:
        cfg = {n: str(tb.service_config(n)) for n in ("sim", "controller", "predictor",
                                                       "supervisor", "recorder")}  # fmt: skip
        tap = tb.spawn("operator", ["-m", "bench.bench_multihost", "tap", "--out", str(dump),
                                    "--zenoh-config", cfg["recorder"]])  # fmt: skip
        waiter = Waiter(LineReader(tap))
        waiter.until(lambda e: e.get("tap") == "ready", 60, "tap ready")
        procs = {
            "predictor": tb.spawn("compute", ["-m", "services", "predictor", "--models",
                                              "wipe@v7", "--models-dir", str(models),
                                              "--score-every-ticks", "33", "--zenoh-config",
                                              cfg["predictor"]]),
            "supervisor": tb.spawn("operator", ["-m", "services", "supervisor", "--scenario",
                                                str(scenario), "--config", str(sup_config),
                                                "--zenoh-config", cfg["supervisor"]]),
            "recorder": tb.spawn("operator", ["-m", "services", "recorder", "--scenario",
                                              str(scenario), "--out", str(tmp_path / "runs"),
                                              "--zenoh-config", cfg["recorder"]]),
            "controller": tb.spawn("robot", ["-m", "services", "controller", "--zenoh-config",
                                             cfg["controller"]]),
        }  # fmt: skip
        readers = {n: LineReader(p) for n, p in procs.items()}
        try:
            # Hot-swap across hosts: the operator loads a model into the compute host's
            # predictor through the models queryable, with `comply models`.
            load = subprocess.run(
                ["ip", "netns", "exec", tb.ns["operator"], sys.executable, "-m", "comply",
                 "models", "load", "recovery@v6", "--json", "--timeout", "120",
                 "--zenoh-config", cfg["supervisor"]],
                capture_output=True, text=True, cwd=REPO, timeout=300,
            )  # fmt: skip
            assert load.returncode == 0, load.stdout + load.stderr
            reply = json.loads(load.stdout)
            assert [m["ref"] for m in reply["models"]] == ["wipe@v7", "recovery@v6"]

            sim = tb.spawn("robot", ["-m", "services", "sim", "--scenario", str(scenario),
                                     "--await", "controller,supervisor,predictor,recorder",
                                     "--decision-every", str(DETECTION.score_every_ticks),
                                     "--zenoh-config", cfg["sim"]])  # fmt: skip
            readers["sim"] = LineReader(sim)
            waiter.until(lambda e: e.get("episode") == "start", 120, "episode start")
            waiter.until(
                lambda e: e.get("tick", 0) >= CUT_AFTER_TICK, 400, f"tick {CUT_AFTER_TICK}"
            )
            # Cut while the controller is stiff, if it is or becomes so within 20 s (after the
            # collision it may cycle between compliant and recovering for a while).
            if waiter.last("compliant"):
                with contextlib.suppress(AssertionError):
                    waiter.until(lambda e: e.get("compliant") is False, 20, "stiffness")
            stiff_at_cut = waiter.last("compliant") is False

            t_cut = time.time()
            tb.cut("compute")
            if waiter.last("failsafe") is True:  # it already was (a flapping link under load)
                failsafe = {"wall": t_cut, "cause": "fail-safe before the cut"}
            else:
                failsafe = waiter.until(lambda e: e.get("failsafe") is True, 30, "fail-safe")
            if not waiter.last("compliant"):
                waiter.until(lambda e: e.get("compliant") is True, 30, "compliance")
            became = max(
                e["wall"] for e in waiter.events if e.get("compliant") is True
            )  # the last change to compliant
            to_failsafe_s = failsafe["wall"] - t_cut
            to_compliant_s = max(became, failsafe["wall"]) - t_cut
            print(
                f"\ncable of compute cut at {t_cut:.3f} (controller "
                f"{'stiff' if stiff_at_cut else 'compliant'} then): fail-safe after "
                f"{to_failsafe_s:.2f} s ({failsafe['cause']}), controller compliant after "
                f"{to_compliant_s:.2f} s"
            )
            # The routers drop the compute host within the lease, the predictor's token
            # vanishes, the supervisor goes fail-safe (not only by its own 4 s deadline).
            assert to_failsafe_s <= LEASE_S + CUT_SLACK_S
            # In lockstep the controller acts only on states, and the sim, waiting for the
            # decision of the tick it reached, sends the next one once the fail-safe status
            # arrives (or after its 10 s decision time-out): in sim time the robot is compliant
            # from the first tick after the cut (checked on the recording below); in wall time
            # within the lease and slack, so the fail-safe status reached the robot host at
            # once, not the time-out.
            assert LEASE_S + CUT_SLACK_S < DECISION_TIMEOUT_S
            assert to_compliant_s <= LEASE_S + CUT_SLACK_S

            time.sleep(1.0)
            t_restore = time.time()
            tb.restore("compute")
            back = waiter.until(lambda e: e.get("failsafe") is False, 60, "scores back")
            resumed = waiter.until(
                lambda e: e.get("compliant") is False and e["wall"] > back["wall"],
                120,
                "the controller leaving compliance after the cable came back",
            )
            print(
                f"cable back: scores judged again after {back['wall'] - t_restore:.2f} s, "
                f"controller {resumed['mode']} (stiffness rising) after "
                f"{resumed['wall'] - t_restore:.2f} s"
            )
            waiter.until(lambda e: "dump" in e, 300, "episode end and the tap's recording")
            sim.wait(30)
            assert sim.returncode == 0, "\n".join(readers["sim"].lines[-20:])
        except AssertionError as exc:
            for p in procs.values():
                stop_process(p)
            logs = "\n".join(f"--- {n}\n" + "\n".join(r.lines[-30:]) for n, r in readers.items())
            raise AssertionError(f"{exc}\n{logs}") from None
        finally:
            for p in procs.values():
                # A clean exit is asserted below: give each time to finish on a loaded machine
                # (the recorder once needed more than 5 s at a load of 23).
                stop_process(p, grace_s=SHUTDOWN_GRACE_S)
    for name, p in procs.items():
        assert p.returncode == 0, f"{name}: " + "\n".join(readers[name].lines[-20:])

    record, rows = _record(dump, scenario)
    result = evaluate_record(record)
    assert result["rejected_messages"] == 0
    (event,) = result["events"]
    assert event["kind"] == "collision" and event["detected_s"] is not None, result["events"]
    assert result["models"] == ["recovery@v6", "wipe@v7"]
    # The first ticks computed after the cut's decision barrier are compliant-bound already.
    tick_cut = max(m.tick for _, m in rows["telemetry"] if m.t_wall <= t_cut)
    every = DETECTION.score_every_ticks
    barrier = (tick_cut // every + 1) * every  # the sim waits there
    tel = record.telemetry
    after_cut = tel.mode[(tel.tick > barrier) & (tel.tick <= barrier + 50)].tolist()
    assert after_cut and set(after_cut) == {"adaptive"}, after_cut
    scores_after = [s for _, s in rows["score"] if s.t_sim * 1e3 > CUT_AFTER_TICK]
    assert scores_after, "no score after the cable came back"
    assert (tmp_path / "runs" / "multihost" / "recording.rrd").is_file()

    print(
        f"collision detected {event['latency_ms']:.0f} ms after onset (sim time), "
        f"compliant {event['stiffness_drop_ms']} ms later"
    )
    print("per-hop latency, wall clock [ms]: p50 / p99 (n)")
    for hop, (p50, p99, n) in _hops_ms(rows).items():
        print(f"  {hop:<55} {p50:7.2f} / {p99:7.2f}  ({n})")
        assert np.isfinite(p50)
