"""The recorder service: everything on ``comply/<robot>/**`` into one Rerun recording per episode.

- Subscribes to ``Keys.all`` with a bounded Zenoh ring (no Python callback on Zenoh's threads),
  drains it in the loop and decodes every payload with ``decode_any``; a rejected payload is
  counted (by reason and by key) and recording goes on.
- An episode's recording opens at the sim's ``EpisodeEvent`` "start" (its id derived from it,
  ``recording_id.py``) and closes at its "end" (after ``linger_s`` for late samples), at the
  next "start", or on SIGINT / SIGTERM: the file ``<out>/<run>/recording.rrd`` is then flushed,
  its footer written and renamed from ``recording.rrd.part``, so a ``recording.rrd`` is always
  complete. ``recording.json`` beside it has the counts (rows per entity, repeats, rejects,
  sequence gaps) and the lag of the recorded samples behind their publication.
- Messages are batched per type and mapped (``mapping.py``) every ``flush_s``; each entity is
  sent with one ``send_columns`` per flush, which keeps up with 1 kHz State and Telemetry.
- A recorder that joins while states already flow, without a "start", records anyway after
  ``late_start_s``.

The services never import rerun: only this package does.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from common.messages import DecodeStats, EpisodeEvent, InvalidMessage, Message, decode_any
from common.transport import declare_alive
from services.common_loop import add_common_arguments, start_service
from services.recorder.mapping import (
    MAPPINGS,
    MapContext,
    MappingConfig,
    keep_new,
    mapping_for,
    styles,
)
from services.recorder.recording_id import recording_id, run_dir, safe_name, wall_stamp

IDLE_S = 0.002  # sleep of the loop when nothing arrived [s]
MAX_DRAIN = 4096  # payloads taken from the ring per loop iteration, so flushes stay on time
LAG_TAGS = ("state", "telemetry")  # messages whose lag the recorder reports


@dataclass(frozen=True)
class RecorderConfig:
    """How the recorder records.

    out_dir: runs are written to ``<out_dir>/<run>/recording.rrd``.
    run_name: the run folder; None = the episode's scenario name (a new run of the same
        scenario replaces the old one, as ``comply demo`` does with its evaluation).
    recording_id: Rerun recording id to use instead of the one derived from the episode.
    grpc_url: also stream every recording to this Rerun viewer, or None.
    mapping: sampling of what is logged (scene rate, ...).
    flush_s: batching period: every entity is sent at most once per period [s].
    min_rows: a flush waits until some type has this many new messages, or ``max_flush_s``
        passed: in a lockstep episode slower than real time, chunks stay as large as at 1 kHz
        realtime (fewer, larger chunks make a smaller file).
    max_flush_s: longest time between two flushes [s].
    linger_s: after the episode's "end", keep recording late samples this long [s].
    late_start_s: with no "start" event, begin recording once states flowed this long [s].
    ring_capacity: payloads the Zenoh ring holds between two drains (1 kHz state, telemetry
        and command are 3000/s: 65536 is 20 s of backlog).
    max_waiting: messages kept while no recording is open (before the "start" event).
    """

    out_dir: Path = Path("runs")
    run_name: str | None = None
    recording_id: str | None = None
    grpc_url: str | None = None
    mapping: MappingConfig = field(default_factory=MappingConfig)
    flush_s: float = 0.1
    min_rows: int = 100
    max_flush_s: float = 1.0
    linger_s: float = 0.5
    late_start_s: float = 2.0
    ring_capacity: int = 1 << 16
    max_waiting: int = 200_000


@dataclass
class SeqGaps:
    """Missing sequence numbers per message type: samples lost before the recorder saw them."""

    last: dict[str, int] = field(default_factory=dict)
    gaps: Counter = field(default_factory=Counter)

    def see(self, msg: Message) -> None:
        """Account for one decoded message."""
        tag = msg.TAG
        prev = self.last.get(tag)
        if prev is not None and msg.seq > prev + 1:
            self.gaps[tag] += msg.seq - prev - 1
        if prev is None or msg.seq > prev or msg.seq < prev - 1000:
            self.last[tag] = msg.seq  # (a much smaller seq: the publisher restarted)


class Episode:
    """One open recording and what it has counted."""

    def __init__(self, sink, ctx: MapContext, info: dict, folder: Path) -> None:
        self.sink = sink
        self.ctx = ctx
        self.info = info
        self.folder = folder
        self.pending: dict[str, list[Message]] = {}
        self.stats = DecodeStats()
        self.rejected_keys: Counter[str] = Counter()
        self.seq = SeqGaps()
        self.kept: Counter[str] = Counter()  # messages recorded per type
        self.lags_s: list[np.ndarray] = []
        self.mapping_errors: Counter[str] = Counter()
        self.close_at: float | None = None  # monotonic time to close after the "end" event


class Recorder:
    """Routes decoded messages into episode recordings; no Zenoh here (the loop feeds it).

    open_sink: ``(recording_id, path, name, properties, start_wall_s) -> sink`` (a
        :class:`~services.recorder.sink.RecordingSink`, or a fake in tests).
    scene: the arm's :class:`~services.recorder.scene.ArmScene` (None: no 3-D arm).
    scenario: the scenario, when known (surface shape, obstacles).
    """

    def __init__(self, config: RecorderConfig, open_sink, log, scene=None, scenario=None):
        self.config = config
        self.open_sink = open_sink
        self.log = log
        self.scene = scene
        self.scenario = scenario
        self.stats = DecodeStats()  # over the recorder's whole life
        self.waiting: deque[Message] = deque(maxlen=config.max_waiting)
        self.first_state_wall: float | None = None
        self.episode: Episode | None = None
        self.next_flush = 0.0
        self.last_flush = 0.0

    # -- input ---------------------------------------------------------------------------------

    def handle(self, key: str, payload: bytes, now: float) -> None:
        """One payload from ``key`` at monotonic time ``now`` [s]."""
        try:
            msg = decode_any(payload)
        except InvalidMessage as e:
            self._reject(key, e)
            return
        self.stats.ok += 1
        if isinstance(msg, EpisodeEvent) and msg.event == "start":
            self.start_episode(msg, now)  # records the start event itself
            return
        ep = self.episode
        if ep is None:
            self.waiting.append(msg)
            if msg.TAG == "state" and self.first_state_wall is None:
                self.first_state_wall = now
            return
        self._add(ep, msg)
        if isinstance(msg, EpisodeEvent) and msg.event == "end":
            ep.info["end"] = msg.detail or "end"
            ep.close_at = now + self.config.linger_s

    def _reject(self, key: str, error: InvalidMessage) -> None:
        self.stats.count_rejected(error)
        if self.episode is not None:
            self.episode.stats.count_rejected(error)
            self.episode.rejected_keys[key] += 1
        n = self.stats.total_rejected
        if n <= 3 or n % 1000 == 0:
            self.log.warning("rejected payload on %s (%d so far): %s", key, n, error)

    def _add(self, ep: Episode, msg: Message) -> None:
        ep.stats.ok += 1
        ep.seq.see(msg)
        ep.pending.setdefault(msg.TAG, []).append(msg)

    # -- episodes ------------------------------------------------------------------------------

    def start_episode(self, start: EpisodeEvent | None, now: float) -> None:
        """Open the recording of a new episode (closing any open one)."""
        if self.episode is not None:
            self.close_episode("next episode started")
        cfg = self.config
        if start is not None:
            scenario_name, t0 = start.scenario, start.t_wall
            rid = cfg.recording_id or recording_id(scenario_name, t0)
        else:
            first = next((m for m in self.waiting if m.TAG == "state"), None)
            t0 = first.t_wall if first is not None else time.time()
            scenario_name = "unnamed"
            rid = cfg.recording_id or f"late-{wall_stamp(t0)}"
            self.log.warning("states flow but no episode start was seen: recording %s", rid)
        scenario = self.scenario
        if scenario is not None and start is not None and scenario.name != scenario_name:
            self.log.warning(
                "episode %r is not the scenario %r the recorder was given: no surface shape",
                scenario_name,
                scenario.name,
            )
            scenario = None
        name = cfg.run_name or (scenario_name if start is not None else rid)
        folder = run_dir(cfg.out_dir, name)
        path = folder / "recording.rrd.part"
        info = {
            "application_id": "comply",
            "recording_id": rid,
            "episode": scenario_name,
            "run": safe_name(name),
            "start_wall": t0,
            "end": None,
        }
        sink = self.open_sink(
            rid, path, f"{scenario_name} {wall_stamp(t0)}", {"episode": scenario_name}, t0
        )
        ctx = MapContext(config=cfg.mapping, scenario=scenario, scene=self.scene)
        self.episode = ep = Episode(sink, ctx, info, folder)
        items = styles()
        if self.scene is not None:
            items += self.scene.statics()
        sink.send_all(items)
        self.log.info("recording %s into %s", rid, folder / "recording.rrd")
        pending = list(self.waiting)
        self.waiting.clear()
        self.first_state_wall = None
        if start is not None:
            pending.append(start)
        for m in pending:
            self._add(ep, m)
        self.next_flush = self.last_flush = now

    def close_episode(self, end: str) -> Path | None:
        """Flush, finish the file and write ``recording.json``; returns the .rrd path."""
        ep = self.episode
        if ep is None:
            return None
        self.flush(time.monotonic())
        self.episode = None
        if ep.info["end"] is None:
            ep.info["end"] = end
        summary = self.summary(ep)
        ep.sink.close()
        final = ep.folder / "recording.rrd"
        os.replace(ep.sink.path, final)
        tmp = ep.folder / "recording.json.part"
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(tmp, ep.folder / "recording.json")
        self.log.info(
            "closed %s (%s): %d states, %d telemetry, %d rejected",
            final,
            ep.info["end"],
            ep.kept["state"],
            ep.kept["telemetry"],
            ep.stats.total_rejected,
        )
        return final

    def summary(self, ep: Episode) -> dict:
        """What ``recording.json`` holds about one episode."""
        lags = np.concatenate(ep.lags_s) * 1e3 if ep.lags_s else np.zeros(0)
        lag = (
            {
                "p50": round(float(np.percentile(lags, 50)), 3),
                "p99": round(float(np.percentile(lags, 99)), 3),
                "max": round(float(lags.max()), 3),
                "n": int(lags.size),
            }
            if lags.size
            else None
        )
        return {
            **ep.info,
            "file": "recording.rrd",
            "messages": dict(sorted(ep.kept.items())),
            "repeats": dict(sorted(ep.ctx.repeats.items())),
            "seq_gaps": dict(sorted(ep.seq.gaps.items())),
            "decode": ep.stats.as_dict(),
            "rejected_by_key": dict(sorted(ep.rejected_keys.items())),
            "mapping_errors": dict(sorted(ep.mapping_errors.items())),
            "generic_types": sorted(ep.ctx.generic_seen),
            "lag_ms": lag,
            "rows": dict(sorted(ep.sink.rows.items())),
        }

    # -- output --------------------------------------------------------------------------------

    def flush(self, now: float) -> None:
        """Map and send everything pending of the open episode."""
        ep = self.episode
        self.next_flush = now + self.config.flush_s
        self.last_flush = now
        if ep is None or not ep.pending:
            return
        pending, ep.pending = ep.pending, {}
        order = [t for t in MAPPINGS if t in pending] + [t for t in pending if t not in MAPPINGS]
        wall = time.time()
        for tag in order:
            try:
                mapping = mapping_for(tag)
                msgs = keep_new(mapping, pending[tag], ep.ctx)
                if not msgs:
                    continue
                ep.kept[tag] += len(msgs)
                ep.sink.send_all(mapping.fn(msgs, ep.ctx))
            except Exception as exc:  # a mapping bug must not stop the recording
                ep.mapping_errors[tag] += 1
                if ep.mapping_errors[tag] <= 3:
                    self.log.exception("mapping %s failed: %s", tag, exc)
                continue
            if tag in LAG_TAGS:
                ep.lags_s.append(wall - np.fromiter((m.t_wall for m in msgs), float, len(msgs)))

    def poll(self, now: float) -> None:
        """Periodic work: flush when due, close after the end's linger, start late."""
        ep = self.episode
        if now >= self.next_flush and ep is not None:
            most = max((len(v) for v in ep.pending.values()), default=0)
            if most >= self.config.min_rows or now - self.last_flush >= self.config.max_flush_s:
                self.flush(now)
        if ep is not None and ep.close_at is not None and now >= ep.close_at:
            self.close_episode("end")
        if (
            self.episode is None
            and self.first_state_wall is not None
            and now - self.first_state_wall >= self.config.late_start_s
        ):
            self.start_episode(None, now)


# --------------------------------------------------------------------------- the process


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply recorder``."""
    parser.add_argument("--out", default="runs", help="runs folder (default runs)")
    parser.add_argument(
        "--run-name", default=None, help="run folder under --out (default: the scenario's name)"
    )
    parser.add_argument(
        "--recording-id",
        default=None,
        help="Rerun recording id (default: derived from the episode start, the same everywhere)",
    )
    parser.add_argument(
        "--scenario", default=None, help="scenario TOML: the surface's shape and obstacles in 3-D"
    )
    parser.add_argument(
        "--connect",
        default=None,
        metavar="URL",
        help="also stream to a Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    parser.add_argument(
        "--spawn", action="store_true", help="start a native Rerun viewer and stream to it"
    )
    parser.add_argument(
        "--scene-hz", type=float, default=30.0, help="rate of the 3-D scene [Hz] (default 30)"
    )
    parser.add_argument(
        "--flush-s", type=float, default=0.1, help="batching period [s] (default 0.1)"
    )
    add_common_arguments(parser)


def _config(args: argparse.Namespace, grpc_url: str | None) -> RecorderConfig:
    from common.errors import ConfigError

    if not 1.0 <= args.scene_hz <= 1000.0:
        raise ConfigError(f"--scene-hz = {args.scene_hz}: use a rate in [1, 1000] Hz")
    if not 0.005 <= args.flush_s <= 5.0:
        raise ConfigError(f"--flush-s = {args.flush_s}: use a period in [0.005, 5] s")
    return RecorderConfig(
        out_dir=Path(args.out),
        run_name=args.run_name,
        recording_id=args.recording_id,
        grpc_url=grpc_url,
        mapping=MappingConfig(scene_hz=args.scene_hz),
        flush_s=args.flush_s,
    )


def main(args: argparse.Namespace) -> int:
    """Record every episode until SIGINT / SIGTERM."""
    from common.errors import ComplyError
    from services.recorder.blueprint import blueprint
    from services.recorder.scene import ArmScene
    from services.recorder.sink import RecordingSink
    from services.recorder.viewer import spawn_viewer

    started = start_service("recorder", args)
    if started is None:
        return 2
    log, stop, session, keys, scenario = started
    try:
        grpc_url = spawn_viewer() if args.spawn else args.connect
        config = _config(args, grpc_url)
        scene = ArmScene()
    except ComplyError as exc:
        log.error("%s", exc)
        session.close()
        return 2
    bp = blueprint()

    def open_sink(rid, path, name, properties, start_wall_s):
        return RecordingSink(
            rid, path, bp, config.grpc_url, name, properties | {"robot": keys.robot}, start_wall_s
        )

    recorder = Recorder(config, open_sink, log, scene=scene, scenario=scenario)
    sub = session.declare_subscriber(keys.all, zenoh.handlers.RingChannel(config.ring_capacity))
    token = declare_alive(session, keys, "recorder")
    log.info("recording %s into %s", keys.all, config.out_dir)
    try:
        while not stop:
            n = _drain(sub, recorder, MAX_DRAIN)
            recorder.poll(time.monotonic())
            if n == 0:
                time.sleep(IDLE_S)
        # Stopping: take what is still arriving (the end of an episode) until it is quiet.
        quiet_since = deadline = time.monotonic()
        deadline += 2.0
        while time.monotonic() < deadline and time.monotonic() - quiet_since < 0.2:
            if _drain(sub, recorder, MAX_DRAIN):
                quiet_since = time.monotonic()
            else:
                time.sleep(IDLE_S)
        recorder.close_episode("stopped")
    finally:
        token.undeclare()
        sub.undeclare()
        session.close()
    log.info("decoded %d messages, rejected %d", recorder.stats.ok, recorder.stats.total_rejected)
    return 0


def _drain(sub, recorder: Recorder, limit: int) -> int:
    """Hand up to ``limit`` waiting samples to the recorder; returns how many."""
    n = 0
    now = time.monotonic()
    while n < limit:
        sample = sub.try_recv()
        if sample is None:
            break
        recorder.handle(str(sample.key_expr), sample.payload.to_bytes(), now)
        n += 1
    return n
