"""Recorder bench: how far the recorder lags behind a realtime episode, and what CPU it takes.

Run: ``.venv/bin/python -m bench.bench_recorder [--quick] [--duration S] [--flush 0.1,0.5]``.

One realtime episode per batching period (``--flush``, the recorder's ``--flush-s``), one after
the other: router, sim (``--mode realtime``, flat surface, 10 N, a collision at half time),
controller (``adaptive``), supervisor and recorder as separate OS processes over Zenoh,
started by :class:`comply.launcher.launcher.Launcher`. The sim waits for the recorder, so it
records from tick 0.

lag       per recorded State and Telemetry: the wall time when the recorder handed it to Rerun
          (``send_columns`` at a flush) minus the message's ``t_wall`` (stamped when it was
          built, just before publication). In realtime sim time runs with the wall clock, so
          this is how far the recording trails sim time; it includes up to one batching period
          by design. From the recorder's own ``recording.json``.
CPU       the recorder process's user + system time (``/proc/<pid>/stat``, all its threads:
          Python loop, Zenoh, Rerun's encoder and file writer) over the episode, as a share of
          one core; also the largest share over one 1-s window. Sampled from the first state to
          the sim's exit; start-up (imports, the arm model) and the final close are not in it.
close     from the stop signal (SIGINT, as the launcher sends when the sim has exited) to the
          recorder's exit: the last samples, flush, footer, rename.
recorded  states in the file against the sim's ticks, and the messages the recorder counted
          as lost before it (sequence gaps: Zenoh dropped them, see docs/recorder.md).

losses    (``--part losses``) what Zenoh's congestion control does to a 1 kHz stream: a
          publisher process puts 8000 express samples of 600 B at 1 kHz, a subscriber process
          (a ring, drained every 1 ms) counts what arrives, both peers of the embedded config
          on a router. The publisher's ``wait_before_drop`` once at Zenoh's default (1 ms: a
          sample for a link whose queue is still full after 1 ms is dropped), once at 50 ms,
          interleaved over ``--rounds`` rounds; the subscriber and the router keep the
          embedded config's (``common.transport.WAIT_BEFORE_DROP_US``). Nothing stalls the
          subscriber on purpose.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import signal
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.bench_loop_jitter import realtime_scenario, summary_line
from bench.osutil import spawn, start_router, stop
from bench.stats import OtherLoad, load_average
from common.transport import free_port
from comply.launcher.launcher import Launcher, LaunchPlan

CLK_TCK = os.sysconf("SC_CLK_TCK")
AWAIT = "controller,supervisor,recorder"  # the sim starts once all three are alive

COLLISION = """
[[disturbances]]
kind = "collision"
at_s = {at_s}
duration_s = 2.5
size_m = 0.04
lead_s = 0.3
"""


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process, all threads [s] (``/proc/<pid>/stat``)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime (fields 14, 15)


def record_episode(duration_s: float, flush_s: float, scene_hz: float = 30.0) -> dict:
    """One realtime episode with the recorder; its lag, CPU and counts."""
    with tempfile.TemporaryDirectory(prefix="bench-recorder-") as tmp:
        path = Path(tmp) / "realtime.toml"
        scenario_text = realtime_scenario("bench-recorder", duration_s)
        path.write_text(scenario_text + COLLISION.format(at_s=duration_s / 2))
        runs = Path(tmp) / "runs"
        scenario = ["--scenario", str(path)]
        plan = LaunchPlan(
            services={
                "sim": [*scenario, "--mode", "realtime", "--await", AWAIT],
                "controller": [],
                "supervisor": scenario,
                "recorder": [
                    *scenario,
                    "--out",
                    str(runs),
                    "--flush-s",
                    str(flush_s),
                    "--scene-hz",
                    str(scene_hz),
                ],
            },
            start_timeout_s=180.0,  # every service imports torch & co.: slow on a busy machine
        )
        out = io.StringIO()
        launcher = Launcher(plan, out=out)
        try:
            launcher.start()
            procs = {c.name: c.proc for c in launcher.children}
            rec, sim = procs["recorder"].pid, procs["sim"]
            t0, c0 = time.monotonic(), cpu_s(rec)
            windows = []  # CPU share over each 1-s window
            t_prev, c_prev = t0, c0
            while sim.poll() is None:
                time.sleep(1.0)
                t, c = time.monotonic(), cpu_s(rec)
                windows.append((c - c_prev) / (t - t_prev))
                t_prev, c_prev = t, c
            t1, c1 = time.monotonic(), cpu_s(rec)
            code = sim.returncode
            t_stop = time.monotonic()
            procs["recorder"].send_signal(signal.SIGINT)  # what the launcher's stop sends
            procs["recorder"].wait(60.0)
            close_s = time.monotonic() - t_stop
        finally:
            launcher.stop(grace_s=30.0)
        if code != 0:
            raise RuntimeError(f"the realtime episode failed (exit code {code}):\n{out.getvalue()}")
        folder = runs / "bench-recorder"
        summary = json.loads((folder / "recording.json").read_text())
        episode = summary_line(launcher.lines_of("sim"), "EPISODE ")
        return {
            "flush_s": flush_s,
            "lag_ms": summary["lag_ms"],
            "cpu_share": (c1 - c0) / (t1 - t0),
            "cpu_max_1s": float(np.max(windows)) if windows else float("nan"),
            "close_s": close_s,
            "states": summary["messages"].get("state", 0),
            "telemetry": summary["messages"].get("telemetry", 0),
            "ticks": episode["ticks"] if episode else None,
            "seq_gaps": summary["seq_gaps"],
            "file_mb": (folder / "recording.rrd").stat().st_size / 1e6,
        }


def format_rows(rows: list[dict]) -> str:
    """The result table as text."""
    lines = [
        f"{'flush [s]':>9} {'lag p50/p99/max [ms]':>22} {'CPU mean/max 1 s':>17} "
        f"{'close [s]':>9} {'states/ticks':>13} {'seq gaps':>16} {'file [MB]':>9}"
    ]
    for r in rows:
        lag = r["lag_ms"]
        gaps = ", ".join(f"{k} {v}" for k, v in r["seq_gaps"].items()) or "0"
        lines.append(
            f"{r['flush_s']:>9g} {lag['p50']:>8.1f} / {lag['p99']:>5.1f} / {lag['max']:>5.0f} "
            f"{r['cpu_share']:>8.0%} / {r['cpu_max_1s']:>5.0%} {r['close_s']:>9.1f} "
            f"{r['states']:>6}/{r['ticks']:<6} {gaps:>16} {r['file_mb']:>9.1f}"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------- losses

LOSS_SAMPLES = 8000
LOSS_KEY = "comply/panda/state"
DEFAULT_WAIT_US = 1000  # Zenoh's transport/link/tx/queue/congestion_control/drop


def _session(endpoint: str, wait_before_drop_us: int | None = None):
    from common.transport import embedded_config, open_session

    conf = embedded_config(endpoint)
    if wait_before_drop_us is not None:
        conf.insert_json5(
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
            str(wait_before_drop_us),
        )
    return open_session(conf)


def _publisher(endpoint: str, n: int, wait_us: int) -> None:
    """Put n express samples at 1 kHz (sample i carries i in its first 8 bytes)."""
    session = _session(endpoint, wait_us)
    pub = session.declare_publisher(LOSS_KEY, express=True)
    time.sleep(2.0)  # the subscriber's peer link comes up through the router
    payload = bytearray(600)
    t = time.perf_counter()
    for i in range(n):
        payload[:8] = i.to_bytes(8, "little")
        pub.put(bytes(payload))
        t += 1e-3
        while time.perf_counter() < t:
            time.sleep(0.0002)
    time.sleep(0.5)
    session.close()


def _subscriber(endpoint: str, seconds: float) -> None:
    """Count the samples that arrive in ``seconds``; print them as JSON."""
    import zenoh

    session = _session(endpoint)
    sub = session.declare_subscriber(LOSS_KEY, zenoh.handlers.RingChannel(1 << 16))
    seen = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.001)
            continue
        seen.append(int.from_bytes(sample.payload.to_bytes()[:8], "little"))
    session.close()
    print(json.dumps({"got": len(set(seen))}), flush=True)


def loss_round(wait_us: int, n: int = LOSS_SAMPLES) -> dict:
    """One publisher → subscriber run; samples lost of ``n``."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = start_router(port)
    try:
        sub = spawn(["-m", "bench.bench_recorder", "--role", "sub", "--endpoint", endpoint,
                     "--seconds", str(n / 1000 + 5.0)])  # fmt: skip
        time.sleep(1.0)
        pub = spawn(["-m", "bench.bench_recorder", "--role", "pub", "--endpoint", endpoint,
                     "--samples", str(n), "--wait-us", str(wait_us)], quiet=True)  # fmt: skip
        pub.wait()
        out, _ = sub.communicate(timeout=60)
    finally:
        stop(router)
    got = json.loads(out.strip().splitlines()[-1])["got"]
    return {"wait_us": wait_us, "sent": n, "lost": n - got}


def format_losses(rows: list[dict]) -> str:
    """The loss table as text."""
    lines = [f"{'wait_before_drop':>16} {'sent':>6} {'lost per round':>24} {'lost in all':>12}"]
    for wait_us in sorted({r["wait_us"] for r in rows}):
        mine = [r for r in rows if r["wait_us"] == wait_us]
        sent = sum(r["sent"] for r in mine)
        lost = sum(r["lost"] for r in mine)
        per = ", ".join(str(r["lost"]) for r in mine)
        lines.append(
            f"{wait_us / 1000:>13g} ms {mine[0]['sent']:>6} {per:>24} {lost:>5} ({lost / sent:.2%})"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (10 s episodes)")
    parser.add_argument("--duration", type=float, default=None, help="episode length [s]")
    parser.add_argument(
        "--flush", default="0.1,0.5", help="batching periods to compare [s] (default 0.1,0.5)"
    )
    parser.add_argument(
        "--part", default="recorder,losses", help="recorder, losses or both (default both)"
    )
    parser.add_argument("--rounds", type=int, default=3, help="loss rounds per setting")
    # Roles of the loss part's child processes.
    parser.add_argument("--role", choices=("pub", "sub"), default=None, help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    parser.add_argument("--samples", type=int, default=LOSS_SAMPLES, help=argparse.SUPPRESS)
    parser.add_argument("--seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    parser.add_argument("--wait-us", type=int, default=DEFAULT_WAIT_US, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "pub":
        return _publisher(args.endpoint, args.samples, args.wait_us)
    if args.role == "sub":
        return _subscriber(args.endpoint, args.seconds)
    parts = set(args.part.split(","))
    duration_s = args.duration or (10.0 if args.quick else 40.0)
    periods = [float(x) for x in args.flush.split(",") if x]
    rounds = 1 if args.quick else args.rounds
    print(
        f"bench_recorder: {duration_s:g} s realtime episodes, flush {args.flush} s; "
        f"{rounds} loss rounds; load average {load_average()}",
        flush=True,
    )
    load = OtherLoad().start()
    if "recorder" in parts:
        rows = [record_episode(duration_s, flush_s) for flush_s in periods]
        print(format_rows(rows), flush=True)
    if "losses" in parts:
        losses = [loss_round(w) for _ in range(rounds) for w in (DEFAULT_WAIT_US, 50_000)]
        print(format_losses(losses))
    print(load.text())


if __name__ == "__main__":
    main()
