"""Plumbing every service process shares: arguments, logging, signals, the session.

Only process plumbing lives here; the math lives in each service's own modules and the wire
contract in :mod:`common`.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import logging
import os
import signal
import sys
import threading
import time
from typing import NamedTuple

import numpy as np
import zenoh

from common.auth import RunCredentials, load_credentials
from common.errors import ComplyError, ConfigError, TransportError
from common.keys import Keys
from common.scenario import load_scenario
from common.transport import load_config, open_session, router_config

_PR_SET_PDEATHSIG = 1
_PR_SET_TIMERSLACK = 29
_libc = ctypes.CDLL("libc.so.6", use_errno=True)
# Wake-up slack of the loops' sleeps [ns]. Linux adds up to 50 µs by default, and a 20 µs poll
# then sleeps ~100 µs here (bench/bench_roundtrip.py: 1 ns slack cut the state→command round
# trip p50 by 10–22 % and the 1 kHz floor's p99 by 4–13 %, for some more CPU).
LOOP_TIMER_SLACK_NS = 1


def die_with_parent() -> None:
    """Ask the kernel to SIGTERM this process when its parent dies (a ``preexec_fn``)."""
    _libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def set_timer_slack_ns(ns: int) -> None:
    """Set the calling thread's timer slack [ns] (0 restores the default 50 µs)."""
    if _libc.prctl(_PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_TIMERSLACK) failed")


ENV_RT_PRIORITY = "COMPLY_RT_PRIORITY"
"""The SCHED_FIFO priority (1–99) of the 1 kHz path: the sim, the controller and the router that
``comply eval`` / ``demo`` / ``up`` host read it (their ``--rt-priority`` default); 0 or unset:
the normal scheduler."""


def rt_priority_from_env() -> int:
    """``$COMPLY_RT_PRIORITY`` as a priority (0 if unset); a ConfigError naming it if it is not
    an integer in 0…99."""
    raw = os.environ.get(ENV_RT_PRIORITY, "").strip()
    if not raw:
        return 0
    try:
        value = int(raw)
    except ValueError:
        value = -1
    if not 0 <= value <= 99:
        raise ConfigError(f"{ENV_RT_PRIORITY} = {raw!r} is not a SCHED_FIFO priority in 0..99")
    return value


def set_rt_priority(priority: int, log: logging.Logger | None = None) -> bool:
    """Run this process under SCHED_FIFO at ``priority`` (1–99; 0 does nothing). Threads made
    afterwards (Zenoh's, the inboxes' readers) inherit it, so call it before the session opens.
    Without the right (root, CAP_SYS_NICE or an ``rtprio`` limit) it warns and the process goes
    on at the normal scheduler; False then."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as exc:
        if log is not None:
            log.warning(
                "cannot run at SCHED_FIFO priority %d (%s): it needs root, CAP_SYS_NICE or an "
                "rtprio limit (ulimit -r); going on at the normal scheduler",
                priority,
                exc.strerror,
            )
        return False
    if log is not None:
        log.info("running at SCHED_FIFO priority %d", priority)
    return True


ENV_CPUS = "COMPLY_CPUS"
"""The CPUs of every service and of the router, as a Linux CPU list (``1``, ``0,2``, ``2-3``):
their ``--cpus`` default; unset: every CPU the process may use."""

ENV_RT_CPUS = "COMPLY_RT_CPUS"
"""The CPUs of the 1 kHz path (the sim, the controller and the router) instead of
``$COMPLY_CPUS``."""

INHERITED_CPUS = frozenset(os.sched_getaffinity(0))
"""The CPUs this process could use when it started, before any ``--cpus``: what the services a
launcher starts get back (:func:`reset_inherited`) and what a CPU list may name."""


def parse_cpus(text: str, what: str) -> frozenset[int]:
    """A Linux CPU list (``1``, ``0,2``, ``2-3``, spaces allowed) as a set of CPU numbers, each
    one this process may run on; a ConfigError naming ``what`` otherwise."""
    cpus: set[int] = set()
    for part in text.replace(" ", "").split(","):
        lo, sep, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            first, last = 0, -1
        if not part or first < 0 or last < first or (sep and not hi):
            raise ConfigError(f"{what} = {text!r} is not a CPU list (like 1, 0,2 or 2-3)")
        cpus.update(range(first, last + 1))
    if unknown := sorted(cpus - INHERITED_CPUS):
        raise ConfigError(
            f"{what} = {text!r} names CPU(s) {', '.join(map(str, unknown))} this process cannot "
            f"run on (it may use {_cpu_list(INHERITED_CPUS)})"
        )
    return frozenset(cpus)


def _cpu_list(cpus) -> str:
    return ",".join(str(c) for c in sorted(cpus))


REALTIME_PATH = ("sim", "controller", "router")
"""The processes of the 1 kHz path: ``$COMPLY_RT_CPUS`` is theirs."""

CPU_SERVICES = (*REALTIME_PATH, "predictor", "supervisor", "recorder")


def service_cpus_var(service: str) -> str:
    """The variable naming one service's own CPUs: ``COMPLY_<SERVICE>_CPUS``."""
    return f"COMPLY_{service.upper()}_CPUS"


def cpus_from_env(service: str) -> frozenset[int] | None:
    """The CPUs of ``service`` as a set, from the first of these that is set:
    ``$COMPLY_<SERVICE>_CPUS``, ``$COMPLY_RT_CPUS`` (the 1 kHz path only), ``$COMPLY_CPUS``;
    None if none is; a ConfigError naming the variable that is not a CPU list."""
    names = [service_cpus_var(service)]
    if service in REALTIME_PATH:
        names.append(ENV_RT_CPUS)
    names.append(ENV_CPUS)
    for name in names:
        if raw := os.environ.get(name, "").strip():
            return parse_cpus(raw, name)
    return None


def lockstep_cpus_env(
    environ: dict[str, str] | None = None, cpus: frozenset[int] = INHERITED_CPUS
) -> dict[str, str]:
    """The CPU layout a launcher gives a lockstep episode when nobody chose one: the chain of a
    tick (the sim, which hosts the router, and the controller: each waits for the other) on
    the last of ``cpus`` (``$COMPLY_RT_CPUS``) and every other service on the rest
    (``$COMPLY_CPUS``), as environment variables for its children. Handing a state or a command
    to a process on the same CPU costs a fraction of waking one on another, and the services
    nobody waits for every tick (the recorder, the predictor between decisions) stay off that
    CPU (bench/README.md, "CPU affinity"). Empty when ``environ`` (default ``os.environ``) sets
    any of the CPU variables, or with fewer than 2 CPUs."""
    environ = os.environ if environ is None else environ
    names = (ENV_CPUS, ENV_RT_CPUS, *(service_cpus_var(s) for s in CPU_SERVICES))
    if any(environ.get(n, "").strip() for n in names) or len(cpus) < 2:
        return {}
    chain = max(cpus)
    return {ENV_RT_CPUS: str(chain), ENV_CPUS: _cpu_list(cpus - {chain})}


def check_cpus_env() -> None:
    """Read every service's CPUs from the environment: a ConfigError naming the first variable
    that is not a usable CPU list (before anything starts)."""
    for service in CPU_SERVICES:
        cpus_from_env(service)


def set_cpus(cpus: frozenset[int] | None, log: logging.Logger | None = None) -> None:
    """Run every thread of this process on ``cpus`` (None does nothing); threads made
    afterwards inherit it. Handing a message to a process on the same CPU costs a fraction of
    waking one on another (bench/README.md, "CPU affinity")."""
    if not cpus:
        return
    for tid in os.listdir("/proc/self/task"):
        with contextlib.suppress(ProcessLookupError):  # a thread that just ended
            os.sched_setaffinity(int(tid), cpus)
    if log is not None:
        log.info("running on CPU %s", _cpu_list(cpus))


def reset_inherited() -> None:
    """In a child a launcher forked, before it runs the service (a ``preexec_fn``): the normal
    scheduler and :data:`INHERITED_CPUS`, not the launcher's realtime priority or CPUs (the
    router it hosts has those); each service then takes its own from its arguments."""
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.sched_setaffinity(0, INHERITED_CPUS)


def off_the_1khz_path(callback):
    """``callback`` run at the normal scheduler: its thread (one Zenoh made for it) leaves the
    SCHED_FIFO priority it inherited from a process that also forwards the 1 kHz path (the
    router ``comply eval`` hosts), on its first call; work nobody on that path waits for."""
    done = threading.local()

    def wrapped(*args):
        if not getattr(done, "yes", False):
            done.yes = True
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return callback(*args)

    return wrapped


def _cpus_arg(text: str) -> frozenset[int]:
    try:
        return parse_cpus(text, "--cpus")
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--cpus = ")) from exc


def _rt_priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{text!r} is not a SCHED_FIFO priority in 0..99")
    return value


def add_common_arguments(
    parser: argparse.ArgumentParser, realtime_path: bool = False, service: bool = True
) -> None:
    """Arguments of every service: robot name, key prefix, Zenoh config, its CPUs and its
    ``--config`` (unless not a ``service``: a tool); with ``realtime_path`` (the sim, the
    controller) also ``--rt-priority``."""
    if service:
        parser.add_argument(
            "--config",
            default=None,
            metavar="TOML",
            help="configuration file (comply.toml): the service reads its own table, e.g. "
            "[controller] (default: the built-in defaults, docs/configuration.md); its options "
            "here override the file",
        )
        env = f"${ENV_RT_CPUS}, " if realtime_path else ""
        parser.add_argument(
            "--cpus",
            type=_cpus_arg,
            default=None,
            help="run on these CPUs, a Linux CPU list like 1 or 0,2 (default "
            f"$COMPLY_<SERVICE>_CPUS, {env}${ENV_CPUS}, else every CPU)",
        )
    if realtime_path:
        parser.add_argument(
            "--rt-priority",
            type=_rt_priority,
            default=None,
            help=f"run under SCHED_FIFO at this priority, 1-99 (default ${ENV_RT_PRIORITY}, "
            "else 0: the normal scheduler); needs root, CAP_SYS_NICE or an rtprio limit",
        )
    parser.add_argument("--robot", default="panda", help="robot name in the keys (default panda)")
    parser.add_argument("--prefix", default="comply", help="top-level key segment")
    parser.add_argument(
        "--zenoh-config",
        default=None,
        help="Zenoh config file (default: $ZENOH_CONFIG, else the embedded loopback default)",
    )
    parser.add_argument(
        "--credentials",
        default=None,
        help="this role's credentials file of the run (user and password, mode 600; default: "
        "$COMPLY_ZENOH_CREDENTIALS): a router of comply up admits only its run's credentials",
    )


def setup_logging(service: str) -> logging.Logger:
    """Line-buffered logging to stderr (the launcher prefixes lines with the service name).

    Also sets the loop thread's timer slack: every service calls this first on its main thread.
    """
    set_timer_slack_ns(LOOP_TIMER_SLACK_NS)
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s.%(msecs)03d %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    return logging.getLogger(service)


TERM_EXIT_S = 5
"""After SIGTERM a service has this long to shut down before the kernel ends it [s]."""


class StopFlag:
    """Set by SIGINT / SIGTERM; loops check it between ticks and shut down cleanly.

    SIGINT is the launcher's graceful stop, which escalates by itself (SIGTERM after its grace,
    SIGKILL 2 s later). SIGTERM is also what the kernel sends when the launcher dies
    (``die_with_parent``), and then nobody escalates: a shutdown that hangs would leave an
    orphan (seen once in a CI run: one service still alive 10 s after the launcher's kill -9;
    where it hung is not known). So SIGTERM also arms
    ``alarm(TERM_EXIT_S)``: SIGALRM has no handler, and its default action ends the process
    even if the main thread is stuck in native code holding the GIL.
    """

    def __init__(self) -> None:
        self._event = threading.Event()
        signal.signal(signal.SIGINT, self._handle)
        signal.signal(signal.SIGTERM, self._handle)

    def _handle(self, signum, frame) -> None:
        if signum == signal.SIGTERM:
            pending = signal.alarm(TERM_EXIT_S)
            if pending:  # a second SIGTERM does not push the bound back
                signal.alarm(pending)
        self._event.set()

    def set(self) -> None:
        """Ask the loop to stop."""
        self._event.set()

    def __bool__(self) -> bool:
        return self._event.is_set()


class RejectLog:
    """Logs rejected inputs without flooding the log: the first rejection of each input at
    once, then at most one line per ``interval_s`` [s] with how many came meanwhile. Every
    rejection is counted by the input's :class:`~common.messages.DecodeStats` regardless."""

    def __init__(self, log: logging.Logger, interval_s: float = 5.0, clock=time.monotonic) -> None:
        self.log = log
        self.interval_s = interval_s
        self.clock = clock  # [s]
        self._last: dict[str, tuple[float, int]] = {}  # input → (time logged, total then)

    def __call__(self, what: str, stats) -> None:
        """Note one more rejection of input ``what`` (its ``stats`` already count it)."""
        now = self.clock()
        total = stats.total_rejected
        logged = self._last.get(what)
        if logged is not None and now - logged[0] < self.interval_s:
            return
        since = total - (logged[1] if logged else 0)
        self._last[what] = (now, total)
        self.log.warning(
            "rejected %s: %s (%d rejected so far%s)",
            what,
            stats.last_error,
            total,
            f", {since} in the last {now - logged[0]:.0f} s" if logged else "",
        )


class ServiceStart(NamedTuple):
    """What every service process has once it started: log, stop flag, session, keys, scenario.

    A tuple, so a service can unpack it: ``log, stop, session, keys, scenario = started``.
    """

    log: logging.Logger
    stop: StopFlag
    session: zenoh.Session
    keys: Keys
    scenario: object | None  # the loaded scenario, for services started with ``--scenario``


def start_service(name: str, args: argparse.Namespace) -> ServiceStart | None:
    """Logging, signals, the scenario (if ``args.scenario``) and the Zenoh session of a service.

    Returns None after logging the error when the scenario or the session cannot be had; the
    caller then exits with code 2.
    """
    log = setup_logging(name)
    stop = StopFlag()
    try:
        if hasattr(args, "cpus"):
            set_cpus(cpus_from_env(name) if args.cpus is None else args.cpus, log)
        if hasattr(args, "rt_priority"):
            priority = rt_priority_from_env() if args.rt_priority is None else args.rt_priority
            set_rt_priority(priority, log)
        scenario = load_scenario(args.scenario) if getattr(args, "scenario", None) else None
        session, keys = session_and_keys(args)
    except ComplyError as exc:
        log.error("%s", exc)
        return None
    return ServiceStart(log, stop, session, keys, scenario)


def session_and_keys(args: argparse.Namespace):
    """Open the Zenoh session of a service from its parsed arguments."""
    keys = Keys(robot=args.robot, prefix=args.prefix)
    listen = getattr(args, "host_router", None)
    if listen:  # this process is the run's router (the sim of comply eval)
        if args.zenoh_config:
            raise TransportError("--host-router hosts the embedded router; not with --zenoh-config")
        auth = RunCredentials.open_or_create(args.auth) if args.auth else None
        return open_session(router_config(listen, auth, args.prefix)), keys
    path = getattr(args, "credentials", None)
    credentials = load_credentials(path) if path else None
    return open_session(load_config(args.zenoh_config, credentials)), keys


def percentiles_us(samples_s: list[float] | np.ndarray) -> dict[str, float | None]:
    """p50 / p99 / max of durations given in seconds, in microseconds, rounded to 0.1 µs;
    None each if there are none (the services' summary lines are strict JSON: no NaN)."""
    a = np.asarray(samples_s, dtype=float) * 1e6
    if a.size == 0:
        return {"p50_us": None, "p99_us": None, "max_us": None}
    return {
        "p50_us": round(float(np.percentile(a, 50)), 1),
        "p99_us": round(float(np.percentile(a, 99)), 1),
        "max_us": round(float(a.max()), 1),
    }
