"""Linux process settings the benches compare or need (prctl through libc)."""

from __future__ import annotations

import ctypes
import signal

_PR_SET_PDEATHSIG = 1
_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30
DEFAULT_TIMER_SLACK_NS = 50_000  # Linux's default for normal (non-realtime) threads

_libc = ctypes.CDLL("libc.so.6", use_errno=True)


def set_timer_slack_ns(ns: int) -> None:
    """Set the calling thread's timer slack [ns]; 0 restores the default (50 µs).

    The kernel may delay a sleeping thread's wake-up by up to its timer slack to batch timer
    interrupts, so ``time.sleep(20e-6)`` sleeps at least 20 µs plus up to the slack.
    """
    if _libc.prctl(_PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_TIMERSLACK) failed")


def timer_slack_ns() -> int:
    """The calling thread's timer slack [ns]."""
    return _libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)


def die_with_parent() -> None:
    """Ask the kernel to SIGTERM this process when its parent dies (a ``preexec_fn``)."""
    _libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
