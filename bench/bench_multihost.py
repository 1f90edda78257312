"""Three hosts on one machine: network namespaces, one Zenoh router each, TLS and access control.

Run (as root): ``.venv/bin/python -m bench.bench_multihost [--quick] [--trips N] [--blocks B]``.

The testbed (:class:`tests.support.netns.Testbed`, shared with
``tests/system/test_multihost.py``) builds what ``deploy/README.md`` describes for three
machines, inside this one:

- network namespaces ``<tag>-robot``, ``<tag>-compute`` and ``<tag>-operator``, each with a veth
  ``eth0`` (10.77.0.1, .2, .3 /24) plugged into a Linux bridge in a fourth namespace
  ``<tag>-sw`` (the switch; it has no address). No address is added outside these namespaces.
  :meth:`Testbed.cut` pulls one host's cable (``ip link set <veth> down`` on the switch side);
- test certificates from ``deploy/zenoh/make-test-certs.sh`` in a temporary directory;
- the committed configs of ``deploy/zenoh/<host>/`` rendered for it: the certificate directory
  and the host names ``comply-<host>`` replaced (:func:`render`), nothing else;
- one router per namespace: ``python -m services router --zenoh-config <host>/router.json5``.

The bench measures the round trip of a 486-byte payload (a State's size), one at a time, from
a ``ping`` process with the controller's identity (it publishes on ``comply/pingbench/command``)
to a ``pong`` process with the predictor's identity (it answers on
``comply/pingbench/predictor/score``), for three paths, interleaved in blocks:

  loopback   both in the robot namespace over the embedded default (peer mode, plain TCP, a
             ``comply router --listen tcp/127.0.0.1:...``): what ``comply up`` uses
  one host   both in the robot namespace through its router (client mode, TLS, access control)
  two hosts  ping on robot, pong on compute: client → router → router → client, TLS on each hop

One way ≈ half the round trip. Every process polls with ``Inbox.recv`` (20 µs polls, 1 ns timer
slack), as the services do.

``python -m bench.bench_multihost cut [--host compute] [--runs N] [--no-user-timeout]`` pulls a
cable instead (no MuJoCo; deploy/README.md, "What happens when a cable is pulled"): on the robot
host a ``sim`` identity publishes a 486-byte state at 1 kHz, a ``controller`` identity receives it
and answers each with a 700-byte telemetry (the robot's own loop, through its router); the
``predictor`` on compute subscribes the telemetry and holds its liveliness token; the
``supervisor`` on operator publishes a status at 30 Hz to the controller and receives the states.
5 s after start the host's cable is cut; for 16 s each receiver notes the pauses over 0.2 s in its
streams and when the predictor's token vanished. ``--no-user-timeout`` runs the routers with
``--tcp-user-timeout-ms 0`` (Zenoh's own behaviour).
"""

from __future__ import annotations

import argparse
import itertools
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from tests.support.netns import (
    HOSTS,
    LineReader,
    Testbed,
    TestbedError,
    unavailable,
)

PING_ROBOT = "pingbench"
PAYLOAD_BYTES = 486


def _open(zenoh_config: str | None):
    from common.transport import load_config, open_session

    return open_session(load_config(zenoh_config))


def pong_main(args: argparse.Namespace) -> int:
    """Answer every payload on ``<robot>/command`` with the same bytes on ``predictor/score``."""
    from common.keys import Keys
    from common.process import StopFlag, set_timer_slack_ns
    from common.transport import Inbox, declare_alive

    set_timer_slack_ns(1)
    stop = StopFlag()
    keys = Keys(robot=args.robot)
    session = _open(args.zenoh_config)
    pub = session.declare_publisher(keys.score, express=True)
    inbox = Inbox(session, keys.command, capacity=64)
    token = declare_alive(session, keys, "predictor")
    print(json.dumps({"pong": "ready"}), flush=True)
    while not stop:
        p = inbox.recv(0.2)
        if p is not None:
            pub.put(p)
    token.undeclare()
    inbox.close()
    session.close()
    return 0


def ping_main(args: argparse.Namespace) -> int:
    """Read ``N`` lines on stdin; for each, time N round trips and print their ns as JSON."""
    from common.keys import Keys
    from common.process import set_timer_slack_ns
    from common.transport import Inbox, declare_alive, wait_for_services

    set_timer_slack_ns(1)
    keys = Keys(robot=args.robot)
    session = _open(args.zenoh_config)
    pub = session.declare_publisher(keys.command, express=True)
    inbox = Inbox(session, keys.score, capacity=64)
    token = declare_alive(session, keys, "controller")
    wait_for_services(session, keys, {"predictor"}, timeout_s=30.0)
    seq = 0
    pad = bytes(PAYLOAD_BYTES - 8)

    def trip(timeout_s: float) -> int | None:
        nonlocal seq
        seq += 1
        mine = seq.to_bytes(8, "little")
        t0 = time.perf_counter_ns()
        pub.put(mine + pad)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            p = inbox.recv(max(0.0, deadline - time.monotonic()))
            if p is not None and p[:8] == mine:
                return time.perf_counter_ns() - t0
        return None

    # The first trips wait for the routes to settle (declarations travel ahead of data).
    deadline = time.monotonic() + 30.0
    while trip(0.5) is None:
        if time.monotonic() > deadline:
            print(json.dumps({"error": "no pong within 30 s"}), flush=True)
            return 1
    print(json.dumps({"ping": "ready"}), flush=True)
    for line in sys.stdin:
        n = int(line)
        for _ in range(min(20, n)):  # warm-up, untimed
            trip(1.0)
        rtts, lost = [], 0
        for _ in range(n):
            r = trip(1.0)
            if r is None:
                lost += 1
            else:
                rtts.append(r)
            time.sleep(0.0005)
        print(json.dumps({"rtt_ns": rtts, "lost": lost}), flush=True)
    token.undeclare()
    inbox.close()
    session.close()
    return 0


def tap_main(args: argparse.Namespace) -> int:
    """Record an episode's messages where this process runs; print what a test waits for.

    Records (receive wall time, payload) of every key ``comply eval`` records
    (``comply.launcher.episode.RECORDED``). Prints one JSON line when it is subscribed
    (``{"tap": "ready"}``), and then on each episode event, every 500 telemetry ticks, each
    change of the controller's mode or of its compliance (stiffness ≤ 2 %), each change of the
    supervisor's fail-safe flag and the first score after a pause of 0.5 s. After the episode's
    ``end`` (or on SIGINT / SIGTERM) it writes the recording to ``--out`` (msgpack: key → list
    of [wall, payload]) and prints ``{"dump": path}``.
    """
    import msgpack

    from common.keys import Keys
    from common.messages import DecodeStats, EpisodeEvent, Status, Telemetry, batch_rows
    from common.process import StopFlag
    from comply.launcher.episode import RECORDED, RECORDED_KEYS

    stop = StopFlag()
    keys = Keys(robot=args.robot)
    session = _open(args.zenoh_config)
    store: dict[str, list] = {name: [] for name in RECORDED}
    lock = threading.Lock()
    stats = DecodeStats()
    seen = {"mode": None, "compliant": None, "failsafe": None, "score_wall": 0.0}
    ended = threading.Event()

    def say(**kw) -> None:
        with lock:
            print(json.dumps(kw), flush=True)

    def on(name: str):
        rows = store[name]

        def callback(sample) -> None:
            wall = time.time()
            payload = sample.payload.to_bytes()
            rows.append((wall, payload))
            if name == "telemetry":
                m = stats.decode(Telemetry, batch_rows(payload)[-1])  # a batch: its newest row
                if m is None:
                    return
                compliant = m.stiffness_scale <= 0.02
                if m.tick % 500 == 0:
                    say(tick=m.tick, wall=wall)
                if m.mode != seen["mode"] or compliant != seen["compliant"]:
                    seen["mode"], seen["compliant"] = m.mode, compliant
                    say(mode=m.mode, compliant=compliant, tick=m.tick, wall=wall,
                        stiffness=m.stiffness_scale)  # fmt: skip
            elif name == "status":
                m = stats.decode(Status, payload)
                if m is not None and m.failsafe != seen["failsafe"]:
                    seen["failsafe"] = m.failsafe
                    say(failsafe=m.failsafe, tick=m.tick, wall=wall, cause=m.cause)
            elif name == "score":
                if wall - seen["score_wall"] > 0.5:
                    say(score="resumed", wall=wall)
                seen["score_wall"] = wall
            elif name == "episode":
                m = stats.decode(EpisodeEvent, payload)
                if m is not None:
                    say(episode=m.event, tick=m.tick, detail=m.detail, wall=wall)
                    if m.event == "end":
                        ended.set()

        return callback

    subs = [session.declare_subscriber(getattr(keys, RECORDED_KEYS[n]), on(n)) for n in RECORDED]
    say(tap="ready")
    while not stop and not ended.wait(0.05):
        pass
    time.sleep(0.5)  # the last messages of the episode
    for s in subs:
        s.undeclare()
    with lock:
        Path(args.out).write_bytes(msgpack.packb(store, use_bin_type=True))
    say(dump=args.out)
    session.close()
    return 0


PATHS = ("loopback", "one host", "two hosts")
PATH_TEXT = {
    "loopback": "loopback: embedded default (peers, plain TCP, no router hop)",
    "one host": "one host through its router (client mode, TLS, access control)",
    "two hosts": "robot → compute: two routers (client, router, router, client; TLS)",
}


def _pair(tb: Testbed, path: str, port: int) -> tuple[subprocess.Popen, LineReader]:
    """Start the pong and ping processes of ``path``; the ping's reader once it is ready."""
    me = ["-m", "bench.bench_multihost"]
    robot = ["--robot", f"{PING_ROBOT}{PATHS.index(path)}"]
    if path == "loopback":
        env = {"COMPLY_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}"}
        tb.spawn("robot", ["-m", "services", "router", "--listen", env["COMPLY_ZENOH_CONNECT"]],
                 stdout=subprocess.DEVNULL)  # fmt: skip
        time.sleep(0.5)
        pong = tb.spawn("robot", [*me, "pong", *robot], env=env)
        ping = tb.spawn("robot", [*me, "ping", *robot], env=env)
    else:
        pong_host = "robot" if path == "one host" else "compute"
        pong = tb.spawn(pong_host, [*me, "pong", *robot, "--zenoh-config",
                                    str(tb.service_config("predictor"))])  # fmt: skip
        ping = tb.spawn("robot", [*me, "ping", *robot, "--zenoh-config",
                                  str(tb.service_config("controller"))])  # fmt: skip
    LineReader(pong)
    reader = LineReader(ping)
    ready = reader.next_json(60.0)
    if not ready or ready.get("ping") != "ready":
        raise TestbedError(f"ping over {path} not ready: {ready} {reader.lines[-5:]}")
    return ping, reader


def measure(tb: Testbed, trips: int, blocks: int) -> dict[str, dict]:
    """Round trips of every path, interleaved in ``blocks`` blocks; percentiles per path."""
    from bench.stats import percentiles_us

    pairs = {p: _pair(tb, p, 7460 + i) for i, p in enumerate(PATHS)}
    rtts: dict[str, list[int]] = {p: [] for p in PATHS}
    lost = dict.fromkeys(PATHS, 0)
    per_block = max(1, trips // blocks)
    for _ in range(blocks):
        for p in PATHS:
            ping, reader = pairs[p]
            ping.stdin.write(f"{per_block}\n")
            ping.stdin.flush()
            res = reader.next_json(120.0)
            if res is None or "rtt_ns" not in res:
                raise TestbedError(f"ping over {p} gave no result: {reader.lines[-5:]}")
            rtts[p] += res["rtt_ns"]
            lost[p] += res["lost"]
    for ping, _ in pairs.values():
        ping.stdin.close()
    return {
        p: {"rtt": percentiles_us(rtts[p]), "one_way_p50_us": float(np.median(rtts[p])) / 2e3,
            "lost": lost[p]}
        for p in PATHS
    }  # fmt: skip


# -- a cut cable, without MuJoCo ------------------------------------------------------------
CUT_ROLES = {
    "sim": "robot",
    "controller": "robot",
    "predictor": "compute",
    "supervisor": "operator",
}
"""The reproducer's processes (their identities' configs) and their hosts."""


def cut_peer_main(args: argparse.Namespace) -> int:
    """One process of ``cut``: publish / receive as ``args.identity``; report on SIGINT.

    Prints ``{"ready": identity}`` once subscribed, and on SIGINT / SIGTERM one JSON line with the
    receive wall times of its streams and the wall times its subscriber on the predictor's token
    saw the token vanish.
    """
    from common.keys import Keys
    from common.process import StopFlag

    stop = StopFlag()
    keys = Keys(robot=args.robot)
    session = _open(args.zenoh_config)
    me = args.identity
    arrivals: dict[str, list[float]] = {}
    vanished: list[float] = []
    subs = []

    def note(name: str):
        rows = arrivals.setdefault(name, [])
        return lambda sample: rows.append(time.time())

    def on_token(sample) -> None:
        if str(sample.kind).endswith("DELETE"):
            vanished.append(time.time())

    token = session.liveliness().declare_token(keys.alive(me))
    if me in ("controller", "supervisor"):
        subs.append(
            session.liveliness().declare_subscriber(keys.alive("predictor"), on_token, history=True)
        )
    if me == "controller":
        telemetry = session.declare_publisher(keys.telemetry)
        states = arrivals.setdefault("state", [])
        pad = bytes(700)

        def on_state(sample) -> None:
            states.append(time.time())
            telemetry.put(pad)

        subs.append(session.declare_subscriber(keys.state, on_state))
        subs.append(session.declare_subscriber(keys.status, note("status")))
    elif me == "predictor":
        subs.append(session.declare_subscriber(keys.telemetry, note("telemetry")))
    elif me == "supervisor":
        subs.append(session.declare_subscriber(keys.state, note("state")))
    # the publishers: key, payload size [B], period [s]
    stream = {"sim": (keys.state, 486, 1e-3), "supervisor": (keys.status, 200, 1 / 30)}.get(me)
    print(json.dumps({"ready": me}), flush=True)
    if stream is None:
        while not stop:
            time.sleep(0.05)
    else:
        pub, payload, period = session.declare_publisher(stream[0]), bytes(stream[1]), stream[2]
        t0, n = time.perf_counter(), 0
        while not stop:
            n += 1
            pub.put(payload)
            time.sleep(max(0.0, t0 + n * period - time.perf_counter()))
    print(json.dumps({"identity": me, "arrivals": arrivals, "vanished": vanished}), flush=True)
    for sub in subs:
        sub.undeclare()
    token.undeclare()
    session.close()
    return 0


def _pauses(times: list[float], t_cut: float, over_s: float = 0.2) -> list[list[float]]:
    """[start after the cut, length] [s] of each pause over ``over_s`` from 1 s before the cut."""
    t = [x for x in times if x >= t_cut - 1.0]
    return [
        [round(a - t_cut, 2), round(b - a, 2)] for a, b in itertools.pairwise(t) if b - a > over_s
    ]


def cut_main(args: argparse.Namespace) -> int:
    """Build the testbed, start the reproducer's processes, cut ``--host``; one line per run."""
    why = unavailable()
    if why:
        print(f"bench_multihost cut: skipped: {why}")
        return 0
    router_args = ("--tcp-user-timeout-ms", "0") if args.no_user_timeout else ()
    for run in range(args.runs):
        with (
            tempfile.TemporaryDirectory(prefix="comply-cut-") as tmp,
            Testbed(Path(tmp), router_args=router_args) as tb,
        ):
            procs = {
                me: tb.spawn(host, ["-m", "bench.bench_multihost", "cutpeer", me,
                                    "--zenoh-config", str(tb.service_config(me))])
                for me, host in CUT_ROLES.items()
            }  # fmt: skip
            readers = {me: LineReader(p) for me, p in procs.items()}
            for me, reader in readers.items():
                ready = reader.next_json(60.0)
                if not ready or ready.get("ready") != me:
                    raise TestbedError(f"cut: {me} not ready: {ready} {reader.lines[-5:]}")
            time.sleep(5.0)
            t_cut = time.time()
            tb.cut(args.host)
            time.sleep(16.0)
            for p in procs.values():
                p.send_signal(signal.SIGINT)
            report = {"run": run + 1, "cut": args.host, "user_timeout": not args.no_user_timeout}
            for me, reader in readers.items():
                res = reader.next_json(30.0) or {}
                for name, times in res.get("arrivals", {}).items():
                    report[f"{me}: {name} pauses"] = _pauses(times, t_cut)
                if me in ("controller", "supervisor"):
                    gone = [round(t - t_cut, 2) for t in res.get("vanished", [])]
                    report[f"{me}: predictor token gone after"] = gone[0] if gone else None
        print(json.dumps(report), flush=True)
    return 0


def bench_main(args: argparse.Namespace) -> int:
    """Build the testbed, measure the three paths, print the table."""
    from bench.stats import OtherLoad, load_average

    why = unavailable()
    if why:
        print(f"bench_multihost: skipped: {why}")
        return 0
    trips = args.trips or (400 if args.quick else 3000)
    blocks = args.blocks or (2 if args.quick else 6)
    print(
        f"bench_multihost: {trips} round trips of {PAYLOAD_BYTES} B per path in {blocks} "
        f"blocks; load average {load_average()}",
        flush=True,
    )
    other = OtherLoad()
    other.start()
    with tempfile.TemporaryDirectory(prefix="comply-multihost-") as tmp, Testbed(Path(tmp)) as tb:
        result = measure(tb, trips, blocks)
    print("\n| path | RTT p50 / p99 [µs] | one way ≈ RTT/2, p50 [µs] | lost |")
    print("|---|---|---|---|")
    for p, r in result.items():
        rtt = r["rtt"]
        print(
            f"| {PATH_TEXT[p]} | {rtt['p50_us']:.0f} / {rtt['p99_us']:.0f} "
            f"| {r['one_way_p50_us']:.0f} | {r['lost']} |"
        )
    print(f"\nother processes used {other.share():.0%} of the CPU during the run")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="role")
    for role in ("ping", "pong", "tap"):
        p = sub.add_parser(role, help=f"the {role} process (started by the bench or a test)")
        p.add_argument("--robot", default=PING_ROBOT if role != "tap" else "panda")
        p.add_argument("--zenoh-config", default=None)
        if role == "tap":
            p.add_argument("--out", required=True, help="file for the recording (msgpack)")
    p = sub.add_parser("cutpeer", help="a process of the cut reproducer (started by cut)")
    p.add_argument("identity", choices=tuple(CUT_ROLES))
    p.add_argument("--robot", default="cut")
    p.add_argument("--zenoh-config", default=None)
    p = sub.add_parser("cut", help="pull a host's cable under load; the pauses it causes")
    p.add_argument("--host", choices=HOSTS, default="compute", help="whose cable (compute)")
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--no-user-timeout", action="store_true",
                   help="routers with --tcp-user-timeout-ms 0 (Zenoh's own behaviour)")  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="short run (400 trips per path)")
    parser.add_argument("--trips", type=int, default=0, help="round trips per path")
    parser.add_argument("--blocks", type=int, default=0, help="interleaved blocks")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args(argv)
    if args.role == "ping":
        return ping_main(args)
    if args.role == "pong":
        return pong_main(args)
    if args.role == "tap":
        return tap_main(args)
    if args.role == "cutpeer":
        return cut_peer_main(args)
    if args.role == "cut":
        return cut_main(args)
    return bench_main(args)


if __name__ == "__main__":
    sys.exit(main())
