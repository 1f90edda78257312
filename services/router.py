"""``comply router``: the embedded Zenoh router every local service connects to."""

from __future__ import annotations

import argparse
import time

from common.errors import ComplyError
from common.transport import DEFAULT_ENDPOINT, open_session, router_config
from services.common_loop import StopFlag, setup_logging


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply router``."""
    parser.add_argument("--listen", default=DEFAULT_ENDPOINT, help="endpoint to listen on")


def main(args: argparse.Namespace) -> int:
    """Run a Zenoh router until SIGINT / SIGTERM."""
    log = setup_logging("router")
    stop = StopFlag()
    try:
        session = open_session(router_config(args.listen))
    except ComplyError as exc:
        log.error("%s", exc)
        return 2
    log.info("zenoh router listening on %s", args.listen)
    while not stop:
        time.sleep(0.05)
    session.close()
    return 0
