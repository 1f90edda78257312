"""The robot bridge's log: the states it published and the commands it took, in batches.

The 1 kHz loop's keys (``state``, ``command``) are for the loop alone; observers (the recorder,
``comply eval``) read the same payloads from the bridge's log on ``Keys.state_log`` and
``Keys.command_log``: a ``state_batch`` / ``command_batch`` (``common.messages.encode_batch``)
every ``every_ticks`` states, the rows being the very payloads the bridge published or took.
So the bridge's router sends each state once, to the controller, and each command once, to the
bridge, and an observer gets one sample per batch instead of one per tick.
"""

from __future__ import annotations

import time

from common.messages import BATCH_MAX_ROWS, encode_batch

DEFAULT_EVERY_TICKS = 10
"""States per batch of the log (10 ms at 1 kHz)."""


class BridgeLog:
    """Collects the payloads of one bridge and publishes them in batches.

    state_pub, command_pub: publishers (anything with ``put(bytes)``) of ``Keys.state_log`` and
        ``Keys.command_log``.
    every_ticks: states per batch (1 to ``BATCH_MAX_ROWS``); the commands taken meanwhile go
        with them, in batches of at most ``BATCH_MAX_ROWS``.
    """

    def __init__(self, state_pub, command_pub, every_ticks: int = DEFAULT_EVERY_TICKS) -> None:
        if not 1 <= every_ticks <= BATCH_MAX_ROWS:
            raise ValueError(
                f"the bridge's log batches 1 to {BATCH_MAX_ROWS} states, got {every_ticks}"
            )
        self.every_ticks = every_ticks
        self._pubs = {"state": state_pub, "command": command_pub}
        self._rows: dict[str, list[bytes]] = {"state": [], "command": []}
        self._seq = {"state": 0, "command": 0}
        self._t_sim = 0.0  # of the newest state logged
        self.batches = 0  # published

    def state(self, payload: bytes, t_sim: float) -> None:
        """A state the bridge published (its payload; oldest first)."""
        self._rows["state"].append(payload)
        self._t_sim = t_sim

    def flush_due(self) -> None:
        """Publish the log if ``every_ticks`` states are collected (the bridge calls it once a
        tick, after its step: off the path from a state to its command)."""
        if len(self._rows["state"]) >= self.every_ticks:
            self.flush()

    def command(self, payload: bytes) -> None:
        """A command the bridge took (its payload, whose map starts with ``v`` and ``type``:
        ``common.messages.starts_canonical``)."""
        rows = self._rows["command"]
        rows.append(payload)
        if len(rows) >= BATCH_MAX_ROWS:
            self._publish("command")

    def flush(self) -> None:
        """Publish what is collected (nothing when nothing is)."""
        self._publish("state")
        self._publish("command")

    def _publish(self, kind: str) -> None:
        rows = self._rows[kind]
        if not rows:
            return
        seq = self._seq[kind]
        self._pubs[kind].put(encode_batch(rows, seq, self._t_sim, time.time(), kind))
        self._seq[kind] = seq + 1
        self._rows[kind] = []
        self.batches += 1
