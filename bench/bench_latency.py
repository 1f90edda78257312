"""Latency bench: how the force-impedance law tracks when the robot applies late commands.

Run: ``.venv/bin/python -m bench.bench_latency [--quick] [--delays 0,1,2,...] [--scenario FILE]
[--duration S] [--controller NAME]``.

Each row is one lockstep episode (``comply eval``, no detection) whose bridge applies at every
tick the command answered to the state ``d`` ticks earlier (``[sim] command_delay_ticks = d``):
a robot whose command path lags by ``d`` control periods, every tick alike. The law's gains are
the defaults; the scenario (default ``deploy/scenarios/flat.toml``, cut to ``--duration``
seconds) has no disturbance, so every figure is the tracking itself: the force RMSE and path
RMSE of the evaluation (normal wiping after its warm-up), the peak contact force and the share
of normal wiping in contact. A lockstep episode does not depend on timing: the figures are
the same on any machine. ``docs/bridge.md`` ("Timing") quotes this table.
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from pathlib import Path

from comply.launcher.detection import NO_DETECTION
from comply.launcher.episode import cut_scenario, run_eval

ROOT = Path(__file__).resolve().parent.parent
DELAYS = (0, 2, 4, 8, 12, 14, 16, 18, 20, 30, 50)
QUICK_DELAYS = (0, 14, 18)


def episode(scenario: Path, delay: int, controller: str, folder: Path) -> dict:
    """The evaluation of one lockstep episode of ``scenario`` with a command delay of ``delay``
    ticks."""
    config = folder / f"delay{delay}.toml"
    config.write_text(f"[sim]\ncommand_delay_ticks = {delay}\n", encoding="utf-8")
    code, result = run_eval(
        str(scenario),
        controller,
        out=io.StringIO(),
        detection=NO_DETECTION,
        config_file=str(config),
    )
    result["exit_code"] = code
    return result


def _num(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help=f"delays {QUICK_DELAYS}, 10 s each")
    p.add_argument("--delays", default=None, help="comma-separated delays in ticks")
    p.add_argument(
        "--scenario", default=str(ROOT / "deploy/scenarios/flat.toml"), help="scenario TOML"
    )
    p.add_argument("--duration", type=float, default=None, help="cut the episode [s] (20)")
    p.add_argument("--controller", default="adaptive", help="control law (adaptive)")
    args = p.parse_args()
    delays = (
        tuple(int(d) for d in args.delays.split(","))
        if args.delays
        else (QUICK_DELAYS if args.quick else DELAYS)
    )
    duration = args.duration or (10.0 if args.quick else 20.0)
    print(
        f"bench_latency: {Path(args.scenario).name} cut to {duration:g} s, lockstep, "
        f"{args.controller}, no detection, {time.strftime('%Y-%m-%d %H:%M')}"
    )
    print(
        f"{'delay [ticks]':>13} {'force RMSE [N]':>15} {'path RMSE [mm]':>15} "
        f"{'peak force [N]':>15} {'in contact':>11} {'complete':>9}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        scenario = cut_scenario(Path(args.scenario), duration, folder)
        for d in delays:
            r = episode(scenario, d, args.controller, folder)
            path = r.get("path_rmse_m")
            print(
                f"{d:>13} {_num(r.get('force_rmse_n'), '15.3f')} "
                f"{_num(None if path is None else path * 1e3, '15.2f')} "
                f"{_num(r.get('peak_contact_force_n'), '15.1f')} "
                f"{_num(r.get('contact_share_normal'), '11.3f')} "
                f"{'yes' if r.get('complete') else 'no':>9}",
                flush=True,
            )


if __name__ == "__main__":
    main()
