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

import atexit
import contextlib
import json
import os
import threading
import time
import weakref
from collections import deque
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


class Inbox:
    """A subscriber whose payloads wait in a bounded buffer, newest kept; a loop takes them
    with :meth:`try_recv` / :meth:`drain`, or blocks in :meth:`recv` until one comes.

    Zenoh's RingChannel keeps the newest ``capacity`` samples and drops the oldest, so a slow
    reader never blocks a publisher (nor Zenoh's network thread) and never reads stale backlog.
    Payloads are returned as ``bytes``; decoding (and counting bad messages) is the caller's job.

    Waiting does not poll. The first :meth:`recv` starts a reader thread that blocks in the
    ring's own ``recv()`` (in Zenoh, without the GIL), moves what came into a deque of
    ``capacity`` (drop-oldest as well) and notifies a condition variable the loop waits on with
    its time-out. Zenoh 1.10's blocking ``recv`` has no time-out, and a loop must be able to
    notice that its input went stale (or that it was asked to stop). An inbox that is only
    drained (a realtime loop that looks once per tick) never starts the thread: ``try_recv``
    reads the ring directly. Once the thread runs, the loop reads the deque; behind it wait at
    most ``capacity`` more in the ring and ``capacity`` in the reader's hands. Whatever is
    dropped, the newest ``capacity`` payloads never are.
    """

    def __init__(self, session: zenoh.Session, key: str, capacity: int = 64) -> None:
        self.key = key
        self.capacity = capacity
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._ready: deque[bytes] = deque(maxlen=capacity)
        self._cond = threading.Condition(threading.Lock())
        self._reader: threading.Thread | None = None

    def _start_reader(self) -> None:
        # The thread holds the handler, not the subscriber: ``close`` (undeclare) must not find
        # the subscriber borrowed by a thread blocked in its ``recv`` ("Already borrowed"), and
        # an inbox that is dropped without ``close`` still undeclares its subscriber.
        self._reader = threading.Thread(
            target=_read_into,
            args=(self._sub.handler, self._ready, self._cond, self.capacity),
            name=f"inbox {self.key}",
            daemon=True,
        )
        _READERS[:] = [t for t in _READERS if t.is_alive()]
        _READERS.append(self._reader)
        _WAITING.add(self)
        self._reader.start()

    def try_recv(self) -> bytes | None:
        """The oldest waiting payload, or None at once if there is none."""
        if self._reader is None:
            sample = self._sub.try_recv()
            return None if sample is None else sample.payload.to_bytes()
        try:
            return self._ready.popleft()
        except IndexError:
            return None

    def drain(self) -> list[bytes]:
        """All waiting payloads, oldest first."""
        out = []
        while (p := self.try_recv()) is not None:
            out.append(p)
        return out

    def recv(self, timeout_s: float, until: Callable[[], bool] | None = None) -> bytes | None:
        """The oldest waiting payload, waiting up to ``timeout_s`` [s] for one to come; None on
        time-out. The wait sleeps on a condition variable: a waiting loop costs no CPU, and a
        payload wakes it as soon as it arrives.

        until: also return None as soon as this is true: checked before waiting and whenever
        :meth:`wake` is called (by whatever made it true, on any thread).
        """
        if self._reader is None:
            if (p := self.try_recv()) is not None:
                return p
            self._start_reader()
        ready = self._ready
        if ready:  # one consumer: what is there stays there until it takes it
            return ready.popleft()
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not ready:
                if until is not None and until():
                    return None
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return None
                self._cond.wait(left)
            return ready.popleft()

    def wake(self) -> None:
        """Make a waiting :meth:`recv` check its ``until`` now (thread-safe; a wait without
        ``until`` goes on waiting)."""
        with self._cond:
            self._cond.notify_all()

    def close(self) -> None:
        """Undeclare the subscriber (a reader thread then ends within milliseconds)."""
        self._sub.undeclare()


_READERS: list[threading.Thread] = []
_WAITING: weakref.WeakSet[Inbox] = weakref.WeakSet()


@atexit.register
def _end_readers() -> None:
    """Undeclare every inbox with a reader thread and wait for the threads to end, before the
    interpreter finalizes: a daemon thread that wakes in Zenoh's ``recv`` after that (it takes
    the GIL every 100 ms to look for signals) is ended by ``pthread_exit`` inside Rust code, and
    the process aborts ("FATAL: exception not rethrown", exit −6)."""
    for inbox in list(_WAITING):
        with contextlib.suppress(Exception):  # already undeclared, or the session closed
            inbox.close()
    for reader in _READERS:
        reader.join(timeout=2.0)


def _read_into(handler, ready: deque[bytes], cond: threading.Condition, capacity: int) -> None:
    """The reader thread of an :class:`Inbox`: block in Zenoh for a sample, move it and the
    others already waiting (up to ``capacity``) into ``ready``, notify, until the subscriber is
    undeclared or the session closed (Zenoh then raises from ``recv``)."""
    recv, try_recv = handler.recv, handler.try_recv
    while True:
        try:
            batch = [recv().payload.to_bytes()]
            while len(batch) < capacity and (sample := try_recv()) is not None:
                batch.append(sample.payload.to_bytes())
        except zenoh.ZError:  # the channel is closed: undeclared, or the session closed
            return
        with cond:
            ready.extend(batch)
            cond.notify()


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
