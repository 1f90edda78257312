"""Lockstep bench: what a lockstep episode with detection costs in CPU and wall time, per process.

Run: ``.venv/bin/python -m bench.bench_lockstep [--quick] [--rounds N] [--duration S]
[--against REF | --tree NAME=DIR ... | --env-lane NAME:VAR=VALUE ...] [--part episode,idle]
[--record]``.

A lockstep episode stops the sim at every decision tick (every 11 ticks at the default
90.9 Hz) until the supervisor has judged the predictor's score of that tick; meanwhile the sim
waits for the supervisor's status, the controller for the next state and the predictor for the
next telemetry. How they wait is what this bench is for: a waiting loop that polls burns CPU
that the scoring and the simulation need on 2 cores.

Lanes: the current tree, and with ``--against REF`` also REF's tree (``git archive`` into a
temporary folder); or the folders given by ``--tree NAME=DIR`` (each a copy of the project;
the same venv runs them all, with the folder as working directory and ``PYTHONPATH``). The
lanes alternate round by round (A B A B ...), so a change in the machine's load hits them
alike. ``--env-lane NAME:VAR=VALUE ...`` adds a lane of the current tree with those
environment variables (e.g. ``COMPLY_CPUS=1``: docs/eval.md, "CPUs"); ``--record`` runs every
episode with the recorder (``comply eval --record``), whose CPU then is a column of its own.

Parts:

- ``episode``: ``comply eval`` of the demo (``deploy/scenarios/demo.toml``: slope, sine force;
  a collision at 10 s, a hand block at 20 s, a drag at 30 s), cut to ``--duration`` seconds
  (default the whole 40 s), with eval's defaults (Bi-GRU detection with the shipped models,
  every 11 ticks). Reported per lane (median over its rounds, and each round): the wall time of
  the whole ``comply eval`` (set-up included), the episode's realtime factor, the CPU time of
  the whole process tree per simulated second (exact: the rusage of the reaped children) and per
  process (``eval`` itself, the sim with the router it hosts, controller, predictor,
  supervisor: ``/proc/<pid>/stat`` sampled every 0.1 s, so the last < 0.1 s of each process
  is missing), the predictor's time per score, and the tree's context switches per simulated
  second (voluntary: a thread that blocked, each a hop of the pipeline's wake-ups; involuntary:
  a thread preempted; the rusage of the reaped children: counts that a slower or faster machine
  does not change as it changes times). A lockstep episode's results do not depend
  on timing: the bench checks that every run of every lane gave the same evaluation (timings
  left out).
- ``idle``: router, controller, predictor (the eval's models) and supervisor (the demo) started
  as processes with nothing to do: no sim publishes states. Once all are alive, the share of a
  core each uses over ``--idle-s`` seconds (default 5; ``/proc/<pid>/stat``) and how often its
  threads wake up (voluntary context switches, ``/proc/<pid>/task/*/status``): on a loaded
  machine a polling loop's sleeps stretch and its CPU share falls, its wake-ups tell it anyway.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.osutil import die_with_parent
from bench.stats import OtherLoad, load_average

ROOT = Path(__file__).resolve().parent.parent
DEMO = Path("deploy") / "scenarios" / "demo.toml"
SERVICES = ("eval", "router", "sim", "controller", "predictor", "supervisor", "recorder")
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
SAMPLE_S = 0.1
IDLE_SERVICES = ("controller", "predictor", "supervisor")
TIMING_KEYS = ("loop", "realtime_factor", "wall_s", "recording")


def short_demo(lane: Path, duration_s: float, out_dir: Path) -> Path:
    """The lane's demo scenario cut to ``duration_s`` [s] (disturbances that would not end
    within it dropped)."""
    text = (lane / DEMO).read_text(encoding="utf-8")
    text = re.sub(r"^duration_s = .*$", f"duration_s = {duration_s}", text, count=1, flags=re.M)
    blocks = text.split("[[disturbances]]")
    keep = [blocks[0]]
    for block in blocks[1:]:
        at = re.search(r"^at_s = ([0-9.]+)", block, flags=re.M)
        length = re.search(r"^duration_s = ([0-9.]+)", block, flags=re.M)
        if at and length and float(at.group(1)) + float(length.group(1)) <= duration_s:
            keep.append(block)
    path = out_dir / "demo.toml"
    path.write_text("[[disturbances]]".join(keep), encoding="utf-8")
    return path


def baseline_tree(ref: str, out_dir: Path) -> Path:
    """REF's tree from ``git archive``, unpacked into ``out_dir``."""
    out_dir.mkdir(parents=True)
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", ref],
        capture_output=True,
        check=False,
    )
    if archive.returncode != 0:
        raise SystemExit(f"--against {ref!r}: git archive failed: {archive.stderr.decode()}")
    subprocess.run(["tar", "-x", "-C", str(out_dir)], input=archive.stdout, check=True)
    return out_dir


# --------------------------------------------------------------------------- processes


def _stat(pid: int) -> tuple[int, float] | None:
    """(parent pid, user + system CPU [s]) of ``pid``, None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            text = f.read()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return int(fields[1]), (int(fields[11]) + int(fields[12])) * TICK_S


def process_tree(root: int) -> tuple[set[int], dict[int, float]]:
    """The pids of ``root`` and every process under it, and the CPU time [s] of each process
    that was read (``/proc/<pid>/stat``)."""
    parents: dict[int, int] = {}
    times: dict[int, float] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (st := _stat(int(entry))) is not None:
            parents[int(entry)], times[int(entry)] = st
    tree, grew = {root}, True
    while grew:
        grew = False
        for pid, ppid in parents.items():
            if ppid in tree and pid not in tree:
                tree.add(pid)
                grew = True
    return tree, times


def _sleeps(pid: int) -> int:
    """Voluntary context switches of every thread of ``pid`` so far: each is a sleep or a
    blocking wait, so their rate is how often the process wakes up (0 if it is gone)."""
    total = 0
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return 0
    for tid in tasks:
        try:
            with open(f"/proc/{pid}/task/{tid}/status") as f:
                for line in f:
                    if line.startswith("voluntary_ctxt_switches:"):
                        total += int(line.split()[1])
        except OSError:
            continue
    return total


def _name(pid: int, root: int) -> str:
    """The service a process of the tree is (``python -m services NAME``), or ``eval``."""
    if pid == root:
        return "eval"
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = f.read().split(b"\0")
    except OSError:
        return "?"
    for i, a in enumerate(argv[:-1]):
        if a == b"services":  # a child between fork and exec still has eval's command line
            return argv[i + 1].decode(errors="replace")
    return "?"


class TreeCpu:
    """CPU time per process of the tree under ``root``, sampled every ``SAMPLE_S``."""

    def __init__(self, root: int) -> None:
        self.root = root
        self.cpu: dict[int, tuple[str, float]] = {}
        self._lock = threading.Lock()  # the sampling thread and mark()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        with self._lock:
            self._sample_locked()

    def _sample_locked(self) -> None:
        tree, times = process_tree(self.root)
        for pid in tree & times.keys():
            name = self.cpu[pid][0] if pid in self.cpu else "eval"
            # Forked, maybe not exec'd yet (eval's command line), or read while exec'ing (an
            # empty one, "?"): look again.
            if name in ("eval", "?") and pid != self.root:
                name = _name(pid, self.root)
            self.cpu[pid] = (name, times[pid])

    def _run(self) -> None:
        while not self._done.wait(SAMPLE_S):
            self._sample()

    def mark(self) -> dict[str, float]:
        """CPU [s] per service name now (a sample taken at once)."""
        with self._lock:
            self._sample_locked()
            return self._totals()

    def _totals(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for name, cpu in self.cpu.values():
            out[name] = out.get(name, 0.0) + cpu
        return out

    def stop(self) -> dict[str, float]:
        """CPU [s] per service name (the last sample of each of its processes, summed)."""
        self._done.set()
        self._thread.join()
        return self._totals()


def lane_env(lane: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(lane), "PYTHONUNBUFFERED": "1"}


def children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def children_switches() -> tuple[int, int]:
    """Voluntary and involuntary context switches of the waited-for descendants: a count of
    the tree's thread hops and preemptions that the machine's speed does not change."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_nvcsw, ru.ru_nivcsw


# --------------------------------------------------------------------------- episode


RECORD: list[Path] = []
"""``--record``: the folder the episodes record into (each its own), when given."""


def run_episode(lane: Path, scenario: Path, out: Path, extra_env: dict | None = None) -> dict:
    """One ``comply eval`` in ``lane`` (with ``extra_env`` in its environment; with the
    recorder under ``--record``); its evaluation, wall time and CPU per process."""
    c0, t0, sw0 = children_cpu_s(), time.monotonic(), children_switches()
    record = ["--record", str(RECORD[0] / out.stem)] if RECORD else []
    cli = "comply" if (lane / "comply" / "cli.py").is_file() else "services"  # an older tree's
    proc = subprocess.Popen(
        [sys.executable, "-m", cli, "eval", str(scenario), "--json", str(out), *record],
        cwd=lane,
        env={**lane_env(lane), **(extra_env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=die_with_parent,
    )
    sampler = TreeCpu(proc.pid)
    stdout, stderr = proc.communicate()
    wall = time.monotonic() - t0
    per_process = sampler.stop()
    total = children_cpu_s() - c0
    voluntary, involuntary = (b - a for a, b in zip(sw0, children_switches(), strict=True))
    if proc.returncode != 0:
        raise RuntimeError(f"comply eval failed ({proc.returncode}): {(stdout + stderr)[-3000:]}")
    report = json.loads(out.read_text(encoding="utf-8"))
    report["wall_s"] = wall
    report["cpu_s"] = {"total": total, **per_process}
    report["switches"] = {"voluntary": voluntary, "involuntary": involuntary}
    return report


def outcome(report: dict) -> str:
    """The evaluation without its timings, as canonical JSON: equal for equal episodes."""
    kept = {k: v for k, v in report.items() if k not in (*TIMING_KEYS, "cpu_s", "switches")}
    if kept.get("recording"):  # its path differs from run to run
        kept["recording"] = {k: v for k, v in kept["recording"].items() if k != "path"}
    if "predictor" in kept:
        kept["predictor"] = {k: v for k, v in kept["predictor"].items() if k != "compute_us"}
    return json.dumps(kept, sort_keys=True)


def episode_rows(runs: list[dict], sim_s: float) -> dict:
    """Medians over a lane's rounds (and the per-round values of the headline figures)."""

    def med(values):
        values = [v for v in values if v is not None]
        return float(np.median(values)) if values else float("nan")

    names = [n for n in ("total", *SERVICES) if any(n in r["cpu_s"] for r in runs)]
    return {
        "wall_s": med([r["wall_s"] for r in runs]),
        "wall_each": [r["wall_s"] for r in runs],
        "realtime_factor": med([r["realtime_factor"] for r in runs]),
        "rtf_each": [r["realtime_factor"] for r in runs],
        "cpu_per_sim_s": {n: med([r["cpu_s"].get(n, 0.0) / sim_s for r in runs]) for n in names},
        "total_each": [r["cpu_s"]["total"] / sim_s for r in runs],
        "voluntary_per_sim_s": med([r["switches"]["voluntary"] / sim_s for r in runs]),
        "involuntary_per_sim_s": med([r["switches"]["involuntary"] / sim_s for r in runs]),
        "score_p50_us": med(
            [r.get("predictor", {}).get("compute_us", {}).get("p50") for r in runs]
        ),
    }


LANE_ENV: dict[str, dict[str, str]] = {}
"""The environment variables of each ``--env-lane`` (by lane name)."""


def parse_env_lane(spec: str) -> tuple[str, dict[str, str]]:
    """``NAME:VAR=VALUE VAR=VALUE ...`` as the lane's name and its variables (none after the
    colon: the environment as it is)."""
    name, sep, rest = spec.partition(":")
    pairs = [p.partition("=") for p in rest.split()]
    if not sep or not name or any(not k or not eq for k, eq, _ in pairs):
        raise ValueError(f"--env-lane {spec!r}: expected NAME:VAR=VALUE [VAR=VALUE ...]")
    return name, {k: v for k, _, v in pairs}


def episode_part(lanes: dict[str, Path], rounds: int, duration_s: float, tmp: Path) -> bool:
    print(f"episode: {rounds} round(s) of a {duration_s:g}-s lockstep demo per lane", flush=True)
    runs: dict[str, list[dict]] = {name: [] for name in lanes}
    scenarios = {}
    for name, lane in lanes.items():
        d = tmp / f"scenario-{len(scenarios)}"
        d.mkdir()
        scenarios[name] = short_demo(lane, duration_s, d)
    for k in range(rounds):
        for i, (name, lane) in enumerate(lanes.items()):
            r = run_episode(lane, scenarios[name], tmp / f"eval-{k}-{i}.json", LANE_ENV.get(name))
            runs[name].append(r)
            cpu = r["cpu_s"]
            print(
                f"  round {k + 1} {name}: wall {r['wall_s']:.1f} s, realtime factor "
                f"{r['realtime_factor']:.3f}, CPU {cpu['total'] / duration_s:.2f} s per sim s ("
                + ", ".join(f"{n} {cpu[n] / duration_s:.2f}" for n in SERVICES if n in cpu)
                + ")",
                flush=True,
            )
    rows = {name: episode_rows(rs, duration_s) for name, rs in runs.items()}
    names = [n for n in ("total", *SERVICES) if any(n in r["cpu_per_sim_s"] for r in rows.values())]
    print("\nCPU [s per simulated s], wall [s], medians over the rounds:")
    print(
        "| lane | wall | realtime factor | "
        + " | ".join(f"CPU {n}" for n in names)
        + " | score p50 [µs] | context switches per sim s, voluntary / involuntary |"
    )
    print("|---" * (len(names) + 5) + "|")
    for name, s in rows.items():
        print(
            f"| {name} | {s['wall_s']:.1f} | {s['realtime_factor']:.3f} | "
            + " | ".join(f"{s['cpu_per_sim_s'].get(n, 0.0):.2f}" for n in names)
            + f" | {s['score_p50_us']:.0f} | {s['voluntary_per_sim_s']:.0f} / "
            f"{s['involuntary_per_sim_s']:.0f} |"
        )
    for name, s in rows.items():
        print(
            f"{name}: wall each round "
            + ", ".join(f"{w:.1f}" for w in s["wall_each"])
            + " s; realtime factor "
            + ", ".join(f"{x:.3f}" for x in s["rtf_each"])
            + "; CPU total per sim s "
            + ", ".join(f"{x:.2f}" for x in s["total_each"])
        )
    if len(rows) == 2:
        (a, sa), (b, sb) = rows.items()
        print(
            f"ratio {b} / {a}: wall {sb['wall_s'] / sa['wall_s']:.2f}, CPU per sim s "
            f"{sb['cpu_per_sim_s']['total'] / sa['cpu_per_sim_s']['total']:.2f}"
        )
    every = [(name, k, r) for name, rs in runs.items() for k, r in enumerate(rs)]
    outcomes = {outcome(r) for _, _, r in every}
    same = len(outcomes) == 1
    print(
        "evaluations (timings left out): "
        + ("the same in every run" if same else f"DIFFER: {len(outcomes)} distinct")
    )
    if not same:
        first_name, _, first = every[0]
        ref = json.loads(outcome(first))
        for name, k, r in every[1:]:
            other = json.loads(outcome(r))
            keys = sorted(k2 for k2 in ref.keys() | other.keys() if ref.get(k2) != other.get(k2))
            for key in keys:
                print(
                    f"  {name} round {k + 1} vs {first_name} round 1, {key}: "
                    f"{json.dumps(other.get(key))[:300]} vs {json.dumps(ref.get(key))[:300]}"
                )
    return same


# --------------------------------------------------------------------------- idle


def idle_once(lane: Path, idle_s: float, tmp: Path) -> dict[str, float]:
    """Router, controller, predictor and supervisor of ``lane`` with nothing to do; the share
    of a core each used over ``idle_s`` [s] once all were alive."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:  # a free loopback port
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = {**lane_env(lane), "COMPLY_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}"}
    env.pop("COMPLY_ZENOH_CREDENTIALS", None)
    env.pop("ZENOH_CONFIG", None)
    scenario = short_demo(lane, 40.0, tmp)
    argv = {
        "router": ["--listen", f"tcp/127.0.0.1:{port}"],
        "controller": ["--controller", "adaptive"],
        "predictor": ["--models", "wipe,recovery", "--models-dir", "models"],
        "supervisor": ["--scenario", str(scenario)],
    }
    procs: dict[str, subprocess.Popen] = {}
    try:
        for name, args in argv.items():
            with open(tmp / f"{name}.log", "w") as log:
                procs[name] = subprocess.Popen(
                    [sys.executable, "-m", "services", name, *args],
                    cwd=lane,
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    preexec_fn=die_with_parent,
                )
            if name == "router":
                time.sleep(1.0)
        watcher = subprocess.run(  # the lane's own tools: its liveliness keys
            [
                sys.executable,
                "-c",
                "import sys; from common.keys import Keys; from common.transport import "
                "open_session, embedded_config, wait_for_services; "
                "s = open_session(embedded_config()); "
                f"wait_for_services(s, Keys(), {list(IDLE_SERVICES)!r}, 120.0); s.close()",
            ],
            cwd=lane,
            env=env,
            capture_output=True,
            text=True,
        )
        if watcher.returncode != 0:
            dead = {n: p.poll() for n, p in procs.items()}
            raise RuntimeError(f"idle services did not come up: {watcher.stderr[-2000:]} {dead}")
        time.sleep(2.0)  # past the start-up (the controller's task query, the first puts)
        c0 = {n: _stat(p.pid) for n, p in procs.items()}
        s0 = {n: _sleeps(p.pid) for n, p in procs.items()}
        w0 = time.monotonic()
        time.sleep(idle_s)
        c1 = {n: _stat(p.pid) for n, p in procs.items()}
        s1 = {n: _sleeps(p.pid) for n, p in procs.items()}
        wall = time.monotonic() - w0
        if dead := [n for n, p in procs.items() if p.poll() is not None]:
            raise RuntimeError(f"{', '.join(dead)} exited while idle")
        return {n: ((c1[n][1] - c0[n][1]) / wall, (s1[n] - s0[n]) / wall) for n in procs}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(2)
        for p in procs.values():
            try:
                p.wait(10.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def idle_part(lanes: dict[str, Path], rounds: int, idle_s: float, tmp: Path) -> None:
    print(f"idle: {rounds} round(s) of {idle_s:g} s per lane", flush=True)
    shares: dict[str, list[dict[str, tuple[float, float]]]] = {name: [] for name in lanes}
    for k in range(rounds):
        for i, (name, lane) in enumerate(lanes.items()):
            d = tmp / f"idle-{k}-{i}"
            d.mkdir()
            s = idle_once(lane, idle_s, d)
            shares[name].append(s)
            print(
                f"  round {k + 1} {name}: "
                + ", ".join(
                    f"{n} {cpu:.1%} ({wakes:.0f} wake-ups/s)" for n, (cpu, wakes) in s.items()
                ),
                flush=True,
            )
    cols = ("router", *IDLE_SERVICES)
    print(
        f"\nshare of a core used while idle over {idle_s:g} s, and wake-ups per second (voluntary "
        "context switches of all threads), medians over the rounds:"
    )
    print("| lane | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for name, ss in shares.items():
        cells = []
        for c in cols:
            cpu = np.median([s[c][0] for s in ss])
            wakes = np.median([s[c][1] for s in ss])
            cells.append(f"{cpu:.1%}, {wakes:.0f}/s")
        print(f"| {name} | " + " | ".join(cells) + " |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 round, a 14-s episode, 3 s idle")
    parser.add_argument("--rounds", type=int, default=2, help="rounds per lane (default 2)")
    parser.add_argument("--duration", type=float, default=40.0, help="episode length [s]")
    parser.add_argument("--idle-s", type=float, default=5.0, help="idle measurement [s]")
    parser.add_argument("--part", default="episode,idle", help="episode, idle (default both)")
    parser.add_argument("--against", default=None, help="also run REF's tree (git archive)")
    parser.add_argument(
        "--tree",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="a lane: a copy of the project in DIR (repeat; replaces the current tree)",
    )
    parser.add_argument(
        "--env-lane",
        action="append",
        default=[],
        metavar="NAME:VAR=VALUE ...",
        help="a lane: the current tree with these environment variables, e.g. "
        "'pinned:COMPLY_RT_CPUS=1 COMPLY_CPUS=0' (repeat; 'plain:' for none)",
    )
    parser.add_argument(
        "--record",
        action="store_true",
        help="every episode with the recorder (comply eval --record, into a temporary folder)",
    )
    args = parser.parse_args(argv)
    rounds = 1 if args.quick else max(1, args.rounds)
    duration = 14.0 if args.quick else args.duration
    idle_s = 3.0 if args.quick else args.idle_s
    parts = [p for p in args.part.split(",") if p]
    if unknown := set(parts) - {"episode", "idle"}:
        parser.error(f"unknown part {', '.join(sorted(unknown))}")
    print(f"bench_lockstep: load average {load_average()}", flush=True)
    load = OtherLoad().start()
    same = True
    with tempfile.TemporaryDirectory(prefix="bench_lockstep-") as tmp_name:
        tmp = Path(tmp_name)
        if args.record:
            RECORD.append(tmp / "recordings")
        lanes: dict[str, Path] = {}
        if args.against:
            lanes[args.against] = baseline_tree(args.against, tmp / "baseline")
        for spec in args.tree:
            name, _, folder = spec.partition("=")
            if not folder or not (Path(folder) / "services").is_dir():
                parser.error(f"--tree {spec!r}: expected NAME=DIR with DIR a copy of the project")
            lanes[name] = Path(folder).resolve()
        for spec in args.env_lane:
            try:
                name, env = parse_env_lane(spec)
            except ValueError as exc:
                parser.error(str(exc))
            lanes[name], LANE_ENV[name] = ROOT, env
        if not args.tree and not args.env_lane:
            lanes["current"] = ROOT
        if "episode" in parts:
            same = episode_part(lanes, rounds, duration, tmp)
        if "idle" in parts:
            idle_part(lanes, rounds, idle_s, tmp)
    print(load.text())
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
