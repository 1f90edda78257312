"""Run every bench in sequence and print their tables: ``python -m bench.run_all [--quick]``.

Each bench runs in its own process (``python -m bench.<name>``), one after the other, so none
of them shares caches, threads or a Zenoh session with another, and none runs while another
is measuring. ``make bench`` calls this module.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time

from bench.stats import load_average

BENCHES = (
    "bench_codec",
    "bench_sim_step",
    "bench_controller",
    "bench_roundtrip",
    "bench_transport",
    "bench_threads",
    "bench_loop_jitter",
    "bench_training",
    "bench_scoring",
    "bench_lockstep",
    "bench_realtime",
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="pass --quick to every bench")
    parser.add_argument(
        "--only", default="", help=f"comma-separated subset of {', '.join(BENCHES)}"
    )
    args = parser.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        parser.error(f"unknown bench {', '.join(unknown)}; allowed: {', '.join(BENCHES)}")
    print(
        f"comply benches, {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, load average {load_average()}",
        flush=True,
    )
    failed = []
    for name in names:
        print(f"\n== {name}", flush=True)
        cmd = [sys.executable, "-m", f"bench.{name}", *(["--quick"] if args.quick else [])]
        code = subprocess.call(cmd)
        if code != 0:
            print(f"{name} failed with exit code {code}", flush=True)
            failed.append(name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
