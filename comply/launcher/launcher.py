"""``comply up``: every service as its own OS process on this machine, over Zenoh.

Starts the embedded Zenoh router (unless a Zenoh config is given), then each service as
``python -m services <name> ...``, prefixes and streams their output, waits until every
liveliness token is seen, and ends them all — on Ctrl-C, when the episode ends (the sim exits),
or when any service dies. Children get PR_SET_PDEATHSIG so they die with the launcher even if it
is killed with SIGKILL: no orphan processes (the SIGTERM it sends them bounds their shutdown to
``common_loop.TERM_EXIT_S``, since nobody escalates after it).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from common.auth import ENV_CREDENTIALS, ROLES, RunCredentials
from common.errors import ComplyError
from common.keys import Keys
from common.process import die_with_parent, reset_inherited
from common.transport import (
    ENV_CONFIG,
    ENV_CONNECT,
    free_port,
    load_config,
    open_session,
    wait_for_services,
)


def _child_setup() -> None:
    """In each child before it runs: end with the launcher; not its priority nor its CPUs."""
    die_with_parent()
    reset_inherited()


SERVICE_ORDER = ("sim", "controller", "predictor", "supervisor", "recorder")


@dataclass
class Child:
    """One started process and the thread that streams its output."""

    name: str
    proc: subprocess.Popen
    lines: list[str] = field(default_factory=list)
    thread: threading.Thread | None = None


@dataclass(frozen=True)
class LaunchPlan:
    """What ``comply up`` starts.

    services: service names with their extra command-line arguments.
    robot / prefix: key layout shared by all services.
    zenoh_config: a Zenoh config file for all services; None = embedded router on ``port``.
    port: loopback port of the embedded router (0 = pick a free one).
    start_router: start the embedded router on ``port``; False when one already listens there.
    router_in_sim: the sim hosts the embedded router on ``port`` (``comply sim --host-router``;
        ``start_router`` must be False): it starts first, the others once it listens, and it
        stops last (it keeps the router up after its ``EPISODE`` line until stopped).
    start_timeout_s: how long to wait for every liveliness token [s].
    auth: the run's credentials, which the embedded router on ``port`` admits (None: fresh
        ones if the launcher starts the router, made when it starts and deleted when it stops;
        none for a router that already listens). Each service gets its role's file in
        ``$COMPLY_ZENOH_CREDENTIALS``. Not used with ``zenoh_config``.
    env: more environment variables for every child (``comply eval``'s lockstep CPU layout).
    """

    services: dict[str, list[str]]
    robot: str = "panda"
    prefix: str = "comply"
    zenoh_config: str | None = None
    port: int = 0
    start_router: bool = True
    router_in_sim: bool = False
    start_timeout_s: float = 60.0
    auth: RunCredentials | None = None
    env: dict[str, str] = field(default_factory=dict)


class Launcher:
    """Starts, watches and stops the processes of one :class:`LaunchPlan`."""

    def __init__(self, plan: LaunchPlan, out=sys.stdout) -> None:
        self.plan = plan
        self.out = out
        self.children: list[Child] = []
        self._lock = threading.Lock()
        self.env = dict(os.environ) | plan.env
        self.env["PYTHONUNBUFFERED"] = "1"
        self.env.pop(ENV_CREDENTIALS, None)
        self.auth: RunCredentials | None = None
        if plan.zenoh_config:
            self.env[ENV_CONFIG] = os.path.abspath(plan.zenoh_config)
        else:
            self.port = plan.port or free_port()
            self.env[ENV_CONNECT] = f"tcp/127.0.0.1:{self.port}"
            self.env.pop(ENV_CONFIG, None)
            # A router we start gets fresh credentials; one that already listens (start_router
            # False) has its own policy: its credentials, if any, come in ``plan.auth``.
            hosted = plan.start_router or plan.router_in_sim
            self.auth = plan.auth or (RunCredentials.create() if hosted else None)
        if plan.router_in_sim and (plan.zenoh_config or plan.start_router):
            raise ValueError("router_in_sim: the sim hosts the embedded router, no other router")

    def _env_of(self, name: str) -> dict[str, str]:
        """The environment of child ``name``: its role's credentials of the run."""
        if self.auth is None or name not in ROLES:
            return self.env
        return {**self.env, ENV_CREDENTIALS: str(self.auth.role_file(name))}

    def _print(self, text: str) -> None:
        with self._lock:
            print(text, file=self.out, flush=True)

    def _stream(self, child: Child) -> None:
        width = max(len(n) for n in (*SERVICE_ORDER, "router"))
        for raw in child.proc.stdout:
            line = raw.rstrip("\n")
            child.lines.append(line)
            self._print(f"[{child.name:<{width}}] {line}")

    def _start(self, name: str, argv: list[str]) -> Child:
        cmd = [sys.executable, "-m", "services", name, *argv]
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            env=self._env_of(name),
            preexec_fn=_child_setup,
        )
        child = Child(name, proc)
        child.thread = threading.Thread(target=self._stream, args=(child,), daemon=True)
        child.thread.start()
        self.children.append(child)
        return child

    def _host(self) -> str:
        """The child that hosts the router (stopped last)."""
        return "sim" if self.plan.router_in_sim else "router"

    def _await_listening(self, child: Child) -> None:
        """Wait until ``child`` (the sim hosting the router) accepts connections on the port."""
        deadline = time.monotonic() + self.plan.start_timeout_s
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return
            except OSError:
                pass
            if child.proc.poll() is not None:
                raise ComplyError(
                    f"{child.name} exited with code {child.proc.returncode} during start-up"
                )
            if time.monotonic() > deadline:
                raise ComplyError(f"{child.name} did not listen on {self.env[ENV_CONNECT]}")
            time.sleep(0.02)

    def start(self, on_bus=None) -> None:
        """Start the router and every service; wait for all liveliness tokens.

        on_bus: called once the router listens, before any other service starts (the
        evaluation's subscribers, which must see the first state)."""
        plan = self.plan
        common = ["--robot", plan.robot, "--prefix", plan.prefix]
        if not plan.zenoh_config and plan.start_router:
            argv = ["--listen", self.env[ENV_CONNECT], "--prefix", plan.prefix]
            router = self._start("router", [*argv, "--auth", str(self.auth.folder)])
            self._print(f"[launcher] router pid {router.proc.pid} on {self.env[ENV_CONNECT]}")
            self._print(
                f"[launcher] run credentials in {self.auth.folder} (a tool joins with "
                f"--credentials {self.auth.folder}/<role>.json)"
            )
            time.sleep(0.3)
        if on_bus is not None and not plan.router_in_sim:
            on_bus()
        for name in sorted(plan.services, key=SERVICE_ORDER.index):
            argv = [*plan.services[name], *common]
            if name == "sim" and plan.router_in_sim:
                argv += ["--host-router", self.env[ENV_CONNECT], "--auth", str(self.auth.folder)]
            child = self._start(name, argv)
            self._print(f"[launcher] {name} pid {child.proc.pid}")
            if name == "sim" and plan.router_in_sim:
                self._await_listening(child)
                self._print(f"[launcher] sim hosts the router on {self.env[ENV_CONNECT]}")
                if on_bus is not None:
                    on_bus()
        keys = Keys(robot=plan.robot, prefix=plan.prefix)
        saved = dict(os.environ)
        os.environ.update(self._env_of("recorder"))  # watching liveliness only reads
        try:
            session = open_session(load_config())
        finally:
            os.environ.clear()
            os.environ.update(saved)
        try:
            deadline = time.monotonic() + plan.start_timeout_s
            while True:
                dead = [c for c in self.children if c.proc.poll() is not None]
                if dead:
                    raise ComplyError(
                        f"{dead[0].name} exited with code {dead[0].proc.returncode} during start-up"
                    )
                try:
                    wait_for_services(session, keys, set(plan.services), timeout_s=1.0)
                    break
                except ComplyError:
                    if time.monotonic() > deadline:
                        raise
            self._print(f"[launcher] all alive: {', '.join(sorted(plan.services))}")
        finally:
            session.close()

    def wait(self, until_exit: str = "sim") -> int:
        """Wait for ``until_exit`` to end the episode or any service to fail; exit code. The
        episode ends at the sim's ``EPISODE`` line (0 if it completed, else 1; a sim that hosts
        the router stays up after it) or when ``until_exit`` exits."""
        while True:
            for c in self.children:
                code = c.proc.poll()
                if code is None and c.name == until_exit:
                    ended = _episode_line(list(c.lines))
                    if ended is not None:
                        return 0 if ended.get("completed") else 1
                if code is None:
                    continue
                if c.name == until_exit and code == 0:
                    return 0
                self._print(f"[launcher] {c.name} exited with code {code}")
                return code if code else 1
            time.sleep(0.05)

    def stop(self, grace_s: float = 5.0) -> None:
        """SIGINT every child (services first, the router's host last), then SIGTERM, then
        SIGKILL."""
        host = self._host()
        for group in (
            [c for c in self.children if c.name != host],
            [c for c in self.children if c.name == host],
        ):
            for c in group:
                if c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGINT)
            deadline = time.monotonic() + grace_s
            for c in group:
                try:
                    c.proc.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    c.proc.terminate()
                    try:
                        c.proc.wait(2.0)
                    except subprocess.TimeoutExpired:
                        c.proc.kill()
                        c.proc.wait()
        for c in self.children:
            if c.thread:
                c.thread.join(timeout=2.0)
        if self.auth is not None and self.plan.auth is None:
            self.auth.remove()  # made for this run: nobody can join it any more

    def lines_of(self, name: str) -> list[str]:
        """Everything a service printed so far."""
        return [line for c in self.children if c.name == name for line in c.lines]


def _episode_line(lines: list[str]) -> dict | None:
    """The sim's ``EPISODE`` summary among its output lines, or None."""
    for line in reversed(lines):
        if line.startswith("EPISODE "):
            try:
                return json.loads(line[len("EPISODE ") :])
            except ValueError:
                return {}
    return None


def run(plan: LaunchPlan, out=sys.stdout, until_exit: str = "sim") -> tuple[int, Launcher]:
    """Start, wait for the episode's end (or Ctrl-C), stop; returns (exit code, launcher)."""
    launcher = Launcher(plan, out)
    code = 1
    try:
        launcher.start()
        code = launcher.wait(until_exit)
    except KeyboardInterrupt:
        launcher._print("[launcher] interrupted, stopping services")
        code = 130
    except ComplyError as exc:
        launcher._print(f"[launcher] error: {exc}")
        code = 1
    finally:
        launcher.stop()
    return code, launcher
