"""``comply collect``: run episodes over Zenoh as ``comply eval`` does and save their telemetry
as datasets (``comply.training.dataset``), one Parquet file per episode.

Episode k runs the scenario with seed SEED0 + k. The sim and the supervisor take the seed only
from the scenario file they are given, so each episode gets a copy of the scenario with the
seed replaced, written as TOML to a temporary directory under the output directory and deleted
after the run; the dataset's metadata keeps the original scenario path.
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.errors import ComplyError
from common.scenario import (
    Scenario,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
    scenario_toml,
)
from comply.config import load
from comply.evaluation import EvalConfig, normal_mask
from comply.launcher.detection import (
    CONTROLLERS,
    config_arg,
    detection_args,
    detection_from_args,
)
from comply.launcher.episode import EpisodeRecord, run_episode
from comply.training.dataset import (
    Dataset,
    disturbance_labels,
    make_meta,
    table_from_columns,
    write_dataset,
)


def with_seed(scenario: Scenario, seed: int) -> dict:
    """The scenario as a dict with its seed replaced (validated)."""
    data = scenario_to_dict(scenario)
    data["seed"] = seed
    scenario_from_dict(data)  # fails here, naming the key, if the seed is out of range
    return data


def episode_dataset(
    record: EpisodeRecord,
    *,
    scenario_path: str,
    config: EvalConfig = EvalConfig(),
) -> Dataset:
    """The dataset of one recorded episode: a row per telemetry tick, sorted by tick (the
    episode run with ``run_episode(..., dataset=True)``)."""
    tel = record.telemetry
    data = tel.dataset
    if data is None:
        raise ComplyError(f"{record.scenario.name}: the episode was not recorded for a dataset")
    if not len(tel):
        raise ComplyError(f"{record.scenario.name}: the episode produced no telemetry")
    in_contact, known = record.states.contact_at(tel.tick)
    # None: that tick's state was not recorded
    contact = [bool(c) if k else None for c, k in zip(in_contact, known, strict=True)]
    tick = tel.tick
    t_s = tel.t_sim
    modes = tel.mode
    v_tool = data["v_tool"]  # (N, 6)
    wrench_tool = data["wrench_tool"]  # (N, 6)
    moving = tick > 0
    dt_s = float(np.median(t_s[moving] / tick[moving])) if moving.any() else 0.001
    dt_s = round(dt_s, 9)
    if np.max(np.abs(t_s - tick * dt_s)) > 1e-6:
        raise ComplyError(f"{record.scenario.name}: telemetry times are not tick · {dt_s} s")
    columns = {
        "tick": tick,
        "t_s": t_s,
        "mode": modes.tolist(),
        "phase": data["phase"],
        **{n: v_tool[:, i] for i, n in enumerate(("vx", "vy", "vz", "wx", "wy", "wz"))},
        **{n: wrench_tool[:, i] for i, n in enumerate(("fx", "fy", "fz", "mx", "my", "mz"))},
        "f_target_n": data["f_target_n"],
        "f_measured_n": data["f_measured_n"],
        "stiffness_scale": tel.stiffness_scale,
        "friction_mu": data["friction_mu"],
        "contact": contact,
        "disturbance": disturbance_labels(t_s, record.scenario.disturbances).tolist(),
        "normal": normal_mask(t_s, record.scenario.disturbances, config, modes, tel.wiping_start_s),
    }
    meta = make_meta(
        scenario_to_dict(record.scenario),
        scenario_path=scenario_path,
        controller=record.controller,
        dt_s=dt_s,
        extra={
            "rejected_messages": record.rejected_messages,
            "states_missing": contact.count(None),
            # disturbance index (as a string: JSON keys) → sim time it first acted on the robot
            "onsets_s": {str(i): t for i, t in sorted(record.onsets_s().items())},
            "eval_config": {
                "warmup_s": config.warmup_s,
                "after_disturbance_s": config.after_disturbance_s,
            },
        },
    )
    return Dataset(table_from_columns(columns), meta, name=f"{record.scenario.name}")


def collect(
    scenario_path: str,
    episodes: int,
    out_dir: str | Path,
    *,
    controller: str = "fixed_stiff",
    seed0: int | None = None,
    out=sys.stdout,
    log=None,
    robot: str = "panda",
    prefix: str = "comply",
    detection=None,
    config_file: str | None = None,
) -> tuple[int, list[Path]]:
    """Run ``episodes`` episodes with seeds seed0, seed0 + 1, ... (default: the scenario's).

    detection: a :class:`~comply.launcher.episode.Detection` to run the predictor and the
    supervisor (the data of an adaptive robot, e.g. for a second model); None: no detection.
    config_file: the configuration file (``comply.toml``) of every service.

    Writes ``out_dir/<scenario>-s<seed>.parquet`` per episode and prints one line per file.
    Returns (exit code, files written); stops at the first failed episode.
    """
    scenario = load_scenario(scenario_path)
    load(config_file)
    if episodes < 1:
        raise ComplyError(f"--episodes {episodes}: expected an int ≥ 1")
    first = scenario.seed if seed0 is None else seed0
    datas = [with_seed(scenario, first + k) for k in range(episodes)]  # validate every seed
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    bar = tqdm(datas, desc=f"collect {scenario.name}", unit="episode", file=sys.stderr)
    for data in bar:
        bar.set_postfix(seed=data["seed"])
        episode_log = io.StringIO() if log is None else log
        with tempfile.TemporaryDirectory(dir=out_dir, prefix=".scenario-") as tmp:
            path = Path(tmp) / f"{scenario.name}-s{data['seed']}.toml"
            path.write_text(scenario_toml(data), encoding="utf-8")  # as tomllib reads
            code, record = run_episode(
                str(path),
                controller,
                out=episode_log,
                robot=robot,
                prefix=prefix,
                config_file=config_file,
                dataset=True,
                **({} if detection is None else {"detection": detection}),
            )
        if code != 0 or record is None or not record.complete:
            if log is None:
                print(episode_log.getvalue(), file=sys.stderr)
            bar.close()
            print(f"error: episode with seed {data['seed']} failed (exit {code})", file=sys.stderr)
            return code or 1, written
        ds = episode_dataset(record, scenario_path=str(scenario_path))
        target = write_dataset(out_dir / f"{scenario.name}-s{data['seed']}.parquet", ds)
        written.append(target)
        normal = int(np.sum(ds.column("normal")))
        bar.write(f"{target}: {len(ds)} rows, {normal} normal", file=out)
    bar.close()
    return 0, written


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``comply collect``."""
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    p.add_argument("--out", required=True, help="directory for <scenario>-s<seed>.parquet")
    p.add_argument(
        "--controller",
        default="fixed_stiff",
        choices=CONTROLLERS,
        help="control law (default fixed_stiff: the paper collects normal data stiffly)",
    )
    config_arg(p)
    p.add_argument(
        "--seed", type=int, default=None, help="seed of the first episode (default: scenario's)"
    )
    p.add_argument("--robot", default="panda")
    p.add_argument("--prefix", default="comply")
    p.add_argument("--verbose", action="store_true", help="stream the services' logs")
    detection_args(p, default_detector="none")


def main(args) -> int:
    """``comply collect``."""
    try:
        code, _ = collect(
            args.scenario,
            args.episodes,
            args.out,
            controller=args.controller,
            seed0=args.seed,
            log=sys.stdout if args.verbose else None,
            robot=args.robot,
            prefix=args.prefix,
            detection=detection_from_args(args),
            config_file=args.config,
        )
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return code
