"""Episode datasets: the controller's telemetry of one episode as one Parquet file, and the
training windows cut from such files.

Schema (:data:`SCHEMA_VERSION` 2): one row per control tick, ticks strictly increasing.

========================  =======  ================================================================
column                    type     meaning
========================  =======  ================================================================
tick                      int64    control tick index (``Telemetry.tick``)
t_s                       float64  sim time of the tick [s]
mode                      string   controller mode: "normal", "adaptive" or "recovery"
phase                     float64  pattern phase in loops since wiping started
vx, vy, vz                float64  tool twist, linear part, tool frame [m/s] (``Telemetry.v_tool``)
wx, wy, wz                float64  tool twist, angular part, tool frame [rad/s]
fx, fy, fz                float64  wrench on the tool, force, tool frame [N] (``wrench_tool``)
mx, my, mz                float64  wrench on the tool, moment, tool frame [N·m]
f_target_n                float64  target force along the target direction [N]
f_measured_n              float64  measured force along the target direction [N]
stiffness_scale           float64  adaptation factor, 1 = full stiffness, 0 = compliant
friction_mu               float64  the controller's online friction estimate μ̂
                                   (``Telemetry.friction_mu``); NaN in a version-1 file
contact                   bool     the tool touches something (``State.contact`` of the same tick);
                                   null where that state was not recorded
disturbance               string   kind of the scenario disturbance whose window
                                   [at_s, at_s + duration_s) contains t_s; "" if none
normal                    bool     the tick lies in a normal phase
                                   (``comply.evaluation.normal_mask``: after the
                                   warm-up, outside every disturbance and its recovery, mode normal)
========================  =======  ================================================================

File metadata (Parquet key-value metadata, key ``comply.dataset``, a JSON object):
``schema_version``, ``scenario`` (``common.scenario.scenario_to_dict``), ``scenario_name``,
``scenario_path`` (the file the episode was started from), ``seed``, ``controller``, ``dt_s``
(control period [s]), ``created_utc``, ``git_commit`` (of comply, or null), and optionally
``rejected_messages``, ``states_missing`` and ``onsets_s`` (disturbance index, as a string, →
sim time the disturbance first acted on the robot: the sim's ``disturbance_onset``).

A version-1 file (written before ``friction_mu`` was kept) is read with that column NaN; a model
that reads it refuses such a file (:func:`cut_windows`).

Windows follow :mod:`common.forcemodel.windows` (:func:`~common.forcemodel.windows.windows_at`),
the one window definition training and serving share.
"""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, fields
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from common.errors import ComplyError
from common.forcemodel.repository import INPUT_FEATURES, OUTPUT_FEATURES, SELECTIONS
from common.forcemodel.windows import windows_at

SCHEMA_VERSION = 2
READ_VERSIONS = (1, 2)
"""Schema versions :func:`read_dataset` takes (1: without ``friction_mu``)."""
META_KEY = b"comply.dataset"

_F64, _STR, _BOOL = pa.float64(), pa.string(), pa.bool_()
SCHEMA = pa.schema(
    [
        ("tick", pa.int64()),
        ("t_s", _F64),
        ("mode", _STR),
        ("phase", _F64),
        *((name, _F64) for name in ("vx", "vy", "vz", "wx", "wy", "wz")),
        *((name, _F64) for name in ("fx", "fy", "fz", "mx", "my", "mz")),
        ("f_target_n", _F64),
        ("f_measured_n", _F64),
        ("stiffness_scale", _F64),
        ("friction_mu", _F64),
        ("contact", _BOOL),
        ("disturbance", _STR),
        ("normal", _BOOL),
    ]
)
"""The columns every dataset file has, in this order (see the module docstring)."""

COLUMNS: tuple[str, ...] = tuple(SCHEMA.names)
_NULLABLE = {"contact"}
META_KEYS = ("schema_version", "scenario", "scenario_name", "scenario_path", "seed")
META_KEYS += ("controller", "dt_s", "created_utc", "git_commit")


class DatasetError(ComplyError):
    """A dataset file is missing, not Parquet, or does not follow the schema."""


@dataclass(frozen=True)
class Dataset:
    """One episode's rows and metadata.

    table: the rows, with exactly :data:`SCHEMA`.
    meta: the file metadata (see the module docstring).
    name: where it came from, for messages (a file name, or a label for data built in memory).
    """

    table: pa.Table
    meta: dict
    name: str = "<memory>"

    def __post_init__(self) -> None:
        _check_table(self.table, self.name)
        _check_meta(self.meta, self.name)

    def __len__(self) -> int:
        return self.table.num_rows

    @property
    def dt_s(self) -> float:
        """Control period [s]."""
        return float(self.meta["dt_s"])

    def column(self, name: str) -> np.ndarray:
        """One column as numpy: int64 / float64 / bool / str arrays.

        ``contact`` comes as float64 (1.0, 0.0, NaN where the state was not recorded).
        """
        if name not in COLUMNS:
            raise DatasetError(f"{self.name}: no column {name!r}; columns: {', '.join(COLUMNS)}")
        col = self.table.column(name)
        if name == "contact":
            return np.array([np.nan if x is None else float(x) for x in col.to_pylist()])
        if pa.types.is_string(col.type):
            return np.asarray(col.to_pylist(), dtype=str)
        return col.to_numpy()

    def features(self, names: tuple[str, ...]) -> np.ndarray:
        """Columns stacked as float64 (N, len(names)), e.g. :data:`INPUT_FEATURES`."""
        return np.stack([self.column(n).astype(np.float64) for n in names], axis=1)


def _check_table(table: pa.Table, name: str) -> None:
    have = set(table.schema.names)
    missing = [c for c in COLUMNS if c not in have]
    if missing:
        raise DatasetError(
            f"{name}: missing column(s) {', '.join(missing)}; a dataset has {', '.join(COLUMNS)}"
        )
    for field in SCHEMA:
        got = table.schema.field(field.name).type
        if got != field.type:
            raise DatasetError(f"{name}: column {field.name!r} is {got}, expected {field.type}")
        if field.name not in _NULLABLE and table.column(field.name).null_count:
            raise DatasetError(f"{name}: column {field.name!r} has null values")
    tick = table.column("tick").to_numpy()
    if tick.size > 1 and not np.all(np.diff(tick) > 0):
        raise DatasetError(f"{name}: ticks must be strictly increasing")
    for c in ("t_s", *INPUT_FEATURES, *OUTPUT_FEATURES):
        if not np.all(np.isfinite(table.column(c).to_numpy())):
            raise DatasetError(f"{name}: column {c!r} has non-finite values")


def _check_meta(meta: dict, name: str) -> None:
    if not isinstance(meta, dict):
        raise DatasetError(f"{name}: metadata must be a JSON object")
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise DatasetError(f"{name}: metadata misses {', '.join(missing)}")
    if meta["schema_version"] != SCHEMA_VERSION:
        raise DatasetError(
            f"{name}: schema_version {meta['schema_version']!r}; a dataset in memory has "
            f"version {SCHEMA_VERSION} (read_dataset converts version 1)"
        )
    dt = meta["dt_s"]
    if not isinstance(dt, int | float) or not (math.isfinite(dt) and 0 < dt <= 1):
        raise DatasetError(f"{name}: metadata dt_s = {dt!r} must be in (0, 1] s")


def disturbance_labels(t_s: np.ndarray, disturbances) -> np.ndarray:
    """Kind (N,) of the disturbance whose window [at_s, at_s + duration_s) holds each time.

    "" outside every window; where windows overlap the later one in the scenario wins.
    """
    t = np.asarray(t_s, dtype=float)
    out = np.full(t.shape, "", dtype=object)
    for d in disturbances:
        out[(t >= d.at_s) & (t < d.end_s)] = d.kind
    return out.astype(str)


def git_commit(repo: Path | None = None) -> str | None:
    """The comply checkout's HEAD commit (with ``+dirty`` if files changed), or None."""
    repo = repo or Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
        if head.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def make_meta(
    scenario_dict: dict,
    *,
    scenario_path: str,
    controller: str,
    dt_s: float,
    extra: dict | None = None,
) -> dict:
    """File metadata for an episode of ``scenario_dict`` (``scenario_to_dict``)."""
    return {
        "schema_version": SCHEMA_VERSION,
        "scenario": scenario_dict,
        "scenario_name": scenario_dict["name"],
        "scenario_path": scenario_path,
        "seed": scenario_dict["seed"],
        "controller": controller,
        "dt_s": dt_s,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "git_commit": git_commit(),
        **(extra or {}),
    }


def table_from_columns(columns: dict[str, np.ndarray | list]) -> pa.Table:
    """A table with exactly :data:`SCHEMA` from per-column arrays (all of the same length)."""
    missing = [c for c in COLUMNS if c not in columns]
    if missing:
        raise DatasetError(f"missing column(s) {', '.join(missing)}")
    extra = sorted(set(columns) - set(COLUMNS))
    if extra:
        raise DatasetError(f"unknown column(s) {', '.join(extra)}; allowed: {', '.join(COLUMNS)}")
    arrays = []
    for field in SCHEMA:
        values = columns[field.name]
        if field.name == "contact":
            values = [None if v is None else bool(v) for v in values]
        try:
            arrays.append(pa.array(values, type=field.type))
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError) as e:
            raise DatasetError(f"column {field.name!r}: {e}") from None
    try:
        return pa.Table.from_arrays(arrays, schema=SCHEMA)
    except pa.ArrowInvalid as e:
        raise DatasetError(f"columns of different lengths ({e})") from None


def write_dataset(path: str | Path, dataset: Dataset) -> Path:
    """Write ``dataset`` as one Parquet file (zstd); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {META_KEY: json.dumps(dataset.meta).encode()}
    table = dataset.table.replace_schema_metadata(meta)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp, compression="zstd")
    tmp.replace(path)
    return path


def read_dataset(path: str | Path) -> Dataset:
    """Read and validate one dataset file; :class:`DatasetError` names what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such dataset file")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise DatasetError(f"{path}: not a readable Parquet file ({e})") from None
    raw = (table.schema.metadata or {}).get(META_KEY)
    if raw is None:
        raise DatasetError(f"{path}: no {META_KEY.decode()!r} metadata: not a comply dataset")
    try:
        meta = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: metadata is not valid JSON ({e})") from None
    table = table.replace_schema_metadata(None)
    if isinstance(meta, dict) and meta.get("schema_version") == 1:
        table, meta = _from_version_1(table, meta, path)
    elif isinstance(meta, dict) and meta.get("schema_version") not in READ_VERSIONS:
        raise DatasetError(
            f"{path}: schema_version {meta.get('schema_version')!r}; this comply reads "
            f"versions {', '.join(map(str, READ_VERSIONS))}"
        )
    return Dataset(table, meta, name=str(path))


def _from_version_1(table: pa.Table, meta: dict, path: Path) -> tuple[pa.Table, dict]:
    """A version-1 table and metadata as version 2: ``friction_mu`` added as NaN."""
    if "friction_mu" in table.schema.names:
        raise DatasetError(f"{path}: schema_version 1 but it has a friction_mu column")
    at = SCHEMA.get_field_index("friction_mu")
    if at > table.num_columns:
        at = table.num_columns  # a short table: _check_table names what is missing
    nan = pa.array(np.full(table.num_rows, np.nan), type=_F64)
    table = table.add_column(at, "friction_mu", nan)
    return table, {**meta, "schema_version": SCHEMA_VERSION, "read_from_version": 1}


# --------------------------------------------------------------------------- windows


def eligible_ends(ticks: np.ndarray, select: np.ndarray, span: int) -> np.ndarray:
    """Rows (bool, (N,)) that can end a window of ``span`` ticks.

    A row qualifies when it and the ``span − 1`` rows before it are all selected and their
    ticks are consecutive (no tick missing in between).
    """
    ticks = np.asarray(ticks, dtype=np.int64)
    good = np.asarray(select, dtype=bool)
    n = ticks.size
    idx = np.arange(n)
    brk = np.ones(n, dtype=bool)
    brk[1:] = ticks[1:] != ticks[:-1] + 1
    # First row of the run of selected, consecutive rows that row i belongs to.
    marker = np.where(~good, idx + 1, np.where(brk, idx, 0))
    first = np.maximum.accumulate(marker) if n else marker
    return good & (idx - first + 1 >= span)


def window_ends(
    dataset: Dataset,
    *,
    span: int,
    hop_ticks: int,
    select: np.ndarray | None = None,
) -> np.ndarray:
    """Row indices (B,) of the window ends: eligible rows (:func:`eligible_ends`) whose tick is
    a multiple of ``hop_ticks``, so ends of every dataset and model lie on one grid."""
    if hop_ticks < 1:
        raise DatasetError(f"hop_ticks = {hop_ticks}: expected an int ≥ 1")
    ticks = dataset.column("tick")
    sel = np.ones(len(dataset), dtype=bool) if select is None else np.asarray(select, bool)
    ok = eligible_ends(ticks, sel, span) & (ticks % hop_ticks == 0)
    return np.flatnonzero(ok)


@dataclass(frozen=True)
class Windows:
    """Windows of velocity and force, float32.

    v: tool-frame twist samples [m/s, rad/s]  # (B, L, 6)
    f: tool-frame force samples [N]  # (B, L, 3)
    source: index of the dataset each window comes from  # (B,)
    end_tick: tick of each window's newest tick  # (B,)
    """

    v: np.ndarray
    f: np.ndarray
    source: np.ndarray
    end_tick: np.ndarray

    def __len__(self) -> int:
        return int(self.v.shape[0])


def cut_windows(
    dataset: Dataset,
    ends: np.ndarray,
    window: int,
    stride: int,
    source: int = 0,
    inputs: tuple[str, ...] = INPUT_FEATURES,
) -> Windows:
    """The windows of ``dataset`` ending at rows ``ends`` (via ``windows_at``); ``inputs``: the
    velocity columns (default the whole tool twist)."""
    ends = np.asarray(ends, dtype=np.int64)
    x = dataset.features(inputs)
    bad = [n for i, n in enumerate(inputs) if not np.all(np.isfinite(x[:, i]))]
    if bad:
        old = " (a version-1 file, recorded before it was kept: collect it again)"
        raise DatasetError(
            f"{dataset.name}: input column(s) {', '.join(bad)} not finite"
            + (old if dataset.meta.get("read_from_version") == 1 else "")
        )
    v = windows_at(x, ends, window, stride)  # (B, L, len(inputs))
    f = windows_at(dataset.features(OUTPUT_FEATURES), ends, window, stride)  # (B, L, 3)
    return Windows(
        v.astype(np.float32),
        f.astype(np.float32),
        np.full(ends.size, source, dtype=np.int64),
        dataset.column("tick")[ends],
    )


def _concat(parts: list[Windows], window: int) -> Windows:
    if not parts:
        return Windows(
            np.zeros((0, window, len(INPUT_FEATURES)), np.float32),
            np.zeros((0, window, len(OUTPUT_FEATURES)), np.float32),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
        )
    return Windows(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Windows)))


@dataclass(frozen=True)
class Split:
    """Training and validation windows that share no tick of any episode.

    method: "episodes" (whole episodes held out) or "time_blocks" (each episode cut into
        blocks).
    val_datasets: names of the held-out episodes ("episodes"); of the dataset of each held-out
        block ("time_blocks").
    val_blocks: tick ranges [start, stop) of the held-out blocks ("time_blocks"), else [].
    """

    train: Windows
    val: Windows
    method: str
    val_datasets: list[str]
    val_blocks: list[tuple[int, int]]

    def describe(self) -> dict:
        """Plain values for a manifest."""
        return {
            "method": self.method,
            "train_windows": len(self.train),
            "val_windows": len(self.val),
            "val_datasets": self.val_datasets,
            "val_blocks": [list(b) for b in self.val_blocks],
        }


def selection_mask(dataset: Dataset, select: str) -> np.ndarray:
    """Boolean mask (N,) of the rows of ``dataset`` that :data:`SELECTIONS` ``select`` means."""
    if select == "normal":
        return np.asarray(dataset.column("normal"), dtype=bool)
    if select == "misbehaviour":
        modes = np.asarray(dataset.column("mode"))
        quiet = np.asarray(dataset.column("disturbance")) == ""
        return (modes != "normal") & quiet
    raise DatasetError(f"select = {select!r}; allowed: {', '.join(SELECTIONS)}")


def split_windows(
    datasets: list[Dataset],
    *,
    window: int,
    stride: int,
    hop_ticks: int,
    val_fraction: float,
    seed: int,
    blocks: int = 10,
    select: str = "normal",
    inputs: tuple[str, ...] = INPUT_FEATURES,
    val: Sequence[int] | None = None,
) -> Split:
    """Normal windows of ``datasets``, split into training and validation without leakage.

    ``val``: the indices of the datasets held out whole, named by the caller instead of drawn
    (``comply train --val-datasets``); ``val_fraction`` and ``seed`` then do not choose them.
    The validation episodes calibrate the model's score reference, and a draw changes with the
    list of files: adding one episode to the training data can put another kind of wiping into
    validation and move the reference (``docs/forcemodel.md``).

    Only windows whose every tick is ``normal`` and consecutive are used (:func:`window_ends`,
    span L·S ticks). If val_fraction of the n datasets is at least one (round(val_fraction · n)
    ≥ 1), whole episodes are held out: that many, at most n − 1, drawn with ``seed``.
    Otherwise (one dataset, or two at the default 0.2) each dataset's tick range is cut into
    ``blocks`` equal blocks and round(val_fraction · blocks) (≥ 1) of each dataset's, drawn
    with ``seed``, are validation: holding out one of two episodes would validate on a
    situation the training never saw (``comply learn``'s recovery models, trained on a judged
    episode and one with whole recoveries, never improved on their initial weights that way).
    A window belongs to the block of its newest tick, and where the split changes between two
    blocks no window touches the first L·S ticks of the later block, so one window's length of
    unused ticks separates training and validation.
    """
    if not datasets:
        raise DatasetError("no datasets given")
    if not 0.0 < val_fraction < 1.0:
        raise DatasetError(f"val_fraction = {val_fraction}: expected a float in (0, 1)")
    span = window * stride
    rng = np.random.default_rng(seed)
    ends = [
        window_ends(ds, span=span, hop_ticks=hop_ticks, select=selection_mask(ds, select))
        for ds in datasets
    ]
    n = len(datasets)
    held: set[int] | None = None  # the episodes held out whole
    if val is not None:
        held = set(val)
        if not held or len(held) >= n or not held <= set(range(n)):
            raise DatasetError(
                f"validation datasets {sorted(held)} of {n}: name at least one and not all"
            )
    elif n >= 2 and round(val_fraction * n) >= 1:
        n_val = min(n - 1, round(val_fraction * n))
        held = set(rng.choice(n, size=n_val, replace=False).tolist())
    if held is not None:
        cut = [cut_windows(ds, ends[i], window, stride, i, inputs) for i, ds in enumerate(datasets)]
        return Split(
            _concat([w for i, w in enumerate(cut) if i not in held], window),
            _concat([w for i, w in enumerate(cut) if i in held], window),
            "episodes",
            [datasets[i].name for i in sorted(held)],
            [],
        )
    if blocks < 2:
        raise DatasetError(f"blocks = {blocks}: expected an int ≥ 2")
    train, val, names, ranges = [], [], [], []
    for i, (ds, e) in enumerate(zip(datasets, ends, strict=True)):
        keep, in_val, held = _time_blocks(ds.column("tick"), e, span, blocks, val_fraction, rng)
        train.append(cut_windows(ds, e[keep & ~in_val], window, stride, i, inputs))
        val.append(cut_windows(ds, e[keep & in_val], window, stride, i, inputs))
        names += [ds.name] * len(held)
        ranges += held
    return Split(_concat(train, window), _concat(val, window), "time_blocks", names, ranges)


def _time_blocks(ticks, ends, span: int, blocks: int, val_fraction: float, rng):
    """One dataset's time-block split (see :func:`split_windows`): which window ends are kept
    and which of them are validation (boolean masks over ``ends``), and the held-out blocks'
    tick ranges [start, stop)."""
    edges = np.linspace(ticks[0], ticks[-1] + 1, blocks + 1).round().astype(np.int64)
    n_val = min(blocks - 1, max(1, round(val_fraction * blocks)))
    is_val = np.zeros(blocks, dtype=bool)
    is_val[rng.choice(blocks, size=n_val, replace=False)] = True
    end_ticks = ticks[ends]
    block = np.clip(np.searchsorted(edges, end_ticks, side="right") - 1, 0, blocks - 1)
    first_tick = end_ticks - (span - 1)
    changed = np.zeros(blocks, dtype=bool)
    changed[1:] = is_val[1:] != is_val[:-1]
    keep = ~changed[block] | (first_tick >= edges[block] + span)
    held = [(int(edges[b]), int(edges[b + 1])) for b in np.flatnonzero(is_val)]
    return keep, is_val[block], held
