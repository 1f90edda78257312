"""``comply router``: the embedded Zenoh router every local service connects to.

By default a router on ``--listen`` (loopback); with ``--zenoh-config FILE`` the router of a
deployment (``deploy/zenoh/<host>/router.json5``: TLS, access control, the other hosts).
"""

from __future__ import annotations

import argparse
import json
import time

from common.errors import ComplyError, TransportError
from common.transport import DEFAULT_ENDPOINT, load_config, open_session, router_config
from services.common_loop import StopFlag, setup_logging


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply router``."""
    parser.add_argument("--listen", default=DEFAULT_ENDPOINT, help="endpoint to listen on")
    parser.add_argument(
        "--zenoh-config",
        default=None,
        help="a Zenoh config file in router mode (e.g. deploy/zenoh/robot/router.json5) "
        "instead of the embedded router on --listen",
    )


def _config(args: argparse.Namespace):
    """The router's Zenoh config and the endpoints it listens on, for the log."""
    if not args.zenoh_config:
        return router_config(args.listen), args.listen
    conf = load_config(args.zenoh_config)
    mode = json.loads(conf.get_json("mode"))
    if mode != "router":
        raise TransportError(
            f"Zenoh config {args.zenoh_config!r}: mode is {mode!r}; comply router needs 'router'"
        )
    return conf, conf.get_json("listen/endpoints")


def main(args: argparse.Namespace) -> int:
    """Run a Zenoh router until SIGINT / SIGTERM."""
    log = setup_logging("router")
    stop = StopFlag()
    try:
        conf, listen = _config(args)
        session = open_session(conf)
    except ComplyError as exc:
        log.error("%s", exc)
        return 2
    log.info("zenoh router listening on %s", listen)
    while not stop:
        time.sleep(0.05)
    session.close()
    return 0
