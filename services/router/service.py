"""``comply router``: the embedded Zenoh router every local service connects to.

By default a router on ``--listen`` (loopback); with ``--zenoh-config FILE`` the router of a
deployment (``deploy/zenoh/<host>/router.json5``: TLS, access control, the other hosts).

A deployment router also gives its TCP connections a ``TCP_USER_TIMEOUT`` (:class:`DeadPeerGuard`):
the kernel then drops a connection whose peer has acknowledged nothing for 3/4 of the Zenoh lease
(a pulled cable, a dead host) instead of retransmitting to it for ~15 min. Zenoh 1.10 offers no
such option, and without it a cut cable stalls the router for ~10 s (deploy/README.md, "What
happens when a cable is pulled"). ``RUST_LOG`` (e.g. ``zenoh=debug``) sends Zenoh's own log to
stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import time

import zenoh

from common.auth import RunCredentials
from common.errors import ComplyError, TransportError
from common.process import (
    StopFlag,
    cpus_from_env,
    rt_priority_from_env,
    set_cpus,
    set_rt_priority,
    setup_logging,
)
from common.transport import DEFAULT_ENDPOINT, load_config, open_session, router_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply router``."""
    parser.add_argument("--listen", default=DEFAULT_ENDPOINT, help="endpoint to listen on")
    parser.add_argument(
        "--zenoh-config",
        default=None,
        help="a Zenoh config file in router mode (e.g. deploy/zenoh/robot/router.json5) "
        "instead of the embedded router on --listen",
    )
    parser.add_argument(
        "--auth",
        default=None,
        metavar="DIR",
        help="admit only sessions with the credentials in DIR (made there if DIR does not "
        "exist: a dictionary and one <role>.json per role for --credentials) and let each role "
        "send only what it may (docs/protocol.md, 'Authentication on one host')",
    )
    parser.add_argument("--prefix", default="comply", help="top-level key segment (for --auth)")
    parser.add_argument(
        "--tcp-user-timeout-ms",
        type=int,
        default=None,
        help="TCP_USER_TIMEOUT of the router's connections [ms] (default with --zenoh-config: "
        "3/4 of its transport/link/tx/lease; 0: leave the kernel's default)",
    )


class DeadPeerGuard:
    """Give every TCP socket of this process a ``TCP_USER_TIMEOUT`` of ``timeout_ms``.

    Zenoh owns the sockets and has no option for it, so :meth:`scan` looks through
    ``/proc/self/fd`` for sockets it has not seen yet and sets the option on a duplicate of each
    (same socket; closing the duplicate leaves Zenoh's descriptor open). A listening socket passes
    it on to every connection it accepts; the connections this router dials get it at the next
    scan (the router scans every 50 ms). Linux only (:meth:`available`).

    Why: when a peer becomes unreachable, Zenoh 1.10 first notices the silence after its lease,
    then closes the link. Its TLS socket has ``SO_LINGER`` = 10 s and unacknowledged data, so
    that close blocks the thread for 10 s — one of Zenoh's two RX threads per dead link; the
    routers dial each other, so a pulled cable leaves two dead links on each router and nothing
    is routed for 10 s. And a link whose send buffer filled before the lease ran out keeps its
    writer stuck in the kernel, so the transport is never closed (the peer's liveliness tokens
    stay). With the user timeout the kernel resets such a connection first: the blocked write
    and the read fail at once, and the close does not linger.
    """

    def __init__(self, timeout_ms: int) -> None:
        self.timeout_ms = int(timeout_ms)
        self._seen: set[str] = set()

    @staticmethod
    def available() -> bool:
        """Whether this system has ``TCP_USER_TIMEOUT`` and ``/proc/self/fd``."""
        return hasattr(socket, "TCP_USER_TIMEOUT") and os.path.isdir("/proc/self/fd")

    def scan(self) -> None:
        """Set the option on the TCP sockets opened since the last scan."""
        open_now = set()
        for name in os.listdir("/proc/self/fd"):
            try:
                target = os.readlink(f"/proc/self/fd/{name}")
            except OSError:  # closed meanwhile
                continue
            if not target.startswith("socket:"):
                continue
            open_now.add(target)
            if target in self._seen:
                continue
            self._seen.add(target)
            try:
                sock = socket.fromfd(int(name), socket.AF_INET, socket.SOCK_STREAM)  # a dup
            except OSError:
                continue
            try:
                family = sock.getsockopt(socket.SOL_SOCKET, socket.SO_DOMAIN)
                kind = sock.getsockopt(socket.SOL_SOCKET, socket.SO_TYPE)
                if family in (socket.AF_INET, socket.AF_INET6) and kind == socket.SOCK_STREAM:
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT, self.timeout_ms)
            except OSError:
                pass
            finally:
                sock.close()
        self._seen &= open_now


def user_timeout_ms(args: argparse.Namespace, conf) -> int:
    """``--tcp-user-timeout-ms``, or 3/4 of the deployment config's lease; 0: none."""
    if args.tcp_user_timeout_ms is not None:
        return max(0, args.tcp_user_timeout_ms)
    if not args.zenoh_config:
        return 0  # the embedded router: loopback only
    return int(json.loads(conf.get_json("transport/link/tx/lease")) * 3 // 4)


def _config(args: argparse.Namespace):
    """The router's Zenoh config and the endpoints it listens on, for the log."""
    if not args.zenoh_config:
        auth = RunCredentials.open_or_create(args.auth) if args.auth else None
        return router_config(args.listen, auth, args.prefix), args.listen
    if args.auth:
        raise TransportError("--auth is for the embedded router; a --zenoh-config has its own")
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
    if os.environ.get("RUST_LOG"):
        # Zenoh's own log (Rust tracing) to stderr, e.g. RUST_LOG=zenoh=debug,zenoh_transport=debug
        zenoh.try_init_log_from_env()
    stop = StopFlag()
    try:
        conf, listen = _config(args)
        timeout_ms = user_timeout_ms(args, conf)
        set_cpus(cpus_from_env("router"), log)  # it forwards the 1 kHz path
        set_rt_priority(rt_priority_from_env(), log)
        session = open_session(conf)
    except ComplyError as exc:
        log.error("%s", exc)
        return 2
    guard = None
    if timeout_ms and not DeadPeerGuard.available():
        log.warning("no TCP_USER_TIMEOUT here: a pulled cable may stall this router for ~10 s")
    elif timeout_ms:
        guard = DeadPeerGuard(timeout_ms)
        guard.scan()
    log.info(
        "zenoh router listening on %s%s%s",
        listen,
        f"; TCP user timeout {timeout_ms} ms" if guard else "",
        f"; admitting the credentials of {args.auth}" if args.auth else "",
    )
    while not stop:
        time.sleep(0.05)
        if guard:
            guard.scan()
    session.close()
    return 0
