"""``comply validate``: check scenario files; exit 1 naming the first bad key of each."""

from __future__ import annotations

import argparse

from common.scenario import validate_files


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``comply validate``."""
    p.add_argument("files", nargs="*", help="scenario TOML files")


def main(args: argparse.Namespace) -> int:
    """0 when every file loads, 1 otherwise (each error printed)."""
    return validate_files(args.files)
