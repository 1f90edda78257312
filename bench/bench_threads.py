"""Threads bench: where a lockstep episode's CPU goes, per process and per thread.

Run: ``.venv/bin/python -m bench.bench_threads [--quick] [--duration S] [--rounds N]``.

One ``comply eval`` of the demo (``deploy/scenarios/demo.toml``, cut to ``--duration`` seconds
as bench_lockstep cuts it; eval's defaults: Bi-GRU detection every 11 ticks) with ``--verbose``.
The CPU time (user and system) of every thread of every process of the tree is read from
``/proc/<pid>/task/<tid>/stat`` when the sim logs its ``episode`` line (all services alive, the
first tick next) and again when it prints its ``EPISODE`` line (the last tick done), so
start-up and shutdown are left out; a thread that ends before that line (the sim's inbox
readers end when it closes its inboxes) counts with its last sample (every 0.1 s). Threads
are grouped by process and by kind: ``main`` (the service's loop: its own work and the Python
side of ``put`` and ``Inbox.recv``), ``python`` (other Python threads: the ``Inbox`` reader
threads; in ``eval`` the threads Zenoh runs the evaluation's subscriber callbacks on), and
Zenoh's runtime threads by name (``rx``, ``tx``, ``app``, ``acc``, ``net``; in ``sim`` they
are also the router's, which it hosts). Reported per round: CPU-s per
simulated second per process and kind, and the whole tree's (start-up included, from the reaped
children's rusage) beside the episode's.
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
from pathlib import Path

from bench.bench_lockstep import ROOT, _name, children_cpu_s, lane_env, process_tree, short_demo
from bench.osutil import die_with_parent
from bench.stats import OtherLoad, load_average

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
SAMPLE_S = 0.1
ZENOH_THREAD = re.compile(r"^(rx|tx|app|acc|net)-\d+$")


def _tree(root: int) -> set[int]:
    return process_tree(root)[0]


def snapshot(root: int) -> dict[tuple[int, int], tuple[str, str, float]]:
    """(pid, tid) → (process name, thread kind, CPU [s]) for every thread of the tree."""
    out = {}
    for pid in _tree(root):
        name = _name(pid, root)
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            try:
                with open(f"/proc/{pid}/task/{tid}/stat") as f:
                    text = f.read()
            except OSError:
                continue
            comm = text[text.index("(") + 1 : text.rindex(")")]
            fields = text[text.rindex(")") + 2 :].split()
            if int(tid) == pid:
                kind = "main"
            elif ZENOH_THREAD.match(comm):
                kind = comm.split("-")[0]
            else:
                kind = "python"
            out[(pid, int(tid))] = (name, kind, (int(fields[11]) + int(fields[12])) * TICK_S)
    return out


def run_once(duration_s: float, tmp: Path) -> dict:
    scenario = short_demo(ROOT, duration_s, tmp)
    c0 = children_cpu_s()
    proc = subprocess.Popen(
        [sys.executable, "-m", "comply", "eval", str(scenario), "--verbose",
         "--json", str(tmp / "evaluation.json")],
        cwd=ROOT, env=lane_env(ROOT), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, preexec_fn=die_with_parent,
    )  # fmt: skip
    start = end = None
    episode: dict = {}
    tail: list[str] = []
    seen: dict[tuple[int, int], tuple[str, str, float]] = {}
    during = threading.Event()
    done = threading.Event()

    def sample() -> None:  # threads that end before the EPISODE line (the inboxes' readers)
        while not done.wait(SAMPLE_S):
            if during.is_set():
                seen.update(snapshot(proc.pid))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    for line in proc.stdout:
        tail = [*tail[-40:], line]
        if start is None and re.search(r"^\[sim\s*\].* episode '.*': \d+ ticks", line):
            start = snapshot(proc.pid)
            during.set()
        if end is None and re.search(r"^\[sim\s*\] EPISODE ", line):
            during.clear()
            end = {**seen, **snapshot(proc.pid)}
            episode = json.loads(line.split("EPISODE", 1)[1])
    done.set()
    sampler.join()
    proc.wait()
    total = children_cpu_s() - c0
    if proc.returncode != 0 or start is None or end is None:
        raise RuntimeError(f"comply eval failed ({proc.returncode}): {''.join(tail)[-3000:]}")
    cpu: dict[tuple[str, str], float] = {}
    for key, (name, kind, c1) in end.items():
        c0_thread = start[key][2] if key in start else 0.0
        cpu[(name, kind)] = cpu.get((name, kind), 0.0) + c1 - c0_thread
    return {"cpu": cpu, "tree_s": total, "rtf": episode.get("realtime_factor")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 round of a 6-s episode")
    parser.add_argument("--duration", type=float, default=15.0, help="episode length [s]")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    duration, rounds = (6.0, 1) if args.quick else (args.duration, max(1, args.rounds))
    print(f"bench_threads: load average {load_average()}", flush=True)
    load = OtherLoad().start()
    runs = []
    for k in range(rounds):
        with tempfile.TemporaryDirectory(prefix="bench_threads-") as tmp:
            runs.append(run_once(duration, Path(tmp)))
        r = runs[-1]
        print(
            f"round {k + 1}: realtime factor {r['rtf']}, episode "
            f"{sum(r['cpu'].values()) / duration:.3f} CPU-s per simulated s, whole tree "
            f"{r['tree_s'] / duration:.3f} (start-up and shutdown included)",
            flush=True,
        )
    keys = sorted({k for r in runs for k in r["cpu"]})
    print(f"\nCPU-s per simulated second during the episode ({duration:g}-s demo), each round:")
    print("| process | threads | " + " | ".join(f"round {k + 1}" for k in range(rounds)) + " |")
    print("|---|---|" + "---|" * rounds)
    for name, kind in keys:
        cells = [r["cpu"].get((name, kind), 0.0) / duration for r in runs]
        if max(cells) >= 0.002:
            print(f"| {name} | {kind} | " + " | ".join(f"{c:.3f}" for c in cells) + " |")
    for name in sorted({n for n, _ in keys}):
        cells = [sum(v for (n, _), v in r["cpu"].items() if n == name) / duration for r in runs]
        print(f"| {name} | all | " + " | ".join(f"{c:.3f}" for c in cells) + " |")
    print(load.text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
