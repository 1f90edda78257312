"""The benches' subscriber waited on with a time-out as ``Inbox.recv`` did before it blocked in
Zenoh itself: a ring and a reader thread, or a direct callback, into a deque and a condition
variable (``bench_transport``'s variants, ``bench_roundtrip``'s ``reader``)."""

from __future__ import annotations

import threading
from collections import deque

import zenoh


class Receiver:
    """A subscriber waited on with a time-out: a ring and a reader thread, or a direct
    callback, both into a deque and a condition variable."""

    def __init__(self, session: zenoh.Session, key: str, direct: bool, capacity: int) -> None:
        self.ready: deque[bytes] = deque(maxlen=capacity)
        self.cond = threading.Condition(threading.Lock())
        if direct:
            self.sub = session.declare_subscriber(
                key, zenoh.handlers.Callback(self._put, indirect=False)
            )
        else:
            self.sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
            threading.Thread(target=self._read, daemon=True).start()

    def _put(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self.cond:
            self.ready.append(payload)
            self.cond.notify()

    def _read(self) -> None:
        handler = self.sub.handler
        while True:
            try:
                payload = handler.recv().payload.to_bytes()
            except zenoh.ZError:
                return
            with self.cond:
                self.ready.append(payload)
                self.cond.notify()

    def recv(self, timeout_s: float) -> bytes | None:
        if self.ready:
            return self.ready.popleft()
        with self.cond:
            if not self.ready:
                self.cond.wait(timeout_s)
            return self.ready.popleft() if self.ready else None

    def drain(self) -> list[bytes]:
        """What is waiting, oldest first."""
        with self.cond:
            out = list(self.ready)
            self.ready.clear()
        return out

    def close(self) -> None:
        """Undeclare the subscriber (the reader thread then ends)."""
        self.sub.undeclare()
