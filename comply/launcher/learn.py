"""``comply learn``: the paper's learning procedure as one command.

1. Run every *normal* scenario with high stiffness (``fixed_stiff``, no detection) and collect
   its telemetry; train model 1 (``--name``, default ``wipe``) on the normal windows.
2. Run every *disturbed* scenario with the adaptive controller and the models learned so far
   (predictor + supervisor, lockstep), recording each episode for the Rerun timeline.
3. If the robot misbehaved, collect the data of what was misjudged, train a model on it, add it
   to the set and go back to 2; stop when every episode passes or after ``--rounds`` rounds:

   - it stopped stiff wiping with no interference (a false alarm that left ``normal``: the
     models do not know this surface or force): each such scenario is wiped again stiffly and
     undisturbed (``fixed_stiff``, its disturbances dropped, ``--episodes`` new seeds per
     round), and a model of normal wiping (``--name`` with a number: ``wipe2``, ``wipe3``, ...)
     is trained on those episodes (``--select normal``);
   - a disturbance not detected, the task not resumed at full stiffness after a disturbance
     ("stuck in recovery"), or a detection that interrupted a recovery with no interference:
     another model (``--extra-name``, default ``recovery``; ``recovery2``, ... when the set
     has that name) is trained on the windows where it misbehaved (``--select misbehaviour``:
     compliant or recovering outside every disturbance). The judged episodes cut every
     recovery short (the models find it abnormal after a fraction of a second, so the data
     never shows the tool pressing again), so each such scenario is also run once more with
     recovery not interruptible (``modes.interrupt_recovery = false``): that episode's whole
     recoveries join the new model's training data.

Each round's episodes are new episodes with the grown set (the predictor of a running episode
takes a new model through the models queryable; see ``comply models``). The work directory
keeps every dataset, recording and evaluation; collected normal datasets are reused when the
command runs again, so it continues where it stopped. The report (``learn.json``) lists each
round's models and per-episode verdict (and, noted but not a failure, the detections slower
than the paper's 70 ms: another model cannot make the model of stiff wiping see sooner): round
1 with model 1 alone against round 2 with models 1 + 2 is the paper's Fig. 5.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from common.errors import ComplyError
from common.forcemodel.repository import INPUT_SETS
from common.scenario import load_scenario
from comply.config import ComplyConfig, load, render
from comply.evaluation import acted
from comply.launcher.collect import collect, episode_dataset, scenario_toml, with_seed
from comply.launcher.detection import Detection, config_arg, predictor_options
from comply.launcher.episode import evaluate_record, run_episode
from comply.training.dataset import read_dataset, selection_mask, write_dataset
from comply.training.train import TrainConfig, fit_and_save, train_command
from services.predictor.config import PredictorConfig


@dataclass(frozen=True)
class LearnPlan:
    """What ``comply learn`` runs.

    normal: scenario files of normal wiping for model 1 (their disturbances, if any, are
        dropped: model 1 learns only stiff, undisturbed wiping).
    disturbed: scenario files the adaptive robot must pass.
    start_models: models already learned (``name@version``): step 1 is skipped and the rounds
        start from these (to continue an earlier run).
    episodes: seeds per normal scenario (the scenario's seed, +1, ...).
    name, extra_name: model 1's name; the name of the models added in later rounds.
    models_dir: the model repository new versions go to.
    work_dir: datasets, recordings, evaluations and the report.
    rounds: most adaptive rounds.
    score_every_ticks, score_samples, threshold: the predictor's scoring period [ticks] and
        judged samples per window, and the supervisor's threshold (None: its config's).
    train: the training options (model 1 selects normal windows, the others misbehaviour).
    config_file: the configuration file (``comply.toml``) of every episode's services, so the
        models describe the controller that will run with them; None: the defaults.
    verbose: stream the services' logs of the judged episodes instead of a progress bar.
    """

    normal: tuple[str, ...]
    disturbed: tuple[str, ...]
    start_models: tuple[str, ...] = ()
    episodes: int = 2
    name: str = "wipe"
    extra_name: str = "recovery"
    models_dir: str = "models"
    work_dir: str = "runs/learn"
    rounds: int = 3
    score_every_ticks: int = PredictorConfig.score_every_ticks
    score_samples: int = PredictorConfig.score_samples
    threshold: float | None = None
    train: TrainConfig = field(default_factory=TrainConfig)
    config_file: str | None = None
    verbose: bool = False

    def __post_init__(self) -> None:
        if not self.normal and not self.start_models:
            raise ComplyError("learn: give normal scenarios (--normal) or --start-models")
        if not self.disturbed:
            raise ComplyError("learn: give at least one disturbed scenario")
        if self.episodes < 1 or self.rounds < 1:
            raise ComplyError(
                f"learn: --episodes {self.episodes} and --rounds {self.rounds} must be ≥ 1"
            )
        for path in (*self.normal, *self.disturbed):
            load_scenario(path)  # every file valid before anything runs


PAPER_LATENCY_MS = 70.0
"""The paper's detection latency [ms]; a slower detection is reported by :func:`slow_detections`
(not a failure of the procedure: another model cannot make the stiff-wiping model see sooner)."""


def slow_detections(evaluation: dict, limit_ms: float = PAPER_LATENCY_MS) -> list[str]:
    """The disturbances of one evaluated episode detected more than ``limit_ms`` after their
    onset, e.g. ``"block seen 103 ms after its onset (over 70 ms)"``."""
    return [
        f"{e['kind']} seen {e['latency_ms']:.0f} ms after its onset (over {limit_ms:g} ms)"
        for e in evaluation.get("events", [])
        if e.get("latency_ms") is not None and e["latency_ms"] > limit_ms
    ]


def verdict(evaluation: dict) -> list[str]:
    """What went wrong in one evaluated episode (empty: it passed)."""
    problems = []
    for e in evaluation.get("events", []):
        if e["detected_s"] is None and acted(e):
            problems.append(f"{e['kind']} at {e['at_s']:g} s not detected")
        if e["resumed_s"] is None:
            problems.append(f"not resumed at full stiffness after the {e['kind']} (stuck)")
    if evaluation.get("false_alarms"):
        times = ", ".join(f"{t:.1f}" for t in evaluation.get("false_alarm_s", []))
        problems.append(
            f"{evaluation['false_alarms']} detection(s) without interference ({times} s)"
        )
    if not evaluation.get("resumed", True):
        problems.append("not back at full stiffness at the end")
    return list(dict.fromkeys(problems))


def _normal_dataset(path: str, seed: int, out_dir: Path, out, config_file=None) -> Path:
    """The stiff, undisturbed dataset of scenario ``path`` with ``seed`` (reused if present)."""
    scenario = load_scenario(path)
    target = out_dir / f"{scenario.name}-s{seed}.parquet"
    if target.exists():
        print(f"reusing {target}", file=out)
        return target
    data = with_seed(scenario, seed)
    data["disturbances"] = []
    clean = out_dir / ".scenarios" / f"{scenario.name}.toml"
    clean.parent.mkdir(parents=True, exist_ok=True)
    clean.write_text(scenario_toml(data), encoding="utf-8")
    code, written = collect(
        str(clean),
        1,
        out_dir,
        controller="fixed_stiff",
        seed0=seed,
        out=out,
        config_file=config_file,
    )
    if code != 0 or not written:
        raise ComplyError(f"learn: collecting {path} (seed {seed}) failed (exit {code})")
    return written[0]


def _train(paths: list[Path], name: str, config: TrainConfig, plan: LearnPlan, out) -> str:
    """Train and save ``name``; returns its ``name@version``."""
    command = train_command(paths, name, plan.models_dir, config)
    where, metrics = fit_and_save(
        [str(p) for p in paths], name, config, models_dir=plan.models_dir, command=command
    )
    ref = f"{where.parent.name}@{where.name}"
    print(
        f"trained {ref}: val NLL/step {metrics.get('val_nll_per_step'):.3f}, reference "
        f"{metrics.get('score_reference'):.1f}",
        file=out,
    )
    return ref


def _detection(models: list[str], plan: LearnPlan):
    return Detection(
        detector="bigru",
        models=",".join(models),
        models_dir=plan.models_dir,
        score_every_ticks=plan.score_every_ticks,
        score_samples=plan.score_samples,
        threshold=plan.threshold,
    )


def _episode(
    path: str,
    detection,
    dataset: Path,
    out,
    what: str,
    record_dir=None,
    config_file=None,
    verbose: bool = False,
):
    """One adaptive episode of scenario ``path``: its record, and its dataset written to
    ``dataset``; ComplyError naming ``what`` if it fails. The services' logs go to ``out`` when
    ``verbose``; else a progress bar of the episode and its events show on stderr, and the logs
    only if it fails."""
    logs = out if verbose else io.StringIO()
    code, record = run_episode(
        path,
        "adaptive",
        out=logs,
        record_dir=record_dir,
        detection=detection,
        config_file=config_file,
        dataset=True,
        progress=None if verbose else sys.stderr,
    )
    if code != 0 or record is None or not record.complete:
        if not verbose:
            print(logs.getvalue()[-LOG_TAIL_CHARS:], file=sys.stderr)
        why = "" if record is None else f": {record.incomplete_reason}"
        raise ComplyError(f"learn: {what} {path} failed (exit {code}){why}")
    return record, write_dataset(dataset, episode_dataset(record, scenario_path=path))


def _round(k: int, models: list[str], plan: LearnPlan, out) -> list[dict]:
    """Run every disturbed scenario with ``models``; their evaluations and dataset files."""
    round_dir = Path(plan.work_dir) / f"round{k}"
    round_dir.mkdir(parents=True, exist_ok=True)
    detection = _detection(models, plan)
    results = []
    for path in plan.disturbed:
        name = load_scenario(path).name
        print(f"round {k}: {name} with {', '.join(models)}", file=out, flush=True)
        record, data = _episode(
            path, detection, round_dir / f"{name}.parquet", out, f"round {k}, episode",
            record_dir=str(round_dir),
            config_file=plan.config_file,
            verbose=plan.verbose,
        )  # fmt: skip
        evaluation = evaluate_record(record)
        problems = verdict(evaluation)
        (round_dir / f"{name}.json").write_text(json.dumps(evaluation, indent=2) + "\n")
        slow = slow_detections(evaluation)
        line = "passed" if not problems else "; ".join(problems)
        if slow:
            line += f" (note: {'; '.join(slow)})"
        print(f"round {k}: {name}: {line}", file=out, flush=True)
        results.append(
            {
                "scenario": name,
                "path": path,
                "passed": not problems,
                "problems": problems,
                "slow_detections": slow,
                "dataset": str(data),
                "recording": str(round_dir / name / "recording.rrd"),
                "events": evaluation["events"],
                "false_alarms": evaluation["false_alarms"],
                "false_alarm_from": evaluation.get("false_alarm_from", []),
                "resumed": evaluation["resumed"],
                "force_rmse_n": evaluation["force_rmse_n"],
            }
        )
    return results


LOG_TAIL_CHARS = 6000
"""Of a failed episode's service logs, this much of the end is printed."""


def collect_config(config_file: str | None) -> ComplyConfig:
    """The configuration of the recovery-collection episodes: ``config_file``'s (or the
    defaults) with ``[supervisor.modes] interrupt_recovery = false``: every recovery runs to
    the end."""
    config = load(config_file)
    modes = replace(config.supervisor.modes, interrupt_recovery=False)
    return replace(config, supervisor=replace(config.supervisor, modes=modes))


def _collect_recoveries(k: int, models: list[str], paths: list[str], plan: LearnPlan, out):
    """Run ``paths`` again with uninterruptible recovery; their dataset files."""
    round_dir = Path(plan.work_dir) / f"round{k}"
    config = round_dir / "collect.toml"
    config.write_text(render(collect_config(plan.config_file)), encoding="utf-8")
    detection = _detection(models, plan)
    files = []
    for path in paths:
        name = load_scenario(path).name
        print(f"round {k}: {name}: collecting whole recoveries", file=out, flush=True)
        dataset = round_dir / f"{name}-recoveries.parquet"
        what = f"round {k}, collecting"
        _, data = _episode(
            path, detection, dataset, out, what, config_file=str(config), verbose=plan.verbose
        )
        files.append(data)
    return files


def stopped_normal_wiping(result: dict) -> bool:
    """A round's episode in which the detector stopped stiff wiping with no interference."""
    return "normal" in result.get("false_alarm_from", [])


def misbehaved_in_recovery(result: dict) -> bool:
    """A round's failed episode with a failure the recovery data can mend: a disturbance not
    detected, no return to full stiffness after one, a false alarm during a recovery, or a
    failure no false alarm explains."""
    origins = result.get("false_alarm_from", [])
    events = result.get("events", [])
    if any((e["detected_s"] is None and acted(e)) or e["resumed_s"] is None for e in events):
        return True
    if any(m != "normal" for m in origins):
        return True
    return not result["passed"] and not origins


def _next_name(base: str, models: list[str]) -> str:
    """``base``, or ``base2``, ``base3``, ... : the first name no model of ``models`` has."""
    taken = {m.partition("@")[0] for m in models}
    return next(n for n in (base, *(f"{base}{i}" for i in range(2, 100))) if n not in taken)


def _collect_surfaces(k: int, paths: list[str], plan: LearnPlan, out) -> list[Path]:
    """Stiff, undisturbed episodes of ``paths`` with the seeds of round ``k`` (``episodes``
    new seeds per round, after the scenario's own)."""
    normal_dir = Path(plan.work_dir) / "normal"
    normal_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for path in paths:
        scenario = load_scenario(path)
        first = scenario.seed + k * plan.episodes
        print(f"round {k}: {scenario.name}: collecting stiff normal wiping", file=out, flush=True)
        files += [
            _normal_dataset(path, first + i, normal_dir, out, plan.config_file)
            for i in range(plan.episodes)
        ]
    return files


def _misbehaviour_rows(path: str) -> int:
    return int(selection_mask(read_dataset(path), "misbehaviour").sum())


def learn(plan: LearnPlan, out=sys.stdout) -> dict:
    """Run the procedure of the module docstring; returns the report (also ``learn.json``)."""
    load(plan.config_file)  # before the first episode
    work = Path(plan.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    report: dict = {"plan": {**asdict(plan), "train": asdict(plan.train)}, "rounds": []}

    def save() -> None:
        (work / "learn.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")

    if plan.start_models:
        models = list(plan.start_models)
        report["model_1"] = {"ref": models[0], "given": True}
    else:
        normal_dir = work / "normal"
        normal_dir.mkdir(exist_ok=True)
        files = []
        for path in plan.normal:
            first = load_scenario(path).seed
            files += [
                _normal_dataset(path, first + i, normal_dir, out, plan.config_file)
                for i in range(plan.episodes)
            ]
        models = [_train(files, plan.name, replace(plan.train, select="normal"), plan, out)]
        report["model_1"] = {"ref": models[0], "datasets": [str(f) for f in files]}
    save()
    for k in range(1, plan.rounds + 1):
        results = _round(k, models, plan, out)
        report["rounds"].append({"round": k, "models": list(models), "episodes": results})
        save()
        failed = [r for r in results if not r["passed"]]
        if not failed:
            print(f"learn: every episode passed in round {k} with {', '.join(models)}", file=out)
            report["passed"] = True
            save()
            return report
        if k == plan.rounds:
            break
        added = []
        surfaces = [r["path"] for r in failed if stopped_normal_wiping(r)]
        if surfaces:
            wiped = _collect_surfaces(k, surfaces, plan, out)
            report["rounds"][-1]["collected_normal"] = [str(c) for c in wiped]
            save()
            name = _next_name(plan.name, models)
            added.append(_train(wiped, name, replace(plan.train, select="normal"), plan, out))
        recovering = [r for r in failed if misbehaved_in_recovery(r)]
        if recovering:
            paths = [r["path"] for r in recovering]
            collected = _collect_recoveries(k, models, paths, plan, out)
            report["rounds"][-1]["collected"] = [str(c) for c in collected]
            save()
            data = [
                d
                for d in (*(r["dataset"] for r in recovering), *map(str, collected))
                if _misbehaviour_rows(d) > 0
            ]
            if data:
                name = _next_name(plan.extra_name, models)
                config = replace(plan.train, select="misbehaviour")
                added.append(_train([Path(d) for d in data], name, config, plan, out))
        if not added:
            print(
                "learn: the robot failed but never misbehaved outside a disturbance; no data "
                "for another model",
                file=out,
            )
            break
        models += added
        save()
    report["passed"] = False
    save()
    print(f"learn: not every episode passed after {len(report['rounds'])} round(s)", file=out)
    return report


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("disturbed", nargs="+", help="scenario files the adaptive robot must pass")
    config_arg(p)
    p.add_argument(
        "--verbose",
        action="store_true",
        help="stream the services' logs of the judged episodes instead of a progress bar",
    )
    p.add_argument(
        "--normal", nargs="+", default=(), help="scenario files of normal wiping (model 1)"
    )
    p.add_argument(
        "--start-models",
        default=None,
        help="name@version,... already learned: skip model 1 and start the rounds from these",
    )
    p.add_argument(
        "--inputs",
        default=TrainConfig.inputs,
        choices=tuple(INPUT_SETS),
        help=f"model inputs ({TrainConfig.inputs}, as the shipped models)",
    )
    p.add_argument("--episodes", type=int, default=2, help="seeds per normal scenario (2)")
    p.add_argument("--name", default="wipe", help="model 1's name (wipe)")
    p.add_argument("--extra-name", default="recovery", help="name of later models (recovery)")
    p.add_argument(
        "--models-dir",
        default=None,
        help="model repository (default [predictor] models_dir of --config, models)",
    )
    p.add_argument("--work-dir", default="runs/learn", help="datasets, recordings, report")
    p.add_argument("--rounds", type=int, default=3, help="most adaptive rounds (3)")
    p.add_argument(
        "--score-every-ticks",
        type=int,
        default=None,
        help="score every Nth control tick (default [predictor] score_every_ticks, "
        f"{PredictorConfig.score_every_ticks})",
    )
    p.add_argument(
        "--score-samples",
        type=int,
        default=None,
        help="judged samples per window, 0 = all (default [predictor] score_samples, "
        f"{PredictorConfig.score_samples})",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="supervisor threshold, calibrated for --score-every-ticks",
    )
    p.add_argument(
        "--epochs", type=int, default=TrainConfig.epochs, help=f"epochs ({TrainConfig.epochs})"
    )
    p.add_argument(
        "--sigma-floor-n",
        type=float,
        default=TrainConfig.sigma_floor_n,
        help=f"σ floor [N] ({TrainConfig.sigma_floor_n:g}, as the shipped models)",
    )
    p.add_argument(
        "--sample-period-s",
        type=float,
        default=TrainConfig.sample_period_s,
        help=f"period of the models' samples [s] ({TrainConfig.sample_period_s:g}, as the "
        "shipped models); with one judged sample, score once per sample (--score-every-ticks)",
    )
    p.add_argument(
        "--window",
        type=int,
        default=TrainConfig.window,
        help=f"samples per window ({TrainConfig.window}, as the shipped models)",
    )


def plan_from_args(args: argparse.Namespace) -> LearnPlan:
    """The LearnPlan of parsed ``comply learn`` arguments (the detection options not given from
    the ``--config`` file's ``[predictor]`` table); ComplyError if one is invalid."""
    detection = predictor_options(args, "models_dir", "score_every_ticks", "score_samples")
    return LearnPlan(
        normal=tuple(args.normal),
        disturbed=tuple(args.disturbed),
        start_models=tuple(r.strip() for r in (args.start_models or "").split(",") if r),
        episodes=args.episodes,
        name=args.name,
        extra_name=args.extra_name,
        models_dir=detection["models_dir"],
        work_dir=args.work_dir,
        rounds=args.rounds,
        score_every_ticks=detection["score_every_ticks"],
        score_samples=detection["score_samples"],
        threshold=args.threshold,
        config_file=args.config,
        verbose=args.verbose,
        train=TrainConfig(
            epochs=args.epochs,
            sigma_floor_n=args.sigma_floor_n,
            inputs=args.inputs,
            sample_period_s=args.sample_period_s,
            window=args.window,
        ),
    )


def main(args: argparse.Namespace) -> int:
    try:
        plan = plan_from_args(args)
        report = learn(plan)
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"report: {Path(plan.work_dir) / 'learn.json'}")
    return 0 if report.get("passed") else 1
