"""The recent per-tick inputs of the models: a ring buffer over consecutive control ticks.

Each row is one telemetry tick: the tool-frame twist ``v_tool`` (6) [m/s, rad/s], the
tool-frame force ``wrench_tool[:3]`` (3) [N], then ``f_measured_n`` and ``f_target_n`` [N],
then the controller's mode as its index in ``common.messages.MODES``, then its friction estimate
``friction_mu``, then the momentum observer's residual with the tool's wrench taken out (7)
[N·m] (``services/predictor/momentum.py``; 0 while no ``momentum`` model is served).
The windows the models see are built from the newest rows by
:func:`common.forcemodel.windows.window_of_recent`, which needs one row per tick with no hole,
so the buffer keeps the ticks consecutive:

- a repeated tick (a lockstep bridge asks again) keeps the first row: a repeat is the same
  state, and counting it twice would shift every window;
- a gap of up to ``max_fill_ticks`` missing ticks is forward-filled with the last row (counted);
- a longer gap, or a tick that goes backwards (a new episode), resets the buffer: the window
  history starts again from that tick.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from common.messages import MAX_JOINTS

ROW_WIDTH = 13 + MAX_JOINTS
"""Columns of a row: v_tool (6), the force f_tool (3), then the force along the target
direction, measured and target (``f_measured_n``, ``f_target_n``: the ``force_threshold``
baseline's input), then the controller mode's index in ``MODES`` (which models judge the
window: ``sumrule.weights_in_mode``), then the friction estimate ``friction_mu``, then the
momentum residual (one per joint, zeros after the arm's last: the ``momentum`` baseline's
input)."""
V_COLS = slice(0, 6)
F_COLS = slice(6, 9)
F_MEASURED_COL = 9
F_TARGET_COL = 10
E_COLS = slice(F_MEASURED_COL, F_TARGET_COL + 1)
MODE_COL = 11
FRICTION_COL = 12
MOMENTUM_COLS = slice(13, 13 + MAX_JOINTS)
INPUT_COLUMNS = {
    **{name: i for i, name in enumerate(("vx", "vy", "vz", "wx", "wy", "wz"))},
    "f_target_n": F_TARGET_COL,
    "friction_mu": FRICTION_COL,
}
"""The row column of each model input feature (``common.forcemodel.repository.INPUT_SETS``)."""


class Push(Enum):
    """What :meth:`TickBuffer.push` did with a tick."""

    APPENDED = "appended"  # the next tick
    FILLED = "filled"  # appended after forward-filling a short gap
    DUPLICATE = "duplicate"  # a repeat of the newest tick: ignored
    RESET = "reset"  # a new history: the first tick, a backwards jump or a long gap


class TickBuffer:
    """The last ``capacity`` consecutive ticks of rows (ROW_WIDTH,), oldest evicted first.

    capacity: rows kept, at least the longest window's L·S ticks [ticks].
    max_fill_ticks: the longest gap that is forward-filled [ticks].
    """

    def __init__(self, capacity: int, max_fill_ticks: int) -> None:
        self._data = np.zeros((max(1, capacity), ROW_WIDTH))  # (capacity, ROW_WIDTH)
        self._head = 0  # index of the next write
        self.count = 0  # valid consecutive rows, ≤ capacity
        self.last_tick: int | None = None
        self.max_fill_ticks = max_fill_ticks
        self.filled = 0  # ticks forward-filled
        self.duplicates = 0
        self.resets = 0  # backwards jumps and long gaps (not the first tick)

    @property
    def capacity(self) -> int:
        """Rows the buffer holds [ticks]."""
        return self._data.shape[0]

    def _write(self, row: np.ndarray) -> None:
        self._data[self._head] = row
        self._head = (self._head + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)

    def clear(self) -> None:
        """Forget every row (the next tick starts a new history)."""
        self._head = 0
        self.count = 0
        self.last_tick = None

    def push(self, tick: int, row: np.ndarray) -> Push:
        """Add the row (ROW_WIDTH,) of ``tick``; see the module docstring for gaps and repeats."""
        last = self.last_tick
        if last is not None and tick == last:
            self.duplicates += 1
            return Push.DUPLICATE
        outcome = Push.APPENDED
        if last is None:
            outcome = Push.RESET
        elif tick < last or tick - last - 1 > self.max_fill_ticks:
            self.resets += 1
            self.clear()
            outcome = Push.RESET
        elif tick > last + 1:
            gap = tick - last - 1
            prev = self._data[(self._head - 1) % self.capacity].copy()
            for _ in range(min(gap, self.capacity)):
                self._write(prev)
            self.filled += gap
            outcome = Push.FILLED
        self._write(row)
        self.last_tick = tick
        return outcome

    def recent(self, n: int) -> np.ndarray:
        """A copy of the newest ``n`` rows, oldest first, (n, ROW_WIDTH); n ≤ count."""
        if not 0 <= n <= self.count:
            raise ValueError(f"asked for {n} rows, the buffer holds {self.count}")
        start = self._head - n
        if start >= 0:
            return self._data[start : self._head].copy()
        return np.concatenate([self._data[start:], self._data[: self._head]])

    def reserve(self, capacity: int) -> None:
        """Grow to hold at least ``capacity`` rows, keeping every row held now."""
        if capacity <= self.capacity:
            return
        rows = self.recent(self.count)
        self._data = np.zeros((capacity, ROW_WIDTH))
        self._data[: rows.shape[0]] = rows
        self._head = rows.shape[0] % capacity
        self.count = rows.shape[0]

    def counters(self) -> dict[str, int]:
        """Gap and repeat counters, for the exit summary."""
        return {"filled": self.filled, "duplicates": self.duplicates, "resets": self.resets}
