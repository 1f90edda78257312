"""Realtime bench: an episode (default the demo) in realtime, N times, through ``comply eval``.

Run: ``.venv/bin/python -m bench.bench_realtime [--quick] [--runs N] [--duration S]
[--scenario FILE] [--floor-s S] [--no-lockstep] [--rt-priority N] [--record] [--json OUT]``.

Each run is ``comply eval SCENARIO --mode realtime --json ...`` as a user would run
it (Bi-GRU detection with the shipped models, eval's defaults), the whole pipeline as processes
on this machine: the sim paces itself at 1 kHz on the wall clock and never waits for the
controller. Reported per run, from the evaluation and the sim's ``EPISODE`` figures in it
(``loop``):

- each disturbance's detection latency (from its onset), and with the lockstep reference the
  difference to the lockstep episode's latency (a lockstep episode is the same in every run,
  so it runs once, first; ``--no-lockstep`` skips it); false alarms; whether the robot resumed
  after each disturbance (``resumed_s``) and at the end;
- the share of ticks without a fresh command (the newest command older than 1 tick, or none
  yet) and the command age p50 / p99 / max [ticks] (``loop.command_age``);
- state → command p99 [µs]: from the sim's publication of a state (its ``t_wall``) to the
  ``t_wall`` of the controller's command for it, when it was sent (one clock: one host); and
  how long after its state the sim took it (its next look, once per tick);
- the loop period p99 and periods over 2 ms, against the machine's floor: the sim's pacing loop
  doing no work in this process (``bench_loop_jitter.floor_periods``, with the services' 1 ns
  timer slack), half of ``--floor-s`` before each episode and half after it;
- CPU seconds per simulated second of each process of the tree (``comply eval`` and its
  services, the sim with the router it hosts; ``bench_lockstep.TreeCpu``: ``/proc/<pid>/stat``
  every 0.1 s) and of the whole tree (the reaped children's rusage, exact), start-up and
  shutdown included; and the same of the episode only: from the sim's line before its first
  tick to its ``EPISODE`` line (``comply eval --verbose``; each process read at both);
- the realtime factor, whether the episode completed, and the share of the machine other
  processes used during that run and the share the hypervisor took from it (steal;
  ``bench/stats.py``'s ``OtherLoad``);
- how fast the machine was just before the run (``bench/stats.py``'s ``machine_probe``: one
  ``mj_step`` in thread CPU time, a pipe round trip between two processes on two CPUs): a VM
  can slow down between two runs with nothing else running.

The services take their CPUs from the ``COMPLY_*CPUS`` variables of this bench's environment as
``comply eval`` would (docs/eval.md, "CPUs"); the floor then runs on the sim's CPUs too.

The machine's load decides most of these figures: read them with the load beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.bench_lockstep import SERVICES, TreeCpu, children_cpu_s, lane_env
from bench.bench_loop_jitter import floor_periods
from bench.osutil import die_with_parent
from bench.stats import OtherLoad, load_average, machine_probe, percentiles_us
from common.process import (
    ENV_RT_PRIORITY,
    LOOP_TIMER_SLACK_NS,
    cpus_from_env,
    set_cpus,
    set_rt_priority,
)
from common.scenario import load_scenario
from comply.launcher.episode import cut_scenario

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "deploy" / "scenarios" / "demo.toml"
LOCKSTEP_MARGIN_MS = 11.0
"""The acceptance's margin over the lockstep latency: one scoring period (11 ticks)."""


EPISODE_START = re.compile(r"^\[sim\s*\].* episode '.*': \d+ ticks")
"""The sim's line before its first tick (all services alive), in ``comply eval --verbose``."""
EPISODE_END = re.compile(r"^\[sim\s*\] EPISODE ")
"""The sim's line after its last tick."""

RECORD: list[Path] = []
"""``--record``: the folder the episodes record into (each its own), when given."""


def run_eval(scenario: Path, mode: str, out: Path, rt_priority: int = 0) -> dict:
    """One ``comply eval --mode MODE``: its evaluation (None if it printed none), exit code,
    wall time, CPU per process and of the tree, the other processes' share of the machine."""
    load = OtherLoad().start()
    c0, t0 = children_cpu_s(), time.monotonic()
    argv = ["-m", "comply", "eval", str(scenario), "--mode", mode, "--json", str(out)]
    argv.append("--verbose")  # the services' lines: the episode's first and last tick
    if RECORD:
        argv += ["--record", str(RECORD[0] / out.stem)]
    env = lane_env(ROOT)
    if rt_priority:
        env[ENV_RT_PRIORITY] = str(rt_priority)
    proc = subprocess.Popen(
        [sys.executable, *argv],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=die_with_parent,
    )
    sampler = TreeCpu(proc.pid)
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True)
    reader.start()
    lines: list[str] = []
    first = last = None  # CPU per process at the episode's first tick and after its last
    for line in proc.stdout:
        lines.append(line)
        if first is None and EPISODE_START.search(line):
            first = sampler.mark()
        elif last is None and EPISODE_END.search(line):
            last = sampler.mark()
    proc.wait()
    reader.join(10)
    stdout, stderr = "".join(lines), "".join(err)
    wall = time.monotonic() - t0
    per_process = sampler.stop()
    total = children_cpu_s() - c0
    episode_cpu = None
    if first is not None and last is not None:
        episode_cpu = {n: last.get(n, 0.0) - first.get(n, 0.0) for n in last}
        episode_cpu["total"] = sum(episode_cpu.values())
    report = json.loads(out.read_text(encoding="utf-8")) if out.is_file() else None
    return {
        "code": proc.returncode,
        "evaluation": report,
        "log_tail": None if proc.returncode == 0 else (stdout + stderr)[-3000:],
        "wall_s": wall,
        "cpu_s": {"total": total, **per_process},
        "episode_cpu_s": episode_cpu,
        "other_load": load.share(),
        "steal": load.steal_share(),
    }


def floor_half(floor_s: float, rt_priority: int = 0) -> np.ndarray:
    """Half of the floor: the bare pacing loop for ``floor_s / 2`` [s], at the services'
    SCHED_FIFO priority when they run at one, and on the 1 kHz path's CPUs
    (``$COMPLY_SIM_CPUS``, ``$COMPLY_RT_CPUS``, ``$COMPLY_CPUS``) when they are set."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    cpus = os.sched_getaffinity(0)
    set_rt_priority(rt_priority)
    set_cpus(cpus_from_env("sim"))
    try:
        return floor_periods(max(2, round(floor_s / 2 / 0.001)), slack_ns=LOOP_TIMER_SLACK_NS)
    finally:
        os.sched_setaffinity(0, cpus)
        if rt_priority:
            os.sched_setscheduler(0, policy, param)


def run_figures(run: dict, floor: np.ndarray, sim_s: float, lockstep: dict | None) -> dict:
    """The figures of one realtime run (``run_eval``) beside its floor periods [s]."""
    ev = run["evaluation"] or {}
    loop = ev.get("loop", {})
    ages = loop.get("command_age") or {}
    period = loop.get("period_us") or {}
    sent = loop.get("command_sent_after") or {}
    taken = loop.get("command_taken_after") or {}
    fl = percentiles_us(floor * 1e9)
    ref = {e["at_s"]: e for e in (lockstep or {}).get("events", [])}
    events = []
    for e in ev.get("events", []):
        r = ref.get(e["at_s"])
        ref_ms = None if r is None else r.get("latency_ms")
        lat = e.get("latency_ms")
        events.append(
            {
                "kind": e["kind"],
                "at_s": e["at_s"],
                "latency_ms": lat,
                "lockstep_latency_ms": ref_ms,
                "vs_lockstep_ms": None if lat is None or ref_ms is None else lat - ref_ms,
                "resumed_s": e.get("resumed_s"),
            }
        )
    cpu = run["cpu_s"]
    return {
        "code": run["code"],
        "complete": ev.get("complete"),
        "incomplete_reason": ev.get("incomplete_reason"),
        "realtime_factor": ev.get("realtime_factor"),
        "events": events,
        "false_alarms": ev.get("false_alarms"),
        "resumed": ev.get("resumed"),
        "no_fresh_share": ages.get("no_fresh_share"),
        "no_fresh_share_after_first": ages.get("no_fresh_share_after_first"),
        "command_age_ticks": {
            "p50": ages.get("p50_ticks"),
            "p99": ages.get("p99_ticks"),
            "max": ages.get("max_ticks"),
            "by_age": ages.get("by_age"),
        },
        "held_ticks": loop.get("held_ticks"),
        "first_command_wait_s": loop.get("first_command_wait_s"),
        "state_to_command_us": {"p50": sent.get("p50_us"), "p99": sent.get("p99_us")},
        "command_taken_after_us": {"p50": taken.get("p50_us"), "p99": taken.get("p99_us")},
        "controller_compute_us": loop.get("compute_us"),
        "period_us": {
            "p50": period.get("p50_us"),
            "p99": period.get("p99_us"),
            "max": period.get("max_us"),
            "over_2ms": period.get("over_2ms"),
        },
        "floor_us": {
            "p50": fl["p50_us"],
            "p99": fl["p99_us"],
            "max": fl["max_us"],
            "over_2ms": int(np.sum(floor > 0.002)),
            "n": fl["n"],
        },
        "cpu_per_sim_s": {n: cpu.get(n, 0.0) / sim_s for n in ("total", *SERVICES) if n in cpu},
        # the same from the episode's first tick to its last: start-up and shutdown left out
        "episode_cpu_per_sim_s": None
        if run.get("episode_cpu_s") is None
        else {n: run["episode_cpu_s"].get(n, 0.0) / sim_s for n in ("total", *SERVICES)},
        "wall_s": run["wall_s"],
        "other_load": run["other_load"],
        "steal": run["steal"],
    }


def _num(v, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def format_run(k: int, f: dict) -> str:
    """One run as a few lines of text."""
    head = (
        f"run {k}: exit {f['code']}, complete {f['complete']}, realtime factor "
        f"{_num(f['realtime_factor'], '.3f')}, other processes {f['other_load']:.0%} of the "
        f"machine, steal {f['steal']:.0%}; the machine before it: mj_step / wake-up "
        f"{_probe(f)} µs"
    )
    lines = [head]
    if f["incomplete_reason"]:
        lines.append(f"  incomplete: {f['incomplete_reason']}")
    for e in f["events"]:
        vs = e["vs_lockstep_ms"]
        vs_text = (
            "" if vs is None else f" ({vs:+.0f} ms vs lockstep {e['lockstep_latency_ms']:.0f})"
        )
        lines.append(
            f"  {e['kind']} at {e['at_s']:g} s: "
            + (
                "not detected"
                if e["latency_ms"] is None
                else f"detected after {e['latency_ms']:.0f} ms{vs_text}"
                + (" (before its onset: an alarm)" if e["latency_ms"] < 0 else "")
            )
            + f", resumed {_num(e['resumed_s'], '.2f')} s"
        )
    a, p, fl = f["command_age_ticks"], f["period_us"], f["floor_us"]
    share, after = f["no_fresh_share"], f["no_fresh_share_after_first"]
    lines.append(
        f"  false alarms {f['false_alarms']}, resumed at the end {f['resumed']}; ticks without a "
        f"fresh command {_num(None if share is None else 100 * share, '.2f')} % (after the "
        f"first command {_num(None if after is None else 100 * after, '.2f')} %), held "
        f"{f['held_ticks']}; command age p50/p99/max {a['p50']}/{a['p99']}/{a['max']} ticks "
        f"{a['by_age']}"
    )
    ratio = None if not p["p99"] or not fl["p99"] else p["p99"] / fl["p99"]
    sent, taken = f["state_to_command_us"], f["command_taken_after_us"]
    lines.append(
        f"  period p50/p99/max {_num(p['p50'], '.0f')}/{_num(p['p99'], '.0f')}/"
        f"{_num(p['max'], '.0f')} µs ({p['over_2ms']} over 2 ms) against the floor "
        f"{fl['p50']:.0f}/{fl['p99']:.0f}/{fl['max']:.0f} µs ({fl['over_2ms']} over 2 ms): p99 "
        f"×{_num(ratio, '.2f')}; state → command p50/p99 {_num(sent['p50'], '.0f')}/"
        f"{_num(sent['p99'], '.0f')} µs, taken after p99 {_num(taken['p99'], '.0f')} µs"
    )
    cpu = f["cpu_per_sim_s"]
    lines.append(
        "  CPU per simulated s, start-up included: "
        + ", ".join(f"{n} {v:.2f}" for n, v in cpu.items())
        + f"; wall {f['wall_s']:.1f} s"
    )
    if f.get("episode_cpu_per_sim_s"):
        lines.append(
            "  CPU per simulated s, the episode only: "
            + ", ".join(f"{n} {v:.2f}" for n, v in f["episode_cpu_per_sim_s"].items())
        )
    return "\n".join(lines)


def format_table(figures: list[dict]) -> str:
    """One row per run: the headline figures."""
    kinds = [f"{e['kind']}@{e['at_s']:g}" for e in (figures[0]["events"] if figures else [])]
    head = (
        "| run | complete | RTF | "
        + " | ".join(f"{k} [ms]" for k in kinds)
        + " | false alarms | resumed | no fresh cmd | age p50/p99/max | state→cmd p99 [µs] "
        "| period p99 / floor p99 [µs] | CPU / sim s: total, episode | other load | steal "
        "| probe: mj_step / wake [µs] |"
    )
    rows = [head, "|---" * (13 + len(kinds)) + "|"]
    for k, f in enumerate(figures, 1):
        lat = []
        for e in f["events"]:
            vs = e["vs_lockstep_ms"]
            lat.append(_num(e["latency_ms"], ".0f") + ("" if vs is None else f" ({vs:+.0f})"))
        resumed = "all" if all(e["resumed_s"] is not None for e in f["events"]) else "no"
        resumed += f", end {f['resumed']}"
        a, p, fl = f["command_age_ticks"], f["period_us"], f["floor_us"]
        share = f["no_fresh_share"]
        rows.append(
            f"| {k} | {f['complete']} | {_num(f['realtime_factor'], '.2f')} | "
            + " | ".join(lat)
            + f" | {f['false_alarms']} | {resumed} | "
            f"{_num(None if share is None else 100 * share, '.2f')} % | "
            f"{a['p50']}/{a['p99']}/{a['max']} | {_num(f['state_to_command_us']['p99'], '.0f')} | "
            f"{_num(p['p99'], '.0f')} / {fl['p99']:.0f} | "
            f"{f['cpu_per_sim_s'].get('total', float('nan')):.2f}, "
            f"{_num((f.get('episode_cpu_per_sim_s') or {}).get('total'), '.2f')} | "
            f"{f['other_load']:.0%} | "
            f"{f['steal']:.0%} | {_probe(f)} |"
        )
    return "\n".join(rows)


def _probe(f: dict) -> str:
    p = f.get("probe") or {}
    return f"{_num(p.get('mj_step_us'), '.1f')} / {_num(p.get('wake_us'), '.1f')}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 run of the demo cut to 14 s")
    parser.add_argument("--runs", type=int, default=5, help="realtime runs (default 5)")
    parser.add_argument("--scenario", default=str(DEMO), help="scenario TOML (default the demo)")
    parser.add_argument(
        "--duration", type=float, default=None, help="cut the scenario to this length [s]"
    )
    parser.add_argument(
        "--floor-s", type=float, default=10.0, help="bare pacing loop per run [s] (default 10)"
    )
    parser.add_argument("--no-lockstep", action="store_true", help="no lockstep reference episode")
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help=f"the realtime runs with ${ENV_RT_PRIORITY} = this (sim, controller, router under "
        "SCHED_FIFO; the floor too); default 0: the normal scheduler",
    )
    parser.add_argument("--json", default=None, metavar="OUT", help="also write the figures")
    parser.add_argument(
        "--record",
        action="store_true",
        help="every episode with the recorder (comply eval --record, into a temporary folder)",
    )
    args = parser.parse_args(argv)
    runs = 1 if args.quick else max(1, args.runs)
    duration = 14.0 if args.quick and args.duration is None else args.duration
    floor_s = min(args.floor_s, 4.0) if args.quick else args.floor_s
    lockstep_too = not args.no_lockstep
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    print(f"bench_realtime: {started}, load average {load_average()}", flush=True)
    load = OtherLoad().start()
    with tempfile.TemporaryDirectory(prefix="bench_realtime-") as tmp_name:
        tmp = Path(tmp_name)
        if args.record:
            RECORD.append(tmp / "recordings")
        scenario = cut_scenario(Path(args.scenario), duration, tmp)
        sim_s = load_scenario(scenario).duration_s
        print(
            f"{runs} realtime run(s) of {scenario.name} ({sim_s:g} s)"
            + (", after one lockstep reference" if lockstep_too else ""),
            flush=True,
        )
        lockstep = None
        if lockstep_too:
            ref = run_eval(scenario, "lockstep", tmp / "lockstep.json")
            lockstep = ref["evaluation"]
            print(
                f"lockstep reference: exit {ref['code']}, "
                + ", ".join(
                    f"{e['kind']} {_num(e['latency_ms'], '.0f')} ms"
                    for e in (lockstep or {}).get("events", [])
                )
                + f", other processes {ref['other_load']:.0%}",
                flush=True,
            )
        figures = []
        for k in range(1, runs + 1):
            probe = machine_probe()
            before = floor_half(floor_s, args.rt_priority)
            run = run_eval(scenario, "realtime", tmp / f"realtime-{k}.json", args.rt_priority)
            after = floor_half(floor_s, args.rt_priority)
            f = run_figures(run, np.concatenate([before, after]), sim_s, lockstep)
            f["probe"] = probe
            figures.append(f)
            print(format_run(k, f), flush=True)
            if run["log_tail"]:
                print(run["log_tail"], flush=True)
    print()
    print(format_table(figures))
    margin = [  # a "detection" before the onset is an alarm, not a detection of it
        0.0 <= e["latency_ms"] and e["vs_lockstep_ms"] <= LOCKSTEP_MARGIN_MS
        for f in figures
        for e in f["events"]
        if e["vs_lockstep_ms"] is not None
    ]
    if lockstep is not None and margin:
        print(
            f"detections within lockstep + {LOCKSTEP_MARGIN_MS:g} ms: {sum(margin)} of "
            f"{sum(len(f['events']) for f in figures)}"
        )
    other = load.text()
    print(other)
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "started": started,
                    "scenario": args.scenario,
                    "duration_s": sim_s,
                    "lockstep": None
                    if lockstep is None
                    else {
                        "events": lockstep.get("events"),
                        "false_alarms": lockstep.get("false_alarms"),
                        "resumed": lockstep.get("resumed"),
                    },
                    "runs": figures,
                    "other_load": load.share(),
                },
                indent=2,
            )
            + "\n"
        )
    return 0 if all(f["code"] == 0 for f in figures) else 1


if __name__ == "__main__":
    sys.exit(main())
