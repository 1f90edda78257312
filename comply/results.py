"""``comply results`` (``make results``): run the episodes behind ``docs/results.md`` and write it.

Every table of the file comes from the lockstep episodes this command runs (``comply eval``'s
evaluation of each, kept as JSON under ``--out``), with the command that reproduces it; the
prose around the tables is this module's. Lockstep episodes give the same evaluation on any
machine and under any load, but for the measured compute times, which no table shows.

Sections (:data:`SECTIONS`):

- ``demo``: the demo with the defaults (``comply demo``'s episode);
- ``controller``: every shipped surface, constant and sine force, with the adaptive controller
  and the two fixed baselines, no detection;
- ``shipped``: the shipped files with a disturbance, the default detector and models;
- ``baselines``: the same files with the ``force_threshold`` and ``momentum`` detectors;
- ``sampled``: ``--n`` normal and ``--n`` disturbed files drawn from the envelope
  (``comply sample``), with the default models and with ``envelope,recovery``;
- ``starts``: the shipped files that start the arm away from the path (``start_*.toml``), the
  planned approach and the joint limits;
- ``ur5``: the demo and every shipped surface's files on the UR5 (copies with
  ``[robot] description = "ur5"``), the default detection.
"""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import textwrap
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path

from tqdm import tqdm

from common.errors import ComplyError
from common.scenario import load_scenario, scenario_file_text
from comply.launcher.detection import DEFAULT_DETECTION, NO_DETECTION, Detection
from comply.launcher.episode import run_eval
from comply.launcher.report import table
from comply.launcher.robustness import report_text, summarize
from comply.paths import DEMO_SCENARIO, REPO
from comply.sampler import Envelope, sample_scenarios

SCENARIOS = REPO / "deploy" / "scenarios"
SURFACES = ("flat", "slope", "step", "half_circle", "wave")
CONTROLLERS = ("adaptive", "fixed_stiff", "fixed_compliant")
SECTIONS = ("demo", "controller", "shipped", "baselines", "sampled", "starts", "ur5")
MAX_RMSE_N = 1.0
"""The force RMSE a robustness episode may have (``comply robustness --max-rmse-n``)."""


@dataclass(frozen=True)
class Job:
    """One episode: its scenario file, controller and detection; ``key`` names its JSON."""

    key: str
    scenario: Path
    controller: str = "adaptive"
    detection: Detection = DEFAULT_DETECTION


def disturbance_files() -> list[Path]:
    """The shipped scenario files with at least one disturbance, sorted."""
    return sorted(p for p in SCENARIOS.glob("*.toml") if load_scenario(p).disturbances)


def sampled_files(out: Path, n: int, seed: int) -> list[Path]:
    """``n`` normal then ``n`` disturbed files of the default envelope, written under ``out``."""
    folder = out / "sampled-scenarios"
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for disturbed in (False, True):
        for s in sample_scenarios(n, seed, Envelope(), disturbances=disturbed):
            path = folder / f"{s.name}.toml"
            path.write_text(scenario_file_text(s, "Drawn by comply results."), encoding="utf-8")
            paths.append(path)
    return paths


def arm_files(out: Path, description: str) -> list[Path]:
    """The demo and every surface's constant and sine file with ``[robot] description`` set to
    ``description``, written under ``out/<description>-scenarios``."""
    folder = out / f"{description}-scenarios"
    folder.mkdir(parents=True, exist_ok=True)
    sources = [
        DEMO_SCENARIO,
        *(SCENARIOS / f"{s}{v}.toml" for s in SURFACES for v in ("", "_sine")),
    ]
    paths = []
    for source in sources:
        s = load_scenario(source)
        s = replace(
            s, name=f"{description}_{s.name}", robot=replace(s.robot, description=description)
        )
        path = folder / f"{s.name}.toml"
        path.write_text(
            scenario_file_text(s, f"{source.name} on the {description}."), encoding="utf-8"
        )
        paths.append(path)
    return paths


def jobs(section: str, out: Path, n: int, seed: int) -> list[Job]:
    """The episodes of ``section``."""
    if section == "demo":
        return [Job("demo/demo", DEMO_SCENARIO)]
    if section == "controller":
        return [
            Job(f"controller/{s}{v}-{c}", SCENARIOS / f"{s}{v}.toml", c, NO_DETECTION)
            for s in SURFACES
            for v in ("", "_sine")
            for c in CONTROLLERS
        ]
    if section == "shipped":
        return [Job(f"shipped/{p.stem}", p) for p in disturbance_files()]
    if section == "baselines":
        return [
            Job(f"baselines/{d}/{p.stem}", p, detection=replace(DEFAULT_DETECTION, detector=d))
            for d in ("force_threshold", "momentum")
            for p in disturbance_files()
        ]
    if section == "sampled":
        files = sampled_files(out, n, seed)
        envelope = replace(DEFAULT_DETECTION, models="envelope,recovery")
        return [Job(f"sampled/default/{p.stem}", p) for p in files] + [
            Job(f"sampled/envelope/{p.stem}", p, detection=envelope) for p in files
        ]
    if section == "starts":
        return [Job(f"starts/{p.stem}", p) for p in sorted(SCENARIOS.glob("start_*.toml"))]
    if section == "ur5":
        return [Job(f"ur5/{p.stem}", p) for p in arm_files(out, "ur5")]
    raise ComplyError(f"no section {section!r}; sections: {', '.join(SECTIONS)}")


def run_jobs(todo: list[Job], out: Path, jobs_at_once: int, reuse: bool, log) -> dict[str, dict]:
    """Each job's evaluation (key → evaluation), run ``jobs_at_once`` at a time (each its own
    processes under its own robot key) or read back from ``out/KEY.json`` with ``reuse``."""
    results: dict[str, dict] = {}
    lock = threading.Lock()

    def one(i: int, job: Job) -> None:
        path = out / f"{job.key}.json"
        if reuse and path.is_file():
            result = json.loads(path.read_text())
        else:
            code, result = run_eval(
                str(job.scenario),
                job.controller,
                out=io.StringIO(),
                detection=job.detection,
                robot=f"results{i % jobs_at_once}",
                cpu_layout=jobs_at_once == 1,
            )
            result["exit_code"] = code
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(result, indent=2), encoding="utf-8")
        with lock:
            results[job.key] = result
            bar.write(f"[{len(results)}/{len(todo)}] {job.key}", file=log)
            bar.update()

    with (
        tqdm(total=len(todo), desc="episodes", file=sys.stderr, disable=None, leave=False) as bar,
        ThreadPoolExecutor(max_workers=jobs_at_once) as pool,
    ):
        list(pool.map(one, range(len(todo)), todo))
    return results


def _ms(x) -> str:
    return "—" if x is None else f"{x:.0f}"


def _events_text(result: dict) -> str:
    parts = []
    for e in result["events"]:
        if e["onset_s"] is None:
            parts.append(f"{e['kind']} never reached")
            continue
        seen = "missed" if e["latency_ms"] is None else f"{_ms(e['latency_ms'])} ms"
        back = "resumed" if e["resumed_s"] is not None else "**not resumed**"
        parts.append(f"{e['kind']} {seen}, {back}")
    return "; ".join(parts)


def _s(x) -> str:
    return "—" if x is None else f"{x:.2f}"


def demo_text(results: dict[str, dict]) -> list[str]:
    """The demo's disturbances: latency, stiffness drop, resumption."""
    r = results["demo/demo"]
    rows = [
        "| disturbance | at [s] | detected after [ms] | stiffness ≤ 2 % after [ms] "
        "| resumed at [s] |",
        "|---|---|---|---|---|",
    ]
    for e in r["events"]:
        rows.append(
            f"| {e['kind']} | {e['at_s']:g} | {_ms(e['latency_ms'])} | "
            f"{_ms(e['stiffness_drop_ms'])} | {_s(e['resumed_s'])} |"
        )
    return [
        "## The demo",
        "",
        "`comply demo`: `deploy/scenarios/demo.toml`, the adaptive controller, models "
        f"{', '.join(r['models'])}, lockstep.",
        "",
        *rows,
        "",
        f"False alarms: {r['false_alarms']}. Force RMSE in normal wiping "
        f"{r['force_rmse_n']:.3f} N, path RMSE {1000 * r['path_rmse_m']:.2f} mm.",
    ]


def controller_text(results: dict[str, dict], out: Path) -> list[str]:
    """Force and path tracking of every surface and controller."""
    keys = sorted(k for k in results if k.startswith("controller/"))
    return [
        "## Controller: force and path tracking",
        "",
        "Every shipped surface (`deploy/scenarios/SURFACE.toml`: a 10-cm circle every 4 s at "
        "10 N, 45 s; `SURFACE_sine.toml`: the paper's 10 − 5 sin(2πt/T) N) with the adaptive "
        "controller and the two fixed baselines, no detection. One row: `comply eval "
        "deploy/scenarios/step.toml --controller fixed_stiff --detector none`. Force RMSE: "
        "measured − target force along the estimated surface normal in normal phases (after "
        "2 s); path RMSE: the tool point's in-plane distance from the pattern's path "
        "(`docs/eval.md`).",
        "",
        *table([str(out / f"{k}.json") for k in keys], realtime=False).splitlines(),
    ]


def _pairs(results: dict[str, dict], prefix: str):
    return [
        (load_scenario(results[k]["_scenario_path"]), results[k])
        for k in sorted(results)
        if k.startswith(prefix)
    ]


def shipped_text(results: dict[str, dict]) -> list[str]:
    """The shipped disturbance files with the default detector."""
    pairs = _pairs(results, "shipped/")
    rows = ["| file | false alarms | force RMSE [N] | disturbances |", "|---|---|---|---|"]
    for s, r in pairs:
        rows.append(
            f"| `{s.name}` | {r['false_alarms']} | {r['force_rmse_n']:.2f} | {_events_text(r)} |"
        )
    summary = summarize(pairs, MAX_RMSE_N)
    return [
        "## Detection on the shipped disturbance files",
        "",
        f"The {len(pairs)} files of `deploy/scenarios/` with a disturbance, the defaults "
        "(`comply robustness $(grep -l '^\\[\\[disturbances' deploy/scenarios/*.toml)`). "
        "Latency: from the disturbance's first contact with the robot to the supervisor's "
        "switch to adaptive; a false alarm: a switch outside every disturbance and its "
        "recovery (`docs/eval.md`).",
        "",
        *report_text(summary).splitlines(),
        "",
        *rows,
    ]


def baselines_text(results: dict[str, dict]) -> list[str]:
    """The same files with the baseline detectors."""
    lines = [
        "## The baselines on the same files",
        "",
        "`--detector force_threshold` (|F − F_d| over 5 N) and `--detector momentum` (De "
        "Luca's momentum observer on the joint torques, the tool's measured wrench taken out, "
        "over 1 N·m), otherwise as above.",
    ]
    for d in ("force_threshold", "momentum"):
        summary = summarize(_pairs(results, f"baselines/{d}/"), MAX_RMSE_N)
        lines += ["", f"### {d}", "", *report_text(summary).splitlines()]
    return lines


def sampled_text(results: dict[str, dict], n: int, seed: int) -> list[str]:
    """Sampled files of the envelope with the default and the envelope models."""
    lines = [
        "## Sampled surfaces, forces and motions",
        "",
        f"{n} normal and {n} disturbed files drawn from the default envelope "
        f"(`comply robustness --n {n} --seed {seed}`; the envelope: `comply sample "
        "--print-envelope`, `docs/scenarios.md`), with the default models and with "
        "`--models envelope,recovery` (trained on sampled normal wiping, `models/README.md`). "
        f"An episode fails with a false alarm, a disturbance not detected (a friction patch "
        f"may pass unseen) or not resumed, or a force RMSE over {MAX_RMSE_N:g} N.",
    ]
    for name, label in (("default", "default models"), ("envelope", "`envelope,recovery`")):
        summary = summarize(_pairs(results, f"sampled/{name}/"), MAX_RMSE_N)
        lines += ["", f"### With the {label}", "", *report_text(summary).splitlines()]
    return lines


def starts_text(results: dict[str, dict]) -> list[str]:
    """The starts away from the path: the approach, the joints' speeds and limits, wiping."""
    rows = [
        "| file | start | wiping from [s] | fastest joint [% of limit] | limits acted [ticks] "
        "| false alarms | force RMSE [N] | path RMSE [mm] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s, r in _pairs(results, "starts/"):
        start = s.robot.start
        if start == "joints":
            start = "[" + ", ".join(f"{q:g}" for q in s.robot.start_joints_rad) + "]"
        acted = ", ".join(f"{k} {v}" for k, v in r["limit_ticks"].items() if v) or "none"
        rows.append(
            f"| `{s.name}` | {start} | {_s(r['wiping_start_s'])} | "
            f"{100 * r['joint_speed_share_max']:.0f} | {acted} | {r['false_alarms']} | "
            f"{r['force_rmse_n']:.3f} | {1000 * r['path_rmse_m']:.2f} |"
        )
    return [
        "## Starts away from the path",
        "",
        "`deploy/scenarios/start_*.toml`: the flat table's circle at 10 N for 20 s, the arm "
        "starting in the ready posture or at other joint positions 0.4 to 0.8 m from the path, "
        "the defaults (`comply eval deploy/scenarios/start_ready.toml`). The controller plans "
        'its approach, lands and wipes (`docs/controller.md`, "The planned approach"); '
        "wiping from: the pattern's start; fastest joint: the largest |q̇ᵢ| / q̇ᵢ,max of the "
        "episode; limits acted: the ticks each joint limit changed the torque "
        "(`limit_ticks`, `docs/eval.md`).",
        "",
        *rows,
    ]


def arm_text(results: dict[str, dict], name: str) -> list[str]:
    """The demo and the surfaces on another arm: tracking, speeds, detection."""
    rows = [
        "| file | force RMSE [N] | path RMSE [mm] | fastest joint [% of limit] | false alarms "
        "| disturbances |",
        "|---|---|---|---|---|---|",
    ]
    for s, r in _pairs(results, f"{name}/"):
        rows.append(
            f"| `{s.name}` | {r['force_rmse_n']:.3f} | {1000 * r['path_rmse_m']:.2f} | "
            f"{100 * r['joint_speed_share_max']:.0f} | {r['false_alarms']} | "
            f"{_events_text(r) if r['events'] else '—'} |"
        )
    return [
        f"## The {name.upper()}",
        "",
        f"`deploy/robots/{name}.toml` (docs/robots.md) with the same sponge: the demo and every "
        "shipped surface, constant and sine force, the defaults and the shipped models, not "
        f'retrained (copies of the files with `[robot] description = "{name}"`; `comply '
        f"results --sections {name}`).",
        "",
        *rows,
    ]


def header(args: argparse.Namespace) -> list[str]:
    commit = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    return [
        "# Results",
        "",
        f"Generated by `make results` (`comply results --n {args.n} --seed {args.seed}`) at "
        f"commit {commit or 'unknown'} on {datetime.now(UTC):%Y-%m-%d}; do not edit by hand. "
        "Every episode is lockstep: its evaluation is the same on any machine and under any "
        "load. What each figure means: `docs/eval.md`; speed and memory: `bench/README.md`.",
    ]


def render(results: dict[str, dict], args: argparse.Namespace, out: Path) -> str:
    """The whole of ``docs/results.md`` from the sections' evaluations."""
    parts = [header(args)]
    if "demo/demo" in results:
        parts.append(demo_text(results))
    if any(k.startswith("controller/") for k in results):
        parts.append(controller_text(results, out))
    if any(k.startswith("shipped/") for k in results):
        parts.append(shipped_text(results))
    if any(k.startswith("baselines/") for k in results):
        parts.append(baselines_text(results))
    if any(k.startswith("sampled/") for k in results):
        parts.append(sampled_text(results, args.n, args.seed))
    if any(k.startswith("starts/") for k in results):
        parts.append(starts_text(results))
    if any(k.startswith("ur5/") for k in results):
        parts.append(arm_text(results, "ur5"))
    return "\n\n".join("\n".join(_wrapped(p)) for p in parts) + "\n"


def _wrapped(lines: list[str], width: int = 100) -> list[str]:
    """Prose lines wrapped at ``width``; tables, list items and headings as they are."""
    out = []
    for line in lines:
        if len(line) <= width or line.startswith(("|", "-", "#")):
            out.append(line)
        else:
            out += textwrap.wrap(line, width, break_long_words=False, break_on_hyphens=False)
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``comply results``."""
    p.add_argument(
        "--sections",
        default=",".join(SECTIONS),
        help=f"comma-separated sections to run (default all: {','.join(SECTIONS)})",
    )
    p.add_argument("--n", type=int, default=10, help="sampled normal and disturbed files, each")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampled files (default 0)")
    p.add_argument("--jobs", type=int, default=2, help="episodes at a time (default 2)")
    p.add_argument("--out", default="runs/results", help="the evaluations' folder")
    p.add_argument(
        "--reuse",
        action="store_true",
        help="read an episode's evaluation from --out when it is there instead of running it",
    )
    p.add_argument(
        "--write", default="docs/results.md", metavar="FILE", help="the markdown written"
    )


def main(args: argparse.Namespace) -> int:
    """Run the sections' episodes, write ``--write``; 0, or 2 on bad arguments."""
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown or not 1 <= args.jobs <= 64 or not 1 <= args.n <= 1000:
        print(
            f"comply results: sections from {', '.join(SECTIONS)} (got {args.sections}), "
            "--jobs 1 to 64, --n 1 to 1000",
            file=sys.stderr,
        )
        return 2
    out = Path(args.out)
    todo = [j for s in sections for j in jobs(s, out, args.n, args.seed)]
    results = run_jobs(todo, out, args.jobs, args.reuse, sys.stdout)
    paths = {j.key: str(j.scenario) for j in todo}
    for key, result in results.items():
        result["_scenario_path"] = paths[key]
    Path(args.write).write_text(render(results, args, out), encoding="utf-8")
    print(f"wrote {args.write}")
    return 0
