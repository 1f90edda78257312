"""Processes of the benches: children that die with the bench, the router, timer slack."""

from __future__ import annotations

import ctypes
import subprocess
import sys

from common.errors import ComplyError
from common.process import die_with_parent, set_timer_slack_ns
from services.recorder.viewer import stop_server as stop
from services.recorder.viewer import wait_listening

__all__ = [
    "die_with_parent",
    "set_timer_slack_ns",
    "spawn",
    "start_router",
    "stop",
    "timer_slack_ns",
]

_PR_GET_TIMERSLACK = 30
DEFAULT_TIMER_SLACK_NS = 50_000  # Linux's default for normal (non-realtime) threads

_libc = ctypes.CDLL("libc.so.6", use_errno=True)


def timer_slack_ns() -> int:
    """The calling thread's timer slack [ns]."""
    return _libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)


def spawn(argv: list[str], quiet: bool = False) -> subprocess.Popen:
    """``python argv...`` as a child that dies with this process; ``quiet`` drops its output."""
    return subprocess.Popen(
        [sys.executable, *argv],
        stdout=subprocess.DEVNULL if quiet else subprocess.PIPE,
        stderr=subprocess.DEVNULL if quiet else None,
        stdin=subprocess.DEVNULL,
        text=True,
        preexec_fn=die_with_parent,
    )


def start_router(port: int, timeout_s: float = 10.0) -> subprocess.Popen:
    """The embedded router (``python -m services router``) on loopback ``port``, listening.

    Raises ComplyError if it exits or does not listen within ``timeout_s`` [s].
    """
    proc = spawn(["-m", "services", "router", "--listen", f"tcp/127.0.0.1:{port}"], quiet=True)
    try:
        wait_listening(port, proc, timeout_s, "the router")
    except ComplyError:
        stop(proc)
        raise
    return proc
