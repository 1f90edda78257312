"""The model repository: ``models/<name>/<version>/{model.safetensors, model.onnx,
manifest.json}``.

Weights are safetensors (never pickle). The manifest (JSON) holds the architecture, the input
and output features, the window and its sample period, the normalisation, what the model was
trained on, its metrics, under ``weights`` the weights file's name, size, sha256 and tensor
shapes, and under ``onnx`` the served graph's file (``model.onnx``, exported from the weights
by :func:`save_model`, ``onnxnet.export_onnx``): name, size, sha256, graph interface, a few
validation windows to check it on. :func:`load_model` checks all of it and raises
:class:`~common.errors.ModelError` naming the file and the first problem. Before reading
anything it refuses a symbolic link below the repository root (name folder, version folder,
manifest, weights, ONNX file: each opened with ``O_NOFOLLOW`` relative to its folder's fd), a
manifest over :data:`MAX_MANIFEST_BYTES`, and a weights or ONNX file whose size on the open
file is not the manifest's ``weights.bytes`` / ``onnx.bytes``
(:class:`~common.errors.ModelFileError`); it then reads exactly that many bytes. A manifest
whose ``weights`` disagree with its architecture or the file (a ``file`` other than
``model.safetensors``, a size or shapes the architecture cannot have, another sha256) is
refused, as are a file that is not valid safetensors, a tensor that is not float32 or not
finite, and a normalisation that differs from the manifest's. With ``runtime=True`` (the
predictor) it also builds the ONNX Runtime session of the graph — from ``model.onnx`` after
its sha256, or exported in memory from the weights for a version without one (the versions
shipped before the graph was) — and refuses a graph whose mixture differs from the torch
network's by more than ``onnxnet.TOLERANCE`` on the check windows. Versions are ``v1``,
``v2``, ... in the order they were written; ``name`` alone means the newest.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import re
import stat
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from common.errors import ModelError, ModelFileError
from common.forcemodel.net import ForceNet, NetConfig
from common.forcemodel.onnxnet import (
    GRAPH,
    ONNX_FILE,
    OPSET,
    OnnxForceNet,
    check_against_torch,
    check_windows_of,
    export_onnx,
    synthetic_windows,
)

FORMAT = "comply.force_model"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
MANIFEST_FILE = "manifest.json"

INPUT_FEATURES = ("vx", "vy", "vz", "wx", "wy", "wz")
"""Default inputs: the tool-frame twist of the telemetry (``v_tool``) [m/s, rad/s]."""
TARGET_FEATURE = "f_target_n"
"""The commanded force along the target direction (telemetry ``f_target_n``) [N]."""
FRICTION_FEATURE = "friction_mu"
"""The controller's online estimate of the friction coefficient (telemetry ``friction_mu``)."""
INPUT_SETS = {
    "twist": INPUT_FEATURES,
    "linear": INPUT_FEATURES[:3],
    "twist_target": (*INPUT_FEATURES, TARGET_FEATURE),
    "linear_target": (*INPUT_FEATURES[:3], TARGET_FEATURE),
    "linear_target_mu": (*INPUT_FEATURES[:3], TARGET_FEATURE, FRICTION_FEATURE),
}
"""The inputs a model may take, by name: the whole tool twist; its linear part only (a model
that does not see the tool's rotation cannot be surprised by a curved surface's); either with
the commanded force (a model that knows the force profile need not guess it from the motion:
wiping with a constant and with a sine force move the same way); and with the controller's
friction estimate as well (a model that knows μ̂ need not guess the sliding force of a surface
it has not seen). ``linear_target`` is the default of ``comply train`` (``docs/forcemodel.md``)."""
OUTPUT_FEATURES = ("fx", "fy", "fz")
"""Default outputs: the tool-frame force of the telemetry (``wrench_tool[:3]``) [N]."""

SELECTIONS = ("normal", "misbehaviour")
"""Which rows a model is trained on: ``normal`` wiping (the ``normal`` column), or
``misbehaviour`` — the robot compliant or recovering (mode ``adaptive`` / ``recovery``) while no
disturbance acts, the data the paper collects when the robot stops in recovery or without any
interference, to train another model."""


SELECTION_MODES: dict[str, tuple[str, ...] | None] = {
    "normal": None,
    "misbehaviour": ("adaptive", "recovery"),
}
"""The windows a model trained on each selection judges (``sumrule.weights_in_mode``): those
with a tick in one of these controller modes; None: every window. A model of normal (stiff)
wiping judges everywhere — stiff wiping is what a recovery must come back to, so in any mode a
window like it is normal; a model of the robot compliant or recovering judges only windows
that reach into those modes, never stiff wiping, where it would accept what the model of
normal wiping rightly rejects."""

_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_VERSION = re.compile(r"^v([1-9][0-9]{0,5})$")
_NORM_KEYS = ("in_mean", "in_std", "out_mean", "out_std")
_OPTIONAL_ARCH = {"sigma_floor_n", "sigma_floor_share", "target_input"}
# added in format version 1 later; defaults: no floor
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_ROOT_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC
_DIR_FLAGS = _ROOT_FLAGS | os.O_NOFOLLOW
_FILE_FLAGS = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC  # a FIFO cannot block

MAX_MANIFEST_BYTES = 1 << 20
"""A larger manifest is refused before it is read (the shipped ones have 7–21 kB)."""
MAX_HEADER_BYTES = 1 << 16
"""Room for the safetensors header (its 8-byte length excluded) beyond the float32 tensors: a
weights file's ``weights.bytes`` must lie within it (the shipped headers have 1792 bytes)."""
MAX_ONNX_EXTRA_BYTES = 1 << 20
"""Room for the graph beyond the float32 tensors: an ONNX file's ``onnx.bytes`` must be at most
the architecture's tensors plus this (the graph of the shipped architecture adds 12 kB)."""


@dataclass(frozen=True)
class ModelInfo:
    """What a served model is: everything but the weights.

    name, version: where it lives in the repository.
    config: the architecture.
    inputs, outputs: feature names, in order (see :data:`INPUT_FEATURES`).
    sample_period_s: period of the window's samples [s].
    manifest: the whole manifest, as read.
    """

    name: str
    version: str
    config: NetConfig
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    sample_period_s: float
    manifest: dict

    @property
    def ref(self) -> str:
        """``name@version``, how the predictor and the score messages name the model."""
        return f"{self.name}@{self.version}"

    @property
    def modes(self) -> tuple[str, ...] | None:
        """The controller modes of the windows it judges (from ``training.config.select``,
        :data:`SELECTION_MODES`); None: every window (also when the manifest does not say)."""
        training = self.manifest.get("training")
        config = training.get("config") if isinstance(training, dict) else None
        select = config.get("select") if isinstance(config, dict) else None
        return SELECTION_MODES.get(select) if isinstance(select, str) else None

    def score_reference(self, samples: int = 0) -> float | None:
        """The calibrated normal-score reference for scores over the newest ``samples`` of a
        window (0: the whole window), from ``metrics.score_reference_by_samples`` (or
        ``metrics.score_reference`` for the whole window); None if the manifest has none.

        Raises ModelError if ``samples`` exceeds the window or the stored value is not a finite
        number.
        """
        length = self.config.window
        if not 0 <= samples <= length:
            raise ModelError(
                f"{self.ref}: score_samples = {samples}, its window has {length} samples"
            )
        metrics = self.manifest.get("metrics")
        metrics = metrics if isinstance(metrics, dict) else {}
        table = metrics.get("score_reference_by_samples")
        k = samples or length
        if table is not None and not (isinstance(table, list) and len(table) == length):
            raise ModelError(
                f"{self.ref}: metrics.score_reference_by_samples must be a list of {length} "
                "numbers, one per judged-samples count"
            )
        if table is not None:
            value, key = table[k - 1], f"metrics.score_reference_by_samples[{k - 1}]"
        elif k == length:
            value, key = metrics.get("score_reference"), "metrics.score_reference"
        else:
            return None
        if value is None:
            return None
        finite = isinstance(value, int | float) and math.isfinite(value)
        if isinstance(value, bool) or not finite:
            raise ModelError(f"{self.ref}: {key} = {value!r} is not a finite number")
        return float(value)


@dataclass(frozen=True)
class LoadedModel:
    """A validated model ready to evaluate (in eval mode, gradients off).

    runtime: the served graph in ONNX Runtime, checked against ``net``; None unless loaded with
        ``runtime=True``.
    runtime_source: where the graph came from: ``model.onnx`` or ``exported at load`` (a
        version without an ONNX file); "" without a runtime.
    """

    info: ModelInfo
    net: ForceNet
    path: Path
    runtime: OnnxForceNet | None = None
    runtime_source: str = ""


def check_name(name: str) -> str:
    """A model name: letters, digits, '_' or '-', at most 64 characters."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ModelError(f"model name {name!r} is not valid: use 1–64 letters, digits, '_' or '-'")
    return name


def versions(root: Path, name: str) -> list[str]:
    """The versions of one model in the repository, oldest first (``[]`` if none)."""
    d = Path(root) / check_name(name)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p.name) for p in d.iterdir() if (m := _VERSION.match(p.name))]
    return [v for _, v in sorted(found)]


def list_models(root: Path) -> dict[str, list[str]]:
    """Every model name in the repository with its versions, oldest first."""
    root = Path(root)
    if not root.is_dir():
        return {}
    out = {}
    for p in sorted(root.iterdir()):
        if p.is_dir() and _NAME.match(p.name) and (vs := versions(root, p.name)):
            out[p.name] = vs
    return out


def resolve(root: Path, ref: str) -> Path:
    """The directory of ``name`` (newest version) or ``name@version``."""
    name, _, version = ref.partition("@")
    vs = versions(root, name)
    if not vs:
        have = ", ".join(list_models(root)) or "none"
        raise ModelError(f"no model {name!r} in {root} (models there: {have})")
    if not version:
        version = vs[-1]
    elif version not in vs:
        raise ModelError(f"model {name!r} has no version {version!r} (versions: {', '.join(vs)})")
    return Path(root) / name / version


def sha256_of(data: bytes) -> str:
    """Hex sha256 of bytes."""
    return hashlib.sha256(data).hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_model(
    root: Path,
    name: str,
    net: ForceNet,
    *,
    sample_period_s: float,
    training: dict[str, Any],
    metrics: dict[str, Any],
    inputs: tuple[str, ...] = INPUT_FEATURES,
    outputs: tuple[str, ...] = OUTPUT_FEATURES,
    check_windows=None,
) -> Path:
    """Write ``net`` as the next version of ``name``; returns the version's directory.

    The weights file is written first, then the ONNX graph exported from them
    (``onnxnet.export_onnx``, checked against ``net`` as the loader will), and the manifest
    last, each atomically: a reader never sees a manifest whose files are missing.
    ``training`` and ``metrics`` are free-form, JSON-serialisable descriptions (datasets,
    command, seed; validation NLL, coverage...). ``check_windows``: a few input windows
    (n ≤ 64, L, input_dim) recorded as ``onnx.check_windows``, the windows the loader checks
    the graph on (``comply train`` gives validation windows); None: the loader uses synthetic
    ones.
    """
    check_name(name)
    cfg = net.config
    if len(inputs) != cfg.input_dim or len(outputs) != cfg.output_dim:
        raise ModelError(
            f"{len(inputs)} input / {len(outputs)} output feature names for a model with "
            f"input_dim {cfg.input_dim} / output_dim {cfg.output_dim}"
        )
    tensors = {k: v.detach().contiguous().cpu() for k, v in net.state_dict().items()}
    blob = st_save(tensors, metadata={"format": FORMAT})
    graph = export_onnx(net)
    onnx_entry: dict[str, Any] = {
        "file": ONNX_FILE,
        "sha256": sha256_of(graph),
        "bytes": len(graph),
        "graph": GRAPH,
        "opset": OPSET,
    }
    if check_windows is not None:
        windows = check_windows_of({"check_windows": check_windows}, cfg, "check_windows")
        onnx_entry["check_windows"] = windows.astype(float).tolist()
    else:
        windows = synthetic_windows(net)
    where = f"{name} (ONNX graph exported at save)"
    error = check_against_torch(OnnxForceNet(graph, net, where), net, windows, where)
    onnx_entry["max_abs_error"] = error
    vs = versions(root, name)
    version = f"v{int(vs[-1][1:]) + 1 if vs else 1}"
    d = Path(root) / name / version
    d.mkdir(parents=True, exist_ok=False)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": name,
        "version": version,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "architecture": {"type": "bigru_mdn", "covariance": "diagonal", **cfg.as_dict()},
        "inputs": list(inputs),
        "outputs": list(outputs),
        "sample_period_s": sample_period_s,
        "sample_filter": "mean",
        "normalisation": {k: getattr(net, k).tolist() for k in _NORM_KEYS},
        "training": training,
        "metrics": metrics,
        "weights": {
            "file": WEIGHTS_FILE,
            "sha256": sha256_of(blob),
            "bytes": len(blob),
            "tensors": {k: list(v.shape) for k, v in tensors.items()},
        },
        "onnx": onnx_entry,
    }
    _atomic_write(d / WEIGHTS_FILE, blob)
    _atomic_write(d / ONNX_FILE, graph)
    _atomic_write(d / MANIFEST_FILE, (json.dumps(manifest, indent=2) + "\n").encode())
    return d


def _need(m: dict, key: str, kind: type | tuple[type, ...], where: str = "manifest") -> Any:
    if key not in m:
        raise ModelError(f"{where}: missing key {key!r}")
    v = m[key]
    if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
        raise ModelError(f"{where}.{key}: expected {kind}, got {type(v).__name__}")
    return v


class _VersionFolder:
    """``<root>/<name>/<version>`` opened one folder at a time, files read through its fd.

    The root is opened as given (it may be, or lie under, a symbolic link: it is the user's
    choice). Below it nothing is followed: the name and version folders are opened with
    ``O_DIRECTORY | O_NOFOLLOW`` relative to their parent's fd, the files with ``O_NOFOLLOW``
    relative to the version folder's, so a link swapped in between a check and a read is
    refused too. Use as a context manager (it holds the version folder's fd).
    """

    def __init__(self, model_dir: Path) -> None:
        self.path = Path(model_dir)
        name, version = self.path.parent.name, self.path.name
        if not _NAME.match(name) or not _VERSION.match(version):
            raise ModelError(
                f"{self.path}: not <repository>/<name>/<version> (name: 1–64 letters, digits, "
                "'_' or '-'; version: v1, v2, ...)"
            )
        root = self.path.parent.parent
        root_fd = _open_at(root, str(root), _ROOT_FLAGS, None, "no such repository folder")
        try:
            name_fd = _open_at(self.path.parent, name, _DIR_FLAGS, root_fd, "no such model folder")
        finally:
            os.close(root_fd)
        try:
            self.fd = _open_at(self.path, version, _DIR_FLAGS, name_fd, "no such version folder")
        finally:
            os.close(name_fd)

    def __enter__(self) -> _VersionFolder:
        return self

    def __exit__(self, *exc: object) -> None:
        os.close(self.fd)

    def read(
        self, filename: str, missing: str, *, size: int | None = None, limit: int | None = None
    ) -> bytes:
        """All of ``filename`` (a regular file, not a link), after its size was checked on the
        open file against ``size`` (exactly) or ``limit`` (at most)."""
        path = self.path / filename
        fd = _open_at(path, filename, _FILE_FLAGS, self.fd, missing)
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise ModelFileError(f"{path}: not a regular file")
            n = st.st_size
            if size is not None and n != size:
                raise ModelFileError(
                    f"{path}: {n} bytes, the manifest says {size}: the file is truncated, "
                    "altered or not this model's; refused before reading it"
                )
            if limit is not None and n > limit:
                raise ModelFileError(
                    f"{path}: {n} bytes, more than the {limit} allowed; refused before reading it"
                )
            chunks, left = [], n
            while left > 0 and (chunk := os.read(fd, left)):
                chunks.append(chunk)
                left -= len(chunk)
            if left or os.read(fd, 1):
                raise ModelFileError(f"{path}: changed size while it was read ({n} bytes at open)")
            return b"".join(chunks)
        finally:
            os.close(fd)

    def manifest(self) -> ModelInfo:
        """The version's manifest, at most :data:`MAX_MANIFEST_BYTES`, parsed and checked."""
        raw = self.read(MANIFEST_FILE, "no manifest", limit=MAX_MANIFEST_BYTES)
        return _parse_manifest(self.path, raw)


def _open_at(path: Path, name: str, flags: int, dir_fd: int | None, missing: str) -> int:
    """``os.open(name, flags, dir_fd=dir_fd)``; a failure as a ModelFileError on ``path``."""
    try:
        return os.open(name, flags, dir_fd=dir_fd)
    except OSError as e:
        is_link = False
        if flags & os.O_NOFOLLOW:
            try:
                is_link = stat.S_ISLNK(os.stat(name, dir_fd=dir_fd, follow_symlinks=False).st_mode)
            except OSError:
                pass
        if is_link:
            problem = "a symbolic link; the repository follows no link below its root"
        elif e.errno == errno.ENOENT:
            problem = missing
        elif e.errno == errno.ENOTDIR:
            problem = "not a folder"
        else:
            problem = f"cannot be opened ({e.strerror})"
        raise ModelFileError(f"{path}: {problem}") from None


def _parse_manifest(model_dir: Path, raw: bytes) -> ModelInfo:
    path = model_dir / MANIFEST_FILE
    try:
        m = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ModelError(f"{path}: not UTF-8 ({e})") from None
    except (ValueError, RecursionError) as e:
        raise ModelError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(m, dict):
        raise ModelError(f"{path}: expected a JSON object")
    if m.get("format") != FORMAT or m.get("format_version") != FORMAT_VERSION:
        raise ModelError(
            f"{path}: format {m.get('format')!r} version {m.get('format_version')!r}; "
            f"this comply reads {FORMAT!r} version {FORMAT_VERSION}"
        )
    arch = dict(_need(m, "architecture", dict))
    if arch.pop("type", None) != "bigru_mdn" or arch.pop("covariance", None) != "diagonal":
        raise ModelError(f"{path}: architecture must be type 'bigru_mdn', covariance 'diagonal'")
    fields = set(NetConfig.__dataclass_fields__)
    missing = fields - set(arch) - _OPTIONAL_ARCH
    if set(arch) - fields or missing:
        raise ModelError(
            f"{path}: architecture keys {sorted(arch)}; expected type, covariance, "
            + ", ".join(sorted(fields))
            + f" ({', '.join(sorted(_OPTIONAL_ARCH))} optional)"
        )
    config = NetConfig(**arch)
    inputs = tuple(_need(m, "inputs", list))
    outputs = tuple(_need(m, "outputs", list))
    if inputs not in INPUT_SETS.values():
        raise ModelError(
            f"{path}: inputs {list(inputs)}; allowed: "
            + "; ".join(f"{list(v)} ({k})" for k, v in INPUT_SETS.items())
        )
    if len(inputs) != config.input_dim or len(outputs) != config.output_dim:
        raise ModelError(
            f"{path}: {len(inputs)} inputs / {len(outputs)} outputs named, architecture has "
            f"input_dim {config.input_dim} / output_dim {config.output_dim}"
        )
    period = _need(m, "sample_period_s", (int, float))
    if not (math.isfinite(period) and 0 < period <= 10):
        raise ModelError(f"{path}: sample_period_s = {period} must be in (0, 10] s")
    if m.get("sample_filter") != "mean":
        raise ModelError(f"{path}: sample_filter must be 'mean', got {m.get('sample_filter')!r}")
    name = check_name(_need(m, "name", str))
    version = _need(m, "version", str)
    if name != model_dir.parent.name or version != model_dir.name:
        raise ModelError(
            f"{path}: manifest names {name}@{version} but lies in "
            f"{model_dir.parent.name}/{model_dir.name}"
        )
    return ModelInfo(name, version, config, inputs, outputs, float(period), m)


def read_manifest(model_dir: Path) -> ModelInfo:
    """Read, parse and check a version's manifest (not the weights); ModelError if wrong."""
    with _VersionFolder(model_dir) as folder:
        return folder.manifest()


@dataclass(frozen=True)
class _DeclaredWeights:
    file: str
    sha256: str
    bytes: int
    tensors: dict[str, tuple[int, ...]]


def _declared_weights(info: ModelInfo, path: Path) -> _DeclaredWeights:
    """The manifest's ``weights``, checked against the architecture before any file is read:
    a plain file name that is :data:`WEIGHTS_FILE`, a hex sha256, the tensors and their
    shapes the architecture has, and a size those float32 tensors plus a safetensors header
    of at most :data:`MAX_HEADER_BYTES` can have."""
    w = _need(info.manifest, "weights", dict)
    where = "manifest.weights"
    file = _need(w, "file", str, where)
    if "/" in file or "\\" in file or "\0" in file or file in ("", ".", ".."):
        raise ModelError(
            f"{path}: weights.file {file!r} is not a plain file name in the version folder"
        )
    if file != WEIGHTS_FILE:
        raise ModelError(
            f"{path}: weights.file {file!r} is not {WEIGHTS_FILE!r}, the file a version's "
            "weights are in"
        )
    digest = _need(w, "sha256", str, where)
    if not _SHA256.match(digest):
        raise ModelError(f"{path}: weights.sha256 {digest[:80]!r} is not 64 lowercase hex digits")
    size = _need(w, "bytes", int, where)
    listed = _need(w, "tensors", dict, where)
    tensors = {}
    for k, shape in listed.items():
        ok = isinstance(shape, list) and all(type(n) is int and n >= 0 for n in shape)
        if not ok:
            raise ModelError(f"{path}: weights.tensors[{k!r}] = {shape!r} is not a shape")
        tensors[k] = tuple(shape)
    with torch.device("meta"):  # shapes only: nothing allocated for a huge architecture
        want = {k: tuple(v.shape) for k, v in ForceNet(info.config).state_dict().items()}
    if set(tensors) != set(want):
        missing, extra = sorted(set(want) - set(tensors)), sorted(set(tensors) - set(want))
        raise ModelError(
            f"{path}: weights.tensors are not the architecture's: missing {missing}, "
            f"unexpected {extra}"
        )
    for k, shape in want.items():
        if tensors[k] != shape:
            raise ModelError(
                f"{path}: weights.tensors: tensor {k!r} has shape {list(tensors[k])}, the "
                f"manifest's architecture needs {list(shape)}"
            )
    data = _tensor_bytes(want)
    lo, hi = data + 8 + 2, data + 8 + MAX_HEADER_BYTES  # 2: the least header, '{}'
    if not lo <= size <= hi:
        raise ModelError(
            f"{path}: weights.bytes = {size}; the architecture's float32 tensors take {data} "
            f"bytes, so its safetensors file has {lo}–{hi}"
        )
    return _DeclaredWeights(file, digest, size, tensors)


def _tensor_bytes(shapes: dict[str, tuple[int, ...]]) -> int:
    return 4 * sum(math.prod(s) for s in shapes.values())


@dataclass(frozen=True)
class _DeclaredOnnx:
    sha256: str
    bytes: int
    check_windows: Any  # (n, L, input_dim) float32 or None


def _declared_onnx(info: ModelInfo, path: Path) -> _DeclaredOnnx | None:
    """The manifest's ``onnx`` (None if it has none, a version saved before the graph was),
    checked before any file is read: ``file`` :data:`ONNX_FILE`, a hex sha256, a size of at
    most the architecture's float32 tensors plus :data:`MAX_ONNX_EXTRA_BYTES`, the graph
    interface :data:`GRAPH`, the check windows of the architecture's shape."""
    if "onnx" not in info.manifest:
        return None
    o = _need(info.manifest, "onnx", dict)
    where = "manifest.onnx"
    file = _need(o, "file", str, where)
    if file != ONNX_FILE:
        raise ModelError(
            f"{path}: onnx.file {file!r} is not {ONNX_FILE!r}, the file a version's graph is in"
        )
    digest = _need(o, "sha256", str, where)
    if not _SHA256.match(digest):
        raise ModelError(f"{path}: onnx.sha256 {digest[:80]!r} is not 64 lowercase hex digits")
    size = _need(o, "bytes", int, where)
    with torch.device("meta"):
        data = _tensor_bytes({k: v.shape for k, v in ForceNet(info.config).state_dict().items()})
    if not 0 < size <= data + MAX_ONNX_EXTRA_BYTES:
        raise ModelError(
            f"{path}: onnx.bytes = {size}; the architecture's float32 tensors take {data} "
            f"bytes, so its graph has at most {data + MAX_ONNX_EXTRA_BYTES}"
        )
    graph = _need(o, "graph", str, where)
    if graph != GRAPH:
        raise ModelError(f"{path}: onnx.graph {graph[:80]!r}; this comply serves {GRAPH!r}")
    windows = check_windows_of(o, info.config, str(path))
    return _DeclaredOnnx(digest, size, windows)


def load_model(model_dir: Path, *, runtime: bool = False) -> LoadedModel:
    """Load and validate one version; raises :class:`ModelError` naming what is wrong.

    Everything that can be checked before the weights are read is: no link below the root,
    the manifest's size and content, its ``weights`` and ``onnx`` against the architecture,
    the weights (and, with ``runtime``, the ONNX) file's size on the open file against
    ``weights.bytes`` (``onnx.bytes``). Then the file is read (exactly that many bytes) and
    its sha256, tensors, dtypes, finiteness and normalisation checked.

    runtime: also build the served graph in ONNX Runtime (``LoadedModel.runtime``): from
        ``model.onnx`` (its sha256 checked; not an ONNX model, tensors stored outside it or
        another interface refused), or exported in memory from the weights if the manifest
        lists none; then checked against the torch network on the manifest's
        ``onnx.check_windows`` (synthetic windows without them) and refused, naming the model
        and the difference, beyond ``onnxnet.TOLERANCE``.
    """
    model_dir = Path(model_dir)
    with _VersionFolder(model_dir) as folder:
        info = folder.manifest()
        declared = _declared_weights(info, model_dir / MANIFEST_FILE)
        declared_onnx = _declared_onnx(info, model_dir / MANIFEST_FILE)
        blob = folder.read(declared.file, "weights file missing", size=declared.bytes)
        graph = None
        if runtime and declared_onnx is not None:
            graph = folder.read(ONNX_FILE, "ONNX file missing", size=declared_onnx.bytes)
    path = model_dir / declared.file
    if sha256_of(blob) != declared.sha256:
        raise ModelError(
            f"{path}: sha256 {sha256_of(blob)[:12]}… does not match the manifest's "
            f"{declared.sha256[:12]}… ({len(blob)} bytes): the file is truncated or altered"
        )
    try:
        tensors = st_load(blob)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise ModelError(f"{path}: not a valid safetensors file ({e})") from None
    net = ForceNet(info.config)
    want = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    have = {k: tuple(v.shape) for k, v in tensors.items()}
    if set(want) != set(have):
        missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
        raise ModelError(f"{path}: tensors missing {missing}, unexpected {extra}")
    for k, shape in want.items():
        if have[k] != shape:
            raise ModelError(
                f"{path}: tensor {k!r} has shape {list(have[k])}, the manifest's architecture "
                f"needs {list(shape)}"
            )
        t = tensors[k]
        if t.dtype != torch.float32:
            raise ModelError(f"{path}: tensor {k!r} is {t.dtype}, expected float32")
        if not torch.isfinite(t).all():
            bad = int((~torch.isfinite(t)).sum())
            raise ModelError(f"{path}: tensor {k!r} has {bad} non-finite value(s)")
    net.load_state_dict(tensors)
    if not bool((net.in_std > 0).all() and (net.out_std > 0).all()):
        raise ModelError(f"{path}: normalisation std must be > 0")
    norm = _need(info.manifest, "normalisation", dict)
    for k in _NORM_KEYS:
        listed = torch.tensor(_need(norm, k, list, "manifest.normalisation"), dtype=torch.float32)
        if listed.shape != getattr(net, k).shape or not torch.allclose(
            listed, getattr(net, k), rtol=1e-6, atol=1e-6
        ):
            raise ModelError(f"{path}: manifest normalisation.{k} differs from the weights file")
    net.eval()
    net.requires_grad_(False)
    if not runtime:
        return LoadedModel(info, net, model_dir)
    if graph is not None:
        source, where = ONNX_FILE, f"{info.ref}: {model_dir / ONNX_FILE}"
        if sha256_of(graph) != declared_onnx.sha256:
            raise ModelError(
                f"{where}: sha256 {sha256_of(graph)[:12]}… does not match the manifest's "
                f"{declared_onnx.sha256[:12]}… ({len(graph)} bytes): the file is truncated or "
                "altered"
            )
    else:
        source, where = "exported at load", f"{info.ref}: the ONNX graph exported at load"
        graph = export_onnx(net)
    served = OnnxForceNet(graph, net, where)
    windows = declared_onnx.check_windows if declared_onnx is not None else None
    check_against_torch(served, net, synthetic_windows(net) if windows is None else windows, where)
    return LoadedModel(info, net, model_dir, served, source)
