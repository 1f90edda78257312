"""The controller's telemetry in batches: the wire form (``encode_batch`` / ``batch_rows``),
what the controller publishes when, and what each consumer takes of a batch."""

from __future__ import annotations

import logging

import msgpack
import numpy as np
import pytest

from common.keys import Keys
from common.messages import (
    BATCH_MAX_ROWS,
    DecodeStats,
    InvalidMessage,
    Reason,
    Telemetry,
    batch_rows,
    encode_batch,
)
from tests.support.synthetic import synthetic_state, synthetic_telemetry

Z = np.zeros


def _telemetry(tick: int) -> bytes:
    return synthetic_telemetry(tick, Z(6), Z(6), t_wall=1.7e9).encode()


def _state(tick: int) -> bytes:
    return synthetic_state(tick, t_wall=1.7e9).encode()


def _batch_map(rows, **over):
    m = {"v": 1, "type": "telemetry_batch", "seq": 3, "t_sim": 0.011, "t_wall": 1.7e9}
    m["rows"] = rows
    m.update(over)
    return m


def test_a_batch_carries_its_rows_in_order_and_a_single_telemetry_is_itself():
    rows = [_telemetry(k) for k in range(1, 12)]
    payload = encode_batch(rows, seq=3, t_sim=0.011, t_wall=1.7e9)
    assert batch_rows(payload) == rows
    assert [Telemetry.decode(r).tick for r in batch_rows(payload)] == list(range(1, 12))
    one = _telemetry(5)
    assert batch_rows(one) == (one,)
    assert batch_rows(b"\x93junk") == (b"\x93junk",)  # not a batch: the caller's decode rejects it
    with pytest.raises(ValueError):
        encode_batch([], 0, 0.0, 0.0)
    with pytest.raises(ValueError):
        encode_batch([one] * (BATCH_MAX_ROWS + 1), 0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("batch", "reason"),
    [
        (_batch_map([], seq=-1), Reason.OUT_OF_RANGE),
        (_batch_map([b"x"], seq=True), Reason.WRONG_TYPE),
        (_batch_map([b"x"], t_sim=float("nan")), Reason.NON_FINITE),
        (_batch_map([b"x"], t_wall=-1.0), Reason.OUT_OF_RANGE),
        (_batch_map([b"x"], t_wall=2**53 + 1), Reason.OUT_OF_RANGE),  # not exactly a float64
        (_batch_map([]), Reason.LENGTH),
        (_batch_map([_telemetry(1)] * (BATCH_MAX_ROWS + 1)), Reason.LENGTH),
        (_batch_map("not a list"), Reason.WRONG_TYPE),
        (_batch_map([_state(1)]), Reason.TYPE_TAG),  # a state smuggled into the telemetry
        (_batch_map([_telemetry(1), "text"]), Reason.TYPE_TAG),
        (_batch_map([_telemetry(1), b""]), Reason.TYPE_TAG),
        ({**_batch_map([_telemetry(1)]), "extra": 1}, Reason.UNKNOWN_FIELD),
    ],
)
def test_a_batch_that_is_not_well_formed_is_refused_whole(batch, reason):
    payload = msgpack.packb(batch, use_bin_type=True)
    with pytest.raises(InvalidMessage) as err:
        batch_rows(payload)
    assert err.value.reason is reason
    assert "telemetry_batch" in str(err.value)


def test_a_batch_without_a_key_is_refused():
    m = _batch_map([_telemetry(1)])
    del m["t_wall"]
    with pytest.raises(InvalidMessage) as err:
        batch_rows(msgpack.packb(m, use_bin_type=True))
    assert err.value.reason is Reason.MISSING_FIELD


def _controller(every: int):
    from common.scenario import load_scenario
    from services.controller.config import TimingConfig
    from services.controller.service import ControllerService, NullSession
    from services.supervisor.task import task_message

    class Recording(NullSession.Publisher):
        def __init__(self) -> None:
            self.sent: list[bytes] = []

        def put(self, payload: bytes) -> None:
            self.sent.append(payload)
            self.last = payload

    bus = NullSession()
    bus.publishers[Keys().telemetry] = sent = Recording()
    config = TimingConfig(telemetry_every_ticks=every)
    service = ControllerService("adaptive", bus, Keys(), logging.getLogger("test"), config)
    service.take_task(task_message(load_scenario("deploy/scenarios/flat.toml"), 0).encode())
    return service, sent.sent


def _ticks(sent: list[bytes]) -> list[list[int]]:
    return [[Telemetry.decode(r).tick for r in batch_rows(p)] for p in sent]


def test_the_controller_publishes_a_block_with_the_command_of_its_last_tick():
    service, sent = _controller(every=11)
    for k in range(0, 24):
        assert service.handle(_state(k))
        if k in (0, 11, 22):  # a multiple of 11: out with that tick's command
            assert _ticks(sent)[-1][-1] == k
    assert _ticks(sent) == [[0], list(range(1, 12)), list(range(12, 23))]
    service.flush_telemetry()  # what is pending (the states paused)
    assert _ticks(sent)[-1] == [23]
    service.flush_telemetry()  # nothing pending: nothing sent
    assert len(sent) == 4
    assert [msgpack.unpackb(p)["seq"] for p in sent] == [0, 1, 2, 3]


def test_a_tick_of_another_block_first_sends_the_pending_one():
    service, sent = _controller(every=11)
    for k in (1, 2, 3, 14, 15, 3, 4):  # skipped ticks, then the bridge started again
        assert service.handle(_state(k))
    service.flush_telemetry()
    assert _ticks(sent) == [[1, 2, 3], [14, 15], [3, 4]]


def test_every_must_fit_a_batch():
    from common.errors import ConfigError
    from services.controller.config import TimingConfig

    for bad in (0, BATCH_MAX_ROWS + 1):
        with pytest.raises(ConfigError, match="telemetry_every_ticks"):
            TimingConfig(telemetry_every_ticks=bad)


def test_the_launcher_batches_by_the_scoring_period_or_a_divisor_of_it():
    from comply.launcher.episode import telemetry_every

    assert telemetry_every(11) == 11
    assert telemetry_every(33) == 33
    assert telemetry_every(1) == 1
    assert telemetry_every(100) == 50
    assert telemetry_every(67) == 1  # a prime beyond a batch: one tick per batch


def test_the_predictor_takes_each_row_and_counts_a_bad_batch_once():
    from services.predictor.service import rows_of

    stats = DecodeStats()
    seen = []
    rows = [_telemetry(k) for k in (1, 2)]
    bad = msgpack.packb(_batch_map([_state(3)]), use_bin_type=True)
    payloads = [encode_batch(rows, 0, 0.002, 1.0), bad, _telemetry(4)]
    out = rows_of(payloads, stats, lambda what, _stats: seen.append(what))
    assert out == [*rows, _telemetry(4)]
    assert stats.total_rejected == 1 and stats.rejected == {Reason.TYPE_TAG: 1}
    assert seen == ["telemetry"]


def test_the_evaluation_keeps_every_row_of_a_batch():
    from common.scenario import load_scenario
    from comply.launcher.streams import EpisodeStreams

    streams = EpisodeStreams(load_scenario("deploy/scenarios/flat.toml"))
    streams.add("telemetry", encode_batch([_telemetry(k) for k in (1, 2, 3)], 0, 0.003, 1.0))
    streams.add("telemetry", msgpack.packb(_batch_map([]), use_bin_type=True))
    assert streams.stats.ok == 3
    assert streams.rejected == 1
    assert list(streams.telemetry().tick) == [1, 2, 3]


def test_the_recorder_records_every_row_of_a_batch():
    from services.recorder.config import RecorderConfig
    from services.recorder.service import Recorder

    recorder = Recorder(RecorderConfig(out_dir="/nonexistent"), None, logging.getLogger("t"))
    recorder.handle("comply/robot/control/telemetry", _state(5), 0.0)
    recorder.handle(
        "comply/robot/control/telemetry", encode_batch([_telemetry(6), _telemetry(7)], 0, 0, 1), 0
    )
    recorder.handle("comply/robot/control/telemetry", msgpack.packb(_batch_map([_state(8)])), 0.0)
    assert recorder.stats.ok == 3
    assert recorder.stats.total_rejected == 1
    assert [m.TAG for m in recorder.waiting] == ["state", "telemetry", "telemetry"]
