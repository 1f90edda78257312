"""The recorder service: everything of ``comply/<robot>`` into one Rerun recording per episode.

- Subscribes to ``Keys.observed`` (every key but the 1 kHz loop's ``state`` and ``command``,
  whose payloads come in the bridge's log, ``common.bridge_log``) with a bounded Zenoh ring (no
  Python callback on Zenoh's threads) read by a thread of its own (``inbox.py``); the loop
  sleeps until samples come or periodic work is due, and decodes every payload once: the rows
  of each batch (``state_batch``, ``command_batch``, ``telemetry_batch``), State, Command and
  Telemetry into rows of their type's columns (``columns.py``), the others with
  ``decode_any``. A rejected payload is counted (by reason and by key) and recording goes on.
- An episode's recording opens at the sim's ``EpisodeEvent`` "start" (its id derived from it,
  ``recording_id.py``) and closes at its "end" (after ``linger_s`` for late samples), at the
  next "start", or on SIGINT / SIGTERM.
- While it is open, every ``segment_s`` of wall time what was logged goes to disk as one more
  complete .rrd segment (``segments.py``), and ``recording.json`` is updated with the counts
  (``"end": null``): a recorder killed with SIGKILL loses at most the last ``segment_s`` (and
  one flush). The segments are joined into ``<out>/<run>/recording.rrd`` as they come (by a
  process of their own), completed at the close; ``recording.json`` then gets its final counts
  and the lag of the recorded samples.
- A recorder that cannot write (full disk, read-only folder, any OSError) goes on recording
  in memory and counting what it could not write; it prints ``RECORDER_ERROR {json}`` when
  writing starts failing and, at exit, ``RECORDER {json}`` with every recording's outcome.
  Its exit code stays 0: a recorder that exits would end the episode.
- A restarted recorder (no "start" seen; states flow) continues the recording of its run
  folder if that one never closed and its states go on: same recording id, new segments after
  the old ones. Other states are recorded after ``late_start_s`` as before.
- Messages are batched per type and mapped (``mapping.py``) every ``flush_s`` (by default at
  each segment); each entity is sent with one ``send_columns`` per flush, which keeps up with
  1 kHz State, Telemetry and Command.

The services never import rerun: only this package does.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import shutil
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.config import load_table, with_options
from common.errors import ComplyError
from common.messages import (
    MESSAGE_TYPES,
    DecodeStats,
    EpisodeEvent,
    InvalidMessage,
    Message,
    Mode,
    Reason,
    Row,
    State,
    batch_rows,
    decode_row,
    row_of,
)
from common.process import add_common_arguments, setup_logging, start_service
from common.robot import scenario_robot
from common.samples import Reservoir
from common.transport import declare_alive
from services.recorder.blueprint import blueprint
from services.recorder.columns import ROW_TAGS, Block, RowBuffer, field_index, message_of
from services.recorder.config import RecorderConfig
from services.recorder.inbox import KeyedInbox
from services.recorder.layout import RECORDING, SEGMENTS, SUMMARY, os_error_text
from services.recorder.mapping import (
    MAPPINGS,
    MapContext,
    keep_new,
    mapping_for,
    styles,
)
from services.recorder.recording_id import recording_id, run_dir, safe_name, wall_stamp
from services.recorder.scene import ArmScene
from services.recorder.sink import RecordingSink
from services.recorder.viewer import spawn_viewer

STOP_CHECK_S = 0.2  # longest sleep of the loop: how soon it sees SIGINT / SIGTERM [s]
PACE_S = 0.05
"""While samples flow, the loop takes them at most this often (``inbox.KeyedInbox``) [s]:
each wake costs about as much as a few messages, and nothing here needs a sample sooner."""
VIEWER_FLUSH_S = 0.1
"""Default ``--flush-s`` when streaming to a viewer (``--connect``, ``--spawn``) [s]."""

MAX_JUMP_TICKS = 10_000
"""A message whose tick (a mode's effective tick) is this far past the newest state seen is
refused as from the future (counted), so a forged far-future tick never lands on the
timeline; a state that goes back starts a new timeline."""
MAX_DRAIN = 4096  # samples handled per loop iteration, so that a backlog does not delay a flush
_TICK = {tag: field_index(MESSAGE_TYPES[tag], "tick") for tag in ROW_TAGS}  # in a Row
LAG_TAGS = ("state", "telemetry")  # messages whose lag the recorder reports
TRIM_S = 5.0
"""Every this long [s] the loop hands the heap's free pages back to the OS (``malloc_trim``):
the allocations of Rerun's and Zenoh's threads, spread over glibc's per-thread arenas, otherwise
fragment them and the resident memory creeps up by ~2 MB a minute at 1 kHz
(``bench/bench_recorder_memory.py``). A trim takes some 10-40 ms."""


def _malloc_trim() -> None:
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


@dataclass
class SeqGaps:
    """Missing sequence numbers per message type: samples lost before the recorder saw them."""

    last: dict[str, int] = field(default_factory=dict)
    gaps: Counter = field(default_factory=Counter)

    def see(self, msg: Message) -> None:
        """Account for one decoded message."""
        self.see_seq(msg.TAG, msg.seq)

    def see_seq(self, tag: str, seq: int) -> None:
        """Account for message ``seq`` of type ``tag``."""
        prev = self.last.get(tag)
        if prev is not None and seq > prev + 1:
            self.gaps[tag] += seq - prev - 1
        if prev is None or seq > prev or seq < prev - 1000:
            self.last[tag] = seq  # (a much smaller seq: the publisher restarted)


class Episode:
    """One open recording and what it has counted."""

    def __init__(self, sink, ctx: MapContext, info: dict, folder: Path, lag_samples: int):
        self.sink = sink
        self.ctx = ctx
        self.info = info
        self.folder = folder
        self.final = folder / RECORDING
        self.pending: dict[str, list[Message] | RowBuffer] = {}  # rows for ROW_TAGS
        self.stats = DecodeStats()
        self.rejected_keys: Counter[str] = Counter()
        self.seq = SeqGaps()
        self.kept: Counter[str] = Counter()  # messages recorded per type
        self.lags_s = Reservoir(lag_samples)
        self.mapping_errors: Counter[str] = Counter()
        self.close_at: float | None = None  # monotonic time to close after the "end" event
        self.segment_at = 0.0  # monotonic time of the last segment
        self.last_tick = -1  # newest state tick seen
        self.restarts = 0  # recorders before this one that wrote this recording
        self.earlier: dict = {}  # what they counted (their recording.json), added to ours
        self.error: str | None = None  # the first write error
        self.write_failures = 0
        self.failing = False  # the last write failed (a new failure is reported)


def print_line(tag: str, payload: dict) -> None:
    """``<tag> <json>`` on stdout (the launcher reads the recorder's lines)."""
    print(f"{tag} {json.dumps(payload)}", file=sys.stdout, flush=True)


class Recorder:
    """Routes decoded messages into episode recordings; no Zenoh here (the loop feeds it).

    open_sink: ``(recording_id, path, name, properties, start_wall_s) -> sink``: a
        :class:`~services.recorder.sink.RecordingSink` for ``path`` (``recording.rrd``), or a
        stand-in in tests with ``send_all``, ``close``, ``rows`` and ``path``; one without
        ``write_segment`` leaves the file to its ``close``.
    scene: the arm's :class:`~services.recorder.scene.ArmScene` (None: no 3-D arm).
    scenario: the scenario, when known (surface shape, obstacles; the run folder a restarted
        recorder continues).
    report: ``(tag, payload)`` of the ``RECORDER_ERROR`` lines (default: printed on stdout).
    """

    def __init__(
        self, config: RecorderConfig, open_sink, log, scene=None, scenario=None, report=print_line
    ):
        self.config = config
        self.open_sink = open_sink
        self.log = log
        self.scene = scene
        self.scenario = scenario
        self.report = report
        self.stats = DecodeStats()  # over the recorder's whole life
        self.newest_state_tick: int | None = None  # the bridge's clock, as far as seen
        self.waiting: deque[Message] = deque(maxlen=config.max_waiting)
        self.first_state_wall: float | None = None
        self.episode: Episode | None = None
        self.next_flush = 0.0
        self.last_flush = 0.0
        self.recordings: list[dict] = []  # the outcome of every closed recording

    # -- input ---------------------------------------------------------------------------------

    def handle(self, key: str, payload: bytes, now: float) -> None:
        """One payload from ``key`` at monotonic time ``now`` [s]: one message, or each row of
        a batch (none of a batch that is not well-formed)."""
        try:
            rows = batch_rows(payload)
        except InvalidMessage as e:
            self._reject(key, e)
            return
        for row in rows:
            self._handle_one(key, row, now)

    def _handle_one(self, key: str, payload: bytes, now: float) -> None:
        try:
            msg = decode_row(payload, ROW_TAGS)
        except InvalidMessage as e:
            self._reject(key, e)
            return
        if type(msg) is Row:
            self._handle_row(key, msg, now)
            return
        tick = msg.effective_tick if isinstance(msg, Mode) else getattr(msg, "tick", None)
        newest = self.newest_state_tick
        if tick is not None and newest is not None and tick > newest + MAX_JUMP_TICKS:
            self._reject(key, _future(msg.TAG, tick, newest))
            return
        self.stats.ok += 1
        if isinstance(msg, State):
            self.newest_state_tick = msg.tick  # a tick that goes back: a new timeline
        if isinstance(msg, EpisodeEvent) and msg.event == "start":
            self.newest_state_tick = msg.tick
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

    def _handle_row(self, key: str, row: Row, now: float) -> None:
        """:meth:`handle` of a State, Command or Telemetry: its row goes to its type's buffer."""
        cls, values = row
        tag = cls.TAG
        tick = values[_TICK[tag]]
        newest = self.newest_state_tick
        if newest is not None and tick > newest + MAX_JUMP_TICKS:
            self._reject(key, _future(tag, tick, newest))
            return
        self.stats.ok += 1
        if tag == "state":
            self.newest_state_tick = tick  # a tick that goes back: a new timeline
        ep = self.episode
        if ep is None:
            self.waiting.append(message_of(row))
            if tag == "state" and self.first_state_wall is None:
                self.first_state_wall = now
            return
        ep.stats.ok += 1
        ep.seq.see_seq(tag, values[0])
        if tag == "state" and tick > ep.last_tick:
            ep.last_tick = tick
        buffer = ep.pending.get(tag)
        if buffer is None:
            buffer = ep.pending[tag] = RowBuffer(cls)
        buffer.rows.append(values)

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
        if msg.TAG == "state":
            ep.last_tick = max(ep.last_tick, msg.tick)
        if msg.TAG in ROW_TAGS:
            buffer = ep.pending.get(msg.TAG)
            if buffer is None:
                buffer = ep.pending[msg.TAG] = RowBuffer(type(msg))
            buffer.rows.append(row_of(msg).values)
        else:
            ep.pending.setdefault(msg.TAG, []).append(msg)

    # -- episodes ------------------------------------------------------------------------------

    def start_episode(self, start: EpisodeEvent | None, now: float) -> None:
        """Open the recording of a new episode (closing any open one), or continue the
        unclosed recording of a killed recorder (no ``start``: see :meth:`_resumable`)."""
        if self.episode is not None:
            self.close_episode("next episode started")
        cfg = self.config
        earlier = None
        if start is not None:
            scenario_name, t0 = start.scenario, start.t_wall
            rid = cfg.recording_id or recording_id(scenario_name, t0)
            name = cfg.run_name or scenario_name
        else:
            first = next((m for m in self.waiting if m.TAG == "state"), None)
            earlier = self._resumable(first)
            if earlier is not None:
                scenario_name, t0 = earlier["episode"], earlier["start_wall"]
                rid, name = earlier["recording_id"], earlier["run"]
                self.log.warning("continuing the unclosed recording %s (a restart)", rid)
            else:
                t0 = first.t_wall if first is not None else time.time()
                scenario_name = "unnamed"
                rid = cfg.recording_id or f"late-{wall_stamp(t0)}"
                name = cfg.run_name or rid
                self.log.warning("states flow but no episode start was seen: recording %s", rid)
        scenario = self.scenario
        if scenario is not None and scenario_name != "unnamed" and scenario.name != scenario_name:
            self.log.warning(
                "episode %r is not the scenario %r the recorder was given: no surface shape",
                scenario_name,
                scenario.name,
            )
            scenario = None
        folder = run_dir(cfg.out_dir, name)
        earlier = self._adopt(folder, rid, earlier)
        info = {
            "application_id": "comply",
            "recording_id": rid,
            "episode": scenario_name,
            "run": safe_name(name),
            "start_wall": t0,
            "end": None,
        }
        sink = self.open_sink(
            rid,
            folder / RECORDING,
            f"{scenario_name} {wall_stamp(t0)}",
            {"episode": scenario_name},
            t0,
        )
        ctx = MapContext(config=cfg.mapping, scenario=scenario, scene=self.scene)
        self.episode = ep = Episode(sink, ctx, info, folder, cfg.lag_samples)
        if earlier is not None:
            self._continue(ep, earlier)
        items = styles()
        if self.scene is not None:
            items += self.scene.statics()
        sink.send_all(items)
        self.log.info("recording %s into %s", rid, ep.final)
        pending = list(self.waiting)
        self.waiting.clear()
        self.first_state_wall = None
        if start is not None:
            pending.append(start)
        for m in pending:
            self._add(ep, m)
        self.next_flush = self.last_flush = ep.segment_at = now
        self._checkpoint(ep)

    def _resumable(self, first: Message | None) -> dict | None:
        """The ``recording.json`` of the recording a restarted recorder should continue.

        That is the one of the run folder this recorder would write (``run_name``, else the
        scenario's name: ``--scenario``) if it never closed (``end`` null), was updated within
        ``resume_within_s`` and the states now flowing are later than its last one (the same
        episode went on; a new one starts at tick 0). None otherwise.
        """
        cfg = self.config
        name = cfg.run_name or (self.scenario.name if self.scenario is not None else None)
        if name is None or first is None:
            return None
        try:
            info = json.loads((run_dir(cfg.out_dir, name) / SUMMARY).read_text())
            checkpoint = info["checkpoint"]
            fresh = time.time() - float(checkpoint["updated_wall"]) <= cfg.resume_within_s
            later = int(first.tick) > int(checkpoint["last_tick"])
            ids = info["recording_id"], info["episode"], info["start_wall"], info["run"]
        except (OSError, ValueError, KeyError, TypeError):
            return None
        if info.get("end") is not None or not fresh or not later:
            return None
        if cfg.recording_id not in (None, ids[0]):
            return None
        return info

    def _adopt(self, folder: Path, rid: str, earlier: dict | None) -> dict | None:
        """Make ``folder`` ready for recording ``rid``; returns what earlier recorders counted
        when it holds an unclosed recording of ``rid`` (continued: its segments are kept).

        For a new recording, segments of another one that never closed are moved to
        ``interrupted/<its id>/`` (not mixed into this one; ``comply recover`` joins them
        there), and the ``recording.rrd`` of an earlier run is removed: this run replaces it
        (it would otherwise hide this run's segments if this recorder were killed).
        """
        segs = folder / SEGMENTS
        if segs.is_dir() or earlier is None:
            try:
                earlier = json.loads((folder / SUMMARY).read_text())
            except (OSError, ValueError):
                earlier = {}
        if earlier.get("end", "") is None and earlier.get("recording_id") == rid:
            return earlier
        try:
            if segs.is_dir() and earlier.get("end") is not None:  # joined, not yet removed
                shutil.rmtree(segs)
            elif segs.is_dir():
                old = earlier.get("recording_id") or f"unknown-{wall_stamp(time.time())}"
                aside = folder / "interrupted" / safe_name(str(old))
                aside.mkdir(parents=True, exist_ok=True)
                os.replace(segs, aside / SEGMENTS)
                if (folder / SUMMARY).is_file():
                    os.replace(folder / SUMMARY, aside / SUMMARY)
                self.log.warning("moved the unclosed recording %s aside to %s", old, aside)
            (folder / RECORDING).unlink(missing_ok=True)
        except OSError as exc:
            self.log.error("could not clear %s for the new recording: %s", folder, exc)
        return None

    def _continue(self, ep: Episode, earlier: dict) -> None:
        """Start the counts of ``ep`` from those of the recorders before it."""
        ep.restarts = int(earlier.get("restarts", 0)) + 1
        ep.earlier = earlier
        ep.kept.update(earlier.get("messages", {}))
        ep.ctx.repeats.update(earlier.get("repeats", {}))
        ep.seq.gaps.update(earlier.get("seq_gaps", {}))
        ep.seq.last.update(earlier.get("checkpoint", {}).get("seq_last", {}))
        ep.last_tick = int(earlier.get("checkpoint", {}).get("last_tick", -1))
        decode = earlier.get("decode", {})
        ep.stats.ok = int(decode.get("ok", 0))
        for reason, n in decode.get("rejected", {}).items():
            try:
                ep.stats.rejected[Reason(reason)] += int(n)
            except ValueError:
                pass
        ep.rejected_keys.update(earlier.get("rejected_by_key", {}))
        ep.mapping_errors.update(earlier.get("mapping_errors", {}))
        ep.ctx.generic_seen.update(earlier.get("generic_types", []))
        for entity, n in earlier.get("rows", {}).items():
            ep.sink.rows[entity] = ep.sink.rows.get(entity, 0) + int(n)
        if hasattr(ep.sink, "rows_lost"):
            ep.sink.rows_lost.update(earlier.get("rows_lost", {}))
        ep.write_failures = int(earlier.get("write_failures", 0))
        ep.error = earlier.get("write_error")

    def close_episode(self, end: str) -> Path | None:
        """Flush, write the last segment, join them into the file and write
        ``recording.json``; returns the .rrd path (written or not: see ``recordings``)."""
        ep = self.episode
        if ep is None:
            return None
        self.flush(time.monotonic())
        self._write_segment(ep)
        self.episode = None
        if ep.info["end"] is None:
            ep.info["end"] = end
        try:
            error = ep.sink.close()
        except Exception as exc:  # the file is lost, the recorder goes on
            error = f"closing {ep.final} failed: {exc}"
        if error:
            self._write_failed(ep, error)
        summary = self.summary(ep)
        self._write_json(ep, summary)
        outcome = {
            "episode": ep.info["episode"],
            "recording_id": ep.info["recording_id"],
            "path": str(ep.final),
            "ok": ep.error is None,
            "error": ep.error,
            "write_failures": ep.write_failures,
            "rows_lost": sum(summary["rows_lost"].values()),
        }
        self.recordings.append(outcome)
        log = self.log.info if outcome["ok"] else self.log.error
        log(
            "closed %s (%s): %d states, %d telemetry, %d rejected%s",
            ep.final,
            ep.info["end"],
            ep.kept["state"],
            ep.kept["telemetry"],
            ep.stats.total_rejected,
            "" if outcome["ok"] else f"; NOT complete: {ep.error}",
        )
        return ep.final

    def summary(self, ep: Episode, lag: bool = True) -> dict:
        """What ``recording.json`` holds about one episode (``lag`` False: no lag figures)."""
        lags = ep.lags_s.sample() * 1e3 if lag else np.zeros(0)
        lag_ms = (
            {
                "p50": round(float(np.percentile(lags, 50)), 3),
                "p99": round(float(np.percentile(lags, 99)), 3),
                "max": round(ep.lags_s.max * 1e3, 3),
                "n": int(ep.lags_s.n),
            }
            if lags.size
            else None
        )
        sink = ep.sink
        return {
            **ep.info,
            "file": RECORDING,
            "messages": dict(sorted(ep.kept.items())),
            "repeats": dict(sorted(ep.ctx.repeats.items())),
            "seq_gaps": dict(sorted(ep.seq.gaps.items())),
            "decode": ep.stats.as_dict(),
            "rejected_by_key": dict(sorted(ep.rejected_keys.items())),
            "mapping_errors": dict(sorted(ep.mapping_errors.items())),
            "generic_types": sorted(ep.ctx.generic_seen),
            "lag_ms": lag_ms,
            "rows": dict(sorted(sink.rows.items())),
            "rows_lost": dict(sorted(getattr(sink, "rows_lost", {}).items())),
            "segments": int(ep.earlier.get("segments", 0)) + getattr(sink, "written", 0),
            "write_failures": ep.write_failures,
            "write_error": ep.error,
            "restarts": ep.restarts,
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
                items = pending[tag]
                if isinstance(items, RowBuffer):
                    items = items.block()
                msgs = keep_new(mapping, items, ep.ctx)
                if not len(msgs):
                    continue
                ep.kept[tag] += len(msgs)
                ep.sink.send_all(mapping.fn(msgs, ep.ctx))
            except Exception as exc:  # a mapping bug must not stop the recording
                ep.mapping_errors[tag] += 1
                if ep.mapping_errors[tag] <= 3:
                    self.log.exception("mapping %s failed: %s", tag, exc)
                continue
            if tag in LAG_TAGS:
                t_wall = (
                    msgs["t_wall"]
                    if isinstance(msgs, Block)
                    else np.fromiter((m.t_wall for m in msgs), float, len(msgs))
                )
                ep.lags_s.add(wall - t_wall)

    def due(self) -> float:
        """Monotonic time [s] at which :meth:`poll` has work next, with no more messages
        coming (``inf``: none until one comes): the loop sleeps until then."""
        cfg = self.config
        ep = self.episode
        if ep is None:
            if self.first_state_wall is None:
                return math.inf
            return self.first_state_wall + cfg.late_start_s
        due = ep.segment_at + cfg.segment_s
        if ep.pending:
            most = max(len(v) for v in ep.pending.values())
            flush = self.next_flush
            if most < cfg.min_rows:
                flush = max(flush, self.last_flush + cfg.max_flush_s)
            due = min(due, flush)
        if ep.close_at is not None:
            due = min(due, ep.close_at)
        return due

    def poll(self, now: float) -> None:
        """Periodic work: flush when due, a segment every ``segment_s``, close after the end's
        linger, start late."""
        ep = self.episode
        if now >= self.next_flush and ep is not None:
            most = max((len(v) for v in ep.pending.values()), default=0)
            if most >= self.config.min_rows or now - self.last_flush >= self.config.max_flush_s:
                self.flush(now)
        if ep is not None and now - ep.segment_at >= self.config.segment_s:
            self.flush(now)
            self._write_segment(ep)
            ep.segment_at = now
            self._checkpoint(ep)
        if ep is not None and ep.close_at is not None and now >= ep.close_at:
            self.close_episode("end")
        if (
            self.episode is None
            and self.first_state_wall is not None
            and now - self.first_state_wall >= self.config.late_start_s
        ):
            self.start_episode(None, now)

    def _write_segment(self, ep: Episode) -> None:
        write = getattr(ep.sink, "write_segment", None)
        if write is None:
            return
        written = ep.sink.written
        error = write()
        if error is not None:
            self._write_failed(ep, error)
        elif ep.sink.written > written and ep.failing:
            ep.failing = False
            self.log.warning("writing %s works again", ep.final)

    def _checkpoint(self, ep: Episode) -> None:
        """``recording.json`` of the open recording: the counts so far, ``end`` null, and what
        a restarted recorder needs to continue it."""
        summary = self.summary(ep, lag=False)
        summary["end"] = None
        summary["checkpoint"] = {
            "updated_wall": time.time(),
            "last_tick": ep.last_tick,
            "seq_last": dict(ep.seq.last),
            "pid": os.getpid(),
        }
        self._write_json(ep, summary)

    def _write_json(self, ep: Episode, summary: dict) -> None:
        path = ep.folder / SUMMARY
        tmp = ep.folder / (SUMMARY + ".part")
        try:
            ep.folder.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(summary, indent=2) + "\n")
            os.replace(tmp, path)
        except OSError as exc:
            self._write_failed(ep, os_error_text(exc, tmp))

    def _write_failed(self, ep: Episode, error: str) -> None:
        """Count a failed write; report it (``RECORDER_ERROR``) when writing starts failing."""
        ep.write_failures += 1
        ep.error = ep.error or error
        if ep.failing:
            return
        ep.failing = True
        payload = {"episode": ep.info["episode"], "path": str(ep.final), "error": error}
        self.report("RECORDER_ERROR", payload)
        self.log.error("%s (recording goes on in memory; what is not written is counted)", error)

    def outcome(self) -> dict:
        """The ``RECORDER`` summary line: messages and every recording's outcome."""
        return {
            "decoded": self.stats.ok,
            "rejected": self.stats.total_rejected,
            "recordings": self.recordings,
        }


# --------------------------------------------------------------------------- the process


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply recorder``."""
    parser.add_argument(
        "--out", default=None, help="runs folder (default [recorder] out_dir, runs)"
    )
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
        "--scene-hz",
        type=float,
        default=None,
        help="rate of the 3-D scene [Hz] (default [recorder.mapping] scene_hz, 30)",
    )
    parser.add_argument(
        "--flush-s",
        type=float,
        default=None,
        help=f"batching period [s] (default: each segment, {RecorderConfig.segment_s:g} s; "
        f"{VIEWER_FLUSH_S:g} s with --connect / --spawn)",
    )
    add_common_arguments(parser)


def _config(args: argparse.Namespace, grpc_url: str | None) -> RecorderConfig:
    """Table ``[recorder]`` of ``--config`` (or the defaults), then the options given."""
    config = load_table(RecorderConfig, args.config, "recorder")
    flush_s = args.flush_s
    if flush_s is None and grpc_url:
        flush_s = VIEWER_FLUSH_S
    mapping = with_options(config.mapping, "recorder.mapping", scene_hz=args.scene_hz)
    return with_options(
        config,
        "recorder",
        out_dir=None if args.out is None else Path(args.out),
        run_name=args.run_name,
        recording_id=args.recording_id,
        grpc_url=grpc_url,
        flush_s=flush_s,
        mapping=None if mapping is config.mapping else mapping,
    )


def main(args: argparse.Namespace) -> int:
    """Record every episode until SIGINT / SIGTERM."""
    try:  # a bad config is named before anything connects
        config = _config(args, args.connect)
    except ComplyError as exc:
        setup_logging("recorder").error("%s", exc)
        return 2
    started = start_service("recorder", args)
    if started is None:
        return 2
    log, stop, session, keys, scenario = started
    try:
        if args.spawn:
            config = _config(args, spawn_viewer())
        scene = ArmScene(scenario_robot(scenario)) if scenario is not None else ArmScene()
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
    inbox = KeyedInbox(session, keys.observed, config.ring_capacity, PACE_S)
    token = None
    try:
        token = declare_alive(session, keys, "recorder")
        log.info("recording %s into %s", keys.observed, config.out_dir)
        now = time.monotonic()
        next_trim = now + TRIM_S
        while not stop:
            # Sleep until samples come, the next periodic work or the next look at the stop
            # flag: no polling.
            wait_s = min(recorder.due(), next_trim) - now
            batch = inbox.wait(min(max(wait_s, 0.0), STOP_CHECK_S), MAX_DRAIN)
            now = time.monotonic()
            for key, payload in batch:
                recorder.handle(key, payload, now)
            recorder.poll(now)
            if now >= next_trim:
                _malloc_trim()
                next_trim = now + TRIM_S
        # Stopping: take what is still arriving (the end of an episode) until it is quiet.
        quiet_since = deadline = time.monotonic()
        deadline += 2.0
        while time.monotonic() < deadline and time.monotonic() - quiet_since < 0.2:
            batch = inbox.wait(0.05, MAX_DRAIN)
            now = time.monotonic()
            for key, payload in batch:
                recorder.handle(key, payload, now)
            if batch:
                quiet_since = now
        recorder.close_episode("stopped")
    finally:
        if token is not None:
            token.undeclare()
        inbox.close()
        session.close()
        print_line("RECORDER", recorder.outcome())
    log.info("decoded %d messages, rejected %d", recorder.stats.ok, recorder.stats.total_rejected)
    return 0


def _future(tag: str, tick: int, newest: int) -> InvalidMessage:
    return InvalidMessage(
        Reason.FUTURE,
        f"{tag}: tick {tick} is more than {MAX_JUMP_TICKS} ticks past the newest state ({newest})",
    )
