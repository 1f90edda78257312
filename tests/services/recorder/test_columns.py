"""The recorder's input path: the keyed inbox (blocking, no polling), the rows of the 1 kHz types
gathered into columns at each flush, and when the loop has work next (``Recorder.due``).

Behaviour only: nothing here asserts a duration (the tests run on a loaded machine).
"""

from __future__ import annotations

import json
import logging
import math
import threading

import msgpack
import numpy as np
import pytest

from common.messages import Command, Reason, State, decode_row, row_of
from services.recorder.columns import ROW_TAGS, Block, RowBuffer, message_of
from services.recorder.inbox import KeyedInbox
from services.recorder.mapping import MAPPINGS, MapContext, keep_new
from tests.services.recorder.test_service import DT, _event, _state, _telemetry

# --------------------------------------------------------------------------- rows and blocks


def _command(tick: int) -> Command:
    return Command(seq=tick, t_sim=tick * DT, t_wall=2.0, tick=tick, tau=np.arange(7.0) + tick)


def test_a_block_holds_every_field_as_the_messages_do():
    msgs = [_state(k) for k in range(5)]
    block = RowBuffer(State)
    for m in msgs:
        block.rows.append(decode_row(m.encode(), ROW_TAGS).values)
    b = block.block()
    assert len(b) == 5 and b.tag == "state"
    np.testing.assert_array_equal(b["q"], np.stack([m.q for m in msgs]))
    assert b["q"].dtype == np.float64 and b["q"].shape == (5, 7)
    assert b["tick"].dtype == np.int64 and b["tick"].tolist() == list(range(5))
    assert b.floats("contact").tolist() == [1.0] * 5
    assert b.floats("held").dtype == np.float64
    part = b.take(np.array([False, True, False, True, False]))
    assert part["tick"].tolist() == [1, 3] and part["q"].shape == (2, 7)


def test_a_block_of_telemetry_keeps_the_modes_as_text():
    msgs = [_telemetry(k, "normal" if k < 2 else "adaptive") for k in range(4)]
    b = Block.of_messages(msgs)
    assert b["mode"] == ("normal", "normal", "adaptive", "adaptive")
    assert b.take(np.array([2, 0]))["mode"] == ("adaptive", "normal")


def test_an_empty_buffer_is_an_empty_block():
    b = RowBuffer(Command).block()
    assert len(b) == 0 and b["tau"].shape[0] == 0 and b["tick"].shape == (0,)
    assert len(keep_new(MAPPINGS["command"], b, MapContext())) == 0


def test_a_row_back_to_its_message():
    msg = _telemetry(3, "recovery")
    assert message_of(row_of(msg)) == msg


def test_repeats_in_a_block_are_those_of_the_message_by_message_rule():
    ticks = [0, 1, 1, 3, 2, 4, 4, 7, 5, 8]
    msgs = [_command(k) for k in ticks]
    by_message, by_block = MapContext(), MapContext()
    kept = keep_new(MAPPINGS["command"], msgs, by_message)
    block = keep_new(MAPPINGS["command"], Block.of_messages(msgs), by_block)
    assert block["tick"].tolist() == [m.tick for m in kept] == [0, 1, 3, 4, 7, 8]
    assert by_block.repeats == by_message.repeats == {"command": 4}
    assert by_block.last_tick == by_message.last_tick == {"command": 8}
    more = keep_new(MAPPINGS["command"], Block.of_messages([_command(8), _command(9)]), by_block)
    assert more["tick"].tolist() == [9]


# --------------------------------------------------------------------------- the recorder


class ListSink:
    """Keeps every batch it is sent (a stand-in for the Rerun sink)."""

    def __init__(self, rid, path, name, properties, start_wall_s) -> None:
        self.recording_id, self.path = rid, path
        self.items: list = []
        self.rows: dict[str, int] = {}

    def send_all(self, items) -> None:
        for item in items:
            self.items.append(item)
            if hasattr(item, "t_s"):
                self.rows[item.entity] = self.rows.get(item.entity, 0) + len(item)

    def close(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_bytes(b"")

    def values(self, entity: str) -> tuple[np.ndarray, np.ndarray]:
        """Every row sent to ``entity``: ticks, values."""
        parts = [b for b in self.items if hasattr(b, "t_s") and b.entity == entity]
        return np.concatenate([b.tick for b in parts]), np.concatenate([b.values for b in parts])


def _recorder(tmp_path, **kw):
    from services.recorder.config import RecorderConfig
    from services.recorder.service import Recorder

    sinks: list[ListSink] = []

    def open_sink(*args):
        sinks.append(ListSink(*args))
        return sinks[-1]

    config = RecorderConfig(out_dir=tmp_path, late_start_s=1.0, **kw)
    return Recorder(config, open_sink, logging.getLogger("test")), sinks


def _with_int_t_wall(msg) -> bytes:
    """A valid payload off the compiled path: ``t_wall`` as an int (the slow path decides)."""
    m = msgpack.unpackb(msg.encode(), raw=False)
    m["t_wall"] = 2
    return msgpack.packb(m, use_bin_type=True)


def test_every_message_lands_in_the_columns_across_flushes_and_segments(tmp_path):
    rec, sinks = _recorder(tmp_path, flush_s=0.1, min_rows=1)
    rec.handle("k", _state(0).encode(), 0.0)  # before the start: waits as a message
    rec.handle("k", _event("start", 0), 0.0)
    n = 1200
    for k in range(1, n):
        now = k * 1e-3
        rec.handle("s", _state(k).encode(), now)
        rec.handle("t", _telemetry(k, "normal" if k < 600 else "adaptive").encode(), now)
        payload = _with_int_t_wall(_command(k)) if k % 100 == 0 else _command(k).encode()
        rec.handle("c", payload, now)
        if k % 50 == 0:
            rec.handle("s", _state(k).encode(), now)  # the lockstep bridge's re-publication
        if k % 97 == 0:
            rec.handle("junk", b"\x93junk", now)
        rec.poll(now)
    rec.close_episode("stopped")
    sink = sinks[0]
    ticks, q = sink.values("/state/q")
    assert ticks.tolist() == list(range(n))
    np.testing.assert_array_equal(q, np.stack([_state(k).q for k in range(n)]))
    ticks, tau = sink.values("/command/tau")
    assert ticks.tolist() == list(range(1, n))
    np.testing.assert_array_equal(tau, np.stack([_command(k).tau for k in range(1, n)]))
    ticks, scale = sink.values("/control/mode_marker")
    assert ticks.tolist() == [1, 600] and scale.tolist() == [0.5, 0.5]
    summary = json.loads((tmp_path / "ep" / "recording.json").read_text())
    assert summary["messages"] == {"command": n - 1, "episode": 1, "state": n, "telemetry": n - 1}
    assert summary["repeats"] == {"state": (n - 1) // 50}
    assert summary["rejected_by_key"] == {"junk": (n - 1) // 97}
    assert summary["seq_gaps"] == {}
    assert summary["lag_ms"]["n"] == n + n - 1  # every state and telemetry
    assert sink.rows["/state/q"] == n and sink.rows["/control/tau_applied"] == n - 1


def test_a_future_row_is_refused_and_counted(tmp_path):
    rec, sinks = _recorder(tmp_path)
    rec.handle("k", _event("start", 0), 0.0)
    rec.handle("k", _state(1).encode(), 0.0)
    rec.handle("c", _command(1 + 10_001).encode(), 0.0)
    rec.handle("t", _telemetry(2, "normal").encode(), 0.0)
    assert rec.stats.rejected[Reason.FUTURE] == 1
    rec.close_episode("stopped")
    assert "/command/tau" not in sinks[0].rows and sinks[0].rows["/control/phase"] == 1


def test_the_loop_sleeps_until_the_recorder_has_work(tmp_path):
    rec, _ = _recorder(tmp_path, flush_s=0.1, min_rows=10, max_flush_s=1.0, segment_s=0.5)
    assert rec.due() == math.inf  # nothing seen: only a message wakes it
    rec.handle("k", _state(0).encode(), 2.0)
    assert rec.due() == pytest.approx(3.0)  # the late start (late_start_s = 1)
    rec.handle("k", _event("start", 1), 2.5)
    assert rec.due() == pytest.approx(3.0)  # the first segment, 0.5 s after the start
    rec.poll(3.0)
    assert rec.due() == pytest.approx(3.5)
    rec.handle("k", _state(2).encode(), 3.1)  # 1 row: the flush waits for 10, or 1 s
    assert rec.due() == pytest.approx(3.5)
    for k in range(3, 13):
        rec.handle("k", _state(k).encode(), 3.2)
    rec.poll(3.2)  # 10 rows and the flush period passed: flushed
    assert not rec.episode.pending
    rec.handle("k", _event("end", 13), 3.3)
    assert rec.due() == pytest.approx(3.5)
    rec.poll(3.5)
    assert rec.due() == pytest.approx(3.8)  # the close, after the linger
    rec.poll(3.8)
    assert rec.episode is None and rec.due() == math.inf


# --------------------------------------------------------------------------- the keyed inbox


def test_the_inbox_gives_every_sample_with_its_key_in_order(session):
    inbox = KeyedInbox(session, "test/keyed/**", capacity=1024, pace_s=0.0)
    try:
        pubs = {k: session.declare_publisher(f"test/keyed/{k}") for k in ("a", "b")}
        for i in range(300):
            pubs["a" if i % 3 else "b"].put(i.to_bytes(2, "big"))
        got: list[tuple[str, bytes]] = []
        while len(got) < 300:
            batch = inbox.wait(10.0)
            assert batch, "nothing came within 10 s"
            got += batch
        assert [int.from_bytes(p, "big") for _, p in got] == list(range(300))
        assert {k for k, _ in got} == {"test/keyed/a", "test/keyed/b"}
        assert all(k.endswith("/b") == (int.from_bytes(p, "big") % 3 == 0) for k, p in got)
        for p in pubs.values():
            p.undeclare()
    finally:
        inbox.close()


def test_a_wait_takes_at_most_its_limit_and_leaves_the_rest_waiting(session):
    inbox = KeyedInbox(session, "test/keyed/limit/**", capacity=1024, pace_s=0.0)
    try:
        pub = session.declare_publisher("test/keyed/limit/x")
        for i in range(50):
            pub.put(bytes([i]))
        got: list[tuple[str, bytes]] = []
        while len(got) < 50:
            batch = inbox.wait(10.0, limit=7)
            assert batch and len(batch) <= 7
            got += batch
        assert [p[0] for _, p in got] == list(range(50))
        pub.undeclare()
    finally:
        inbox.close()


def test_a_wait_without_samples_ends_at_its_time_out_empty(session):
    inbox = KeyedInbox(session, "test/keyed/none/**", capacity=16)
    try:
        assert inbox.wait(0.05) == []
        assert inbox.wait(0.0) == []
    finally:
        inbox.close()


def test_a_sample_wakes_a_waiting_loop(session):
    inbox = KeyedInbox(session, "test/keyed/wake/**", capacity=16)
    got: list = []
    waiter = threading.Thread(target=lambda: got.extend(inbox.wait(60.0)))
    try:
        waiter.start()
        session.put("test/keyed/wake/x", b"hello")
        waiter.join(60.0)
        assert not waiter.is_alive() and got == [("test/keyed/wake/x", b"hello")]
    finally:
        inbox.close()


def test_close_ends_the_reader_thread(session):
    inbox = KeyedInbox(session, "test/keyed/close/**", capacity=16)
    inbox.close()
    assert not inbox.reading
    assert inbox.wait(0.01) == []


# --------------------------------------------------------------------------- the process


def test_an_idle_recorder_waiting_for_input_stops_on_sigint(tmp_path):
    from tests.services.recorder.test_segments import Bus, start_recorder

    bus = Bus()
    try:
        rec = start_recorder(bus, tmp_path / "runs")
        code = rec.stop()
    finally:
        bus.close()
    assert code == 0, rec.text()
    assert rec.tagged("RECORDER") == [{"decoded": 0, "rejected": 0, "recordings": []}]
