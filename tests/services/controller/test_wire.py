"""The controller's compiled codec (services/controller/wire.py) against common.messages."""

import logging
import math

import msgpack
import numpy as np
import pytest

from common.keys import Keys
from common.messages import MODES, Command, InvalidMessage, State, Telemetry, batch_rows
from services.controller import wire
from services.controller.force_impedance import O_SIZE

RNG = np.random.default_rng(7)


def _state(tick: int = 1234, seq: int = 56, t_sim: float = 1.234, **kw) -> State:
    fields = {
        "seq": seq,
        "t_sim": t_sim,
        "t_wall": 1.7e9,
        "tick": tick,
        "q": RNG.standard_normal(7),
        "dq": RNG.standard_normal(7),
        "tau_measured": RNG.standard_normal(7),
        "p_world_tool": RNG.standard_normal(3),
        "quat_world_tool": np.array([1.0, 0.0, 0.0, 0.0]),
        "v_world_tool": RNG.standard_normal(6),
        "wrench_tool": RNG.standard_normal(6),
        "contact": True,
        "held": False,
    }
    fields.update(kw)
    return State(**fields)


def _fast(payload):
    si, sv = np.zeros(2, np.int64), np.full(wire.SV_SIZE, np.nan)
    t = wire.PANDA_TABLES
    code = wire.decode_state_k(payload, si, sv, np.zeros(1024, np.uint8), t.rows, t.bounds, t.keys)
    return code, si, sv


def _rows(state: State):
    si, sv = np.zeros(2, np.int64), np.zeros(wire.SV_SIZE)
    wire.state_rows(state, si, sv)
    return si, sv


@pytest.mark.parametrize("tick", [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32, 2**62])
def test_a_plain_state_decodes_to_the_codec_s_values(tick):
    state = _state(tick=tick, seq=tick // 3, contact=tick % 2 == 0, held=tick % 3 == 0)
    code, si, sv = _fast(state.encode())
    assert code == 0
    ref_si, ref_sv = _rows(State.decode(state.encode()))
    np.testing.assert_array_equal(si, ref_si)
    np.testing.assert_array_equal(sv, ref_sv)


def _reordered(state: State) -> bytes:
    m = msgpack.unpackb(state.encode(), raw=False)
    return msgpack.packb(dict(reversed(list(m.items()))), use_bin_type=True)


def test_keys_in_any_order_decode_alike():
    state = _state()
    code, si, sv = _fast(_reordered(state))
    assert code == 0
    ref_si, ref_sv = _rows(state)
    np.testing.assert_array_equal(sv, ref_sv)
    np.testing.assert_array_equal(si, ref_si)


def _edit(state: State, **changes) -> bytes:
    m = msgpack.unpackb(state.encode(), raw=False)
    for k, v in changes.items():
        if v is KeyError:
            del m[k]
        else:
            m[k] = v
    return msgpack.packb(m, use_bin_type=True)


NAN_Q = np.array([np.nan] + [0.0] * 6).tobytes()
OTHER_CASES = {
    "malformed": b"\x93junk",
    "empty": b"",
    "not a map": msgpack.packb([1, 2, 3]),
    "trailing": _state().encode() + b"\x00",
    "missing key": _edit(_state(), held=KeyError),
    "unknown key": _edit(_state(), extra=1),
    "other type": _edit(_state(), type="command"),
    "other version": _edit(_state(), v=2),
    "negative tick": _edit(_state(), tick=-1),
    "negative t_sim": _edit(_state(), t_sim=-1.0),
    "nan t_sim": _edit(_state(), t_sim=math.nan),
    "inf t_wall": _edit(_state(), t_wall=math.inf),
    "nan in q": _edit(_state(), q=NAN_Q),
    "short q": _edit(_state(), q=b"\x00" * 48),
    "bool tick": _edit(_state(), tick=True),
    "int contact": _edit(_state(), contact=1),
    "str q": _edit(_state(), q="abc"),
    "tick beyond int64": _edit(_state(), tick=2**63),
    # valid for the codec, but not the plain case: left to State.decode
    "int t_sim": _edit(_state(), t_sim=3),
    "float32 t_sim": msgpack.packb(
        msgpack.unpackb(_state().encode(), raw=False), use_bin_type=True, use_single_float=True
    ),
}


@pytest.mark.parametrize("case", sorted(OTHER_CASES))
def test_anything_but_the_plain_case_is_left_to_the_codec(case):
    assert _fast(OTHER_CASES[case])[0] != 0


def test_every_truncation_is_refused():
    payload = _state().encode()
    for n in range(len(payload)):
        assert _fast(payload[:n])[0] != 0


def test_what_the_fast_path_accepts_the_codec_accepts_with_the_same_values():
    payload = _state().encode()
    accepted = 0
    for _ in range(3000):
        b = bytearray(payload)
        for i in RNG.integers(0, len(b), RNG.integers(1, 4)):
            b[i] = RNG.integers(0, 256)
        code, si, sv = _fast(bytes(b))
        if code == 0:
            accepted += 1
            ref_si, ref_sv = _rows(State.decode(bytes(b)))  # raises if the codec refuses
            np.testing.assert_array_equal(si, ref_si)
            np.testing.assert_array_equal(sv, ref_sv)
        else:
            try:
                State.decode(bytes(b))
            except InvalidMessage:
                pass
    assert accepted > 100  # flips inside the float payloads stay valid


@pytest.mark.parametrize("seq", [0, 5, 127, 128, 300, 70000, 2**33])
def test_the_command_s_bytes_are_the_codec_s(seq):
    tau = RNG.standard_normal(7)
    buf = np.zeros(4096, np.uint8)
    args = (seq, 0.5 * seq + 0.25, 1.7e9 + seq, seq + 1, tau, np.zeros(64, np.uint8))
    n = wire.encode_command_k(buf, wire.COMMAND_KEYS, wire.COMMAND_OFFSETS, *args)
    ref = Command.encode_trusted(seq=seq, t_sim=args[1], t_wall=args[2], tick=seq + 1, tau=tau)
    assert buf[:n].tobytes() == ref


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("seq", [0, 200, 2**20])
@pytest.mark.parametrize("limits", [0, 5, 31])
def test_the_telemetry_s_bytes_are_the_codec_s(mode, seq, limits):
    from services.controller import force_impedance as fi

    row = RNG.standard_normal(O_SIZE)
    row[fi.O_SCALARS] = abs(row[fi.O_SCALARS])  # phase ≥ 0
    row[fi.O_SCALARS + 3 : fi.O_SCALARS + 5] = abs(row[fi.O_SCALARS + 3 : fi.O_SCALARS + 5])
    wrench, computed, applied = (RNG.standard_normal(n) for n in (6, 7, 7))
    joints = RNG.standard_normal(wire.SV_SIZE)
    buf = np.zeros(4096, np.uint8)
    n = wire.encode_telemetry_k(
        buf, wire.TELEMETRY_KEYS, wire.TELEMETRY_OFFSETS, wire.MODE_BYTES, wire.MODE_OFFSETS,
        wire.MODE_INDEX[mode], seq, 2.5, 1.7e9, seq + 3, row, wrench, computed, applied, 0.5,
        0.03, 123.4, joints[wire.SV_Q : wire.SV_Q + 7], joints[wire.SV_DQ : wire.SV_DQ + 7],
        joints[wire.SV_TAU : wire.SV_TAU + 7], limits, np.zeros(64, np.uint8),
    )  # fmt: skip
    s = fi.O_SCALARS
    ref = Telemetry.encode_trusted(
        seq=seq,
        t_sim=2.5,
        t_wall=1.7e9,
        tick=seq + 3,
        mode=mode,
        phase=row[s],
        f_target_n=row[s + 1],
        f_measured_n=row[s + 2],
        n_target_world=row[fi.O_N : fi.O_N + 3].copy(),
        v_tool=row[fi.O_V : fi.O_V + 6].copy(),
        wrench_tool=wrench,
        p_ref_world=row[fi.O_PREF : fi.O_PREF + 3].copy(),
        p_path_world=row[fi.O_PATH : fi.O_PATH + 3].copy(),
        pose_error=row[fi.O_EX : fi.O_EX + 6].copy(),
        stiffness_scale=0.5,
        k_trans_n_per_m=row[s + 3],
        kp_force=0.03,
        friction_mu=row[s + 4],
        tau_computed=computed,
        tau_applied=applied,
        compute_us=123.4,
        q=joints[wire.SV_Q : wire.SV_Q + 7].copy(),
        dq=joints[wire.SV_DQ : wire.SV_DQ + 7].copy(),
        tau_measured=joints[wire.SV_TAU : wire.SV_TAU + 7].copy(),
        limits=limits,
    )
    assert buf[:n].tobytes() == ref
    Telemetry.decode(ref)  # and the codec takes it back


def test_the_service_answers_a_state_the_fast_path_leaves_to_the_codec():
    from common.scenario import load_scenario
    from services.controller.service import ControllerService, NullSession
    from services.supervisor.task import task_message

    task = task_message(load_scenario("deploy/scenarios/flat.toml"), 0).encode()
    state = _state(tick=0, t_sim=0.0, t_wall=1024.0)  # exact in float32 too
    plain = state.encode()
    single = msgpack.packb(  # valid, but floats as float32: not the plain case
        msgpack.unpackb(plain, raw=False), use_bin_type=True, use_single_float=True
    )
    assert _fast(single)[0] != 0
    commands = []
    for payload in (plain, single):
        bus = NullSession()
        service = ControllerService("adaptive", bus, Keys(), logging.getLogger("test"))
        service.take_task(task)
        assert service.handle(payload)
        assert service.stats["state"].ok == 1
        commands.append(Command.decode(bus.publishers[Keys().command].last))
        assert service.handle(b"\x93junk") is False  # and a malformed one is counted
        assert service.stats["state"].total_rejected == 1
    np.testing.assert_array_equal(commands[0].tau, commands[1].tau)
    assert commands[0].tick == commands[1].tick == 0


def test_a_non_finite_torque_is_replaced_and_logged_as_applied():
    from common.scenario import load_scenario
    from services.controller.service import ControllerService, NullSession
    from services.supervisor.task import task_message

    task = task_message(load_scenario("deploy/scenarios/flat.toml"), 0).encode()
    from common.messages import batch_rows
    from services.controller.config import TimingConfig

    bus = NullSession()
    service = ControllerService(
        "adaptive", bus, Keys(), logging.getLogger("test"), TimingConfig(telemetry_every_ticks=1)
    )
    service.take_task(task)
    law = service.law
    tick = law.tick

    def nan_tick(t_s, x):  # the law computes a NaN torque
        scales = tick(t_s, x)
        law.row[0] = np.nan
        return scales

    law.tick = nan_tick
    for k in range(2):  # the first has no previous command (C q̇ + g replaces it), then it
        state = _state(tick=k, t_sim=0.001 * k)  # holds the previous one
        assert service.handle(state.encode())
        command = Command.decode(bus.publishers[Keys().command].last)
        (row,) = batch_rows(bus.publishers[Keys().telemetry].last)  # a batch of one tick
        telemetry = Telemetry.decode(row)
        assert command.tick == telemetry.tick == k
        assert np.isfinite(command.tau).all()
        np.testing.assert_array_equal(telemetry.tau_computed, command.tau)
        np.testing.assert_array_equal(telemetry.tau_applied, command.tau)
        assert service.guard.nonfinite == k + 1
        if k == 0:  # no command before: the arm's own C q̇ + g of the state, within limits
            limit = service.model.limits.tau_max
            nle = service.model.nonlinear_effects(state.q.copy(), state.dq.copy())
            np.testing.assert_allclose(command.tau, np.clip(nle, -limit, limit), atol=1e-12)
            first = command.tau
    np.testing.assert_array_equal(command.tau, first)  # then the previous command again


def test_the_telemetry_names_the_limits_that_acted_and_the_service_counts_them():
    from common.robot import Q_READY
    from common.scenario import load_scenario
    from services.controller.config import TimingConfig
    from services.controller.safety import LIMIT_VELOCITY
    from services.controller.service import ControllerService, NullSession
    from services.supervisor.task import task_message

    bus = NullSession()
    service = ControllerService(
        "adaptive", bus, Keys(), logging.getLogger("test"), TimingConfig(telemetry_every_ticks=1)
    )
    service.take_task(task_message(load_scenario("deploy/scenarios/flat.toml"), 0).encode())
    fast = np.zeros(7)
    fast[0] = 0.8 * service.model.limits.dq_max[0]  # above the soft velocity
    for k, dq in enumerate((np.zeros(7), fast)):
        state = _state(tick=k, t_sim=0.001 * k, q=Q_READY.copy(), dq=dq)
        assert service.handle(state.encode())
        (row,) = batch_rows(bus.publishers[Keys().telemetry].last)
        bits = Telemetry.decode(row).limits
        assert bool(bits & LIMIT_VELOCITY) == (k == 1)
    assert service.summary()["limits"]["velocity"] == 1


def test_an_arm_that_adds_gravity_gets_the_torque_less_g_and_a_raw_wrench_is_compensated(
    tmp_path,
):
    from common.robot import Q_READY, RobotModel, tool_weight_wrench
    from common.robot_description import load_description
    from common.scenario import load_scenario
    from services.controller.config import TimingConfig
    from services.controller.service import ControllerService, NullSession
    from services.supervisor.task import task_message
    from tests.support.descriptions import franka_like

    task = task_message(load_scenario("deploy/scenarios/flat.toml"), 0).encode()
    answers = {}
    for name, description in (("panda", None), ("franka", franka_like(tmp_path))):
        bus = NullSession()
        kw = {} if description is None else {"description": load_description(description)}
        service = ControllerService(
            "adaptive",
            bus,
            Keys(),
            logging.getLogger("t"),
            TimingConfig(telemetry_every_ticks=1),
            **kw,
        )
        service.take_task(task)
        model = RobotModel()
        wrench = np.array([0.3, -0.2, -8.0, 0.01, 0.02, 0.0])  # as compensated
        if description is not None:  # the raw sensor: the tool's weight stays in it
            R = model.tool_pose(Q_READY)[1]
            wrench = wrench + tool_weight_wrench(model.tool, R, model.model.gravity.linear)
        state = _state(tick=0, t_sim=0.0, q=Q_READY.copy(), dq=np.zeros(7), wrench_tool=wrench)
        assert service.handle(state.encode())
        (row,) = batch_rows(bus.publishers[Keys().telemetry].last)
        answers[name] = (
            Command.decode(bus.publishers[Keys().command].last).tau,
            Telemetry.decode(row),
            model.gravity(Q_READY),
        )
    (tau_p, tel_p, g), (tau_f, tel_f, _) = answers["panda"], answers["franka"]
    np.testing.assert_allclose(tel_f.wrench_tool, tel_p.wrench_tool, atol=1e-12)
    np.testing.assert_allclose(tel_f.tau_applied, tel_p.tau_applied, atol=1e-9)
    np.testing.assert_array_equal(tau_p, tel_p.tau_applied)  # the whole torque
    np.testing.assert_allclose(tau_f, tel_f.tau_applied - g, atol=1e-12)  # less g(q)


def test_a_six_joint_state_decodes_on_the_fast_path_as_the_codec_decodes_it():
    state = _state(q=RNG.standard_normal(6), dq=RNG.standard_normal(6),
                   tau_measured=RNG.standard_normal(6))  # fmt: skip
    t = wire.state_tables(6)
    L = t.layout
    si, sv = np.zeros(2, np.int64), np.full(L.SIZE, np.nan)
    payload = state.encode()
    assert wire.decode_state_k(payload, si, sv, np.zeros(1024, np.uint8), *t[:3]) == 0
    np.testing.assert_array_equal(sv[L.Q : L.Q + 6], state.q)
    np.testing.assert_array_equal(sv[L.TAU : L.TAU + 6], state.tau_measured)
    np.testing.assert_array_equal(sv[L.WRENCH : L.WRENCH + 6], state.wrench_tool)
    assert sv[L.HELD] == 0.0 and sv[L.T_SIM] == state.t_sim
    p = wire.PANDA_TABLES  # the Panda's tables leave a six-joint state to the codec
    assert wire.decode_state_k(payload, si, np.zeros(p.layout.SIZE), np.zeros(1024, np.uint8),
                               *p[:3]) != 0  # fmt: skip


def test_a_ur5_controller_answers_six_torques_and_refuses_a_seven_joint_state():
    from common.robot_description import load_description
    from common.scenario import load_scenario
    from services.controller.config import TimingConfig
    from services.controller.service import ControllerService, NullSession
    from services.supervisor.task import task_message

    ur5 = load_description("ur5")
    bus = NullSession()
    service = ControllerService(
        "adaptive", bus, Keys(), logging.getLogger("t"), TimingConfig(telemetry_every_ticks=1),
        description=ur5,
    )  # fmt: skip
    service.take_task(task_message(load_scenario("deploy/scenarios/flat.toml"), 0).encode())
    q = np.array(ur5.ready_rad)
    state = _state(tick=0, t_sim=0.0, q=q, dq=np.zeros(6), tau_measured=np.zeros(6))
    assert service.handle(state.encode())
    command = Command.decode(bus.publishers[Keys().command].last)
    (row,) = batch_rows(bus.publishers[Keys().telemetry].last)
    assert command.tau.shape == (6,) and Telemetry.decode(row).q.shape == (6,)
    seven = _state(tick=1, t_sim=0.001, q=np.zeros(7), dq=np.zeros(7), tau_measured=np.zeros(7))
    assert not service.handle(seven.encode())
    assert service.stats["state"].rejected["length"] == 1
    assert "7, 7, 7 values, the robot has 6 joints" in service.stats["state"].last_error
