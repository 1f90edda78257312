"""``comply robustness``: sampled normal and disturbed episodes, evaluated, in one table.

N normal and N disturbed scenarios are drawn from the envelope (``comply sample``,
:mod:`comply.sampler`) and run one after the other in lockstep with the detector and the
controller given; each evaluation is kept as ``OUT/eval/<name>.json`` beside the files
(``OUT/scenarios/``). The report (printed, and ``OUT/robustness.md`` / ``.json``): false alarms
per normal episode, detection latency per kind (median, p90, max, and how many were detected),
resumed, force RMSE, and the files that failed and why. An episode *fails* when it did not
complete, raised a false alarm, missed a disturbance, did not resume after one, or its force
RMSE is over ``--max-rmse-n``.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.errors import ConfigError
from common.scenario import load_scenario, scenario_file_text
from comply.evaluation import acted
from comply.launcher.detection import config_arg, detection_args, detection_from_args
from comply.launcher.episode import run_eval
from comply.sampler import Envelope, envelope_from_toml, sample_scenarios

OPTIONAL_DETECTION = ("friction",)
"""Kinds that need no compliance: a sticky or slippery patch may be detected or not (it must
not leave the robot stuck: not resuming after one still fails)."""

LATENCY_LIMIT_MS = 70.0
"""The paper's detection latency: a detection later than this is reported as slow."""


def _drag_kind(e: dict, disturbance) -> str:
    if e["kind"] != "drag":
        return e["kind"]
    if disturbance.body != "tool":
        return "arm_push"
    return "hand_drag" if disturbance.hand_stiffness_n_per_m > 0 else "drag"


def failures(evaluation: dict, max_rmse_n: float) -> list[str]:
    """Why one episode's evaluation fails (empty: it passed)."""
    why = []
    if not evaluation.get("complete", True):
        why.append(f"incomplete: {evaluation.get('incomplete_reason')}")
    elif evaluation.get("exit_code", 0) != 0:
        why.append(f"comply eval exited with {evaluation['exit_code']}")
    if evaluation.get("false_alarms"):
        times = ", ".join(f"{t:.1f}" for t in evaluation.get("false_alarm_s", []))
        why.append(f"{evaluation['false_alarms']} false alarm(s) at {times} s")
    for e in evaluation.get("events", []):
        if not acted(e):
            continue
        if e["detected_s"] is None and e["kind"] not in OPTIONAL_DETECTION:
            why.append(f"{e['kind']} at {e['at_s']:.1f} s not detected")
        elif e["resumed_s"] is None:
            why.append(f"not resumed after the {e['kind']} at {e['at_s']:.1f} s")
    rmse = evaluation.get("force_rmse_n")
    if rmse is not None and rmse > max_rmse_n:
        why.append(f"force RMSE {rmse:.2f} N > {max_rmse_n:g} N")
    return why


def summarize(runs: list[tuple[object, dict]], max_rmse_n: float) -> dict:
    """The report of ``(scenario, evaluation)`` pairs: per kind of run (normal / disturbed) and
    per kind of disturbance."""

    def stats(values: list[float]) -> dict:
        if not values:
            return {"median": None, "p90": None, "max": None}
        a = np.asarray(values, dtype=float)
        return {
            "median": round(float(np.median(a)), 3),
            "p90": round(float(np.percentile(a, 90)), 3),
            "max": round(float(a.max()), 3),
        }

    normal = [(s, e) for s, e in runs if not s.disturbances]
    disturbed = [(s, e) for s, e in runs if s.disturbances]
    kinds: dict[str, dict] = {}
    for s, ev in disturbed:
        for d, e in zip(s.disturbances, ev.get("events", []), strict=False):
            k = kinds.setdefault(
                _drag_kind(e, d),
                {"n": 0, "detected": 0, "resumed": 0, "latencies": [], "untouched": 0},
            )
            if not acted(e):
                k["untouched"] += 1
                continue
            k["n"] += 1
            if e["detected_s"] is not None:
                k["detected"] += 1
                k["latencies"].append(e["latency_ms"])
            k["resumed"] += e["resumed_s"] is not None
    by_kind = {
        name: {
            "n": k["n"],
            "detected": k["detected"],
            "resumed": k["resumed"],
            "latency_ms": stats(k["latencies"]),
            "within_limit": sum(x <= LATENCY_LIMIT_MS for x in k["latencies"]),
            "untouched": k["untouched"],
        }
        for name, k in sorted(kinds.items())
    }

    def group(pairs) -> dict:
        rmse = [e["force_rmse_n"] for _, e in pairs if e.get("force_rmse_n") is not None]
        alarms = [e.get("false_alarms", 0) for _, e in pairs]
        lowest = [
            rel["min"]
            for _, e in pairs
            if (rel := (e.get("predictor") or {}).get("relative_score_normal")) is not None
        ]
        return {
            "episodes": len(pairs),
            "without_false_alarm": sum(a == 0 for a in alarms),
            "false_alarms": sum(alarms),
            "compliant_without_cause_s": round(
                sum(e.get("compliant_without_cause_s") or 0.0 for _, e in pairs), 3
            ),
            "force_rmse_n": stats(rmse),
            "rmse_within": sum(x <= max_rmse_n for x in rmse),
            "passed": sum(not failures(e, max_rmse_n) for _, e in pairs),
            "lowest_relative_score": round(min(lowest), 4) if lowest else None,
        }

    failed = {s.name: why for s, e in runs if (why := failures(e, max_rmse_n))}  # name → reasons
    return {
        "normal": group(normal),
        "disturbed": group(disturbed),
        "by_kind": by_kind,
        "failed": failed,
        "max_rmse_n": max_rmse_n,
        "latency_limit_ms": LATENCY_LIMIT_MS,
    }


def _num(x, digits: int = 1) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def report_text(summary: dict, header: str = "") -> str:
    """The report as markdown tables."""
    lines = [header, ""] if header else []
    lines += [
        "| episodes | n | without a false alarm | false alarms | compliant without cause [s] "
        "| force RMSE median / p90 / max [N] | RMSE ≤ limit | passed | lowest relative score |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in ("normal", "disturbed"):
        g = summary[name]
        if not g["episodes"]:
            continue  # e.g. --only, or files that all have disturbances
        r = g["force_rmse_n"]
        lines.append(
            f"| {name} | {g['episodes']} | {g['without_false_alarm']} | {g['false_alarms']} | "
            f"{g['compliant_without_cause_s']:.2f} | {_num(r['median'], 2)} / "
            f"{_num(r['p90'], 2)} / {_num(r['max'], 2)} | {g['rmse_within']} | {g['passed']} | "
            f"{_num(g['lowest_relative_score'], 2)} |"
        )
    lines += [
        "",
        f"| disturbance | n | detected | latency median / p90 / max [ms] | ≤ "
        f"{summary['latency_limit_ms']:g} ms | resumed | never touched |",
        "|---|---|---|---|---|---|---|",
    ]
    for kind, k in summary["by_kind"].items():
        lat = k["latency_ms"]
        lines.append(
            f"| {kind} | {k['n']} | {k['detected']} | {_num(lat['median'])} / "
            f"{_num(lat['p90'])} / {_num(lat['max'])} | {k['within_limit']} | {k['resumed']} | "
            f"{k['untouched']} |"
        )
    if summary["failed"]:
        lines += ["", "Failed:"]
        lines += [f"- `{name}`: {'; '.join(why)}" for name, why in summary["failed"].items()]
    else:
        lines += ["", "No episode failed."]
    return "\n".join(lines) + "\n"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``comply robustness``."""
    p.add_argument(
        "files",
        nargs="*",
        help="scenario files to run instead of sampled ones (reported as normal or disturbed "
        "by whether they have disturbances)",
    )
    p.add_argument("--n", type=int, default=10, help="normal and disturbed episodes, each")
    p.add_argument("--seed", type=int, default=0, help="the draw's seed (default 0)")
    p.add_argument("--ranges", default=None, metavar="FILE", help="an envelope TOML file")
    p.add_argument("--out", default="runs/robustness", metavar="DIR", help="its folder")
    p.add_argument(
        "--controller",
        default="adaptive",
        choices=("adaptive", "fixed_stiff", "fixed_compliant"),
    )
    p.add_argument(
        "--max-rmse-n", type=float, default=1.0, help="force RMSE over this fails an episode"
    )
    p.add_argument("--only", choices=("normal", "disturbed"), default=None, help="one half only")
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="episodes at a time, each its own processes, router and robot key (default 1; "
        "with more than 1 and no COMPLY_*CPUS variable set, the episodes are not pinned)",
    )
    detection_args(p)
    config_arg(p)


def main(args: argparse.Namespace, detection=None, out=sys.stdout, err=sys.stderr) -> int:
    """Run the episodes with ``detection`` (a :class:`~comply.launcher.detection.Detection`;
    None: the one of ``args``, ``comply eval``'s detector options) and print the report; 0 when
    every episode passed, 1 if one failed, 2 on bad arguments."""
    try:
        if detection is None:
            detection = detection_from_args(args)
        env = envelope_from_toml(args.ranges) if args.ranges else Envelope()
        if not 1 <= args.n <= 1000:
            raise ConfigError(f"--n must be 1 to 1000, got {args.n}")
        halves = [False, True] if args.only is None else [args.only == "disturbed"]
        if args.files:
            given = {load_scenario(f).name: f for f in args.files}
            if len(given) != len(args.files):
                raise ConfigError("two of the files have the same scenario name")
            scenarios = [load_scenario(f) for f in given.values()]
        else:
            scenarios = [
                s for d in halves for s in sample_scenarios(args.n, args.seed, env, disturbances=d)
            ]
    except ConfigError as exc:
        print(f"comply robustness: {exc}", file=err)
        return 2
    if not 1 <= args.jobs <= 64:
        print(f"comply robustness: --jobs must be 1 to 64, got {args.jobs}", file=err)
        return 2
    folder = Path(args.out)
    (folder / "scenarios").mkdir(parents=True, exist_ok=True)
    (folder / "eval").mkdir(parents=True, exist_ok=True)
    done = [0]
    lock = threading.Lock()

    def run(i: int, s) -> tuple[object, dict]:
        if args.files:
            path = Path(given[s.name])
        else:
            path = folder / "scenarios" / f"{s.name}.toml"
            path.write_text(scenario_file_text(s, "Drawn by comply robustness."), encoding="utf-8")
        code, result = run_eval(
            str(path),
            args.controller,
            out=io.StringIO(),
            detection=detection,
            config_file=getattr(args, "config", None),
            robot=f"job{i % args.jobs}",
            cpu_layout=args.jobs == 1,  # side by side, every episode's tick on one CPU: unpinned
        )
        result["exit_code"] = code
        (folder / "eval" / f"{s.name}.json").write_text(
            json.dumps(result, indent=2), encoding="utf-8"
        )
        why = failures(result, args.max_rmse_n)
        with lock:
            done[0] += 1
            bar.write(
                f"[{done[0]}/{len(scenarios)}] {s.name}: " + ("ok" if not why else "; ".join(why)),
                file=out,
            )
            bar.update()
        return s, result

    with (
        tqdm(total=len(scenarios), desc="episodes", file=err, disable=None, leave=False) as bar,
        ThreadPoolExecutor(max_workers=args.jobs) as pool,
    ):
        runs = list(pool.map(run, range(len(scenarios)), scenarios))
    summary = summarize(runs, args.max_rmse_n)
    what = f"{len(args.files)} files" if args.files else f"--n {args.n} --seed {args.seed}"
    header = (
        f"comply robustness {what}"
        + (f" --ranges {args.ranges}" if args.ranges else "")
        + f" --controller {args.controller} (detector {detection.detector}"
        + (
            f", models {detection.models} from {detection.models_dir})"
            if detection.detector == "bigru"
            else ")"
        )
    )
    text = report_text(summary, header)
    (folder / "robustness.md").write_text(text, encoding="utf-8")
    (folder / "robustness.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    out.write("\n" + text)
    return 0 if not summary["failed"] else 1
