"""The recorder's configuration: :class:`RecorderConfig`, the ``[recorder]`` table of
``comply.toml``, with :class:`MappingConfig`, its ``[recorder.mapping]`` table."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from common.config import check, setting


@dataclass(frozen=True)
class MappingConfig:
    """How the recorder samples what it logs: the ``[recorder.mapping]`` table.

    dt_s: control period [s], for the tick of messages that carry none.
    scene_hz: rate of the 3-D scene (link poses, force arrow, reference points) [Hz]; the
        1 kHz signals are all logged, the scene is decimated to keep the file small.
    path_every_s: how often the tool's path so far is re-logged as one line strip [sim s].
    path_max_points: the path keeps at most this many points: when it has more, every other
        one is dropped (the older parts get coarser), so memory and the strip stay bounded
        over a long episode (2000: 67 s at 30 Hz before the first thinning).
    force_arrow_m_per_n: length of the contact force arrow per newton [m/N].
    """

    dt_s: float = setting(0.001, gt=0, le=0.1, unit="s")
    scene_hz: float = setting(30.0, ge=1, le=1000, unit="Hz")
    path_every_s: float = setting(0.5, gt=0, unit="s")
    path_max_points: int = setting(2000, ge=2)
    force_arrow_m_per_n: float = setting(0.01, ge=0, unit="m/N")

    def __post_init__(self) -> None:
        check(self)

    @property
    def scene_every_ticks(self) -> int:
        """Ticks between two 3-D frames (≥ 1)."""
        return max(1, round(1.0 / (self.scene_hz * self.dt_s)))


@dataclass(frozen=True)
class RecorderConfig:
    """How the recorder records: the ``[recorder]`` table of ``comply.toml``.

    out_dir: runs are written to ``<out_dir>/<run>/recording.rrd``.
    run_name: the run folder; None = the episode's scenario name (a new run of the same
        scenario replaces the old one, as ``comply demo`` does with its evaluation).
    recording_id: Rerun recording id to use instead of the one derived from the episode.
    grpc_url: also stream every recording to this Rerun viewer, or None.
    mapping: sampling of what is logged (scene rate, ...).
    flush_s: batching period: every entity is sent at most once per period [s]; the default is
        the segment period (one ``send_columns`` per entity and segment: Rerun's cost is
        mostly per call); ``--flush-s`` is 0.1 s when streaming to a viewer.
    min_rows: a flush waits until some type has this many new messages, or ``max_flush_s``
        passed: in a lockstep episode slower than real time, chunks stay as large as at 1 kHz
        realtime (fewer, larger chunks make a smaller file).
    max_flush_s: longest time between two flushes [s].
    linger_s: after the episode's "end", keep recording late samples this long [s].
    late_start_s: with no "start" event, begin recording once states flowed this long [s].
    ring_capacity: payloads the Zenoh ring holds between two drains (an episode at 1 kHz
        sends the recorder ~500 a second: the bridge's log, telemetry batches, scores and
        statuses; 8192 is 16 s of backlog).
    max_waiting: messages kept while no recording is open (before the "start" event).
    segment_s: every this long [wall s] what was logged is written as one more segment file.
    resume_within_s: a restarted recorder continues an unclosed recording only if that one's
        ``recording.json`` was updated at most this long ago [s].
    lag_samples: lags kept for the percentiles of ``lag_ms`` (a uniform sample beyond that).
    """

    out_dir: Path = setting("runs")  # a Path once checked
    run_name: str | None = setting(None)
    recording_id: str | None = setting(None)
    grpc_url: str | None = setting(None)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    flush_s: float = setting(0.5, ge=0.005, le=5, unit="s")
    min_rows: int = setting(100, ge=1)
    max_flush_s: float = setting(1.0, gt=0, le=60, unit="s")
    linger_s: float = setting(0.5, ge=0, le=60, unit="s")
    late_start_s: float = setting(2.0, ge=0, unit="s")
    ring_capacity: int = setting(1 << 13, ge=16, le=1 << 24)
    max_waiting: int = setting(200_000, ge=1)
    segment_s: float = setting(0.5, gt=0, le=3600, unit="s")
    resume_within_s: float = setting(300.0, ge=0, unit="s")
    lag_samples: int = setting(100_000, ge=1)

    def __post_init__(self) -> None:
        check(self)
