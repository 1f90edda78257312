"""``comply sample``: scenario files drawn from the envelope of normal wiping
(:mod:`comply.sampler`), with or without disturbances."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from common.errors import ConfigError
from common.scenario import load_scenario, scenario_file_text
from comply.sampler import Envelope, envelope_from_toml, envelope_toml, sample_scenarios

MAX_FILES = 10_000


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``comply sample``."""
    p.add_argument("--n", type=int, default=None, help=f"how many files (1-{MAX_FILES})")
    p.add_argument("--seed", type=int, default=0, help="the draw's seed (default 0)")
    p.add_argument(
        "--disturbances",
        action="store_true",
        help="also place collisions, blocks and drags (the envelope's count, default 1-3)",
    )
    p.add_argument(
        "--ranges",
        default=None,
        metavar="FILE",
        help="an envelope TOML file: the defaults with its keys (see --print-envelope)",
    )
    p.add_argument("--out", default=None, metavar="DIR", help="folder for the files")
    p.add_argument(
        "--print-envelope",
        action="store_true",
        help="print the envelope (the defaults, or --ranges) as TOML and exit",
    )


def _write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in its folder (a symlink at
    ``path`` is replaced, never followed)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(args: argparse.Namespace, out=sys.stdout, err=sys.stderr) -> int:
    """Write the files; 0, or 2 naming what is wrong with the arguments or the envelope."""
    try:
        env = envelope_from_toml(args.ranges) if args.ranges else Envelope()
        if args.print_envelope:
            out.write(envelope_toml(env))
            return 0
        if args.n is None or args.out is None:
            raise ConfigError("--n and --out are required (or --print-envelope)")
        if not 1 <= args.n <= MAX_FILES:
            raise ConfigError(f"--n must be 1 to {MAX_FILES}, got {args.n}")
        scenarios = sample_scenarios(args.n, args.seed, env, args.disturbances)
    except ConfigError as exc:
        print(f"comply sample: {exc}", file=err)
        return 2
    folder = Path(args.out)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"comply sample: --out {folder}: {exc.strerror or exc}", file=err)
        return 2
    what = "with disturbances" if args.disturbances else "normal wiping"
    source = f"--ranges {args.ranges}" if args.ranges else "the default envelope"
    for s in scenarios:
        path = folder / f"{s.name}.toml"
        comment = (
            f"Sampled by `comply sample --seed {args.seed}` ({what}, {source}); "
            'docs/scenarios.md, "Sampled scenarios".'
        )
        _write(path, scenario_file_text(s, comment))
        if load_scenario(path) != s:  # what was written reads back as drawn
            print(f"comply sample: {path} does not read back as written", file=err)
            return 1
    print(f"wrote {len(scenarios)} scenarios ({what}, seed {args.seed}) to {folder}", file=out)
    return 0
