"""The unicast transport of the embedded router and its clients: Zenoh's queued transport on
both ends, as in every deploy config, and the largest payloads the protocol allows pass it
(Zenoh 1.10's low-latency transport drops puts of 50 kB and more: bench/bench_transport.py,
part sizes)."""

from __future__ import annotations

import json
import threading

import pytest
import zenoh

from common.auth import RunCredentials
from common.keys import Keys
from common.messages import MAX_PAYLOAD_BYTES
from common.transport import embedded_config, free_port, open_session, router_config
from services.predictor.requests import MAX_REPLY_BYTES
from tests.support.paths import REPO

KEYS = Keys()
DEPLOY = REPO / "deploy" / "zenoh"


def _unicast(conf: zenoh.Config) -> tuple[bool, bool]:
    return (
        json.loads(conf.get_json("transport/unicast/lowlatency")),
        json.loads(conf.get_json("transport/unicast/qos/enabled")),
    )


def test_the_embedded_router_and_its_clients_use_the_queued_transport():
    assert _unicast(router_config("tcp/127.0.0.1:7447")) == (False, True)
    assert _unicast(embedded_config("tcp/127.0.0.1:7447")) == (False, True)


def test_every_deploy_config_keeps_the_queued_transport():
    files = sorted(DEPLOY.glob("*/*.json5"))
    assert files
    for path in files:
        assert _unicast(zenoh.Config.from_file(str(path))) == (False, True), path


@pytest.fixture()
def router(tmp_path):
    auth = RunCredentials.create(tmp_path / "auth")
    port = free_port()
    session = open_session(router_config(f"tcp/127.0.0.1:{port}", auth, KEYS.prefix))
    yield port, auth
    session.close()


def test_the_largest_payloads_pass_the_router(router):
    """A put of MAX_PAYLOAD_BYTES and a reply of MAX_REPLY_BYTES (the protocol's limits) arrive
    whole through the embedded router, and small ones still do after them."""
    port, auth = router
    endpoint = f"tcp/127.0.0.1:{port}"
    # the supervisor may publish the mode and query the models; the predictor answers them
    sup = open_session(embedded_config(endpoint, auth.role("supervisor")))
    pred = open_session(embedded_config(endpoint, auth.role("predictor")))
    try:
        got: list[int] = []
        arrived = threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            got.append(len(sample.payload.to_bytes()))
            if len(got) == 3:
                arrived.set()

        sub = pred.declare_subscriber(KEYS.mode, on_sample)
        queryable = pred.declare_queryable(
            KEYS.models,
            lambda q: q.reply(KEYS.models, bytes(MAX_REPLY_BYTES)),
        )
        pub = sup.declare_publisher(KEYS.mode)
        for _ in range(200):  # the subscription reaches the publisher through the router
            if pub.matching_status.matching:
                break
            threading.Event().wait(0.05)
        for size in (100, MAX_PAYLOAD_BYTES, 100):
            pub.put(bytes(size))
        assert arrived.wait(30.0), got
        assert got == [100, MAX_PAYLOAD_BYTES, 100]
        replies = list(sup.get(KEYS.models, timeout=30.0))
        assert [len(r.ok.payload.to_bytes()) for r in replies if r.ok is not None] == [
            MAX_REPLY_BYTES
        ]
        sub.undeclare()
        queryable.undeclare()
    finally:
        sup.close()
        pred.close()
