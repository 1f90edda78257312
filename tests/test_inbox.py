"""common.transport.Inbox: bounded (newest kept), drain / try_recv / recv(timeout), no polling.

One peer-mode Zenoh session without a router: a session delivers its own puts to its own
subscribers.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from common.transport import Inbox


@pytest.fixture(scope="module")
def session():
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    s = zenoh.open(conf)
    yield s
    s.close()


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


def test_bounded_with_newest_kept_once_the_reader_runs(session):
    k = key()
    inbox = Inbox(session, k, capacity=4)
    assert inbox.recv(0.01) is None  # starts the reader thread
    put_all(session, k, [b"%d" % i for i in range(20)])
    time.sleep(0.1)
    got = inbox.drain()
    assert len(got) <= 2 * inbox.capacity
    assert got[-4:] == [b"16", b"17", b"18", b"19"]
    assert got == sorted(got, key=int)
    inbox.close()


def test_wake_ends_a_wait_whose_until_holds(session):
    inbox = Inbox(session, key(), capacity=4)
    flag = threading.Event()
    threading.Timer(0.1, inbox.wake).start()  # until() is false: the wait goes on
    t0 = time.monotonic()
    assert inbox.recv(0.3, until=flag.is_set) is None
    assert time.monotonic() - t0 >= 0.3

    def set_and_wake() -> None:
        flag.set()
        inbox.wake()

    threading.Timer(0.1, set_and_wake).start()
    t0 = time.monotonic()
    assert inbox.recv(5.0, until=flag.is_set) is None
    assert time.monotonic() - t0 < 1.0
    assert inbox.recv(5.0, until=flag.is_set) is None  # still true: at once
    inbox.close()


def test_close_ends_the_reader_thread(session):
    inbox = Inbox(session, key(), capacity=4)
    assert inbox.recv(0.01) is None
    reader = inbox._reader
    assert reader is not None and reader.is_alive()
    inbox.close()
    reader.join(2.0)
    assert not reader.is_alive()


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
inboxes = [Inbox(session, f"test/exit/{i}", 4) for i in range(3)]
for inbox in inboxes:
    inbox.recv(0.01)  # reader threads blocked in Zenoh
if sys.argv[1] == "close":
    session.close()
"""


@pytest.mark.parametrize("how", ["open", "close"])
def test_a_process_exits_cleanly_with_reader_threads_waiting(how):
    """Without the atexit hook a reader that wakes in Zenoh during finalization aborts the
    process ("FATAL: exception not rethrown", exit -6)."""
    for _ in range(3):
        proc = subprocess.run(
            [sys.executable, "-c", EXIT_WITH_OPEN_INBOXES, how],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
