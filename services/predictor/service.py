"""The predictor service: telemetry in, one ``Score`` per due tick out, models hot-swapped.

The loop (main thread) takes every waiting telemetry message, oldest first, decodes it
(a malformed one is rejected and counted, never fatal) and feeds the batch to the
:class:`~services.predictor.stream.ScoringStream`, which keeps the tick buffer, decides which
ticks to score and scores them with the served set; each score is published on ``Keys.score``.

The admin thread answers the models queryable (``Keys.models``: list / load / unload /
weights) and runs the ``--watch``; loading and warming up a model happen there, never on the
scoring path. The token ``alive/predictor`` is declared once the configured models are loaded
and warmed up. While the set is empty nothing is published (the supervisor treats missing
scores as fail-safe). At exit a ``PREDICTOR {json}`` summary line is printed.
"""

from __future__ import annotations

import argparse
import json
import threading

import torch
import zenoh

from common.errors import ComplyError
from common.messages import (
    DecodeStats,
    InvalidMessage,
    Reason,
    Telemetry,
    batch_rows,
    decode_values,
)
from common.process import (
    RejectLog,
    add_common_arguments,
    percentiles_us,
    setup_logging,
    start_service,
)
from common.robot import RobotModel, configured_robot
from common.transport import Inbox, declare_alive
from services.predictor import config as predictor_config
from services.predictor.config import PredictorConfig
from services.predictor.hotswap import EMPTY_WARNING, ModelAdmin, load_served
from services.predictor.scorer import ModelSet, schedule_warning
from services.predictor.stream import ScoringStream, telemetry_row

ADMIN_POLL_S = 0.01


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply predictor``."""
    predictor_config.add_arguments(parser)
    parser.add_argument(
        "--description",
        default=None,
        metavar="NAME|TOML",
        help="the robot's description, for the momentum baseline: a shipped name (panda) or a "
        "file (default [robot] description, panda; docs/robots.md)",
    )
    add_common_arguments(parser)


def initial_set(config: PredictorConfig) -> ModelSet:
    """The configured models, loaded and warmed up on a zero window; ModelError if one fails."""
    models = tuple(load_served(config, ref, None) for ref in config.models)
    return ModelSet(models, config.weights or ())


class AdminThread:
    """Answers queries on ``Keys.models`` one at a time and runs the watch, until stopped."""

    def __init__(self, session: zenoh.Session, keys, admin: ModelAdmin, log) -> None:
        self.keys, self.admin, self.log = keys, admin, log
        self.queryable = session.declare_queryable(keys.models)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="predictor-admin", daemon=True)

    def start(self) -> None:
        """Start answering."""
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            query = self.queryable.try_recv()
            if query is None:
                self.admin.maybe_watch()
                self._stop.wait(ADMIN_POLL_S)
                continue
            try:
                payload = query.payload.to_bytes() if query.payload is not None else None
                reply = self.admin.handle(payload)
                query.reply(self.keys.models, reply)
            except Exception:  # a broken query must not end the admin thread
                self.log.exception("models query failed")
            finally:
                query.drop()

    def stop(self) -> None:
        """Stop and undeclare the queryable (waits for a request in progress)."""
        self._stop.set()
        self.thread.join(timeout=10.0)
        self.queryable.undeclare()


def summary(
    stream: ScoringStream, stats: DecodeStats, admin: ModelAdmin, config: PredictorConfig
) -> dict:
    """Figures printed when the service stops."""
    c = stream.counters
    return {
        "models": list(stream.model_set.refs),
        "rate_hz": config.rate_hz,
        "score_every_ticks": stream.every,
        "telemetry": stats.as_dict(),
        "scores_published": c.published,
        "skipped_behind": c.skipped_behind,
        "skipped_gap": c.skipped_gap,
        "nonfinite": c.nonfinite,
        "not_full": c.not_full,
        "no_models": c.no_models,
        "swaps": c.swaps,
        "buffer": stream.buffer.counters(),
        "compute": percentiles_us(list(stream.compute_s)),
        "requests": admin.summary(),
    }


def rows_of(payloads: list[bytes], stats: DecodeStats, reject_log) -> list[bytes]:
    """The telemetry payloads that ``payloads`` carry (each row of a ``telemetry_batch``),
    oldest first; a batch that is not well-formed is counted as one rejected payload."""
    out: list[bytes] = []
    for p in payloads:
        try:
            out.extend(batch_rows(p))
        except InvalidMessage as exc:
            stats.count_rejected(exc)
            reject_log("telemetry", stats)
    return out


def main(args: argparse.Namespace) -> int:
    """Serve scores until SIGINT / SIGTERM."""
    try:  # a bad config is named before anything connects
        config = predictor_config.config_from_args(args)
        description = configured_robot(args.config, args.description)
    except ComplyError as exc:
        setup_logging("predictor").error("%s", exc)
        return 2
    started = start_service("predictor", args)
    if started is None:
        return 2
    log, stop, session, keys = started.log, started.stop, started.session, started.keys
    # One thread: the loop scores one window at a time, and the other core belongs to the
    # 1 kHz controller and sim.
    torch.set_num_threads(1)
    try:
        model_set = initial_set(config)
    except ComplyError as exc:
        log.error("%s", exc)
        session.close()
        return 2
    stream = ScoringStream(config, model_set, log, robot=RobotModel(description))
    stats = DecodeStats()
    inbox = Inbox(session, keys.telemetry, capacity=config.inbox_capacity)
    # Block rather than drop on congestion: the supervisor integrates every score, and a
    # dropped one reads as a missing one (fail-safe). A stall here is caught up within
    # max_lag_ticks.
    pub = session.declare_publisher(
        keys.score, express=True, congestion_control=zenoh.CongestionControl.BLOCK
    )
    admin = ModelAdmin(config, stream, log)
    admin_thread = AdminThread(session, keys, admin, log)
    admin_thread.start()
    token = declare_alive(session, keys, "predictor")
    if model_set.models:
        log.info(
            "serving %s (weights %s) every %d ticks (%.1f Hz) on %s",
            ", ".join(model_set.refs),
            ", ".join(f"{w:.3f}" for w in model_set.weights),
            stream.every,
            config.rate_hz,
            keys.score,
        )
    else:
        log.warning("no model configured: %s", EMPTY_WARNING)
    for m in model_set.models:
        if warning := schedule_warning(m, stream.every):
            log.warning("%s", warning)
    reject_log = RejectLog(log)
    newest, jump = None, config.max_jump_ticks  # the telemetry's clock
    try:
        while not stop:
            payload = inbox.recv(timeout_s=config.idle_swap_s)  # blocks: no polling
            if payload is None:
                stream.on_idle()
                continue
            batch = []
            for p in rows_of([payload, *inbox.drain()], stats, reject_log):
                try:  # the field values, no Telemetry object: what Telemetry.decode accepts
                    msg = telemetry_row(decode_values(Telemetry, p))
                    stats.ok += 1
                except InvalidMessage as exc:
                    stats.count_rejected(exc)
                    msg = None
                if msg is not None and newest is not None and msg.tick > newest + jump:
                    stats.reject(
                        Reason.FUTURE,
                        f"telemetry.tick {msg.tick} is more than {jump} ticks past the newest "
                        f"one ({newest})",
                    )
                    msg = None
                if msg is None:
                    reject_log("telemetry", stats)
                    continue
                newest = msg.tick
                batch.append(msg)
            for score in stream.feed(batch):
                pub.put(score.encode())
    finally:
        admin_thread.stop()
        figures = summary(stream, stats, admin, config)
        c = figures["compute"]
        log.info(
            "published %d scores, skipped %d (behind) + %d (gaps), %d non-finite, "
            "%d telemetry rejected; scoring p50 %s µs, p99 %s µs",
            figures["scores_published"],
            figures["skipped_behind"],
            figures["skipped_gap"],
            figures["nonfinite"],
            stats.total_rejected,
            "n/a" if c["p50_us"] is None else f"{c['p50_us']:.0f}",
            "n/a" if c["p99_us"] is None else f"{c['p99_us']:.0f}",
        )
        print("PREDICTOR " + json.dumps(figures), flush=True)
        token.undeclare()
        inbox.close()
        session.close()
    return 0
