"""Recorder CPU bench: CPU seconds the recorder takes per simulated second of a 1 kHz stream.

Run: ``.venv/bin/python -m bench.bench_recorder_cpu [--quick] [--duration S] [--rate R,...]
[--rounds N] [--against REF] [--part stream,eval] [--eval-duration S]``.

Part ``stream`` (the default). A Zenoh router in this process, the recorder (``python -m
services recorder``) as its own process, and this process publishing a synthetic episode: an
``EpisodeEvent`` "start", then per tick a State, a Telemetry and a Command
(``tests/support/synthetic.py``; no sim, no controller), one tick every ``1 ms / R`` of wall time
(``--rate``: 1 is realtime; a lockstep episode on a loaded machine runs at a fraction of it),
then an "end". The same episode goes to the recorder of this tree and, with ``--against
REF``, to the recorder of git REF (its tree from ``git archive``), interleaved: new, REF,
new, REF, ... for ``--rounds`` rounds per rate.

idle      the recorder's CPU share of one core over ``IDLE_S`` with nothing published (after
          its start-up), before the episode.
CPU/sim s the recorder's user + system time, its children's included (the joiner that appends
          the segments to ``recording.rrd``), from the "start" event to ``recording.rrd`` on
          disk (the close included), divided by the simulated seconds published (ticks / 1000).
stream    the same without the close: from the "start" to the last tick published.
recorded  states in the file against the ticks published (every one must be there).
threads   (``--threads``) the stream's CPU per simulated second split by thread of the
          recorder (``/proc/<pid>/task/*/stat``: ``main`` is the loop, ``python`` its other
          Python threads, the inbox's reader; Zenoh's and Rerun's by their names) and its
          children (the joiner), summed by name.

Part ``eval``: the recorder in the whole pipeline, as the issue's figure was taken: a lockstep
``comply eval --record`` of the demo (``deploy/scenarios/demo.toml``) cut to
``--eval-duration`` seconds (``bench_lockstep.short_demo``), in this tree and in REF's,
interleaved. The recorder's CPU (its joiner included: waited for, it is in the recorder's
children's time) is sampled every 0.1 s from its start to its exit (start-up and close
included), per simulated second; beside it the episode's realtime factor.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench.bench_recorder import CLK_TCK
from bench.bench_recorder_memory import Feed, archive, children
from bench.stats import OtherLoad, load_average
from common.keys import Keys
from common.transport import (
    ENV_CONFIG,
    ENV_CONNECT,
    free_port,
    open_session,
    router_config,
    wait_for_services,
)

REPO = Path(__file__).resolve().parent.parent
IDLE_S = 3.0
SCENARIO = "bench-memory"  # Feed's episode name


def cpu_tree_s(pid: int) -> float:
    """User + system CPU time of a process, all its threads, and its waited-for children, plus
    that of its living children [s] (``/proc/<pid>/stat``)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    total = sum(int(x) for x in fields[11:15]) / CLK_TCK  # utime, stime, cutime, cstime
    for child in children(pid):
        try:
            with open(f"/proc/{child}/stat") as f:
                cf = f.read().rsplit(")", 1)[1].split()
            total += sum(int(x) for x in cf[11:15]) / CLK_TCK
        except OSError:  # it just ended (then it is in cutime once waited for)
            pass
    return total


def run(duration_s: float, rate: float, root: Path = REPO) -> dict:
    """One episode of ``duration_s`` simulated seconds at ``rate`` × realtime into the recorder
    of the tree ``root``; its CPU figures."""
    keys = Keys()
    port = free_port()
    session = open_session(router_config(f"tcp/127.0.0.1:{port}"))
    with tempfile.TemporaryDirectory(prefix="bench-recorder-cpu-") as tmp:
        out = Path(tmp) / "runs"
        env = {k: v for k, v in os.environ.items()
               if k not in (ENV_CONFIG, "COMPLY_ZENOH_CREDENTIALS")}  # fmt: skip
        env.update({ENV_CONNECT: f"tcp/127.0.0.1:{port}", "PYTHONUNBUFFERED": "1"})
        cmd = [sys.executable, "-m", "services", "recorder", "--out", str(out)]
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=root
        )
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
        reader.start()
        feed = Feed(session, keys, period_s=1e-3 / rate)
        ticks = round(duration_s * 1000)
        try:
            wait_for_services(session, keys, ["recorder"], 180.0)
            time.sleep(1.0)  # the rest of its start-up
            i0, ci0 = time.monotonic(), cpu_tree_s(proc.pid)
            time.sleep(IDLE_S)
            idle = (cpu_tree_s(proc.pid) - ci0) / (time.monotonic() - i0)
            c0, th0 = cpu_tree_s(proc.pid), thread_cpu_s(proc.pid)
            feed.event("start")
            feed.start(ticks)
            feed.wait()
            c_stream, th1 = cpu_tree_s(proc.pid), thread_cpu_s(proc.pid)
            feed.event("end", "completed")
            rrd = out / SCENARIO / "recording.rrd"
            t_end = time.monotonic()
            while not rrd.is_file() and time.monotonic() - t_end < 600:
                time.sleep(0.05)
            time.sleep(0.5)  # the joiner waited for, recording.json written
            c1 = cpu_tree_s(proc.pid)
            proc.send_signal(2)
            proc.wait(120)
            reader.join(5)
        finally:
            if proc.poll() is None:
                proc.kill()
            session.close()
        summary = json.loads((out / SCENARIO / "recording.json").read_text())
    sim_s = feed.tick / 1000
    return {
        "rate": rate,
        "idle_share": idle,
        "cpu_per_sim_s": (c1 - c0) / sim_s,
        "stream_per_sim_s": (c_stream - c0) / sim_s,
        "states": summary["messages"].get("state", 0),
        "ticks": feed.tick,
        "ok": any(x.startswith("RECORDER {") for x in lines),
        "threads": {n: (c - th0.get(n, 0.0)) / sim_s for n, c in th1.items()},
    }


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU time [s] of each thread of ``pid`` (``main`` for the main thread, others by their
    name, summed by name) and of its living children (``children``)."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except OSError:
            continue
        name = "main" if task.name == str(pid) else text[text.index("(") + 1 : text.rindex(")")]
        fields = text.rsplit(")", 1)[1].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / CLK_TCK
    out["children"] = cpu_tree_s(pid) - sum(out.values())  # living and waited-for children
    return out


def _recorder_pid(root: int) -> int | None:
    """The ``python -m services recorder`` process under ``root``, if it runs."""
    from bench.bench_lockstep import _name, process_tree

    tree = process_tree(root)[0]
    return next((pid for pid in tree - {root} if _name(pid, root) == "recorder"), None)


def eval_run(lane: Path, duration_s: float, tmp: Path) -> dict:
    """One lockstep ``comply eval --record`` of the demo cut to ``duration_s`` in ``lane``."""
    from bench.bench_lockstep import die_with_parent, lane_env, short_demo

    out = Path(tempfile.mkdtemp(dir=tmp))
    scenario = short_demo(lane, duration_s, out)
    cmd = [sys.executable, "-m", "comply", "eval", str(scenario), "--json", str(out / "e.json")]
    proc = subprocess.Popen(
        [*cmd, "--record", str(out / "runs")],
        cwd=lane,
        env=lane_env(lane),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=die_with_parent,
    )
    result: dict = {"recorder_s": 0.0}

    def sample() -> None:
        pid = None
        while proc.poll() is None:
            pid = pid or _recorder_pid(proc.pid)
            if pid is not None:
                try:
                    result["recorder_s"] = cpu_tree_s(pid)
                except OSError:  # it exited
                    pid = None
            time.sleep(0.1)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    stdout, stderr = proc.communicate()
    sampler.join()
    if proc.returncode != 0:
        raise RuntimeError(f"comply eval failed ({proc.returncode}): {(stdout + stderr)[-3000:]}")
    report = json.loads((out / "e.json").read_text(encoding="utf-8"))
    return {
        "cpu_per_sim_s": result["recorder_s"] / duration_s,
        "realtime_factor": report.get("realtime_factor"),
    }


def format_row(label: str, r: dict) -> str:
    """One run as a table row."""
    return (
        f"| {label} | {r['rate']:g} | {r['idle_share']:.1%} | {r['cpu_per_sim_s']:.3f} | "
        f"{r['stream_per_sim_s']:.3f} | {r['states']} / {r['ticks']} |"
    )


HEADER = (
    "| recorder | rate [× realtime] | idle [% of a core] | CPU per sim s [s] | stream only [s] "
    "| states recorded / ticks |\n|---|---|---|---|---|---|"
)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short episodes (10 s), 1 round")
    parser.add_argument("--duration", type=float, default=None, help="simulated seconds [s]")
    parser.add_argument("--rate", default="1,0.36", help="ticks per ms of wall time (1: realtime)")
    parser.add_argument("--rounds", type=int, default=None, help="rounds per rate (default 3)")
    parser.add_argument("--against", default=None, help="also run the recorder of git REF")
    parser.add_argument("--part", default="stream", help="stream, eval or both (stream,eval)")
    parser.add_argument("--threads", action="store_true", help="the stream's CPU by thread")
    parser.add_argument(
        "--eval-duration", type=float, default=None, help="demo cut for part eval [s] (40)"
    )
    args = parser.parse_args(argv)
    parts = set(args.part.split(","))
    duration_s = args.duration or (10.0 if args.quick else 30.0)
    rounds = args.rounds or (1 if args.quick else 3)
    rates = [float(x) for x in args.rate.split(",")]
    print(
        f"bench_recorder_cpu: {duration_s:g} simulated s per episode, rates {rates}, "
        f"{rounds} round(s); load average {load_average()}",
        flush=True,
    )
    load = OtherLoad().start()
    results: dict[tuple[str, float], list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-recorder-ref-") as tmp:
        trees = [("this tree", REPO)]
        if args.against:
            (Path(tmp) / "ref").mkdir()
            trees.append((args.against, archive(args.against, Path(tmp) / "ref")))
        if "stream" in parts:
            print(HEADER, flush=True)
            for rate in rates:
                for _ in range(rounds):
                    for label, root in trees:
                        r = run(duration_s, rate, root)
                        results.setdefault((label, rate), []).append(r)
                        print(format_row(label, r), flush=True)
                        if args.threads:
                            split = sorted(r["threads"].items(), key=lambda kv: -kv[1])
                            text = ", ".join(f"{n} {c:.3f}" for n, c in split if c >= 0.0005)
                            print(f"|   by thread [s per sim s]: {text} |||||", flush=True)
        if "eval" in parts:
            eval_s = args.eval_duration or (10.0 if args.quick else 40.0)
            print(f"\neval: lockstep comply eval --record of the demo cut to {eval_s:g} s")
            print("| recorder | realtime factor | recorder CPU per sim s [s] |\n|---|---|---|")
            for _ in range(rounds):
                for label, root in trees:
                    e = eval_run(root, eval_s, Path(tmp))
                    print(
                        f"| {label} | {e['realtime_factor']:.3f} | {e['cpu_per_sim_s']:.3f} |",
                        flush=True,
                    )
    if args.against and "stream" in parts:
        for rate in rates:
            new = statistics.median(r["cpu_per_sim_s"] for r in results[("this tree", rate)])
            old = statistics.median(r["cpu_per_sim_s"] for r in results[(args.against, rate)])
            print(
                f"rate {rate:g}: median CPU per simulated second {old:.3f} s ({args.against}) → "
                f"{new:.3f} s (this tree): {old / new:.1f}× less"
            )
    print(load.text())


if __name__ == "__main__":
    main()
