"""The recorder's input: every sample of ``Keys.observed`` with its key, waited for without
polling.

:class:`common.transport.Inbox` gives payloads without their key; the recorder counts rejected
payloads by key, so it has this keyed variant of the same mechanism: Zenoh's RingChannel (no
Python callback on Zenoh's threads), a reader thread blocked in the ring's own ``recv()``
(in Zenoh, without the GIL) that moves what came into a bounded deque and notifies a
condition variable, and :meth:`KeyedInbox.wait`, which sleeps on it with a time-out.

The recorder needs no sample at once (it writes every ``flush_s``), so after each batch the
reader pauses ``pace_s`` and lets the next samples gather in the ring: while an episode runs
(some 500 samples a second at 1 kHz) the loop wakes about ``1 / pace_s`` times a second
(20 at the recorder's 50 ms) instead of a thousand, and each wake takes all that came. With
nothing arriving both threads sleep: an idle recorder takes no CPU beyond the loop's periodic
work.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import zenoh

READER_JOIN_S = 2.0  # longest wait for the reader thread at close [s]


class KeyedInbox:
    """Samples of ``key_expr`` as ``(key, payload)``, oldest first, at most ``capacity`` waiting
    in the ring and ``capacity`` in the deque (the oldest are dropped beyond: the recorder sees
    them as sequence gaps)."""

    def __init__(
        self, session: zenoh.Session, key_expr: str, capacity: int, pace_s: float = 0.05
    ) -> None:
        self.capacity = capacity
        self.pace_s = pace_s
        self._sub = session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(capacity))
        self._ready: deque[tuple[str, bytes]] = deque(maxlen=capacity)
        self._cond = threading.Condition(threading.Lock())
        # The thread holds the handler, not the subscriber: undeclaring it must not find the
        # subscriber borrowed by a thread blocked in its recv (see common.transport.Inbox).
        self._reader = threading.Thread(
            target=self._read, args=(self._sub.handler,), name=f"inbox {key_expr}", daemon=True
        )
        self._reader.start()

    def _read(self, handler) -> None:
        recv, try_recv = handler.recv, handler.try_recv
        ready, cond, capacity, pace_s = self._ready, self._cond, self.capacity, self.pace_s
        while True:
            try:
                sample = recv()
                batch = [(str(sample.key_expr), sample.payload.to_bytes())]
                while len(batch) < capacity and (sample := try_recv()) is not None:
                    batch.append((str(sample.key_expr), sample.payload.to_bytes()))
            except zenoh.ZError:  # the channel is closed: undeclared, or the session closed
                return
            with cond:
                ready.extend(batch)
                cond.notify()
            if pace_s > 0.0:
                time.sleep(pace_s)

    def wait(self, timeout_s: float, limit: int | None = None) -> list[tuple[str, bytes]]:
        """What is waiting, oldest first (at most ``limit``: the rest is there for the next
        call, which then returns at once); if nothing is, sleep until something comes or
        ``timeout_s`` [s] passed (then ``[]``)."""
        ready = self._ready
        with self._cond:
            if not ready and timeout_s > 0.0:
                self._cond.wait(timeout_s)
            if limit is None or len(ready) <= limit:
                out = list(ready)
                ready.clear()
            else:
                out = [ready.popleft() for _ in range(limit)]
        return out

    @property
    def reading(self) -> bool:
        """Whether the reader thread still runs (False once :meth:`close` returned)."""
        return self._reader.is_alive()

    def close(self) -> None:
        """Undeclare the subscriber and wait for the reader thread to end (it must not wake in
        Zenoh after the interpreter finalized: see ``common.transport._end_readers``)."""
        try:
            self._sub.undeclare()
        except zenoh.ZError:  # the session is closed already: the channel is too
            pass
        self._reader.join(READER_JOIN_S)
