"""The model repository: ``models/<name>/<version>/{model.safetensors, manifest.json}``.

Weights are safetensors (never pickle). The manifest (JSON) holds the architecture, the input
and output features, the window and its sample period, the normalisation, what the model was
trained on, its metrics and the sha256 of the weights file. :func:`load_model` checks all of it
and raises :class:`~common.errors.ModelError` naming the first problem: a truncated or altered
file, a manifest that does not match the tensors, a non-finite weight. Versions are ``v1``,
``v2``, ... in the order they were written; ``name`` alone means the newest.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from common.errors import ModelError
from common.forcemodel.net import ForceNet, NetConfig

FORMAT = "comply.force_model"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
MANIFEST_FILE = "manifest.json"

INPUT_FEATURES = ("vx", "vy", "vz", "wx", "wy", "wz")
"""Default inputs: the tool-frame twist of the telemetry (``v_tool``) [m/s, rad/s]."""
TARGET_FEATURE = "f_target_n"
"""The commanded force along the target direction (telemetry ``f_target_n``) [N]."""
INPUT_SETS = {
    "twist": INPUT_FEATURES,
    "linear": INPUT_FEATURES[:3],
    "twist_target": (*INPUT_FEATURES, TARGET_FEATURE),
    "linear_target": (*INPUT_FEATURES[:3], TARGET_FEATURE),
}
"""The inputs a model may take, by name: the whole tool twist; its linear part only (a model
that does not see the tool's rotation cannot be surprised by a curved surface's); either with
the commanded force (a model that knows the force profile need not guess it from the motion:
wiping with a constant and with a sine force move the same way). ``linear_target`` is the
default of ``comply train`` (``docs/forcemodel.md``)."""
OUTPUT_FEATURES = ("fx", "fy", "fz")
"""Default outputs: the tool-frame force of the telemetry (``wrench_tool[:3]``) [N]."""

_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_VERSION = re.compile(r"^v([1-9][0-9]{0,5})$")
_NORM_KEYS = ("in_mean", "in_std", "out_mean", "out_std")
_OPTIONAL_ARCH = {"sigma_floor_n"}  # added in format version 1 later; default 0 (no floor)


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
        :data:`common.forcemodel.dataset.SELECTION_MODES`); None: every window (also when the
        manifest does not say)."""
        from common.forcemodel.dataset import SELECTION_MODES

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
    """A validated model ready to evaluate (in eval mode, gradients off)."""

    info: ModelInfo
    net: ForceNet
    path: Path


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
) -> Path:
    """Write ``net`` as the next version of ``name``; returns the version's directory.

    The weights file is written first and the manifest last, each atomically: a reader never
    sees a manifest whose weights are missing. ``training`` and ``metrics`` are free-form,
    JSON-serialisable descriptions (datasets, command, seed; validation NLL, coverage...).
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
    }
    _atomic_write(d / WEIGHTS_FILE, blob)
    _atomic_write(d / MANIFEST_FILE, (json.dumps(manifest, indent=2) + "\n").encode())
    return d


def _need(m: dict, key: str, kind: type | tuple[type, ...], where: str = "manifest") -> Any:
    if key not in m:
        raise ModelError(f"{where}: missing key {key!r}")
    v = m[key]
    if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
        raise ModelError(f"{where}.{key}: expected {kind}, got {type(v).__name__}")
    return v


def read_manifest(model_dir: Path) -> ModelInfo:
    """Parse and check a version's manifest (not the weights)."""
    model_dir = Path(model_dir)
    path = model_dir / MANIFEST_FILE
    try:
        m = json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelError(f"{path}: no manifest") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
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


def load_model(model_dir: Path) -> LoadedModel:
    """Load and validate one version; raises :class:`ModelError` naming what is wrong."""
    model_dir = Path(model_dir)
    info = read_manifest(model_dir)
    w = _need(info.manifest, "weights", dict)
    path = model_dir / WEIGHTS_FILE
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise ModelError(f"{path}: weights file missing") from None
    expected = _need(w, "sha256", str, "manifest.weights")
    if sha256_of(blob) != expected:
        raise ModelError(
            f"{path}: sha256 {sha256_of(blob)[:12]}… does not match the manifest's "
            f"{expected[:12]}… ({len(blob)} bytes, manifest says {w.get('bytes')}): the file is "
            "truncated or altered"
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
    return LoadedModel(info, net, model_dir)
