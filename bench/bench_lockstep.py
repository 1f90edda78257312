"""Lockstep bench: what the idle loops' polling costs a lockstep episode with detection.

Run: ``.venv/bin/python -m bench.bench_lockstep [--quick] [--rounds N] [--duration S]``.

A lockstep episode stops the sim at every decision tick (every 33 ticks at 30 Hz) until the
supervisor has judged the predictor's score of that tick. Meanwhile the sim waits for the
supervisor's status and the controller for the next state. Each of them looks at its input,
sleeps and looks again: ``common.transport.poll_sleep_s`` sleeps 20 µs during the first
``BACKOFF_AFTER_S`` (2 ms) of a wait, then ``IDLE_POLL_S``. The bench runs the same episode
(``comply eval`` of the demo cut to ``--duration`` seconds: slope, sine force, the collision at
10 s; Bi-GRU detection with the shipped models, 30 Hz, θ −0.01, not the default every 11
ticks) with two values of ``IDLE_POLL_S``,
set through ``COMPLY_IDLE_POLL_S`` in every service's environment, alternating A B A B ...:

- ``20 µs``: the loops poll every 20 µs however long they wait (what they did before);
- ``200 µs``: the default.

Reported per variant, over its rounds: the predictor's time per score (p50 / p99 of the
``Score.compute_us`` of all its scores, read from the evaluation's ``predictor`` figures, one
p50 / p99 per round), the episode's realtime factor and the wall time of the whole
``comply eval`` (set-up included); and the ratio of the two variants' medians. A lockstep
episode's results do not depend on timing; the bench also checks that both variants gave the
same detections.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.stats import OtherLoad, load_average

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "deploy" / "scenarios" / "demo.toml"
VARIANTS = (("20 µs", "2e-05"), ("200 µs", "0.0002"))


def short_demo(duration_s: float, out_dir: Path) -> Path:
    """The demo scenario cut to ``duration_s`` [s] (its disturbances after that are dropped)."""
    text = DEMO.read_text(encoding="utf-8")
    text = re.sub(r"^duration_s = .*$", f"duration_s = {duration_s}", text, count=1, flags=re.M)
    blocks = text.split("[[disturbances]]")
    keep = [blocks[0]]
    for block in blocks[1:]:
        at = re.search(r"^at_s = ([0-9.]+)", block, flags=re.M)
        if at and float(at.group(1)) + 1.0 < duration_s:
            keep.append(block)
    path = out_dir / "demo_short.toml"
    path.write_text("[[disturbances]]".join(keep), encoding="utf-8")
    return path


AT_30_HZ = ("--rate-hz", "30", "--threshold", "-0.01")
"""As bench/README.md measured it (the default is every 11 ticks since 2026-12-22)."""


def run_once(scenario: Path, idle_poll: str, out: Path) -> dict:
    """One ``comply eval`` with ``COMPLY_IDLE_POLL_S = idle_poll``; its evaluation and wall time."""
    env = {**os.environ, "COMPLY_IDLE_POLL_S": idle_poll}
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "services", "eval", str(scenario), "--json", str(out), *AT_30_HZ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"comply eval failed ({proc.returncode}): {proc.stderr[-2000:]}")
    report = json.loads(out.read_text(encoding="utf-8"))
    report["wall_s"] = wall
    return report


def summarise(runs: list[dict]) -> dict:
    """Median over the rounds of each figure."""
    p50 = [r["predictor"]["compute_us"]["p50"] for r in runs]
    p99 = [r["predictor"]["compute_us"]["p99"] for r in runs]
    return {
        "score_p50_us": float(np.median(p50)),
        "score_p99_us": float(np.median(p99)),
        "realtime_factor": float(np.median([r["realtime_factor"] for r in runs])),
        "wall_s": float(np.median([r["wall_s"] for r in runs])),
        "detections": {tuple((e["kind"], e["latency_ms"]) for e in r["events"]) for r in runs},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 round of a 12-s episode")
    parser.add_argument("--rounds", type=int, default=2, help="rounds per variant (default 2)")
    parser.add_argument("--duration", type=float, default=14.0, help="episode length [s]")
    args = parser.parse_args(argv)
    rounds = 1 if args.quick else max(1, args.rounds)
    duration = 12.0 if args.quick else args.duration
    print(
        f"bench_lockstep: {rounds} round(s) of a {duration:g}-s episode per variant; "
        f"load average {load_average()}"
    )
    load = OtherLoad().start()
    runs: dict[str, list[dict]] = {name: [] for name, _ in VARIANTS}
    with tempfile.TemporaryDirectory(prefix="bench_lockstep-") as tmp:
        scenario = short_demo(duration, Path(tmp))
        for k in range(rounds):
            for name, value in VARIANTS:
                r = run_once(scenario, value, Path(tmp) / f"eval-{k}-{value}.json")
                runs[name].append(r)
                p50 = r["predictor"]["compute_us"]["p50"]
                print(
                    f"  round {k + 1} {name:>7}: score p50 {p50:.0f} µs, realtime factor "
                    f"{r['realtime_factor']:.3f}, wall {r['wall_s']:.1f} s",
                    flush=True,
                )
    rows = {name: summarise(rs) for name, rs in runs.items()}
    print("\n| idle poll | score p50 [µs] | score p99 [µs] | realtime factor | wall [s] |")
    print("|---|---|---|---|---|")
    for name, s in rows.items():
        print(
            f"| {name} | {s['score_p50_us']:.0f} | {s['score_p99_us']:.0f} | "
            f"{s['realtime_factor']:.3f} | {s['wall_s']:.1f} |"
        )
    (a, sa), (b, sb) = rows.items()
    print(
        f"\nratio {a} / {b}: score p50 {sa['score_p50_us'] / sb['score_p50_us']:.2f}, "
        f"wall {sa['wall_s'] / sb['wall_s']:.2f}"
    )
    same = len(sa["detections"] | sb["detections"]) == 1
    print(
        "detections: "
        + ("the same in every run" if same else f"DIFFER: {sa['detections']} vs {sb['detections']}")
    )
    print(load.text())
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
