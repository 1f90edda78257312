"""Zenoh sessions, loop-friendly subscribers and liveliness tokens.

Configuration, in order of precedence:
1. an explicit Zenoh config file (``--zenoh-config FILE`` of every service),
2. the file named by ``ZENOH_CONFIG``,
3. the embedded default: a client of the local comply router at ``COMPLY_ZENOH_CONNECT``
   (default ``tcp/127.0.0.1:7447``), multicast scouting off, authenticating with the role
   credentials named by ``COMPLY_ZENOH_CREDENTIALS`` (``--credentials``) if any.

The launcher starts that router (``comply router``) with a fresh set of credentials
(:mod:`common.auth`) and sets ``COMPLY_ZENOH_CONNECT`` and each service's credentials for the
services it starts, so several stacks can run side by side on one machine on different ports,
and a local process without the run's credentials cannot join them.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from common.auth import Credentials, RunCredentials, access_control, credentials_from_env
from common.errors import TransportError
from common.keys import Keys

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENV_CONNECT = "COMPLY_ZENOH_CONNECT"
ENV_CONFIG = "ZENOH_CONFIG"


TLS_FILE_KEYS = (
    "root_ca_certificate",
    "listen_certificate",
    "listen_private_key",
    "connect_certificate",
    "connect_private_key",
)
"""The file paths of a Zenoh config's ``transport/link/tls`` section (deploy/zenoh/)."""


def check_tls_files(conf: zenoh.Config, source: str) -> None:
    """Raise TransportError naming the key and path of a TLS file that does not exist.

    Zenoh itself only fails to connect (or, with retries, waits forever) without saying which
    certificate is missing.
    """
    tls = json.loads(conf.get_json("transport/link/tls"))
    for key in TLS_FILE_KEYS:
        path = tls.get(key)
        if path is not None and not Path(path).is_file():
            raise TransportError(
                f"Zenoh config {source}: transport/link/tls/{key} {path!r} does not exist"
            )


def _from_file(path: str | os.PathLike) -> zenoh.Config:
    p = Path(path)
    if not p.is_file():
        raise TransportError(f"Zenoh config file {str(p)!r} does not exist")
    try:
        conf = zenoh.Config.from_file(str(p))
    except Exception as exc:  # zenoh raises its own ZError with the parser's message
        raise TransportError(f"Zenoh config file {str(p)!r} is invalid: {exc}") from exc
    check_tls_files(conf, repr(str(p)))
    return conf


# How long a publisher waits for room in a full transmit queue before dropping a sample [µs].
# Zenoh's default of 1 ms lost 0.1–5 % of the 1 kHz state / telemetry between processes on this
# loaded 2-core machine (bench/bench_recorder.py: 2.8 % at 1 ms, none at 50 ms); 20 ms keeps
# every sample there while bounding how long a realtime loop can be held by a stuck peer.
WAIT_BEFORE_DROP_US = 20_000


def _common(conf: zenoh.Config) -> None:
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        str(WAIT_BEFORE_DROP_US),
    )


CONNECT_TIMEOUT_MS = 10_000
"""How long a client of the embedded default waits for its router at start-up [ms]: the
launcher starts the router a moment before the services; a wrong password also ends here."""


def embedded_config(
    endpoint: str | None = None, credentials: Credentials | None = None
) -> zenoh.Config:
    """Client-mode config connected to the local router, no multicast.

    credentials: the role to authenticate as (default: ``$COMPLY_ZENOH_CREDENTIALS``, else none;
    a router of ``comply up`` then refuses the session).
    """
    endpoint = endpoint or os.environ.get(ENV_CONNECT, DEFAULT_ENDPOINT)
    if credentials is None:
        credentials = credentials_from_env()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
    if credentials is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(credentials.usrpwd()))
    _common(conf)
    return conf


def router_config(
    listen: str = DEFAULT_ENDPOINT, auth: RunCredentials | None = None, prefix: str = "comply"
) -> zenoh.Config:
    """Config of the embedded comply router: router mode on ``listen``, no multicast.

    auth: the run's credentials: the router then admits only sessions that authenticate with
    them and lets each role send only what :data:`common.auth.ROLE_WRITES` allows under
    ``prefix``.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    if auth is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth.router_usrpwd()))
        conf.insert_json5("access_control", json.dumps(access_control(prefix)))
    _common(conf)
    return conf


def load_config(
    config_file: str | None = None, credentials: Credentials | None = None
) -> zenoh.Config:
    """The Zenoh config a service uses (explicit file, ``ZENOH_CONFIG``, or embedded).

    credentials: authenticate as this role (over a config file's own ``transport/auth``);
    default: ``$COMPLY_ZENOH_CREDENTIALS`` for the embedded config.
    """
    file = config_file or os.environ.get(ENV_CONFIG)
    if not file:
        return embedded_config(credentials=credentials)
    conf = _from_file(file)
    if credentials is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(credentials.usrpwd()))
    return conf


def open_session(config: zenoh.Config | None = None) -> zenoh.Session:
    """Open a Zenoh session; raises TransportError with the reason if it cannot."""
    try:
        return zenoh.open(config if config is not None else load_config())
    except Exception as exc:
        hint = ""
        if "Unable to connect" in str(exc):
            hint = (
                " (is the router running? a router of comply up admits only its own run's "
                "credentials: --credentials FILE or $COMPLY_ZENOH_CREDENTIALS)"
            )
        raise TransportError(f"cannot open a Zenoh session: {exc}{hint}") from exc


BACKOFF_AFTER_S = 0.002
"""A wait longer than this is not the next 1 kHz message [s]: the loop sleeps longer."""
ENV_IDLE_POLL = "COMPLY_IDLE_POLL_S"


def _idle_poll_s(default_s: float = 0.0002) -> float:
    """``COMPLY_IDLE_POLL_S`` if it is a time in (0, 10 ms], else ``default_s`` (a bad value
    is reported on stderr, not fatal: it only tunes how often an idle loop looks)."""
    raw = os.environ.get(ENV_IDLE_POLL, "")
    if not raw:
        return default_s
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not 0.0 < value <= 0.01:
        print(
            f"warning: {ENV_IDLE_POLL} = {raw!r} is not a time in (0, 0.01] s; using {default_s} s",
            file=sys.stderr,
        )
        return default_s
    return value


IDLE_POLL_S = _idle_poll_s()
"""Sleep between looks once a wait is past ``BACKOFF_AFTER_S`` [s] (default 200 µs; the
environment variable ``COMPLY_IDLE_POLL_S`` sets it). In a lockstep episode the sim and the
controller wait for the predictor at every decision tick; polling every 20 µs there took CPU
from the scoring on 2 cores (``bench/bench_lockstep.py``)."""


def poll_sleep_s(
    waited_s: float,
    poll_s: float,
    backoff_after_s: float = BACKOFF_AFTER_S,
    idle_poll_s: float = IDLE_POLL_S,
) -> float:
    """Sleep before the next look at an input after waiting ``waited_s`` [s]: ``poll_s`` at
    first, ``max(poll_s, idle_poll_s)`` once the wait is past ``backoff_after_s``."""
    return poll_s if waited_s < backoff_after_s else max(poll_s, idle_poll_s)


class Inbox:
    """A subscriber whose samples wait in a bounded ring; the loop polls it.

    Zenoh's RingChannel keeps the newest ``capacity`` payloads and drops the oldest, so a slow
    reader never blocks a publisher and never reads stale backlog. Payloads are returned as
    ``bytes``; decoding (and counting bad messages) is the caller's job.
    """

    def __init__(self, session: zenoh.Session, key: str, capacity: int = 64) -> None:
        self.key = key
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))

    def try_recv(self) -> bytes | None:
        """The oldest waiting payload, or None at once if there is none."""
        sample = self._sub.try_recv()
        return None if sample is None else sample.payload.to_bytes()

    def drain(self) -> list[bytes]:
        """All waiting payloads, oldest first."""
        out = []
        while (p := self.try_recv()) is not None:
            out.append(p)
        return out

    def recv(
        self,
        timeout_s: float,
        poll_s: float = 20e-6,
        backoff_after_s: float = BACKOFF_AFTER_S,
        idle_poll_s: float = IDLE_POLL_S,
    ) -> bytes | None:
        """Wait up to ``timeout_s`` [s] for a payload; None on time-out.

        Polls with short sleeps: Zenoh's blocking ``recv`` cannot time out, and a loop must be
        able to notice that its input went stale. The sleeps are ``poll_s`` for the first
        ``backoff_after_s`` of the wait, then ``idle_poll_s`` (:func:`poll_sleep_s`).
        """
        start = time.perf_counter()
        deadline = start + timeout_s
        while True:
            sample = self._sub.try_recv()
            if sample is not None:
                return sample.payload.to_bytes()
            now = time.perf_counter()
            if now >= deadline:
                return None
            time.sleep(poll_sleep_s(now - start, poll_s, backoff_after_s, idle_poll_s))

    def close(self) -> None:
        """Undeclare the subscriber."""
        self._sub.undeclare()


def declare_alive(session: zenoh.Session, keys: Keys, service: str) -> zenoh.LivelinessToken:
    """Declare the liveliness token of ``service``; it vanishes when the process dies."""
    return session.liveliness().declare_token(keys.alive(service))


def alive_services(session: zenoh.Session, keys: Keys, timeout_s: float = 1.0) -> set[str]:
    """Names of the services whose liveliness tokens are currently visible."""
    names = set()
    for reply in session.liveliness().get(keys.alive_all, timeout=timeout_s):
        if reply.ok is not None:
            name = keys.service_of_alive(str(reply.ok.key_expr))
            if name:
                names.add(name)
    return names


def wait_for_services(
    session: zenoh.Session,
    keys: Keys,
    services: set[str] | list[str],
    timeout_s: float,
    on_wait: Callable[[set[str]], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> None:
    """Block until every named service's liveliness token is visible.

    Raises TransportError naming the missing services after ``timeout_s`` [s], or at once when
    ``stop()`` becomes true (the process is asked to end while it waits).
    """
    wanted = set(services)
    deadline = time.monotonic() + timeout_s
    while True:
        missing = wanted - alive_services(session, keys, timeout_s=0.5)
        if not missing:
            return
        if time.monotonic() >= deadline:
            raise TransportError(
                f"services not alive after {timeout_s:.0f} s: {', '.join(sorted(missing))}"
            )
        if stop is not None and stop():
            raise TransportError(f"stopped while waiting for {', '.join(sorted(missing))}")
        if on_wait:
            on_wait(missing)
        time.sleep(0.05)


def wait_for_subscriber(
    publisher: zenoh.Publisher, timeout_s: float, stop: Callable[[], bool] | None = None
) -> bool:
    """Wait until ``publisher`` has a matching subscriber; False on time-out or ``stop()``."""
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline or (stop is not None and stop()):
            return False
        time.sleep(0.01)
    return True
