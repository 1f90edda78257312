"""Transport bench: what a lockstep tick's messages cost in CPU, for Zenoh transport variants.

Run: ``.venv/bin/python -m bench.bench_transport [--quick] [--trips N] [--blocks B]
[--variants NAME,...]``.

Each variant is a set of four processes with the same Zenoh settings on every session:

- ``router``: the embedded router (:func:`~common.transport.router_config`, the run's
  credentials and access control) with a subscriber on ``state`` and ``telemetry`` that takes
  every payload, as ``comply eval``'s router does for the evaluation;
- ``sim``: publishes a real :class:`~common.messages.State` for tick k (express, as the sim) and
  waits for the :class:`~common.messages.Command` of tick k, trip after trip;
- ``controller``: answers each State with a Command and a Telemetry-sized payload (express, as
  the controller);
- ``predictor``: takes every telemetry payload.

So one trip carries the messages of one lockstep tick: three into the router, three out of it
over TCP, two to the router's own subscriber. Blocks of trips alternate between the variants
(A B C ... A B C ...), so a change in the machine's load hits them alike. Reported per variant:
the round trip p50 / p99 (sim side, ``State.encode`` to ``Command.decode``), and the CPU time
per trip [µs] of each process (``/proc/<pid>/stat``, every thread, around each block) and their
sum: what the transport costs a tick beside the services' own work.

Variants (``--variants``; default all):

- ``queued``: Zenoh's queued unicast transport (a transmit task per link that batches, QoS on:
  Zenoh's default and the embedded config's); subscribers as the former ``Inbox`` waited: a
  ring, a reader thread, a condition variable (the services now block in the ring's ``recv()``
  itself, ``bench_roundtrip``'s ``inbox`` against ``reader``);
- ``queued-direct``, ``queued-direct-1rx``: the queued transport with the subscribers of
  ``lowlatency-direct`` (and ``lowlatency-direct-1rx``'s runtime);
- ``lowlatency``: ``transport/unicast/lowlatency`` with QoS off: a put is written to the socket
  by the publishing thread; the same subscribers;
- ``lowlatency-direct``: lowlatency, every subscriber a callback run on Zenoh's receiving thread
  (``indirect=False``) into the deque and condition variable (one thread hop fewer), and the
  router's own subscriber likewise;
- ``lowlatency-direct-1rx``: as above with ``ZENOH_RUNTIME`` giving every process one receive
  worker thread and the acceptor and network runtimes handed over to the application runtime;
- ``unix``, ``unix-lowlatency``: the first two over a Unix stream socket instead of loopback TCP;
- ``queued-open``: ``queued`` without credentials and access control (not a configuration comply
  runs: what authentication and access control cost the router);
- ``queued-router-apart``: ``queued`` with the router in a process of its own and the
  evaluation's subscriber in a fifth process, a client (``comply eval`` hosts the router).
- ``router-in-sim``: ``queued`` with the router (the run's credentials and access control) in
  the sim's process, its own publications and subscriptions in that router session; the
  evaluation's subscriber a client as in ``queued-router-apart``.

Part ``wake``: the machine's floor for handing a message to another process, a one-byte pipe
round trip between two processes on one CPU and on two CPUs (the kernel's wake-up of a blocked
process and nothing else), interleaved blocks.

Part ``sizes``: which put sizes up to the protocol's ``MAX_PAYLOAD_BYTES`` (1 MiB) arrive, for
the queued and the low-latency transport, with Zenoh's shared memory on (its default) and off:
three puts of each size (smallest first, then in new sessions largest first) from the
supervisor to the predictor through an embedded router with the run's credentials,
in-process, 3 rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from bench.bench_roundtrip import sample_state
from bench.osutil import die_with_parent, set_timer_slack_ns
from bench.receiver import Receiver
from bench.stats import OtherLoad, load_average, percentiles_us
from common.auth import RunCredentials
from common.keys import Keys
from common.messages import Command, State
from common.transport import embedded_config, free_port, open_session, router_config

KEYS = Keys()
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
TELEMETRY_BYTES = 420  # about a Telemetry payload
ONE_RX = "(rx: (worker_threads: 1), acc: (handover: app), net: (handover: app))"
VARIANTS: dict[str, dict] = {
    "queued": {"lowlatency": False, "direct": False, "runtime": None, "unix": False},
    "queued-open": {"lowlatency": False, "direct": False, "runtime": None, "unix": False},
    "queued-router-apart": {"lowlatency": False, "direct": False, "runtime": None, "unix": False},
    "router-in-sim": {"lowlatency": False, "direct": False, "runtime": None, "unix": False},
    "queued-direct": {"lowlatency": False, "direct": True, "runtime": None, "unix": False},
    "queued-direct-1rx": {"lowlatency": False, "direct": True, "runtime": ONE_RX, "unix": False},
    "lowlatency": {"lowlatency": True, "direct": False, "runtime": None, "unix": False},
    "lowlatency-direct": {"lowlatency": True, "direct": True, "runtime": None, "unix": False},
    "lowlatency-direct-1rx": {"lowlatency": True, "direct": True, "runtime": ONE_RX, "unix": False},
    "unix": {"lowlatency": False, "direct": False, "runtime": None, "unix": True},
    "unix-lowlatency": {"lowlatency": True, "direct": False, "runtime": None, "unix": True},
}
ROLES = ("router", "controller", "predictor", "sim")
APART_ROLES = ("router", "eval", "controller", "predictor", "sim")
SIM_ROUTER_ROLES = ("sim", "eval", "controller", "predictor")
WARMUP_TRIPS = 200
SIZES = (100, 3000, 16000, 32000, 50000, 60000, 64000, 65536, 70000, 131072, 1 << 20)
"""Put sizes of part ``sizes`` [bytes]: up to the protocol's MAX_PAYLOAD_BYTES."""


def set_low_latency(conf: zenoh.Config, on: bool) -> zenoh.Config:
    """Zenoh's low-latency unicast transport (QoS off) on ``conf``, or its queued one (QoS on,
    Zenoh's default and the embedded config's). Both ends of a link must have the same."""
    conf.insert_json5("transport/unicast/lowlatency", json.dumps(on))
    conf.insert_json5("transport/unicast/qos/enabled", json.dumps(not on))
    return conf


# --------------------------------------------------------------------------- roles


def role_main(role: str, variant: str, port: int, auth_dir: str) -> int:
    """One process of a variant; prints READY, then serves (the sim: a block per stdin line)."""
    set_timer_slack_ns(1)
    v = VARIANTS[variant]
    auth = RunCredentials(Path(auth_dir))
    endpoint = f"tcp/127.0.0.1:{port}"
    if v["unix"]:
        endpoint = f"unixsock-stream/{auth_dir}/router.sock"
    if role == "router":
        conf = router_config(endpoint, None if variant == "queued-open" else auth, KEYS.prefix)
        session = open_session(set_low_latency(conf, v["lowlatency"]))
        taken = [0]

        def take(sample: zenoh.Sample) -> None:
            taken[0] += len(sample.payload.to_bytes())

        cb = zenoh.handlers.Callback(take, indirect=not v["direct"])
        subs = []
        if variant != "queued-router-apart":
            subs = [session.declare_subscriber(k, cb) for k in (KEYS.state, KEYS.telemetry)]
        print("READY", flush=True)
        sys.stdin.read()  # until the bench closes stdin
        for s in subs:
            s.undeclare()
        session.close()
        return 0
    cred = None if variant == "queued-open" else auth.role("recorder" if role == "eval" else role)
    if role == "sim" and variant == "router-in-sim":
        session = open_session(router_config(endpoint, auth, KEYS.prefix))
    else:
        session = open_session(set_low_latency(embedded_config(endpoint, cred), v["lowlatency"]))
    if role == "eval":  # the evaluation's subscriber in a client of its own
        taken = [0]

        def take_apart(sample: zenoh.Sample) -> None:
            taken[0] += len(sample.payload.to_bytes())

        for k in (KEYS.state, KEYS.telemetry):
            session.declare_subscriber(k, zenoh.handlers.Callback(take_apart))
        print("READY", flush=True)
        sys.stdin.read()
        session.close()
        return 0
    if role == "predictor":
        rx = Receiver(session, KEYS.telemetry, v["direct"], 256)
        print("READY", flush=True)
        while True:
            rx.recv(0.2)
    if role == "controller":
        rx = Receiver(session, KEYS.state, v["direct"], 8)
        pub_cmd = session.declare_publisher(KEYS.command, express=True)
        pub_tel = session.declare_publisher(KEYS.telemetry, express=True)
        tau, telemetry, seq = np.zeros(7), bytes(TELEMETRY_BYTES), 0
        print("READY", flush=True)
        while True:
            payload = rx.recv(0.2)
            if payload is None:
                continue
            state = State.decode(payload)
            cmd = Command(seq=seq, t_sim=state.t_sim, t_wall=time.time(), tick=state.tick, tau=tau)
            pub_cmd.put(cmd.encode())
            pub_tel.put(telemetry)
            seq += 1
    # the sim: a block of trips per line on stdin ("TRIPS"), its round trips on stdout
    rx = Receiver(session, KEYS.command, v["direct"], 256)
    pub = session.declare_publisher(KEYS.state, express=True)
    rng = np.random.default_rng(0)
    tick = 0
    if variant != "router-in-sim":  # (that sim is the router: the others connect after READY)
        while not pub.matching_status.matching:
            time.sleep(0.01)
    print("READY", flush=True)
    for line in sys.stdin:
        while not pub.matching_status.matching:
            time.sleep(0.01)
        trips = int(line)
        rtt = np.empty(trips, dtype=np.int64)
        for i in range(-WARMUP_TRIPS if tick == 0 else 0, trips):
            tick += 1
            t0 = time.perf_counter_ns()
            pub.put(sample_state(tick, rng).encode())
            while True:
                payload = rx.recv(1.0)
                if payload is None:
                    pub.put(sample_state(tick, rng).encode())  # lost: ask again
                    continue
                if Command.decode(payload).tick == tick:
                    break
            if i >= 0:
                rtt[i] = time.perf_counter_ns() - t0
        print(json.dumps(rtt.tolist()), flush=True)
    session.close()
    return 0


# --------------------------------------------------------------------------- bench


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        text = f.read()
    fields = text[text.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) * TICK_S


class Lane:
    """The four processes of one variant."""

    def __init__(self, variant: str, tmp: Path) -> None:
        self.variant = variant
        port = free_port()
        auth_dir = tmp / f"auth-{variant}"
        RunCredentials.create(auth_dir)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env.pop("ZENOH_RUNTIME", None)
        if VARIANTS[variant]["runtime"]:
            env["ZENOH_RUNTIME"] = VARIANTS[variant]["runtime"]
        self.procs: dict[str, subprocess.Popen] = {}
        roles = {"queued-router-apart": APART_ROLES, "router-in-sim": SIM_ROUTER_ROLES}
        for role in roles.get(variant, ROLES):
            p = subprocess.Popen(
                [sys.executable, "-m", "bench.bench_transport", "--role", role,
                 "--variant", variant, "--port", str(port), "--auth-dir", str(auth_dir)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                env=env,
                preexec_fn=die_with_parent,
            )  # fmt: skip
            line = p.stdout.readline()
            if line.strip() != "READY":
                raise SystemExit(f"{variant} {role} did not start: {line!r}")
            self.procs[role] = p
        self.rtt: list[int] = []
        self.cpu: dict[str, float] = dict.fromkeys(self.procs, 0.0)
        self.trips = 0
        self.block(WARMUP_TRIPS, record=False)

    def block(self, trips: int, record: bool = True) -> None:
        c0 = {r: _cpu_s(p.pid) for r, p in self.procs.items()}
        sim = self.procs["sim"]
        sim.stdin.write(f"{trips}\n")
        sim.stdin.flush()
        rtt = json.loads(sim.stdout.readline())
        if record:
            for r, p in self.procs.items():
                self.cpu[r] += _cpu_s(p.pid) - c0[r]
            self.rtt.extend(rtt)
            self.trips += trips

    def close(self) -> None:
        for p in self.procs.values():
            p.stdin.close()
        for p in self.procs.values():
            p.kill()
            p.wait()

    def row(self) -> dict:
        per = {r: 1e6 * c / max(1, self.trips) for r, c in self.cpu.items()}
        return {"rtt": percentiles_us(self.rtt), "cpu_us": {**per, "total": sum(per.values())}}


def trips_part(names: list[str], trips: int, blocks: int, tmp: Path) -> None:
    lanes = [Lane(n, tmp) for n in names]
    try:
        for _ in range(blocks):
            for lane in lanes:
                lane.block(trips // blocks)
    finally:
        for lane in lanes:
            lane.close()
    rows = {lane.variant: lane.row() for lane in lanes}
    print(f"\n{trips} trips per variant in {blocks} blocks, interleaved")
    print(
        "| variant | round trip p50 / p99 [µs] | CPU per trip [µs]: sim | controller | "
        "predictor | router (+ eval apart) | total | total / first |"
    )
    print("|---|---|---|---|---|---|---|---|")
    first = None
    for name, r in rows.items():
        c = r["cpu_us"]
        first = first or c["total"]
        print(
            f"| {name} | {r['rtt']['p50_us']:.0f} / {r['rtt']['p99_us']:.0f} | {c['sim']:.0f} | "
            f"{c['controller']:.0f} | {c['predictor']:.0f} | "
            + (f"{c['router']:.0f}" if "router" in c else "(in the sim)")
            + (f" + {c['eval']:.0f}" if "eval" in c else "")
            + f" | {c['total']:.0f} | {c['total'] / first:.2f} |"
        )


def sizes_once(
    lowlatency: bool, shm: bool, tmp: Path, sizes: tuple[int, ...], repeat: int = 3
) -> list[int]:
    """The ``sizes`` (in this order) of which a put did not arrive (``repeat`` puts each), from the
    supervisor to the predictor through an embedded router with the run's credentials; every
    session of one transport, shared memory on or off."""
    auth = RunCredentials.create(tmp / f"auth-sizes-{int(lowlatency)}{int(shm)}")
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def conf(c: zenoh.Config) -> zenoh.Config:
        c.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
        return set_low_latency(c, lowlatency)

    router = open_session(conf(router_config(endpoint, auth, KEYS.prefix)))
    sup = open_session(conf(embedded_config(endpoint, auth.role("supervisor"))))
    pred = open_session(conf(embedded_config(endpoint, auth.role("predictor"))))
    got: list[int] = []
    try:
        sub = pred.declare_subscriber(KEYS.mode, lambda s: got.append(len(s.payload.to_bytes())))
        pub = sup.declare_publisher(KEYS.mode)
        deadline = time.monotonic() + 10.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        for size in sizes:
            for _ in range(repeat):
                pub.put(bytes(size))
                time.sleep(0.05)
        time.sleep(1.0)
        sub.undeclare()
    finally:
        for session in (pred, sup, router):
            session.close()
    return [n for n in sizes if got.count(n) < repeat]


def sizes_part(tmp: Path, rounds: int) -> None:
    print(f"\nsizes: {rounds} round(s), 3 puts of each size through the embedded router")
    print("| transport | shared memory | order | sizes lost [bytes], each round |")
    print("|---|---|---|---|")
    for lowlatency in (False, True):
        for shm in (True, False):
            for order, sizes in (("smallest first", SIZES), ("largest first", SIZES[::-1])):
                lost = []
                for k in range(rounds):
                    folder = tmp / f"sizes-{k}-{order[0]}"
                    folder.mkdir(exist_ok=True)
                    lost.append(sizes_once(lowlatency, shm, folder, sizes))
                cells = "; ".join(", ".join(map(str, x)) or "none" for x in lost)
                name = "lowlatency" if lowlatency else "queued"
                print(f"| {name} | {'on' if shm else 'off'} | {order} | {cells} |")


def pingpong_ns(n: int, cpus: tuple[int, int]) -> np.ndarray:
    """Round trips [ns] of one byte between this process on ``cpus[0]`` and a child on
    ``cpus[1]`` over two pipes: the kernel's wake-up of a blocked process, nothing else."""
    r1, w1 = os.pipe()
    r2, w2 = os.pipe()
    before = os.sched_getaffinity(0)
    pid = os.fork()
    if pid == 0:  # the child: answer every byte
        try:
            os.sched_setaffinity(0, {cpus[1]})
            for _ in range(n + 100):
                os.read(r1, 1)
                os.write(w2, b"x")
        finally:
            os._exit(0)
    os.sched_setaffinity(0, {cpus[0]})
    out = np.empty(n, dtype=np.int64)
    try:
        for i in range(-100, n):
            t0 = time.perf_counter_ns()
            os.write(w1, b"x")
            os.read(r2, 1)
            if i >= 0:
                out[i] = time.perf_counter_ns() - t0
    finally:
        os.waitpid(pid, 0)
        os.sched_setaffinity(0, before)
        for fd in (r1, w1, r2, w2):
            os.close(fd)
    return out


def wake_part(n: int, blocks: int) -> None:
    """The machine's floor for handing a message to another process: a pipe round trip with
    both processes on one CPU and on two, in interleaved blocks."""
    cpus = sorted(os.sched_getaffinity(0))
    pairs = {"one CPU": (cpus[0], cpus[0])}
    if len(cpus) > 1:
        pairs["two CPUs"] = (cpus[0], cpus[-1])
    got: dict[str, list[np.ndarray]] = {name: [] for name in pairs}
    for _ in range(blocks):
        for name, pair in pairs.items():
            got[name].append(pingpong_ns(max(1, n // blocks), pair))
    print(f"\npipe round trip between two processes, {n} per row in {blocks} blocks")
    print("| processes on | p50 [µs] | p99 [µs] |")
    print("|---|---|---|")
    for name, parts in got.items():
        rtt = percentiles_us(np.concatenate(parts))
        print(f"| {name} | {rtt['p50_us']:.1f} | {rtt['p99_us']:.1f} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1000 trips in 2 blocks")
    parser.add_argument("--trips", type=int, default=6000, help="timed trips per variant")
    parser.add_argument("--blocks", type=int, default=6, help="blocks per variant")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument(
        "--part", default="wake,trips,sizes", help="wake, trips, sizes (default all)"
    )
    parser.add_argument("--role", choices=APART_ROLES, help=argparse.SUPPRESS)
    parser.add_argument("--variant", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--auth-dir", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role:
        return role_main(args.role, args.variant, args.port, args.auth_dir)
    trips, blocks = (1000, 2) if args.quick else (args.trips, args.blocks)
    names = [n for n in args.variants.split(",") if n]
    if unknown := set(names) - VARIANTS.keys():
        parser.error(f"unknown variant {', '.join(sorted(unknown))}")
    print(f"bench_transport: load average {load_average()}", flush=True)
    load = OtherLoad().start()
    parts = [p for p in args.part.split(",") if p]
    with tempfile.TemporaryDirectory(prefix="bench_transport-") as tmp:
        if "wake" in parts:
            wake_part(trips, blocks)
        if "trips" in parts:
            trips_part(names, trips, blocks, Path(tmp))
        if "sizes" in parts:
            sizes_part(Path(tmp), 1 if args.quick else 3)
    print(load.text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
