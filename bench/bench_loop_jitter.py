"""Loop jitter bench: period of the 1 kHz realtime loop, empty and with the whole pipeline.

Run: ``.venv/bin/python -m bench.bench_loop_jitter [--quick] [--duration S]``.

floor     the pacing loop of ``SimService.run_realtime`` (sleep until the next deadline on
          ``time.perf_counter``, then measure the period) doing no work, in this process: what
          the machine and the OS give a sleeping 1 kHz Python loop.
floor, slack 1 ns
          the same with this thread's timer slack set to 1 ns (``prctl(PR_SET_TIMERSLACK)``);
          by default Linux lets a sleep end up to 50 µs late.
pipeline  router, sim (``--mode realtime``, flat surface, 10 N), controller (``--controller``,
          default the project's default ``adaptive``) and supervisor (it sends the task the
          controller needs) as separate OS processes over Zenoh, started by
          :class:`comply.launcher.launcher.Launcher`; the period figures are the sim's own
          (its ``EPISODE`` line), measured by the same pacing code while it publishes states,
          drains commands and steps MuJoCo. The bench starts the router itself and subscribes
          to the states as an observer (a callback that stores the payload) before the services
          start, to tell the held ticks at the start from watchdog misses later.

One run measures all three: half of each floor before the pipeline's episode and half after
it, so a change in the machine's load shows up in every row. Reported: period p50 / p99 / max,
the share of periods over 2 ms, the ratio pipeline / floor (default slack), the held ticks (the
bridge held because no command had arrived yet, at the start, or because the newest one was
older than the watchdog's 20 ticks, after it) and the controller's compute time (its
``CONTROLLER`` line).
"""

from __future__ import annotations

import argparse
import io
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.osutil import set_timer_slack_ns, start_router, stop
from bench.stats import OtherLoad, load_average, percentiles_us
from common.keys import Keys
from common.messages import State
from common.transport import embedded_config, free_port, open_session
from comply.launcher.launcher import Launcher, LaunchPlan, run

DT_S = 0.001
PUSH_N = 10.0

SCENARIO = """\
# Written by bench/bench_loop_jitter.py's realtime_scenario: flat table, constant force, realtime.
name = "{name}"
duration_s = {duration_s}
seed = 0
mode = "realtime"

[surface]
shape = "flat"

[task]
pattern = "circle"
size_m = 0.10
period_s = 4.0
force_n = {force_n}
force_amplitude_n = 0.0
"""


def realtime_scenario(name: str, duration_s: float, force_n: float = PUSH_N) -> str:
    """The benches' realtime scenario text: flat table, circle, constant ``force_n`` [N].

    A bench may append ``[[disturbances]]`` tables.
    """
    return SCENARIO.format(name=name, duration_s=float(duration_s), force_n=force_n)


def floor_periods(n_ticks: int, dt_s: float = DT_S, slack_ns: int = 0) -> np.ndarray:
    """Periods [s] of the sim's pacing loop doing no work, ``n_ticks - 1`` of them.

    slack_ns: timer slack of this thread during the loop [ns]; 0 keeps Linux's default (50 µs).
    """
    set_timer_slack_ns(slack_ns)
    try:
        return _pace(n_ticks, dt_s)
    finally:
        set_timer_slack_ns(0)


def _pace(n_ticks: int, dt_s: float) -> np.ndarray:
    # The same statements as SimService.run_realtime, minus the tick's work.
    periods: list[float] = []
    t_next = time.perf_counter()
    t_prev = None
    for _ in range(n_ticks):
        t_next += dt_s
        now = time.perf_counter()
        if t_next > now:
            time.sleep(t_next - now)
        now = time.perf_counter()
        if t_prev is not None:
            periods.append(now - t_prev)
        t_prev = now
    return np.asarray(periods)


def pipeline_episode(duration_s: float, controller: str) -> tuple[dict, dict, dict]:
    """One realtime episode of the pipeline; returns its EPISODE, CONTROLLER and held figures."""
    port = free_port()
    router = start_router(port)  # started here so that the observer subscribes before the sim
    try:
        session = open_session(embedded_config(f"tcp/127.0.0.1:{port}"))
        payloads: list[bytes] = []  # decoded afterwards: the observer's callback stays cheap
        sub = session.declare_subscriber(
            Keys().state, lambda sample: payloads.append(sample.payload.to_bytes())
        )
        try:
            code, launcher, log = _launch(duration_s, controller, port)
        finally:
            sub.undeclare()
            session.close()
    finally:
        stop(router)
    episode = summary_line(launcher.lines_of("sim"), "EPISODE ")
    summary = summary_line(launcher.lines_of("controller"), "CONTROLLER ")
    if code != 0 or episode is None:
        raise RuntimeError(f"the realtime episode failed (exit code {code}):\n{log}")
    held = {}
    for p in payloads:
        state = State.decode(p)
        held[state.tick] = state.held
    return episode, summary or {}, _held_figures(held, episode)


def _launch(duration_s: float, controller: str, port: int) -> tuple[int, Launcher, str]:
    """Start sim, controller and supervisor on the router at ``port``; run one episode."""
    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        path = Path(tmp) / "realtime.toml"
        path.write_text(realtime_scenario("bench-loop-jitter", duration_s))
        scenario = ["--scenario", str(path)]
        plan = LaunchPlan(
            services={
                "sim": [*scenario, "--mode", "realtime", "--await", "controller,supervisor"],
                "controller": ["--controller", controller],
                "supervisor": scenario,
            },
            port=port,
            start_router=False,
        )
        out = io.StringIO()
        code, launcher = run(plan, out=out)
    return code, launcher, out.getvalue()


def _held_figures(held: dict[int, bool], episode: dict) -> dict:
    """Split the held ticks into the start (no command yet) and watchdog misses after it.

    The state of tick k carries the ``held`` flag of the step from k - 1 to k, so tick 0 is never
    held; the first tick k >= 1 that is not held is the first one driven by a command.
    """
    first_fresh = min((t for t, h in held.items() if t >= 1 and not h), default=None)
    if first_fresh is None:
        return {"observed": len(held), "start": episode["held_ticks"], "after_start": 0, "of": 0}
    after = [h for t, h in held.items() if t > first_fresh]
    return {
        "observed": len(held),
        "first_observed": min(held),
        "start": first_fresh - 1,  # ticks 1 .. first_fresh - 1 were held: no command yet
        "after_start": int(sum(after)),
        "of": len(after),
    }


def summary_line(lines: list[str], tag: str) -> dict | None:
    """The JSON of a service's first output line that starts with ``tag``, or None."""
    for line in lines:
        if line.startswith(tag):
            return json.loads(line[len(tag) :])
    return None


def run_bench(duration_s: float = 20.0, controller: str = "adaptive") -> dict[str, dict]:
    """Floor (half before, half after) and one pipeline episode of ``duration_s`` [s] each."""
    n_half = round(duration_s / DT_S / 2)
    floor = [floor_periods(n_half)]
    floor_slack = [floor_periods(n_half, slack_ns=1)]
    episode, summary, held = pipeline_episode(duration_s, controller)
    floor_slack.append(floor_periods(n_half, slack_ns=1))
    floor.append(floor_periods(n_half))
    rows: dict[str, dict] = {}
    for name, parts in (("floor", floor), ("floor, slack 1 ns", floor_slack)):
        p = np.concatenate(parts)
        rows[name] = {**percentiles_us(p * 1e9), "over_2ms": int(np.sum(p > 0.002)), "held": None}
    period = episode["period"]
    ticks = episode["ticks"]
    rows["pipeline"] = {
        "p50_us": period["p50_us"],
        "p99_us": period["p99_us"],
        "max_us": period["max_us"],
        "n": ticks - 1,
        "over_2ms": period["over_2ms"],
        "held": episode["held_ticks"] / ticks,
        "held_ticks": episode["held_ticks"],
        "held_start": held["start"],
        "held_after_start": held["after_start"],
        "ticks_after_start": held["of"],
        "observed": held["observed"],
        "first_observed": held.get("first_observed", 0),
    }
    rows["pipeline / floor"] = {
        k: rows["pipeline"][k] / rows["floor"][k] for k in ("p50_us", "p99_us", "max_us")
    }
    rows["controller compute"] = {**summary.get("compute", {}), "n": summary.get("commands", 0)}
    rows["controller compute"]["controller"] = summary.get("controller", controller)
    return rows


def format_rows(rows: dict[str, dict]) -> str:
    """The result table as text."""
    lines = [
        f"{'loop':<18} {'p50 [us]':>9} {'p99 [us]':>9} {'max [us]':>9} {'n':>6} "
        f"{'>2 ms':>10} {'held':>11}"
    ]
    for name in ("floor", "floor, slack 1 ns", "pipeline"):
        r = rows[name]
        over = f"{r['over_2ms']} ({r['over_2ms'] / r['n']:.2%})"
        held = "" if r["held"] is None else f"{r['held_ticks']} ({r['held']:.2%})"
        lines.append(
            f"{name:<18} {r['p50_us']:>9.1f} {r['p99_us']:>9.1f} {r['max_us']:>9.0f} "
            f"{int(r['n']):>6} {over:>10} {held:>11}"
        )
    r = rows["pipeline / floor"]
    lines.append(
        f"{'pipeline / floor':<18} {r['p50_us']:>9.2f} {r['p99_us']:>9.2f} {r['max_us']:>9.2f}"
    )
    c = rows["controller compute"]
    if "p50_us" in c:
        lines.append(
            f"{'controller compute':<18} {c['p50_us']:>9.1f} {c['p99_us']:>9.1f} "
            f"{c['max_us']:>9.0f} {int(c['n']):>6}  ({c['controller']})"
        )
    p = rows["pipeline"]
    start = f"{p['held_start']}" if p["held_start"] >= p["first_observed"] else "?"
    lines.append(
        f"held ticks: {start} at the start (no command yet), then "
        f"{p['held_after_start']} of {p['ticks_after_start']} "
        f"({p['held_after_start'] / max(p['ticks_after_start'], 1):.2%}) missed the watchdog; "
        f"{p['observed']} of {p['n'] + 1} states observed, from tick {p['first_observed']}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (5 s episode)")
    parser.add_argument("--duration", type=float, default=None, help="episode length [s]")
    parser.add_argument(
        "--controller", default="adaptive", help="control law of the controller service"
    )
    args = parser.parse_args(argv)
    duration_s = args.duration or (5.0 if args.quick else 20.0)
    print(
        f"bench_loop_jitter: {duration_s:g} s floor and {duration_s:g} s pipeline at 1 kHz, "
        f"load average {load_average()}",
        flush=True,
    )
    load = OtherLoad().start()
    rows = run_bench(duration_s, args.controller)
    print(format_rows(rows))
    print(load.text())


if __name__ == "__main__":
    main()
