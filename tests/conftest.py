"""Session set-up and fixtures shared by every test module."""

import json

import pytest


def pytest_sessionstart(session) -> None:
    """Load (or, after a change of a controller module, compile) the controller's numba kernels
    once in this process, before any test starts a controller process: a controller that
    compiled them itself would take most of a minute to come up on a loaded machine."""
    from services.controller.service import warm_up

    warm_up()


@pytest.fixture(scope="module")
def session():
    """One peer-mode Zenoh session of the test module, without a router, listening on a free
    loopback port: a session delivers its own puts to its own subscribers."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    s = zenoh.open(conf)
    yield s
    s.close()
