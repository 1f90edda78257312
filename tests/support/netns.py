"""Three hosts on one machine: network namespaces joined by a Linux bridge, one Zenoh router
each with the committed configs of ``deploy/zenoh/<host>/`` (TLS, access control), rendered for
test certificates (:class:`Testbed`; ``tests/system/test_multihost.py``,
``bench/bench_multihost.py``). Needs root; :func:`unavailable` says why it cannot run.
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy" / "zenoh"
CERTS_SCRIPT = DEPLOY / "make-test-certs.sh"
CERTS_PLACEHOLDER = "/etc/comply/certs"
HOSTS = ("robot", "compute", "operator")
ADDRESSES = {"robot": "10.77.0.1", "compute": "10.77.0.2", "operator": "10.77.0.3"}
"""The testbed's host addresses: only inside its namespaces, on its own bridge."""
PREFIX_LEN = 24
SERVICE_CONFIGS = {
    "sim": "robot/sim.json5",
    "controller": "robot/controller.json5",
    "predictor": "compute/predictor.json5",
    "supervisor": "operator/supervisor.json5",
    "recorder": "operator/recorder.json5",
}
"""Each service identity's committed Zenoh config (it connects to ``tls/localhost:7447``)."""
ROUTER_LOG_ENV = "COMPLY_TESTBED_ROUTER_LOG"
"""Set to a ``RUST_LOG`` filter to keep the routers' logs (:meth:`Testbed.start_routers`)."""


class TestbedError(RuntimeError):
    """The namespaces, certificates or routers of the testbed could not be set up."""


def unavailable() -> str | None:
    """Why the testbed cannot be built on this machine, or None."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    for tool, pkg in (("ip", "iproute2"), ("openssl", "openssl")):
        if shutil.which(tool) is None:
            return f"{tool} not found (apt-get install {pkg})"
    return None


def make_certs(out_dir: Path, clients: tuple[str, ...] = ()) -> Path:
    """Test certificates for the testbed's addresses (and extra client CNs) in ``out_dir``."""
    sans = [f"{h}=IP:{a}" for h, a in ADDRESSES.items()]
    extra = [x for c in clients for x in ("--client", c)]
    r = subprocess.run(
        ["bash", str(CERTS_SCRIPT), str(out_dir), *sans, *extra],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        raise TestbedError(f"{CERTS_SCRIPT.name} failed: {r.stderr.strip()}")
    return out_dir


def render(
    src: Path, dst: Path, certs: Path, hosts: dict[str, str], replace: dict[str, str] | None = None
) -> Path:
    """Write ``src`` to ``dst`` with the certificate directory and host names substituted.

    hosts: ``comply-<host>`` → address; replace: further literal substitutions (tests).
    """
    text = src.read_text().replace(CERTS_PLACEHOLDER, str(certs))
    for host, addr in hosts.items():
        text = text.replace(f"comply-{host}", addr)
    for a, b in (replace or {}).items():
        if a not in text:
            raise TestbedError(f"render {src}: {a!r} not in the file")
        text = text.replace(a, b)
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text(text)
    return dst


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise TestbedError(f"ip {' '.join(args)}: {r.stderr.strip()}")


def _die_with_parent() -> None:
    from common.process import die_with_parent

    die_with_parent()


class Testbed:
    """Three namespaced hosts on a bridge, their certificates, configs and routers.

    ``with Testbed(workdir) as tb:`` builds everything and starts the routers; leaving the block
    ends every process it started and deletes its namespaces. ``clients``: extra certificate
    CNs (e.g. a rogue one); ``router_args``: more arguments for every ``comply router``.
    """

    __test__ = False  # not a pytest class despite its name

    def __init__(
        self, workdir: Path, clients: tuple[str, ...] = (), router_args: tuple[str, ...] = ()
    ) -> None:
        self.workdir = Path(workdir)
        self.router_args = router_args
        self.tag = f"cmh{secrets.token_hex(2)}"
        self.ns = {h: f"{self.tag}-{h}" for h in HOSTS}
        self.switch = f"{self.tag}-sw"
        self.veth = {h: f"v{self.tag[3:]}{h[0]}" for h in HOSTS}  # switch side, ≤ 15 chars
        self.certs = self.workdir / "certs"
        self.configs = self.workdir / "zenoh"
        self.clients = clients
        self.procs: list[subprocess.Popen] = []
        self.routers: dict[str, subprocess.Popen] = {}

    # -- namespaces -------------------------------------------------------------------------
    def up(self) -> None:
        """Create the namespaces, the bridge and the cables; certificates and configs."""
        _ip("netns", "add", self.switch)
        for h in HOSTS:
            _ip("netns", "add", self.ns[h])
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for h in HOSTS:
            ns, veth = self.ns[h], self.veth[h]
            _ip("link", "add", veth, "netns", self.switch, "type", "veth", "peer", "name", "eth0",
                "netns", ns)  # fmt: skip
            _ip("-n", self.switch, "link", "set", veth, "master", "br0")
            _ip("-n", self.switch, "link", "set", veth, "up")
            _ip("-n", ns, "addr", "add", f"{ADDRESSES[h]}/{PREFIX_LEN}", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        make_certs(self.certs, self.clients)
        for h in HOSTS:
            render(DEPLOY / h / "router.json5", self.configs / h / "router.json5", self.certs,
                   ADDRESSES)  # fmt: skip
        for name in (*SERVICE_CONFIGS, *self.clients):
            self.service_config(name)

    def down(self) -> None:
        """End every process started here and delete the namespaces (and so the veths)."""
        for p in reversed(self.procs):
            stop_process(p)
        for ns in (*self.ns.values(), self.switch):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

    def __enter__(self) -> Testbed:
        try:
            self.up()
            self.start_routers()
        except BaseException:
            self.down()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.down()

    def cut(self, host: str) -> None:
        """Pull ``host``'s cable: its veth on the switch goes down."""
        _ip("-n", self.switch, "link", "set", self.veth[host], "down")

    def restore(self, host: str) -> None:
        """Plug ``host``'s cable back in."""
        _ip("-n", self.switch, "link", "set", self.veth[host], "up")

    # -- configs and processes --------------------------------------------------------------
    def service_config(self, identity: str) -> Path:
        """The client config of ``identity`` (a service, or an extra client CN), rendered.

        It connects to ``tls/localhost:7447``, the router of whichever namespace runs it.
        """
        dst = self.configs / "clients" / f"{identity}.json5"
        if dst.is_file():
            return dst
        if identity in SERVICE_CONFIGS:
            return render(DEPLOY / SERVICE_CONFIGS[identity], dst, self.certs, ADDRESSES)
        cert = f"{CERTS_PLACEHOLDER}/recorder"
        return render(
            DEPLOY / SERVICE_CONFIGS["recorder"],
            dst,
            self.certs,
            ADDRESSES,
            {f"{cert}.pem": f"{self.certs}/{identity}.pem",
             f"{cert}-key.pem": f"{self.certs}/{identity}-key.pem"},
        )  # fmt: skip

    def spawn(
        self, host: str, argv: list[str], stdout=subprocess.PIPE, env: dict | None = None
    ) -> subprocess.Popen:
        """``python argv...`` inside ``host``'s namespace, dying with this process."""
        full_env = {k: v for k, v in os.environ.items() if k not in ("ZENOH_CONFIG",)}
        full_env.pop("COMPLY_ZENOH_CONNECT", None)
        full_env["PYTHONUNBUFFERED"] = "1"
        full_env.update(env or {})
        proc = subprocess.Popen(
            ["ip", "netns", "exec", self.ns[host], sys.executable, *argv],
            stdout=stdout,
            stderr=subprocess.STDOUT if stdout is subprocess.PIPE else stdout,
            stdin=subprocess.PIPE,
            text=True,
            cwd=REPO,
            env=full_env,
            preexec_fn=_die_with_parent,
        )
        self.procs.append(proc)
        return proc

    def start_routers(self, timeout_s: float = 30.0) -> None:
        """One router per host, each listening before this returns.

        With ``COMPLY_TESTBED_ROUTER_LOG`` set (a ``RUST_LOG`` filter, e.g.
        ``zenoh=debug,zenoh_transport=debug``) each router's output, Zenoh's own log included,
        is kept in ``<workdir>/logs/router-<host>.log``; otherwise it is discarded.
        """
        rust_log = os.environ.get(ROUTER_LOG_ENV)
        for h in HOSTS:
            cfg = self.configs / h / "router.json5"
            out, env = subprocess.DEVNULL, None
            if rust_log:
                (self.workdir / "logs").mkdir(exist_ok=True)
                out = open(self.workdir / "logs" / f"router-{h}.log", "w")
                env = {"RUST_LOG": rust_log}
            self.routers[h] = self.spawn(
                h, ["-m", "services", "router", "--zenoh-config", str(cfg), *self.router_args],
                stdout=out, env=env,
            )  # fmt: skip
            if out is not subprocess.DEVNULL:
                out.close()  # the router has its own copy
        deadline = time.monotonic() + timeout_s
        for h in HOSTS:
            while not self._listening(h):
                if self.routers[h].poll() is not None:
                    raise TestbedError(
                        f"the router of {h} exited with {self.routers[h].returncode}"
                    )
                if time.monotonic() > deadline:
                    raise TestbedError(f"the router of {h} does not listen after {timeout_s:g} s")
                time.sleep(0.1)

    def _listening(self, host: str) -> bool:
        r = subprocess.run(
            ["ip", "netns", "exec", self.ns[host], "ss", "-Hltn", "sport = :7447"],
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:  # no ss: give the router a moment instead
            time.sleep(1.0)
            return True
        return bool(r.stdout.strip())


def stop_process(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """SIGINT, then SIGTERM, then SIGKILL; waits."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                proc.wait(2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


class LineReader:
    """The lines a child prints, collected by a thread; wait for one that matches."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._q: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for raw in self.proc.stdout:
            line = raw.rstrip("\n")
            self.lines.append(line)
            self._q.put(line)
        self._q.put(None)

    def next_json(self, timeout_s: float) -> dict | None:
        """The next line that is a JSON object, or None on time-out or end of output."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._q.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                return None
            if line is None:
                return None
            if line.startswith("{"):
                try:
                    return json.loads(line)
                except json.JSONDecodeError:
                    continue


# -- ping / pong ----------------------------------------------------------------------------
