"""TLS and access control: a rogue client gets no command applied and loads no model.

One router from the committed ``deploy/zenoh/robot/router.json5`` (mutual TLS, access control
by certificate common name), on a loopback port, with test certificates made by
``deploy/zenoh/make-test-certs.sh`` in a temporary directory. The real sim (realtime, so it
applies the newest command it receives and otherwise holds) and the real predictor run as
processes with their committed client configs. Then:

- a client without a certificate, and one over plain TCP, cannot even connect;
- a client whose certificate the CA signed but whose CN has no role (``rogue``) and the
  recorder (a role, but not the controller) publish commands for the current tick: the sim
  keeps holding; the controller's identity publishing the same commands gets them applied
  (the check that the test can see an applied command);
- the rogue and the recorder ask the predictor's models queryable to list and to load a
  model: no answer, and the served set does not change; the supervisor's identity can.

Needs openssl; no root, no namespace.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from common.keys import Keys
from common.messages import Command, State
from common.transport import free_port, load_config, open_session
from comply.models_client import query_models
from services.predictor.requests import ModelsRequest
from tests.support.netns import (
    DEPLOY,
    SERVICE_CONFIGS,
    LineReader,
    make_certs,
    render,
    stop_process,
)
from tests.support.paths import REPO

pytestmark = pytest.mark.processes
KEYS = Keys()
SCENARIO = """
name = "security"
duration_s = 30.0
seed = 0
mode = "realtime"
[surface]
shape = "flat"
"""


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    """Certificates, a TLS router with access control, and a config per identity."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not found (apt-get install openssl)")
    tmp = tmp_path_factory.mktemp("security")
    certs = make_certs(tmp / "certs", clients=("rogue",))
    port = free_port()
    router_cfg = render(
        DEPLOY / "robot" / "router.json5",
        tmp / "router.json5",
        certs,
        {},
        {
            "tls/0.0.0.0:7447": f"tls/127.0.0.1:{port}",
            'endpoints: ["tls/comply-compute:7447", "tls/comply-operator:7447"]': "endpoints: []",
        },
    )
    configs = {}
    for who in (*SERVICE_CONFIGS, "rogue"):
        src = DEPLOY / SERVICE_CONFIGS.get(who, SERVICE_CONFIGS["recorder"])
        subs = {"tls/localhost:7447": f"tls/localhost:{port}"}
        if who == "rogue":
            subs |= {"/recorder.pem": "/rogue.pem", "/recorder-key.pem": "/rogue-key.pem"}
        configs[who] = str(render(src, tmp / f"{who}.json5", certs, {}, subs))
    router = subprocess.Popen(
        [sys.executable, "-m", "services", "router", "--zenoh-config", str(router_cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=REPO,
    )
    reader = LineReader(router)
    deadline = time.monotonic() + 60
    while not any("listening" in line for line in reader.lines):
        assert router.poll() is None, "\n".join(reader.lines)
        assert time.monotonic() < deadline, "the router does not listen"
        time.sleep(0.05)
    yield {"tmp": tmp, "certs": certs, "port": port, "configs": configs}
    stop_process(router)


def _session(secured, who: str) -> zenoh.Session:
    return open_session(load_config(secured["configs"][who]))


def _spawn(secured, service: str, *argv: str) -> tuple[subprocess.Popen, LineReader]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "services", service, *argv, "--zenoh-config",
         secured["configs"][service]],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
    )  # fmt: skip
    return proc, LineReader(proc)


def test_no_certificate_no_connection(secured):
    no_cert = zenoh.Config()
    no_cert.insert_json5("mode", '"client"')
    no_cert.insert_json5("connect/endpoints", f'["tls/localhost:{secured["port"]}"]')
    no_cert.insert_json5(
        "transport/link/tls/root_ca_certificate", f'"{secured["certs"] / "ca.pem"}"'
    )
    no_cert.insert_json5("scouting/multicast/enabled", "false")
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", f'["tcp/localhost:{secured["port"]}"]')
    plain.insert_json5("scouting/multicast/enabled", "false")
    for conf in (no_cert, plain):
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(conf)


class StateWatch:
    """The recorder's view of the sim: (tick, held) of every state."""

    def __init__(self, session: zenoh.Session) -> None:
        self.rows: list[tuple[int, bool]] = []
        self._sub = session.declare_subscriber(KEYS.state, self._on)

    def _on(self, sample) -> None:
        s = State.decode(sample.payload.to_bytes())
        self.rows.append((s.tick, s.held))

    def tick(self) -> int:
        return self.rows[-1][0] if self.rows else -1

    def held_since(self, tick: int, until: int | None = None) -> list[bool]:
        return [h for t, h in self.rows if t > tick and (until is None or t <= until)]


def _command_for_a_while(
    session: zenoh.Session, watch: StateWatch, seconds: float
) -> tuple[int, int]:
    """Publish a zero-torque Command for the newest state's tick at ~1 kHz.

    Returns the newest tick before the first and after the last command.
    """
    pub = session.declare_publisher(KEYS.command, express=True)
    time.sleep(0.3)  # the publisher's route
    start = watch.tick()
    end = time.monotonic() + seconds
    seq = 0
    while time.monotonic() < end:
        cmd = Command(seq=seq, t_sim=0.0, t_wall=time.time(), tick=max(watch.tick(), 0),
                      tau=np.zeros(7))  # fmt: skip
        pub.put(cmd.encode())
        seq += 1
        time.sleep(0.001)
    pub.undeclare()
    return start, watch.tick()


def test_rogue_commands_are_not_applied(secured, tmp_path):
    scenario = tmp_path / "security.toml"
    scenario.write_text(SCENARIO)
    observer = _session(secured, "recorder")
    watch = StateWatch(observer)
    sim, sim_log = _spawn(secured, "sim", "--scenario", str(scenario), "--await", "")
    try:
        deadline = time.monotonic() + 120
        while watch.tick() < 200:
            assert sim.poll() is None, "\n".join(sim_log.lines)
            assert time.monotonic() < deadline, "no state from the sim\n" + "\n".join(sim_log.lines)
            time.sleep(0.05)
        assert all(watch.held_since(0)), "the sim applied a command before anyone sent one"
        for who in ("rogue", "recorder"):
            s = _session(secured, who)
            held = watch.held_since(*_command_for_a_while(s, watch, 1.5))
            s.close()
            assert len(held) > 300 and all(held), f"{who}: a command was applied"
        # The controller's identity: the same commands are applied (the bridge stops holding).
        s = _session(secured, "controller")
        held = watch.held_since(*_command_for_a_while(s, watch, 1.5))
        s.close()
        # Applied while they were fresh (the watchdog holds after 20 ticks without one; under
        # load a third of the ticks was seen applied).
        assert held.count(False) > 100, "the controller's commands were not applied"
    finally:
        stop_process(sim)
        observer.close()


@pytest.fixture(scope="module")
def predictor(secured):
    models = secured["tmp"] / "models"
    for ref in ("wipe/v7", "recovery/v6"):
        shutil.copytree(REPO / "models" / ref, models / ref)
    proc, log = _spawn(secured, "predictor", "--models", "wipe@v7", "--models-dir", str(models))
    yield proc, log
    stop_process(proc)


def _served(secured, who: str, timeout_s: float) -> list[str] | None:
    s = _session(secured, who)
    try:
        reply = query_models(s, KEYS, ModelsRequest("list"), timeout_s)
    finally:
        s.close()
    return None if reply is None else [m["ref"] for m in reply["models"]]


def test_rogue_cannot_list_or_load_models(secured, predictor):
    assert _served(secured, "supervisor", 180) == ["wipe@v7"], "\n".join(predictor[1].lines)
    for who in ("rogue", "recorder", "controller"):
        s = _session(secured, who)
        try:
            assert query_models(s, KEYS, ModelsRequest("list"), 3.0) is None, who
            assert query_models(s, KEYS, ModelsRequest("load", ref="recovery@v6"), 3.0) is None
        finally:
            s.close()
    assert _served(secured, "supervisor", 30) == ["wipe@v7"]
    # The supervisor may: the same load is done.
    s = _session(secured, "supervisor")
    try:
        reply = query_models(s, KEYS, ModelsRequest("load", ref="recovery@v6"), 60.0)
    finally:
        s.close()
    assert reply is not None and reply["ok"], reply
    assert [m["ref"] for m in reply["models"]] == ["wipe@v7", "recovery@v6"]
    assert predictor[0].poll() is None
