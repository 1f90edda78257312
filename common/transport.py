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
import math
import os
import secrets
import socket
import threading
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


class Inbox:
    """A subscriber whose payloads wait in Zenoh's bounded ring, newest kept; a loop takes them
    with :meth:`try_recv` / :meth:`drain`, or blocks in :meth:`recv` until one comes.

    Zenoh's RingChannel keeps the newest ``capacity`` samples and drops the oldest, so a slow
    reader never blocks a publisher (nor Zenoh's network thread) and never reads stale backlog.
    Payloads are returned as ``bytes``; decoding (and counting bad messages) is the caller's job.

    Waiting does not poll, and costs no thread hop: :meth:`recv` blocks the calling thread in
    the ring's own ``recv()`` (in Zenoh, without the GIL), so a payload wakes the loop straight
    from Zenoh's receiving thread. Zenoh 1.10's blocking ``recv`` has no time-out; the process's
    alarm thread (:class:`_Alarm`) ends a wait at its deadline by putting a wake sample into the
    ring (a session-local put, never on the network, told apart by an attachment only this
    process knows), and :meth:`wake` puts one at once. Wake samples are never returned; one left
    behind by a wait that a payload ended first is skipped.
    """

    def __init__(self, session: zenoh.Session, key: str, capacity: int = 64) -> None:
        self.key = key
        self.capacity = capacity
        self._session = session
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._closed = False

    def try_recv(self) -> bytes | None:
        """The oldest waiting payload, or None at once if there is none (or it is closed)."""
        try_recv = self._sub.try_recv
        try:
            while (sample := try_recv()) is not None:
                if not _is_wake(sample):
                    return sample.payload.to_bytes()
        except zenoh.ZError:  # undeclared, or the session closed
            pass
        return None

    def drain(self) -> list[bytes]:
        """All waiting payloads, oldest first."""
        out = []
        while (p := self.try_recv()) is not None:
            out.append(p)
        return out

    def recv(self, timeout_s: float, until: Callable[[], bool] | None = None) -> bytes | None:
        """The oldest waiting payload, waiting up to ``timeout_s`` [s] for one to come; None on
        time-out. The wait blocks in Zenoh: a waiting loop costs no CPU, and a payload wakes it
        as soon as it arrives.

        until: also return None as soon as this is true: checked before waiting and whenever
        :meth:`wake` is called (by whatever made it true, on any thread).
        """
        if (p := self.try_recv()) is not None:
            return p
        if (until is not None and until()) or timeout_s <= 0.0:
            return None
        deadline = time.monotonic() + timeout_s
        if self._closed:  # nothing will come
            _ALARM.exiting.wait(timeout_s)
            return None
        recv = self._sub.handler.recv
        _ALARM.arm(self, deadline)
        try:
            while True:
                try:
                    sample = recv()
                except zenoh.ZError:  # undeclared, or the session closed: nothing will come
                    _ALARM.exiting.wait(max(deadline - time.monotonic(), 0.0))
                    return None
                if not _is_wake(sample):
                    return sample.payload.to_bytes()
                if (until is not None and until()) or time.monotonic() >= deadline:
                    return None
        finally:
            _ALARM.disarm(self)

    def wake(self) -> None:
        """Make a waiting :meth:`recv` check its ``until`` now (thread-safe; a wait without
        ``until`` goes on waiting)."""
        self._put_wake()

    def _put_wake(self) -> None:
        with contextlib.suppress(Exception):  # the session is closed: nobody waits any more
            self._session.put(
                self.key,
                b"",
                attachment=_WAKE_TOKEN,
                allowed_destination=zenoh.Locality.SESSION_LOCAL,
            )

    def close(self) -> None:
        """Undeclare the subscriber (a wait in :meth:`recv` then ends at its deadline)."""
        self._closed = True
        with contextlib.suppress(zenoh.ZError):  # already undeclared, or the session closed
            self._sub.undeclare()


_WAKE_TOKEN = secrets.token_bytes(16)
"""The attachment of this process's wake samples (session-local: no other process sees them,
nor can it forge one)."""


def _is_wake(sample: zenoh.Sample) -> bool:
    attachment = sample.attachment
    return attachment is not None and attachment.to_bytes() == _WAKE_TOKEN


class _Alarm:
    """The process's alarm: one daemon thread that wakes each :class:`Inbox` wait at its
    deadline. A wait arms it (a dict entry under a lock; the thread is notified only when the
    new deadline comes before the one it sleeps towards) and disarms it when it ends; so the
    thread wakes at most once per deadline, and never while nothing waits."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._armed: dict[Inbox, float] = {}  # waiting inbox → its deadline (time.monotonic)
        self._waiting: dict[Inbox, int] = {}  # inbox → its waits in recv now (fired or not)
        self._next = math.inf  # the deadline the thread sleeps towards
        self._thread: threading.Thread | None = None
        self._stopped = False
        self.exiting = threading.Event()  # set at exit: a wait on a closed inbox ends at once

    def arm(self, inbox: Inbox, deadline: float) -> None:
        """Wake ``inbox``'s wait at ``deadline`` (``time.monotonic``) unless disarmed first."""
        with self._cond:
            self._armed[inbox] = deadline
            self._waiting[inbox] = self._waiting.get(inbox, 0) + 1
            if self._thread is None and not self._stopped:
                self._thread = threading.Thread(target=self._run, name="inbox alarm", daemon=True)
                self._thread.start()
            if deadline < self._next:
                self._cond.notify()

    def disarm(self, inbox: Inbox) -> None:
        """``inbox``'s wait ended."""
        with self._cond:
            self._armed.pop(inbox, None)
            n = self._waiting.pop(inbox, 1) - 1
            if n > 0:
                self._waiting[inbox] = n

    def waiting(self) -> list[Inbox]:
        """The inboxes with a wait in :meth:`Inbox.recv` now."""
        with self._cond:
            return list(self._waiting)

    def _run(self) -> None:
        while True:
            with self._cond:
                while True:
                    if self._stopped:
                        return
                    now = time.monotonic()
                    due = [inbox for inbox, d in self._armed.items() if d <= now]
                    for inbox in due:
                        del self._armed[inbox]
                    self._next = min(self._armed.values(), default=math.inf)
                    if due:
                        break
                    self._cond.wait(None if self._next == math.inf else self._next - now)
            for inbox in due:
                inbox._put_wake()

    def stop(self) -> None:
        """End the thread (at exit)."""
        with self._cond:
            self._stopped = True
            self._cond.notify()
            thread = self._thread
        if thread is not None:
            thread.join(timeout=2.0)


_ALARM = _Alarm()


@atexit.register
def _end_waits() -> None:
    """Before the interpreter finalizes: undeclare the inbox of every wait still blocked in
    Zenoh (on another thread; such a thread that wakes in Zenoh's ``recv`` during
    finalization, which takes the GIL every 100 ms to look for signals, is ended by
    ``pthread_exit`` inside Rust code and the process aborts: "FATAL: exception not rethrown",
    exit −6), wait for those waits to end, then stop the alarm thread."""
    _ALARM.exiting.set()
    for inbox in _ALARM.waiting():
        inbox.close()
    deadline = time.monotonic() + 2.0
    while _ALARM.waiting() and time.monotonic() < deadline:
        time.sleep(0.005)
    _ALARM.stop()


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


def free_port() -> int:
    """A TCP port on loopback that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
