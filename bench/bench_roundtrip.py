"""Round-trip bench: State out, Command back, between two OS processes over Zenoh.

Run: ``.venv/bin/python -m bench.bench_roundtrip [--quick] [--trips N] [--strategies ...]
[--part trips,gil]``.

The bench process starts the embedded router (``python -m services router``) on a free loopback
port and an echo process (this module with ``--echo``), both connected with
:func:`~common.transport.embedded_config`, as the launcher connects the services. The bench
process plays the sim in lockstep: it encodes a real :class:`~common.messages.State` for tick k,
publishes it (express, as the sim does) and waits for the :class:`~common.messages.Command` of
tick k; the echo process plays the controller: it waits for a State, decodes it, builds and
encodes a Command for that tick and publishes it. One round trip is timed from before
``State.encode`` to after ``Command.decode`` of the matching tick; trips run back to back.
Both processes set a 1 ns timer slack, as every service loop does.

Waiting strategies, used by both processes in a block:
  inbox   ``Inbox.recv(timeout)`` (the services now): the loop blocks in the ring's
          ``recv()``, the process's alarm thread ends the wait at its deadline
  reader  the former ``Inbox.recv`` (``bench.receiver.Receiver``): a reader thread blocks
          in the ring's ``recv()``, moves the payload into a deque and notifies a condition
          variable the loop waits on with its time-out (one thread hop more per message)
  poll    what ``Inbox.recv`` did before: ``try_recv``, else sleep 20 µs and look again (200 µs
          once the wait is past 2 ms)
  block   ``subscriber.recv()`` on a RingChannel: blocks in Zenoh, cannot time out
  spin    ``subscriber.try_recv()`` in a busy loop: one core per waiting process
  queue   a Python callback subscriber (Zenoh runs it on a thread of its own) putting payloads
          into a ``queue.SimpleQueue``, waited on with ``get(timeout)``
Blocks of trips alternate between the strategies (inbox, reader, poll, block, spin, queue, ...),
so a change in the machine's load hits every strategy alike; each block redeclares its
subscribers on both sides and starts with untimed warm-up trips.

Part ``gil``: what a receiving thread costs the loop's own Python work. The echo process
publishes States at 1 kHz; the bench process runs fixed chunks of pure-Python work (about
200 µs each, holding the GIL) back to back and takes what arrived between two chunks: without a
subscriber (``none``), from the ring directly (``ring``: ``Inbox.try_recv`` before any
``recv``, as the realtime sim drains its commands; ``Inbox.recv`` starts no thread), from the
former inbox with its reader thread started (``reader``: it takes the GIL for every arrival)
and from a callback queue (``queue``). Reported:
the chunk's wall time p50 / p99, the process's CPU share, and its CPU time (every thread) per
chunk: what receiving costs beside the work; alternating blocks as above.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from bench.osutil import set_timer_slack_ns, spawn, start_router, stop
from bench.receiver import Receiver
from bench.stats import OtherLoad, load_average, percentiles_us
from common.keys import Keys
from common.messages import Command, State
from common.transport import Inbox, embedded_config, free_port, open_session, wait_for_subscriber

STRATEGIES = ("inbox", "reader", "poll", "block", "spin", "queue")
GIL_VARIANTS = ("none", "ring", "reader", "queue")
KEYS = Keys(robot="roundtrip", prefix="bench")
STRIDE = 1_000_000  # tick = block * STRIDE + i: the tick tells the echo process the block
WARMUP_TRIPS = 100
RESEND_S = 0.05  # warm-up: publish the state again if no command came (subscriber not ready)
STALL_S = 20.0  # give up if no trip completes for this long (a process died)
SLEEP_PROBE_S = 20e-6  # the poll period of the former Inbox.recv
POLL_BACKOFF_AFTER_S = 0.002  # ... and its back-off: 200 µs once a wait is past 2 ms
POLL_IDLE_S = 0.0002

Wait = Callable[[float | None], bytes | None]


class Waiter:
    """One strategy's subscriber on ``key``; ``wait(timeout_s)`` returns a payload or None.

    ``timeout_s`` None means "as the strategy waits in the timed trips"; a number bounds the wait
    (the warm-up trips, whose first state may arrive before the other side subscribed).
    """

    def __init__(self, session: zenoh.Session, key: str, strategy: str, capacity: int) -> None:
        self.strategy = strategy
        self._inbox: Inbox | Receiver | None = None
        self._sub = None
        self._queue: queue.SimpleQueue[bytes] | None = None
        if strategy == "inbox":
            self._inbox = Inbox(session, key, capacity=capacity)
        elif strategy == "reader":
            self._inbox = Receiver(session, key, direct=False, capacity=capacity)
        elif strategy in ("poll", "block", "spin"):
            self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        elif strategy == "queue":
            q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
            self._queue = q
            self._sub = session.declare_subscriber(key, lambda s: q.put(s.payload.to_bytes()))
        else:
            raise ValueError(f"strategy {strategy!r}: allowed {', '.join(STRATEGIES)}")
        self.wait = self._wait_function()

    def _wait_function(self) -> Wait:
        inbox, sub, q = self._inbox, self._sub, self._queue
        clock = time.perf_counter

        def try_until(deadline: float) -> bytes | None:
            while (s := sub.try_recv()) is None:
                if clock() >= deadline:
                    return None
            return s.payload.to_bytes()

        if self._inbox is not None:
            return lambda timeout_s: inbox.recv(1.0 if timeout_s is None else timeout_s)
        if self.strategy == "poll":

            def poll(timeout_s: float | None) -> bytes | None:
                start = clock()
                deadline = start + (1.0 if timeout_s is None else timeout_s)
                while True:
                    s = sub.try_recv()
                    if s is not None:
                        return s.payload.to_bytes()
                    now = clock()
                    if now >= deadline:
                        return None
                    waited = now - start
                    time.sleep(SLEEP_PROBE_S if waited < POLL_BACKOFF_AFTER_S else POLL_IDLE_S)

            return poll
        if self.strategy == "block":

            def block(timeout_s: float | None) -> bytes | None:
                if timeout_s is None:
                    return sub.recv().payload.to_bytes()
                deadline = clock() + timeout_s
                while (s := sub.try_recv()) is None:  # warm-up only: recv() cannot time out
                    if clock() >= deadline:
                        return None
                    time.sleep(SLEEP_PROBE_S)
                return s.payload.to_bytes()

            return block
        if self.strategy == "spin":
            return lambda timeout_s: try_until(clock() + (1.0 if timeout_s is None else timeout_s))

        def from_queue(timeout_s: float | None) -> bytes | None:
            try:
                return q.get(timeout=1.0 if timeout_s is None else timeout_s)
            except queue.Empty:
                return None

        return from_queue

    def drain(self) -> None:
        """Drop what is waiting (commands of earlier blocks)."""
        while self.wait(0.0) is not None:
            pass

    def close(self) -> None:
        if self._inbox is not None:
            self._inbox.close()
        else:
            self._sub.undeclare()


def sample_state(tick: int, rng: np.random.Generator) -> State:
    """A State as the sim publishes it, with random joint values."""
    v = rng.standard_normal(40)
    return State(
        seq=tick,
        t_sim=tick * 1e-3,
        t_wall=time.time(),
        tick=tick,
        q=v[0:7],
        dq=v[7:14],
        tau_measured=v[14:21],
        p_world_tool=v[21:24],
        quat_world_tool=np.array([1.0, 0.0, 0.0, 0.0]),
        v_world_tool=v[24:30],
        wrench_tool=v[30:36],
        contact=True,
        held=False,
    )


# --------------------------------------------------------------------------- echo process


def echo(endpoint: str, schedule: list[str], trips: int) -> int:
    """The controller side: answer every State with a Command, block after block."""
    set_timer_slack_ns(1)  # as every service loop (common/process.py)
    session = open_session(embedded_config(endpoint))
    pub = session.declare_publisher(KEYS.command, express=True)
    tau = np.zeros(7)
    seq = 0
    cpu: list[dict[str, float]] = []
    for block, strategy in enumerate(schedule):
        waiter = Waiter(session, KEYS.state, strategy, capacity=8)  # the controller's capacity
        last = block * STRIDE + WARMUP_TRIPS + trips - 1
        c0, w0 = time.process_time(), time.perf_counter()
        while True:
            payload = waiter.wait(None)
            if payload is None:
                continue  # Inbox.recv timed out: keep waiting, as the controller does
            state = State.decode(payload)
            cmd = Command(seq=seq, t_sim=state.t_sim, t_wall=time.time(), tick=state.tick, tau=tau)
            pub.put(cmd.encode())
            seq += 1
            if state.tick == last:
                break
        cpu.append({"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0})
        waiter.close()
    print("ECHO " + json.dumps(cpu), flush=True)
    session.close()
    return 0


def publish(endpoint: str, rate_hz: float, duration_s: float) -> int:
    """The ``gil`` part's source: States at ``rate_hz`` for ``duration_s`` [s], paced by sleeps
    (the realtime sim's pacing)."""
    set_timer_slack_ns(1)
    session = open_session(embedded_config(endpoint))
    pub = session.declare_publisher(KEYS.state, express=True)
    rng = np.random.default_rng(1)
    payloads = [sample_state(i, rng).encode() for i in range(1000)]
    if not wait_for_subscriber(pub, 30.0):
        return 1
    dt = 1.0 / rate_hz
    t_next = time.perf_counter()
    end = t_next + duration_s
    i = 0
    while t_next < end:
        t_next += dt
        now = time.perf_counter()
        if t_next > now:
            time.sleep(t_next - now)
        pub.put(payloads[i % len(payloads)])
        i += 1
    session.close()
    return 0


# --------------------------------------------------------------------------- bench process


def sleep_overshoot(samples: int = 2000) -> dict[str, float]:
    """How long ``time.sleep(20 µs)`` really takes [µs]: the former Inbox.recv's poll period."""
    clock = time.perf_counter_ns
    out = []
    for _ in range(samples):
        t0 = clock()
        time.sleep(SLEEP_PROBE_S)
        out.append(clock() - t0)
    return percentiles_us(out)


def run(trips: int = 5000, blocks: int = 5, strategies: tuple[str, ...] = STRATEGIES) -> dict:
    """Round trips per strategy; returns ``{strategy: {p50_us, p99_us, max_us, n, ...}}``."""
    per_block = -(-trips // blocks)
    schedule = [s for _ in range(blocks) for s in strategies]
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = start_router(port)
    echo_proc = None
    progress = [time.monotonic()]
    done = threading.Event()

    def watchdog() -> None:  # a blocking recv cannot time out: kill the peers if it hangs
        while not done.wait(1.0):
            if time.monotonic() - progress[0] > STALL_S:
                print(f"bench_roundtrip: no trip for {STALL_S:.0f} s, stopping", file=sys.stderr)
                for p in (echo_proc, router):
                    if p is not None and p.poll() is None:
                        p.kill()
                os._exit(1)

    threading.Thread(target=watchdog, daemon=True).start()
    samples: dict[str, list[list[int]]] = {s: [] for s in strategies}  # per block
    cpu_a: dict[str, list[float]] = {s: [] for s in strategies}
    cpu_b: dict[str, list[float]] = {s: [] for s in strategies}
    try:
        session = open_session(embedded_config(endpoint))
        pub = session.declare_publisher(KEYS.state, express=True)
        echo_proc = spawn(
            [
                "-m",
                "bench.bench_roundtrip",
                "--echo",
                "--endpoint",
                endpoint,
                "--schedule",
                ",".join(schedule),
                "--trips",
                str(per_block),
            ]
        )
        if not wait_for_subscriber(pub, 30.0):
            raise RuntimeError("the echo process did not subscribe to the state")
        rng = np.random.default_rng(0)
        clock = time.perf_counter_ns
        for block, strategy in enumerate(schedule):
            waiter = Waiter(session, KEYS.command, strategy, capacity=256)  # the sim's capacity
            waiter.drain()
            base = block * STRIDE
            for i in range(WARMUP_TRIPS):  # untimed; the echo side may still be subscribing
                msg = sample_state(base + i, rng)
                while True:
                    pub.put(msg.encode())
                    deadline = time.perf_counter() + RESEND_S
                    got = False
                    while (left := deadline - time.perf_counter()) > 0:
                        payload = waiter.wait(left)
                        if payload is not None and Command.decode(payload).tick == msg.tick:
                            got = True
                            break
                    if got:
                        break
            progress[0] = time.monotonic()
            wait = waiter.wait
            times: list[int] = []
            samples[strategy].append(times)
            c0, w0 = time.process_time(), time.perf_counter()
            for i in range(WARMUP_TRIPS, WARMUP_TRIPS + per_block):
                msg = sample_state(base + i, rng)
                t0 = clock()
                pub.put(msg.encode())
                while True:
                    payload = wait(None)
                    if payload is not None and Command.decode(payload).tick == msg.tick:
                        break
                times.append(clock() - t0)
                progress[0] = time.monotonic()
            cpu_a[strategy].append((time.process_time() - c0) / (time.perf_counter() - w0))
            waiter.close()
        out, _ = echo_proc.communicate(timeout=30.0)
        echo_cpu = json.loads(next(ln for ln in out.splitlines() if ln.startswith("ECHO "))[5:])
        for strategy, c in zip(schedule, echo_cpu, strict=True):
            cpu_b[strategy].append(c["cpu_s"] / c["wall_s"])
        session.close()
    finally:
        done.set()
        if echo_proc is not None:
            stop(echo_proc)
        stop(router)

    rows: dict[str, dict[str, float]] = {}
    for s in strategies:
        a = np.concatenate(samples[s])
        rows[s] = {
            **percentiles_us(a),
            "block_p50_us": [percentiles_us(b)["p50_us"] for b in samples[s]],
            "over_2ms": int(np.sum(a > 2_000_000)),
            "cpu_a": float(np.mean(cpu_a[s])),
            "cpu_b": float(np.mean(cpu_b[s])),
        }
    rows["time.sleep(20 us)"] = sleep_overshoot()
    return rows


def _into(q: queue.SimpleQueue[bytes]) -> Callable[[zenoh.Sample], None]:
    return lambda sample: q.put(sample.payload.to_bytes())


WORK_N = 4000  # iterations of the gil part's work chunk: about 200 µs of Python here


def work_chunk(n: int = WORK_N) -> int:
    """Pure-Python work that holds the GIL throughout (a stand-in for a control step)."""
    acc = 0
    for k in range(n):
        acc = (acc + k * k) % 1_000_003
    return acc


def gil(duration_s: float = 4.0, blocks: int = 3, variants: tuple[str, ...] = GIL_VARIANTS) -> dict:
    """The ``gil`` part: chunk time and CPU share per way of receiving a 1 kHz stream."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = start_router(port)
    schedule = [v for _ in range(blocks) for v in variants]
    chunks: dict[str, list[int]] = {v: [] for v in variants}
    cpu: dict[str, list[float]] = {v: [] for v in variants}
    cpu_s: dict[str, float] = {v: 0.0 for v in variants}  # of the process, all its threads
    received: dict[str, int] = {v: 0 for v in variants}
    src = None
    try:
        session = open_session(embedded_config(endpoint))
        clock = time.perf_counter_ns
        for variant in schedule:
            inbox = sub = None
            q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
            if variant == "ring":
                inbox = Inbox(session, KEYS.state, capacity=256)
            elif variant == "reader":
                inbox = Receiver(session, KEYS.state, direct=False, capacity=256)
            elif variant == "queue":
                sub = session.declare_subscriber(KEYS.state, _into(q))
            else:  # none: the source needs a subscriber to start; one in another session
                other = open_session(embedded_config(endpoint))
                sub = other.declare_subscriber(KEYS.state, zenoh.handlers.RingChannel(1))
            src = spawn(
                [
                    "-m",
                    "bench.bench_roundtrip",
                    "--publish",
                    "--endpoint",
                    endpoint,
                    "--duration",
                    str(duration_s + 1.0),
                ],
                quiet=True,
            )
            time.sleep(1.0)  # the source's session and first puts
            times = chunks[variant]
            c0, w0 = time.process_time(), time.perf_counter()
            end = w0 + duration_s - 0.5
            while time.perf_counter() < end:
                t0 = clock()
                work_chunk()
                times.append(clock() - t0)
                if inbox is not None:
                    received[variant] += len(inbox.drain())
                elif variant == "queue":
                    while True:
                        try:
                            q.get_nowait()
                        except queue.Empty:
                            break
                        received[variant] += 1
            cpu_s[variant] += time.process_time() - c0
            cpu[variant].append((time.process_time() - c0) / (time.perf_counter() - w0))
            src.wait(timeout=30.0)
            if inbox is not None:
                inbox.close()
            elif variant == "queue":
                sub.undeclare()
            else:
                sub.undeclare()
                other.close()
        session.close()
    finally:
        if src is not None and src.poll() is None:
            stop(src)
        stop(router)
    rows: dict[str, dict[str, float]] = {}
    for v in variants:
        rows[v] = {
            **percentiles_us(chunks[v]),
            "cpu": float(np.mean(cpu[v])),
            "cpu_per_chunk_us": cpu_s[v] / max(1, len(chunks[v])) * 1e6,
            "received": received[v],
        }
    return rows


def format_gil(rows: dict[str, dict[str, float]]) -> str:
    """The ``gil`` part's table as text."""
    lines = [
        f"{'receiving':<10} {'chunk p50':>10} {'chunk p99':>10} {'max [us]':>9} {'chunks':>7} "
        f"{'cpu':>5} {'cpu/chunk':>10} {'received':>9}"
    ]
    for name, r in rows.items():
        lines.append(
            f"{name:<10} {r['p50_us']:>10.1f} {r['p99_us']:>10.1f} {r['max_us']:>9.0f} "
            f"{int(r['n']):>7} {r['cpu']:>5.0%} {r['cpu_per_chunk_us']:>10.1f} {r['received']:>9}"
        )
    return "\n".join(lines)


def format_rows(rows: dict[str, dict[str, float]]) -> str:
    """The result table as text."""
    lines = [
        f"{'strategy':<18} {'p50 [us]':>9} {'p99 [us]':>9} {'max [us]':>9} {'n':>6} "
        f"{'>2 ms':>6} {'cpu A':>6} {'cpu B':>6}  p50 of each block [us]"
    ]
    for name, r in rows.items():
        line = (
            f"{name:<18} {r['p50_us']:>9.1f} {r['p99_us']:>9.1f} {r['max_us']:>9.0f} "
            f"{int(r['n']):>6}"
        )
        if "over_2ms" in r:
            blocks = " ".join(f"{x:.0f}" for x in r["block_p50_us"])
            line += f" {r['over_2ms']:>6} {r['cpu_a']:>6.0%} {r['cpu_b']:>6.0%}  {blocks}"
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (1000 trips each)")
    parser.add_argument("--trips", type=int, default=None, help="timed trips per strategy")
    parser.add_argument(
        "--strategies",
        default=",".join(STRATEGIES),
        help=f"comma-separated, from {', '.join(STRATEGIES)}",
    )
    parser.add_argument("--part", default="trips,gil", help="trips, gil (default both)")
    parser.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--publish", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--schedule", help=argparse.SUPPRESS)
    parser.add_argument("--duration", type=float, default=4.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo:
        return echo(args.endpoint, args.schedule.split(","), args.trips)
    if args.publish:
        return publish(args.endpoint, 1000.0, args.duration)
    parts = [p for p in args.part.split(",") if p]
    if unknown_parts := set(parts) - {"trips", "gil"}:
        parser.error(f"unknown part {', '.join(sorted(unknown_parts))}")
    strategies = tuple(s for s in args.strategies.split(",") if s)
    unknown = [s for s in strategies if s not in STRATEGIES]
    if unknown:
        parser.error(f"unknown strategy {', '.join(unknown)}; allowed: {', '.join(STRATEGIES)}")
    trips = args.trips or (1000 if args.quick else 5000)
    blocks = 2 if args.quick else 5
    print(
        f"bench_roundtrip: {trips} trips per strategy in {blocks} blocks, "
        f"load average {load_average()}",
        flush=True,
    )
    set_timer_slack_ns(1)  # as every service loop (common/process.py)
    load = OtherLoad().start()
    if "trips" in parts:
        rows = run(trips, blocks, strategies)
        print(format_rows(rows))
    if "gil" in parts:
        duration = 2.0 if args.quick else 4.0
        print(
            f"\ngil: ~200 µs chunks of Python work beside a 1 kHz stream, {blocks} blocks of "
            f"{duration - 0.5:g} s per variant"
        )
        print(format_gil(gil(duration, blocks)))
    print(load.text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
