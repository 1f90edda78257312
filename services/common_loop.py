"""Plumbing every service process shares: arguments, logging, signals, the session.

Only process plumbing lives here; the math lives in each service's own modules and the wire
contract in :mod:`common`.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

import numpy as np

from common.keys import Keys
from common.transport import load_config, open_session


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of every service: robot name, key prefix, Zenoh config."""
    parser.add_argument("--robot", default="panda", help="robot name in the keys (default panda)")
    parser.add_argument("--prefix", default="comply", help="top-level key segment")
    parser.add_argument(
        "--zenoh-config",
        default=None,
        help="Zenoh config file (default: $ZENOH_CONFIG, else the embedded loopback default)",
    )


def setup_logging(service: str) -> logging.Logger:
    """Line-buffered logging to stderr; the launcher prefixes lines with the service name."""
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s.%(msecs)03d %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    return logging.getLogger(service)


class StopFlag:
    """Set by SIGINT / SIGTERM; loops check it between ticks and shut down cleanly."""

    def __init__(self) -> None:
        self._event = threading.Event()
        signal.signal(signal.SIGINT, self._handle)
        signal.signal(signal.SIGTERM, self._handle)

    def _handle(self, signum, frame) -> None:
        self._event.set()

    def set(self) -> None:
        """Ask the loop to stop."""
        self._event.set()

    def __bool__(self) -> bool:
        return self._event.is_set()


def session_and_keys(args: argparse.Namespace):
    """Open the Zenoh session of a service from its parsed arguments."""
    keys = Keys(robot=args.robot, prefix=args.prefix)
    return open_session(load_config(args.zenoh_config)), keys


def percentiles_us(samples_s: list[float] | np.ndarray) -> dict[str, float]:
    """p50 / p99 / max of durations given in seconds, in microseconds."""
    a = np.asarray(samples_s, dtype=float) * 1e6
    if a.size == 0:
        return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan")}
    return {
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }
