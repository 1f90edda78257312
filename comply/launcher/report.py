"""``comply report``: a markdown table of ``comply eval`` JSON files."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _fmt(value, digits: int) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def table(paths: list[str], realtime: bool = True) -> str:
    """One row per evaluation file: scenario, controller, force/path RMSE, peak force; with
    ``realtime`` also the realtime factor (the machine's, not the episode's)."""
    rows = [
        "| scenario | controller | force RMSE [N] | path RMSE [mm] | peak force [N] | "
        "contact in normal phases |" + (" realtime factor |" if realtime else ""),
        "|---|---|---|---|---|---|" + ("---|" if realtime else ""),
    ]
    for p in paths:
        r = json.loads(Path(p).read_text())
        path_mm = None if r["path_rmse_m"] is None else 1000.0 * r["path_rmse_m"]
        share = r.get("contact_share_normal")
        rows.append(
            f"| {r['scenario']} | {r['controller']} | {_fmt(r['force_rmse_n'], 3)} | "
            f"{_fmt(path_mm, 2)} | {_fmt(r['peak_contact_force_n'], 1)} | "
            f"{'—' if share is None else f'{100 * share:.1f} %'} |"
            + (f" {_fmt(r.get('realtime_factor'), 2)} |" if realtime else "")
        )
    return "\n".join(rows)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``comply report``."""
    p.add_argument("files", nargs="+", help="evaluation JSON files")


def main(args) -> int:
    """Print the table of ``args.files``."""
    missing = [f for f in args.files if not Path(f).is_file()]
    if missing:
        print(f"error: no such evaluation file: {', '.join(missing)}", file=sys.stderr)
        return 2
    print(table(args.files))
    return 0
