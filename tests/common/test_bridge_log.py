"""The robot bridge's log (``common.bridge_log``): the states it published and the commands it
took, in ``state_batch`` / ``command_batch`` payloads whose rows are the very payloads."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from common.bridge_log import BridgeLog
from common.messages import (
    BATCH_MAX_ROWS,
    Command,
    InvalidMessage,
    Reason,
    State,
    batch_rows,
    batch_type,
    encode_batch,
    starts_canonical,
)
from tests.support.paths import REPO
from tests.support.synthetic import synthetic_state, synthetic_telemetry


class Pub:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


def _state(tick: int) -> bytes:
    return synthetic_state(tick, t_wall=1.7e9).encode()


def _command(tick: int) -> bytes:
    return Command(seq=tick, t_sim=tick * 1e-3, t_wall=1.7e9, tick=tick, tau=np.zeros(7)).encode()


def test_the_log_goes_out_every_n_states_with_the_commands_taken_meanwhile():
    states, commands = Pub(), Pub()
    log = BridgeLog(states, commands, every_ticks=4)
    for k in range(10):
        log.state(_state(k), k * 1e-3)
        if k:
            log.command(_command(k - 1))
        log.flush_due()
    assert [batch_type(p) for p in states.sent] == ["state", "state"]
    assert [[State.decode(r).tick for r in batch_rows(p)] for p in states.sent] == [
        [0, 1, 2, 3],
        [4, 5, 6, 7],
    ]
    assert [[Command.decode(r).tick for r in batch_rows(p)] for p in commands.sent] == [
        [0, 1, 2],
        [3, 4, 5, 6],
    ]
    log.flush()  # the episode's end: what is left
    assert [State.decode(r).tick for r in batch_rows(states.sent[-1])] == [8, 9]
    assert [Command.decode(r).tick for r in batch_rows(commands.sent[-1])] == [7, 8]
    heads = [msgpack.unpackb(p)["seq"] for p in states.sent]
    assert heads == [0, 1, 2]  # per key
    assert msgpack.unpackb(states.sent[-1])["t_sim"] == pytest.approx(9e-3)
    log.flush()
    assert len(states.sent) == 3 and len(commands.sent) == 3  # nothing to send: nothing sent
    assert log.batches == 6


def test_the_rows_are_the_payloads_as_they_crossed_the_loop():
    states, commands = Pub(), Pub()
    log = BridgeLog(states, commands, every_ticks=1)
    payload = _state(7)
    log.state(payload, 7e-3)
    log.flush_due()
    assert batch_rows(states.sent[0]) == [payload]


def test_commands_go_out_in_batches_of_at_most_the_limit():
    states, commands = Pub(), Pub()
    log = BridgeLog(states, commands, every_ticks=BATCH_MAX_ROWS)
    for k in range(BATCH_MAX_ROWS + 3):
        log.command(_command(k))
    assert len(commands.sent) == 1 and len(batch_rows(commands.sent[0])) == BATCH_MAX_ROWS
    log.flush()
    assert len(batch_rows(commands.sent[1])) == 3


@pytest.mark.parametrize("every", [0, BATCH_MAX_ROWS + 1])
def test_a_log_period_beyond_a_batch_is_refused(every):
    with pytest.raises(ValueError, match="1 to 64"):
        BridgeLog(Pub(), Pub(), every)


def test_a_batch_carries_only_rows_of_its_own_type():
    telemetry = synthetic_telemetry(3, np.zeros(6), np.zeros(6), t_wall=1.7e9).encode()
    for row_type, foreign in (("state", telemetry), ("command", _state(1)), ("state", _command(1))):
        payload = encode_batch([foreign], 0, 0.0, 1.0, row_type)
        with pytest.raises(InvalidMessage) as e:
            batch_rows(payload)
        assert e.value.reason == Reason.TYPE_TAG
        assert f"not a {row_type} payload" in str(e.value)


def test_a_command_in_another_key_order_is_valid_but_not_a_row_as_it_is():
    m = msgpack.unpackb(_command(2))
    reordered = msgpack.packb(dict(reversed(list(m.items()))), use_bin_type=True)
    assert Command.decode(reordered).tick == 2  # a decoder takes any key order
    assert not starts_canonical(reordered, "command")
    assert starts_canonical(_command(2), "command")
    assert not starts_canonical(_command(2), "state")
    assert not starts_canonical(b"", "state")


@pytest.mark.processes
def test_the_sim_logs_every_state_and_each_command_in_the_codecs_form(tmp_path):
    """A lockstep sim answered by a controller whose commands have their keys in another
    (valid) order: the log has every state as published and every command as the codec
    writes it, so each row passes a batch's check."""
    import os
    import subprocess
    import sys
    import threading

    from common.keys import Keys
    from common.transport import free_port, open_session, router_config
    from comply.launcher.episode import cut_scenario

    repo = REPO
    scenario = cut_scenario(repo / "deploy" / "scenarios" / "flat.toml", 0.1, tmp_path)
    keys, port = Keys(), free_port()
    session = open_session(router_config(f"tcp/127.0.0.1:{port}"))
    published, logged, commands = [], {"state": [], "command": []}, []
    lock = threading.Lock()
    pub = session.declare_publisher(keys.command)

    def answer(sample) -> None:
        state = State.decode(sample.payload.to_bytes())
        cmd = Command(seq=state.tick, t_sim=state.t_sim, t_wall=1.7e9, tick=state.tick,
                      tau=np.zeros(7)).encode()  # fmt: skip
        reordered = msgpack.packb(dict(reversed(msgpack.unpackb(cmd).items())))
        with lock:
            published.append(sample.payload.to_bytes())
            commands.append(cmd)
        pub.put(reordered)

    def log(kind):
        def callback(sample) -> None:
            with lock:
                logged[kind].extend(batch_rows(sample.payload.to_bytes()))

        return callback

    subs = [
        session.declare_subscriber(keys.state, answer),
        session.declare_subscriber(keys.state_log, log("state")),
        session.declare_subscriber(keys.command_log, log("command")),
    ]
    try:
        env = dict(os.environ, COMPLY_ZENOH_CONNECT=f"tcp/127.0.0.1:{port}")
        env.pop("COMPLY_ZENOH_CREDENTIALS", None)
        proc = subprocess.run(
            [sys.executable, "-m", "services", "sim", "--scenario", str(scenario), "--await", ""],
            env=env, capture_output=True, text=True, timeout=120, cwd=repo,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-2000:]
        deadline = time.monotonic() + 10.0  # the last batches may still be on their way
        while len(logged["state"]) < 100 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.1)
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    assert [State.decode(r).tick for r in logged["state"]] == list(range(100))
    # The very payloads; a state re-sent on a loaded machine is the same bytes, logged once
    # (and its second answer taken as a late one).
    assert logged["state"] == list(dict.fromkeys(published))[:100]
    assert all(starts_canonical(r, "command") for r in logged["command"])
    assert list(dict.fromkeys(logged["command"])) == list(dict.fromkeys(commands))[:100]
