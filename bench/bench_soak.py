"""Soak bench: does any process's memory grow over a long lockstep episode?

Run: ``.venv/bin/python -m bench.bench_soak [--quick] [--duration S] [--interval S]
[--detector bigru|none] [--json OUT]``.

One ``comply eval --record`` episode of ``--duration`` simulated seconds (600 by default; 60
with ``--quick``): ``deploy/scenarios/flat.toml`` (circle wiping at 10 N on the flat table, no
disturbance) with its duration replaced, written to a temporary folder, lockstep, Bi-GRU
detection with the shipped models (so the predictor runs too) and the recorder. While it runs
the bench samples the resident memory (``VmRSS`` of ``/proc/<pid>/status``) of every process:
sim (which hosts the run's Zenoh router), controller, predictor, supervisor, recorder, and the
``comply eval`` process itself, which keeps what the evaluation needs of the streams. Samples:
the first ``--settle`` seconds of wall time after the sim's first tick (``start``), then every
``--interval`` seconds, and the last one taken before the sim exited (``end``).

Reported per process: RSS at ``start`` and at ``end`` [MiB], growth between them [%] (goal:
≤ 10 %), the peak (``VmHWM``) at the end, and the three mappings whose resident memory grew
most between those samples (``/proc/<pid>/smaps``: by start address and name); the samples
in between with ``--json``. And the recording: its size, size per simulated minute, and the
evaluation's ``complete`` / ``recording`` entries. A lockstep episode runs at about 0.6–0.7×
real time on the project's 2-core VM with the recorder: the default 10 minutes take about
15–17 min of wall time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench.stats import OtherLoad, load_average

REPO = Path(__file__).resolve().parent.parent
FLAT = REPO / "deploy" / "scenarios" / "flat.toml"
SERVICES = ("sim", "controller", "predictor", "supervisor", "recorder")
NAME = "soak"


def scenario_file(folder: Path, duration_s: float) -> Path:
    """flat.toml with ``duration_s`` and the name ``soak``, validated, written to ``folder``."""
    from common.scenario import load_scenario, scenario_from_dict, scenario_to_dict
    from comply.launcher.collect import scenario_toml

    data = scenario_to_dict(load_scenario(FLAT))
    data["duration_s"] = duration_s
    data["name"] = NAME
    scenario_from_dict(data)  # fails here, naming the key, if out of range
    path = folder / f"{NAME}.toml"
    path.write_text(scenario_toml(data), encoding="utf-8")
    return path


def memory_kib(pid: int) -> dict[str, int] | None:
    """VmRSS and VmHWM [KiB] of ``pid``, or None once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            text = f.read()
    except (FileNotFoundError, ProcessLookupError):
        return None
    out = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0])
    return out if "VmRSS" in out else None


def mappings_kib(pid: int) -> dict[str, int]:
    """Resident memory [KiB] of each mapping of ``pid`` (``/proc/<pid>/smaps``), by its start
    address and name (``7f60c89b0000 [anon]``, ``55916df54000 [heap]``, a file's path); {}
    once it is gone."""
    out: dict[str, int] = {}
    name = None
    try:
        with open(f"/proc/{pid}/smaps") as f:
            for line in f:
                head = line.split(maxsplit=6)
                if "-" in head[0] and len(head) >= 5 and not head[0].endswith(":"):
                    name = (
                        f"{head[0].split('-')[0]} {head[5].strip() if len(head) > 5 else '[anon]'}"
                    )
                elif head[0] == "Rss:" and name is not None:
                    out[name] = out.get(name, 0) + int(head[1])
    except (FileNotFoundError, ProcessLookupError):
        return {}
    return out


def grown_mappings(first: dict[str, int], end: dict[str, int], top: int = 3) -> list[tuple]:
    """The ``top`` mappings whose resident memory grew most from ``first`` to ``end``:
    (name, KiB at first, KiB at the end)."""
    grown = sorted(end, key=lambda k: end[k] - first.get(k, 0), reverse=True)[:top]
    return [(k, first.get(k, 0), end[k]) for k in grown if end[k] > first.get(k, 0)]


class Episode:
    """``comply eval --verbose`` in a child process, its output read as it comes."""

    def __init__(self, argv: list[str]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "comply", "eval", *argv, "--verbose"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )
        self.lines: list[str] = []
        self.pids: dict[str, int] = {"eval": self.proc.pid}
        self.first_tick = threading.Event()
        self.stderr = ""
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._read_err, daemon=True).start()

    def _read(self) -> None:
        for raw in self.proc.stdout:
            line = raw.rstrip("\n")
            self.lines.append(line)
            if line.startswith("[launcher] ") and " pid " in line:
                name = line.split()[1]
                if name in SERVICES:
                    self.pids[name] = int(line.split(" pid ")[1])
            elif line.startswith("[sim") and f"episode '{NAME}'" in line:
                self.first_tick.set()

    def _read_err(self) -> None:
        self.stderr = self.proc.stderr.read()

    def evaluation(self) -> dict | None:
        starts = [i for i, x in enumerate(self.lines) if x == "{"]
        if not starts:
            return None
        try:
            return json.loads("\n".join(self.lines[starts[-1] :]))
        except ValueError:
            return None


def _size(files) -> int:
    size = 0
    for f in files:
        try:
            size += f.stat().st_size if f.is_file() else 0
        except FileNotFoundError:  # joined, renamed or removed meanwhile
            pass
    return size


def sample(pids: dict[str, int], t0: float, rrd_folder: Path) -> dict:
    """One sample: wall time since ``t0`` [s], memory of every pid, the recording's size (the
    file being written, and the segments of a recorder that writes segments)."""
    mem = {name: memory_kib(pid) for name, pid in pids.items()}
    return {
        "t_wall_s": round(time.monotonic() - t0, 1),
        "memory_kib": mem,
        "mappings_kib": {name: mappings_kib(pid) for name, pid in pids.items()},
        "rrd_bytes": _size(rrd_folder.glob("recording.rrd*")),
        "segments_bytes": _size((rrd_folder / "recording.segments").glob("*")),
    }


def run(duration_s: float, interval_s: float, settle_s: float, detector: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_soak-") as tmp:
        tmp = Path(tmp)
        scenario = scenario_file(tmp, duration_s)
        runs = tmp / "runs"
        ep = Episode(
            [
                str(scenario),
                "--detector",
                detector,
                "--record",
                str(runs),
                "--json",
                str(tmp / "evaluation.json"),
            ]
        )
        t_start = time.monotonic()
        while not ep.first_tick.wait(1.0):
            if ep.proc.poll() is not None:
                raise SystemExit(f"comply eval exited with {ep.proc.returncode}:\n{ep.stderr}")
        t0 = time.monotonic()
        print(f"first tick after {t0 - t_start:.1f} s of start-up; pids {ep.pids}", flush=True)
        samples, last = [], None
        next_at = settle_s
        sim = ep.pids["sim"]
        while memory_kib(sim) is not None:
            s = sample(ep.pids, t0, runs / NAME)
            if all(s["memory_kib"][n] is not None for n in ep.pids):
                last = s  # the newest complete sample: the end, once the sim is gone
            if s["t_wall_s"] >= next_at and last is s:
                samples.append(s)
                row = "  ".join(
                    f"{n} {s['memory_kib'][n]['VmRSS'] / 1024:.0f}" for n in ep.pids
                )  # fmt: skip
                print(f"t {s['t_wall_s']:7.1f} s  RSS [MiB]  {row}", flush=True)
                next_at = s["t_wall_s"] + interval_s
            time.sleep(1.0)
        t_sim_gone = time.monotonic()
        code = ep.proc.wait(600)
        shutdown_s = time.monotonic() - t_sim_gone
        time.sleep(0.5)
        rrd = runs / NAME / "recording.rrd"
        size = rrd.stat().st_size if rrd.is_file() else None
        result = ep.evaluation()
        if last is not None and (not samples or samples[-1] is not last):
            samples.append(last)
    grown = {}
    if samples:  # where each process grew, from the first sample to the end
        first, end = samples[0]["mappings_kib"], samples[-1]["mappings_kib"]
        grown = {n: grown_mappings(first.get(n, {}), end.get(n, {})) for n in end}
    for s in samples:
        del s["mappings_kib"]
    return {
        "grown_mappings": grown,
        "duration_s": duration_s,
        "detector": detector,
        "exit_code": code,
        "wall_s": round(time.monotonic() - t_start, 1),
        "samples": samples,
        "rrd_bytes": size,
        "evaluation": None
        if result is None
        else {
            k: result.get(k)
            for k in ("complete", "incomplete_reason", "recording", "realtime_factor", "samples")
        },
        "shutdown_s": round(shutdown_s, 1),
        "stderr_tail": ep.stderr[-2000:],
        "log_tail": [x for x in ep.lines if x.startswith(("[recorder", "[launcher]"))][-30:],
    }


def table(out: dict) -> str:
    first, end = out["samples"][0], out["samples"][-1]
    rows = [
        f"| process | RSS at {first['t_wall_s']:.0f} s [MiB] | RSS at the end "
        f"({end['t_wall_s']:.0f} s) [MiB] | growth | peak (VmHWM) [MiB] |",
        "|---|---|---|---|---|",
    ]
    for name in (*SERVICES, "eval"):
        a, b = first["memory_kib"].get(name), end["memory_kib"].get(name)
        if a is None or b is None:
            continue
        growth = 100.0 * (b["VmRSS"] - a["VmRSS"]) / a["VmRSS"]
        label = {"eval": "eval (streams)", "sim": "sim (with the router)"}.get(name, name)
        rows.append(
            f"| {label} | {a['VmRSS'] / 1024:.1f} | {b['VmRSS'] / 1024:.1f} | "
            f"{growth:+.1f} % | {b['VmHWM'] / 1024:.1f} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="60 s of simulated time")
    parser.add_argument("--duration", type=float, default=None, help="simulated seconds (600)")
    parser.add_argument("--interval", type=float, default=30.0, help="seconds between samples")
    parser.add_argument("--settle", type=float, default=5.0, help="wall seconds to the start")
    parser.add_argument("--detector", default="bigru", choices=("bigru", "none"))
    parser.add_argument("--json", default=None, help="also write every sample to this file")
    args = parser.parse_args(argv)
    duration = args.duration or (60.0 if args.quick else 600.0)
    print(
        f"bench_soak: {duration:g} s lockstep, detector {args.detector}, recorder; "
        f"load average {load_average()}",
        flush=True,
    )
    load = OtherLoad().start()
    out = run(duration, args.interval, args.settle, args.detector)
    out["other_load"] = load.share()
    out["steal"] = load.steal_share()
    print(
        f"\ncomply eval exited with {out['exit_code']} after {out['wall_s']:.0f} s, "
        f"{out['shutdown_s']:.0f} s after the sim"
    )
    print(table(out))
    print("\nthe mappings that grew most, from the first sample to the end [MiB]:")
    for name, grown in out["grown_mappings"].items():
        text = "; ".join(f"{k} {a / 1024:.1f} → {b / 1024:.1f}" for k, a, b in grown) or "none"
        print(f"  {name}: {text}")
    ev = out["evaluation"] or {}
    size = out["rrd_bytes"]
    if size is None:  # no recording.rrd: how much was written by the last sample
        last = out["samples"][-1]
        size = max(last["rrd_bytes"], last.get("segments_bytes", 0)) or None
    if size is not None:
        print(
            f"\nrecording {size / 2**20:.1f} MiB, {size / 2**20 / (duration / 60):.2f} MiB per "
            "simulated minute"
        )
    print(
        f"complete {ev.get('complete')} ({ev.get('incomplete_reason')}), recording "
        f"{ev.get('recording')}, realtime factor {ev.get('realtime_factor')}"
    )
    if not (ev.get("recording") or {}).get("ok"):
        print("the recorder's and the launcher's last lines:", *out["log_tail"][-10:], sep="\n  ")
    print(load.text())
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0 if out["exit_code"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
