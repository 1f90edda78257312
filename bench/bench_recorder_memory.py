"""Recorder memory bench: the recorder's resident memory over a long synthetic 1 kHz episode.

Run: ``.venv/bin/python -m bench.bench_recorder_memory [--quick] [--duration S] [--against REF]``.

A Zenoh router in this process, the recorder (``python -m services recorder``) as its own
process, and this process publishing a synthetic realtime episode: an ``EpisodeEvent`` "start",
then every 1 ms a State, a Telemetry and a Command (``bench/synthetic.py``: no sim, no
controller; the states and commands on their keys and in the bridge's log, ``common.bridge_log``,
as a bridge publishes them; the telemetry in batches of 11, as the controller sends it), an
"end" at the end. The recorder's resident memory (``VmRSS`` of
``/proc/<pid>/status``) is sampled every second.

RSS start   after the start event and a warm-up of ``WARMUP_S`` (the allocator's and
            Rerun's buffers sized, the lag sample of ``recording.json`` filled: 100000
            lags, 50 s; the tool path at its 2000 points: 67 s).
RSS end     the last sample before the "end" event.
slope       least-squares slope of RSS over the samples after the warm-up [MB per minute].
peak        the largest sample, the close included.
join        the peak RSS of the recorder's child that joins the segments into
            ``recording.rrd`` as they come (``segments.Joiner``, a Python process of its own),
            sampled every second, every 50 ms during the close.
CPU         the recorder's user + system time over the episode, share of one core.
close       from the "end" event to ``recording.rrd`` on disk (0.5 s linger, the last segment,
            the rest of the join: its backlog and the footer).
recorded    states in the file against the ticks published, and the file size.

``--against REF`` (a git commit, branch or tag) then runs the recorder of REF (its tree from
``git archive``, started from there) on an episode of the same length, after the current one.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.bench_recorder import cpu_s
from bench.stats import OtherLoad, load_average
from common.bridge_log import BridgeLog
from common.keys import Keys
from common.messages import Command, EpisodeEvent, encode_batch
from common.transport import (
    ENV_CONFIG,
    ENV_CONNECT,
    free_port,
    open_session,
    router_config,
    wait_for_services,
)
from tests.support.synthetic import synthetic_state, synthetic_telemetry

REPO = Path(__file__).resolve().parent.parent
WARMUP_S = 60.0
TELEMETRY_EVERY = 11
"""Telemetry rows per batch, as the controller sends them by default."""
SCENARIO = "bench-memory"


def children(pid: int) -> list[int]:
    """Child processes of ``pid`` (``/proc/<pid>/task/*/children``)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def children_mb(pid: int) -> float:
    """The largest resident memory of the children of ``pid`` [MB] (0: none)."""
    out = 0.0
    for child in children(pid):
        try:
            out = max(out, rss_mb(child))
        except (OSError, RuntimeError):  # it just ended
            pass
    return out


def rss_mb(pid: int) -> float:
    """Resident memory of a process [MB] (``VmRSS``)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


class Feed:
    """A synthetic episode published from a thread: State, Telemetry, Command per tick, one tick
    every ``period_s`` of wall time (1 ms: 1 kHz realtime)."""

    def __init__(self, session, keys: Keys, period_s: float = 1e-3) -> None:
        names = ("episode", "state", "command", "state_log", "command_log", "telemetry")
        self.pubs = {n: session.declare_publisher(getattr(keys, n)) for n in names}
        # The states and commands as a bridge logs them for the observers, and on the 1 kHz
        # keys too (which a recorder from before the bridge's log subscribed to).
        self.log = BridgeLog(self.pubs["state_log"], self.pubs["command_log"])
        self.period_s = period_s  # wall time per tick [s]
        self.tick = 0
        self.ticks: int | None = None  # stop after this many ticks (None: at stop())
        self.events = 0
        self.batches = 0  # telemetry batches published
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def event(self, event: str, detail: str = "") -> None:
        msg = EpisodeEvent(
            seq=self.events,
            t_sim=self.tick * 1e-3,
            t_wall=time.time(),
            event=event,
            tick=self.tick,
            scenario=SCENARIO,
            detail=detail,
        )
        self.events += 1
        self.pubs["episode"].put(msg.encode())

    def _run(self) -> None:
        z6, z7 = np.zeros(6), np.zeros(7)
        rows: list[bytes] = []
        t_next = time.perf_counter()
        while not self._stop.is_set() and (self.ticks is None or self.tick < self.ticks):
            k, now = self.tick, time.time()
            state = synthetic_state(k, now).encode()
            self.pubs["state"].put(state)
            self.log.state(state, k * 1e-3)
            rows.append(synthetic_telemetry(k, z6, z6, now).encode())
            if len(rows) == TELEMETRY_EVERY:  # as the controller batches them
                self.pubs["telemetry"].put(encode_batch(rows, self.batches, k * 1e-3, now))
                self.batches += 1
                rows = []
            cmd = Command(seq=k, t_sim=k * 1e-3, t_wall=now, tick=k, tau=z7).encode()
            self.pubs["command"].put(cmd)
            self.log.command(cmd)
            self.log.flush_due()
            self.tick += 1
            t_next += self.period_s
            pause = t_next - time.perf_counter()
            if pause > 0:
                time.sleep(pause)

    def start(self, ticks: int | None = None) -> None:
        """Publish from a thread until :meth:`stop`, or ``ticks`` ticks."""
        self.ticks = ticks
        self._thread.start()

    def wait(self) -> None:
        """Until the thread published its ``ticks`` (and the rest of the log)."""
        self._thread.join()
        self.log.flush()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.log.flush()


def archive(ref: str, into: Path) -> Path:
    """The tree of git ``ref`` extracted into ``into``; SystemExit naming ref if git fails."""
    git = subprocess.run(["git", "archive", ref], cwd=REPO, capture_output=True)
    if git.returncode != 0:
        raise SystemExit(f"--against {ref!r}: git archive failed: {git.stderr.decode()[-300:]}")
    subprocess.run(["tar", "-x", "-C", str(into)], input=git.stdout, check=True)
    return into


def run(duration_s: float, root: Path = REPO) -> dict:
    """One episode of ``duration_s`` into the recorder of the tree ``root``; its figures."""
    keys = Keys()
    port = free_port()
    session = open_session(router_config(f"tcp/127.0.0.1:{port}"))
    with tempfile.TemporaryDirectory(prefix="bench-recorder-memory-") as tmp:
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
        feed = Feed(session, keys)
        try:
            wait_for_services(session, keys, ["recorder"], 180.0)
            rss_idle = rss_mb(proc.pid)
            feed.event("start")
            feed.start()
            t0, c0 = time.monotonic(), cpu_s(proc.pid)
            samples: list[tuple[float, float]] = []  # (s since start, MB)
            join_peak = 0.0
            while time.monotonic() - t0 < duration_s:
                time.sleep(1.0)
                samples.append((time.monotonic() - t0, rss_mb(proc.pid)))
                join_peak = max(join_peak, children_mb(proc.pid))
            c1, t1 = cpu_s(proc.pid), time.monotonic()
            feed.stop()
            feed.event("end", "completed")
            t_end = time.monotonic()
            rrd = out / SCENARIO / "recording.rrd"
            peak = max(mb for _, mb in samples)
            while not rrd.is_file() and time.monotonic() - t_end < 600:
                peak = max(peak, rss_mb(proc.pid))
                join_peak = max(join_peak, children_mb(proc.pid))
                time.sleep(0.05)
            close_s = time.monotonic() - t_end
            time.sleep(0.5)  # the rename is done; recording.json follows it
            proc.send_signal(2)
            proc.wait(120)
            reader.join(5)
        finally:
            if proc.poll() is None:
                proc.kill()
            session.close()
        summary = json.loads((out / SCENARIO / "recording.json").read_text())
        file_mb = rrd.stat().st_size / 1e6
    after = [(t, mb) for t, mb in samples if t >= WARMUP_S]
    ts, mbs = np.array([t for t, _ in after]), np.array([mb for _, mb in after])
    slope = float(np.polyfit(ts, mbs, 1)[0]) * 60 if ts.size >= 2 else float("nan")
    outcome = [json.loads(x[9:]) for x in lines if x.startswith("RECORDER {")]
    return {
        "duration_s": duration_s,
        "rss_idle_mb": rss_idle,
        "rss_start_mb": float(mbs[0]) if mbs.size else float("nan"),
        "rss_end_mb": float(mbs[-1]) if mbs.size else float("nan"),
        "slope_mb_per_min": slope,
        "peak_mb": peak,
        "join_peak_mb": join_peak,
        "cpu_share": (c1 - c0) / (t1 - t0),
        "close_s": close_s,
        "states": summary["messages"].get("state", 0),
        "ticks": feed.tick,
        "seq_gaps": summary["seq_gaps"],
        "segments": summary.get("segments", 0),
        "file_mb": file_mb,
        "ok": bool(outcome and all(r["ok"] for r in outcome[-1]["recordings"])),
        "samples": samples,
    }


def format_row(r: dict) -> str:
    """The result as text."""
    gaps = ", ".join(f"{k} {v}" for k, v in r["seq_gaps"].items()) or "0"
    return (
        f"episode {r['duration_s']:g} s at 1 kHz (State + Telemetry + Command)\n"
        f"RSS idle / start / end / peak [MB]  {r['rss_idle_mb']:.1f} / {r['rss_start_mb']:.1f} / "
        f"{r['rss_end_mb']:.1f} / {r['peak_mb']:.1f}\n"
        f"slope after {WARMUP_S:g} s [MB/min]    {r['slope_mb_per_min']:+.2f}\n"
        f"CPU mean                         {r['cpu_share']:.0%}\n"
        f"close [s], join child peak [MB]  {r['close_s']:.1f}, {r['join_peak_mb']:.0f}\n"
        f"states recorded / ticks          {r['states']} / {r['ticks']} (seq gaps {gaps})\n"
        f"segments, file [MB], ok          {r['segments']}, {r['file_mb']:.1f}, {r['ok']}"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (120 s episode)")
    parser.add_argument("--duration", type=float, default=None, help="episode length [s]")
    parser.add_argument("--against", default=None, help="also run the recorder of git REF")
    args = parser.parse_args(argv)
    duration_s = args.duration or (120.0 if args.quick else 600.0)
    print(
        f"bench_recorder_memory: {duration_s:g} s realtime episode; load average {load_average()}",
        flush=True,
    )
    load = OtherLoad().start()
    print(format_row(run(duration_s)), flush=True)
    if args.against:
        with tempfile.TemporaryDirectory(prefix="bench-recorder-ref-") as tmp:
            print(f"\n{args.against}:", flush=True)
            print(format_row(run(duration_s, archive(args.against, Path(tmp)))), flush=True)
    print(load.text())


if __name__ == "__main__":
    main()
