"""common.transport.Inbox: bounded (newest kept), drain / try_recv / recv(timeout), no polling.

One peer-mode Zenoh session without a router: a session delivers its own puts to its own
subscribers.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from common.transport import Inbox

_n = iter(range(1_000_000))


def key() -> str:
    return f"test/inbox/{next(_n)}"


def put_all(session, k: str, payloads) -> None:
    pub = session.declare_publisher(k)
    for p in payloads:
        pub.put(p)
    pub.undeclare()


def test_try_recv_and_drain_keep_order_and_newest(session):
    k = key()
    inbox = Inbox(session, k, capacity=4)
    assert inbox.try_recv() is None
    put_all(session, k, [b"%d" % i for i in range(10)])
    time.sleep(0.05)
    assert inbox.drain() == [b"6", b"7", b"8", b"9"]  # the ring keeps the newest 4
    assert inbox.drain() == []
    inbox.close()


def test_recv_returns_none_on_time_out(session):
    inbox = Inbox(session, key(), capacity=4)
    t0 = time.monotonic()
    assert inbox.recv(0.1) is None
    waited = time.monotonic() - t0
    assert 0.1 <= waited < 1.0
    assert inbox.recv(0.0) is None
    inbox.close()


def test_recv_returns_what_waits_then_blocks_until_a_payload_comes(session):
    k = key()
    inbox = Inbox(session, k, capacity=8)
    put_all(session, k, [b"a", b"b"])
    time.sleep(0.05)
    assert inbox.recv(1.0) == b"a"  # from the ring, before any thread
    assert inbox.recv(1.0) == b"b"
    got: list[tuple[bytes | None, float]] = []

    def waiter() -> None:
        p = inbox.recv(5.0)
        got.append((p, time.monotonic()))

    th = threading.Thread(target=waiter)
    th.start()
    time.sleep(0.2)
    assert not got  # still waiting
    sent = time.monotonic()
    put_all(session, k, [b"c"])
    th.join(5.0)
    assert got and got[0][0] == b"c"
    assert got[0][1] - sent < 0.5  # woken by the payload, not by the time-out
    put_all(session, k, [b"d", b"e", b"f"])
    time.sleep(0.05)
    assert inbox.recv(1.0) == b"d"
    assert inbox.drain() == [b"e", b"f"]  # drain after recv: the rest, in order
    assert inbox.try_recv() is None
    inbox.close()


def test_bounded_with_newest_kept_after_a_wait(session):
    k = key()
    inbox = Inbox(session, k, capacity=4)
    assert inbox.recv(0.01) is None  # a wait ended by the alarm: its wake sample is not returned
    put_all(session, k, [b"%d" % i for i in range(20)])
    time.sleep(0.1)
    assert inbox.drain() == [b"16", b"17", b"18", b"19"]
    inbox.close()


def test_waits_of_several_threads_end_at_their_own_deadlines(session):
    """A wait armed after a longer one, with an earlier deadline, still ends on time."""
    inboxes = [Inbox(session, key(), capacity=4) for _ in range(3)]
    timeouts = [1.5, 0.2, 0.6]
    ended: dict[int, float] = {}
    t0 = time.monotonic()

    def waiter(i: int) -> None:
        assert inboxes[i].recv(timeouts[i]) is None
        ended[i] = time.monotonic() - t0

    threads = []
    for i in range(3):
        threads.append(threading.Thread(target=waiter, args=(i,)))
        threads[-1].start()
        time.sleep(0.02)
    for th in threads:
        th.join(5.0)
    for i, timeout in enumerate(timeouts):
        assert timeout <= ended[i] < timeout + 0.5, (i, ended)
    for inbox in inboxes:
        inbox.close()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def peer(**entries) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for path, value in entries.items():
        conf.insert_json5(path.replace("__", "/"), json.dumps(value))
    return zenoh.open(conf)


def test_wake_samples_stay_in_the_process_and_are_never_payloads():
    """The alarm's and wake()'s samples are session-local: a subscriber of another session
    sees none; a payload with some other attachment is a payload like any other."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    local = peer(listen__endpoints=[endpoint])
    remote = peer(connect__endpoints=[endpoint])
    try:
        k = key()
        inbox = Inbox(local, k, capacity=8)
        seen: list[bytes] = []
        sub = remote.declare_subscriber(k, lambda s: seen.append(s.payload.to_bytes()))
        time.sleep(0.3)  # routes
        assert inbox.recv(0.05) is None  # ended by the alarm's wake sample
        inbox.wake()
        remote.put(k, b"real", attachment=b"not the token")
        assert inbox.recv(2.0) == b"real"  # the wake samples left in the ring skipped
        assert inbox.try_recv() is None
        time.sleep(0.1)
        assert seen == [b"real"]  # no wake sample crossed the network
        sub.undeclare()
        inbox.close()
    finally:
        remote.close()
        local.close()


def assert_woken_early(inbox: Inbox, flag: threading.Event) -> None:
    """A wait of 5 s on ``until=flag.is_set`` ends within 1 s when another thread sets the flag
    and calls ``wake`` 0.1 s in."""

    def set_and_wake() -> None:
        flag.set()
        inbox.wake()

    threading.Timer(0.1, set_and_wake).start()
    t0 = time.monotonic()
    assert inbox.recv(5.0, until=flag.is_set) is None
    assert time.monotonic() - t0 < 1.0


def test_wake_ends_a_wait_whose_until_holds(session):
    inbox = Inbox(session, key(), capacity=4)
    flag = threading.Event()
    threading.Timer(0.1, inbox.wake).start()  # until() is false: the wait goes on
    t0 = time.monotonic()
    assert inbox.recv(0.3, until=flag.is_set) is None
    assert time.monotonic() - t0 >= 0.3

    assert_woken_early(inbox, flag)
    assert inbox.recv(5.0, until=flag.is_set) is None  # still true: at once
    inbox.close()


def test_close_ends_a_wait_of_another_thread_at_its_deadline(session):
    inbox = Inbox(session, key(), capacity=4)
    got: list[object] = []
    th = threading.Thread(target=lambda: got.append(inbox.recv(0.5)))
    th.start()
    time.sleep(0.1)
    inbox.close()
    th.join(3.0)
    assert not th.is_alive() and got == [None]
    assert inbox.recv(0.05) is None  # closed: times out, never raises
    inbox.close()  # twice: harmless


def test_a_waiting_inbox_uses_no_cpu(session):
    """Waiting 1 s costs the process well under 5 % of a core (polling every 200 µs cost
    about 4 %, every 20 µs about 30 %)."""
    inbox = Inbox(session, key(), capacity=4)
    assert inbox.recv(0.01) is None
    c0, w0 = time.process_time(), time.monotonic()
    assert inbox.recv(1.0) is None
    share = (time.process_time() - c0) / (time.monotonic() - w0)
    assert share < 0.05, share
    inbox.close()


EXIT_WITH_OPEN_INBOXES = """
import json, sys, zenoh
from common.transport import Inbox
conf = zenoh.Config()
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
session = zenoh.open(conf)
import threading, time
inboxes = [Inbox(session, f"test/exit/{i}", 4) for i in range(3)]
inboxes[0].recv(0.01)  # the alarm thread runs
for inbox in inboxes:  # daemon threads blocked in Zenoh
    threading.Thread(target=inbox.recv, args=(30.0,), daemon=True).start()
time.sleep(0.2)
if sys.argv[1] == "close":
    session.close()
"""


@pytest.mark.parametrize("how", ["open", "close"])
def test_a_process_exits_cleanly_with_threads_waiting_in_zenoh(how):
    """Without the atexit hook a waiting thread that wakes in Zenoh during finalization aborts the
    process ("FATAL: exception not rethrown", exit -6)."""
    for _ in range(3):
        proc = subprocess.run(
            [sys.executable, "-c", EXIT_WITH_OPEN_INBOXES, how],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, proc.stderr[-2000:]


def test_a_wait_on_the_run_router_with_access_control_ends_at_its_deadline():
    """The sim hosts the run's router, whose access control lets the sim's role put none of
    the keys it waits on (commands, statuses): the session-local wake sample still ends the
    wait, and wake() still wakes it."""
    from common.auth import RunCredentials
    from common.keys import Keys
    from common.transport import router_config

    router = zenoh.open(router_config(f"tcp/127.0.0.1:{free_port()}", RunCredentials.create()))
    try:
        inbox = Inbox(router, Keys().command, capacity=8)
        t0 = time.monotonic()
        assert inbox.recv(0.1) is None
        assert 0.1 <= time.monotonic() - t0 < 1.0
        assert_woken_early(inbox, threading.Event())
        inbox.close()
    finally:
        router.close()
