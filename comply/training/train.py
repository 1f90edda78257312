"""Training a force predictive model on episode datasets (paper, "Learning Force Predictive
Models"): minimise the NLL of the tool-frame force windows given the velocity windows.

Procedure (:func:`train`): normal windows of the datasets (``dataset.split_windows``: every tick
normal and consecutive, ends every ``hop_ticks`` ticks) split into training and validation
without leakage; the model's normalisation fitted on all training samples; Adam on
``net.nll_loss`` in shuffled mini-batches; after every epoch the validation NLL, and early
stopping that restores the weights of the best validation epoch. Deterministic for a given
seed and thread count (``torch.manual_seed``, a seeded ``numpy.random.Generator`` and
``torch.Generator``).

``comply train DATASET... --name NAME`` trains and writes ``models/<name>/<version>/``.

torch and pyarrow are imported inside the functions: ``comply``'s argument parser imports this
module for :func:`add_arguments`, and every ``comply`` command would otherwise pay for them.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm import tqdm

from common.config import check, field_doc, setting
from common.errors import ComplyError, ConfigError, ModelError
from common.forcemodel.net import ForceNet, NetConfig, nll_loss
from common.forcemodel.onnxnet import CHECK_WINDOWS
from common.forcemodel.repository import INPUT_SETS, SELECTIONS, check_name, save_model, sha256_of
from common.forcemodel.windows import sample_ticks
from comply.training.dataset import read_dataset, split_windows
from comply.training.evaluate import coverage_3sigma, window_log_probs, window_outputs

if TYPE_CHECKING:
    from common.forcemodel.net import ForceNet, NetConfig
    from comply.training.dataset import Dataset, Split, Windows


def _opt(default: Any, doc: str, lo: float | None = None, hi: float | None = None):
    """A :func:`~common.config.setting` in [lo, hi] with its help text."""
    return setting(default, ge=lo, le=hi, doc=doc)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run but its datasets and, if named, which of them
    validate (``train(val=...)``, recorded in the manifest's split); each field's ``doc`` says
    why it exists (``comply train --help`` shows them). The defaults are the shipped models'
    recipe (``models/README.md``). Validated on construction: a :class:`ConfigError` names the
    key and its allowed range."""

    epochs: int = _opt(25, "most epochs to run; early stopping usually ends sooner", 1, 10_000)
    batch_size: int = _opt(256, "windows per Adam step", 1, 65_536)
    learning_rate: float = _opt(1e-3, "Adam step size", 1e-6, 1.0)
    weight_decay: float = _opt(0.0, "Adam L2 weight decay (the paper allows overfitting)", 0.0, 1.0)
    patience: int = _opt(
        8, "stop after this many epochs without a better validation NLL", 1, 10_000
    )
    lr_halve_after: int = _opt(
        3,
        "halve the learning rate after this many epochs without a better validation NLL "
        "(0: never); the mixture's σ keeps shrinking long after the mean is learnt, and a "
        "constant rate makes the validation NLL jump between epochs",
        0,
        10_000,
    )
    hop_ticks: int = _opt(
        30, "control ticks between successive window ends (30 ticks = 30 ms)", 1, 100_000
    )
    val_fraction: float = _opt(
        0.2, "share of episodes (≥ 2 datasets) or time blocks (1 dataset) held out", 0.01, 0.9
    )
    blocks: int = _opt(10, "time blocks one dataset is cut into for the split", 2, 1000)
    seed: int = _opt(0, "seed of the weights, the split and the batch order", 0, 2**32 - 1)
    threads: int = _opt(
        1,
        "torch CPU threads (torch.set_num_threads); 1 because on a small machine shared with "
        "the 1 kHz services more threads wait on each other (bench/bench_training.py)",
        1,
        256,
    )
    grad_clip_norm: float = _opt(
        5.0,
        "largest gradient norm per step: keeps a few improbable windows from blowing up "
        "the mixture early in training",
        1e-3,
        1e6,
    )
    hidden: int = _opt(64, "GRU hidden units per direction (NetConfig.hidden)", 1, 1024)
    layers: int = _opt(2, "stacked GRU layers (NetConfig.layers)", 1, 8)
    components: int = _opt(5, "Gaussians in the mixture (NetConfig.components)", 1, 64)
    window: int = _opt(20, "samples per window, L (NetConfig.window; paper: 20)", 2, 1000)
    sigma_floor_n: float = _opt(
        3.0,
        "least σ of each predicted force component [N] (NetConfig.sigma_floor_n; 0 = none): "
        "a model should not be surer than a real F/T sensor and force loop repeat",
        0.0,
        100.0,
    )
    sigma_floor_share: float = _opt(
        0.0,
        "least σ as a share of the sample's commanded force |f_target_n| as well "
        "(NetConfig.sigma_floor_share; 0 = none; needs inputs with f_target_n): the same "
        "relative tolerance at every force",
        0.0,
        1.0,
    )
    select: str = _opt(
        "normal",
        "rows to train on: normal (normal wiping) or misbehaviour (compliant or recovering "
        "while no disturbance acts: the paper's second model)",
    )
    inputs: str = _opt(
        "linear_target",
        "what the model sees: linear_target (the tool's linear velocity and the commanded "
        "force f_target_n: the force profile need not be guessed from the motion, and the "
        "tool's rotation on a curved surface does not surprise it; docs/forcemodel.md), "
        "linear_target_mu (also the controller's friction estimate friction_mu: the sliding "
        "force of a surface need not be guessed), twist_target (the 6-D twist and the "
        "commanded force), twist (the twist only: the paper's) or linear (the linear "
        "velocity only)",
    )
    sample_period_s: float = _opt(
        0.033,
        "period of the window's samples [s]: 33 ticks at 1 kHz ≈ the paper's 30 Hz",
        1e-4,
        10.0,
    )
    input_noise_m_s: float = _opt(
        0.0,
        "std of Gaussian noise added to each linear-velocity input sample while training "
        "[m/s] (0 = none): the model may not read the force from velocity differences "
        "smaller than this. Off by default: the linear velocity carries the pattern, and "
        "5 mm/s made the collision's detection slower (CHANGELOG.md)",
        0.0,
        1.0,
    )
    input_noise_rad_s: float = _opt(
        0.05,
        "the same for each angular-velocity input [rad/s]: stiff wiping turns the tool by "
        "a few mrad/s only, and a model trained without it predicted a 6 N different force "
        "from 0.01–0.03 rad/s more rotation after a recovery (CHANGELOG.md)",
        0.0,
        10.0,
    )

    def __post_init__(self) -> None:
        if self.select not in SELECTIONS:
            raise ConfigError(f"train.select = {self.select!r}; allowed: {', '.join(SELECTIONS)}")
        if self.inputs not in INPUT_SETS:
            raise ConfigError(f"train.inputs = {self.inputs!r}; allowed: {', '.join(INPUT_SETS)}")
        try:
            check(self)
        except ConfigError as exc:
            raise ConfigError(f"train.{exc}") from None
        self.net_config()  # architecture limits of the model itself

    @property
    def input_features(self) -> tuple[str, ...]:
        """The dataset columns of ``inputs``."""
        return INPUT_SETS[self.inputs]

    def input_noise(self) -> np.ndarray:
        """Training noise std per input feature (its order), [m/s] or [rad/s]; none on the
        commanded force and the friction estimate (the controller's own numbers)."""
        std = {"v": self.input_noise_m_s, "w": self.input_noise_rad_s}
        return np.array(
            [std.get(name[0], 0.0) if len(name) == 2 else 0.0 for name in self.input_features]
        )

    def net_config(self) -> NetConfig:
        """The architecture (input: the velocity of ``inputs``, output: the 3-D tool force)."""
        try:
            return NetConfig(
                input_dim=len(self.input_features),
                hidden=self.hidden,
                layers=self.layers,
                components=self.components,
                window=self.window,
                sigma_floor_n=self.sigma_floor_n,
                sigma_floor_share=self.sigma_floor_share,
                target_input=(
                    self.input_features.index("f_target_n")
                    if "f_target_n" in self.input_features
                    else -1
                ),
            )
        except ModelError as e:
            raise ConfigError(str(e)) from None

    def as_dict(self) -> dict:
        """Plain values for the manifest."""
        return asdict(self)


@dataclass
class TrainResult:
    """What :func:`train` returns.

    net: the trained model, best validation weights, in eval mode.
    metrics: summary (see :func:`train`).
    history: one dict per epoch (epoch 0 = before training): train / val NLL per step, seconds.
    split: the windows and how they were split.
    """

    net: ForceNet
    metrics: dict
    history: list[dict]
    split: Split


def train_epoch(net: ForceNet, opt, v, f, generator, config: TrainConfig) -> float:
    """One epoch: Adam steps ``opt`` over every training window (tensors v (B, L, D), f (B, L, 3))
    in batches of ``config.batch_size`` in an order drawn from ``generator``, each batch's
    velocities with fresh noise of ``config.input_noise()`` (the validation windows stay
    clean), the gradient norm clipped at ``config.grad_clip_norm``; returns the epoch's mean
    training NLL per step (on the noisy inputs)."""

    net.train()
    order = torch.randperm(len(v), generator=generator)
    noise = torch.as_tensor(config.input_noise(), dtype=v.dtype)  # (D,)
    total = 0.0
    for i in range(0, len(order), config.batch_size):
        idx = order[i : i + config.batch_size]
        v_batch = v[idx]
        if bool(torch.any(noise > 0)):
            v_batch = v_batch + noise * torch.randn(v_batch.shape, generator=generator)
        loss = nll_loss(net, v_batch, f[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip_norm)
        opt.step()
        total += float(loss.detach()) * len(idx)
    return total / len(order)


def mean_nll(net: ForceNet, w: Windows) -> float:
    """Mean NLL per step [nats] of ``net`` over the windows ``w`` (no gradients); NaN if none."""
    if len(w) == 0:
        return float("nan")
    scores, _, _ = window_outputs(net, w)
    return float(-scores.mean() / w.v.shape[1])


def train(
    datasets: list[Dataset],
    config: TrainConfig | None = None,
    progress: bool = True,
    val: list[int] | None = None,
) -> TrainResult:
    """Train one model on ``datasets`` (default config: ``TrainConfig()``); ``val``: indices
    of the datasets to validate on, held out whole (default: drawn, ``split_windows``).

    metrics: ``initial_val_nll_per_step`` (before the first step), ``train_nll_per_step`` and
    ``val_nll_per_step`` (best weights, eval mode, mean NLL per window step in nats: the
    log-density of the 3-D force in N⁻³), ``best_epoch``, ``epochs_run``,
    ``seconds_per_epoch`` (mean over the epochs run), ``seconds_total``, ``windows``
    (train / val counts), ``split`` and ``val_coverage_3sigma`` (share of validation windows
    whose newest force sample lies within mean ± 3σ, per axis and all three at once).
    """

    config = config or TrainConfig()
    t_start = time.perf_counter()
    if not datasets:
        raise ComplyError("train: no datasets given")
    dts = {ds.dt_s for ds in datasets}
    if len(dts) != 1:
        raise ComplyError(f"train: datasets have different control periods {sorted(dts)} s")
    stride = sample_ticks(config.sample_period_s, dts.pop())
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    split = split_windows(
        datasets,
        window=config.window,
        stride=stride,
        hop_ticks=config.hop_ticks,
        val_fraction=config.val_fraction,
        seed=config.seed,
        blocks=config.blocks,
        select=config.select,
        inputs=config.input_features,
        val=val,
    )
    if len(split.train) == 0 or len(split.val) == 0:
        raise ComplyError(
            f"train: {len(split.train)} training and {len(split.val)} validation windows; a "
            f"window needs {config.window * stride} consecutive normal ticks"
        )
    net = ForceNet(config.net_config())
    v_train, f_train = torch.from_numpy(split.train.v), torch.from_numpy(split.train.f)
    net.set_normalisation(v_train.reshape(-1, v_train.shape[-1]), f_train.reshape(-1, 3))
    opt = torch.optim.Adam(
        net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    gen = torch.Generator().manual_seed(config.seed)

    net.eval()
    initial_val = mean_nll(net, split.val)
    history = [
        {
            "epoch": 0,
            "train_nll": None,
            "val_nll": initial_val,
            "learning_rate": config.learning_rate,
            "seconds": 0.0,
        }
    ]
    best = (initial_val, 0, {k: v.clone() for k, v in net.state_dict().items()})
    since_halved = 0  # epochs without a better validation NLL since the last change of rate
    bar = tqdm(
        range(1, config.epochs + 1),
        desc="train",
        unit="epoch",
        file=sys.stderr,
        disable=not progress,
    )
    for epoch in bar:
        t0 = time.perf_counter()
        train_nll = train_epoch(net, opt, v_train, f_train, gen, config)
        net.eval()
        val = mean_nll(net, split.val)
        history.append(
            {
                "epoch": epoch,
                "train_nll": train_nll,
                "val_nll": val,
                "learning_rate": opt.param_groups[0]["lr"],
                "seconds": time.perf_counter() - t0,
            }
        )
        if val < best[0]:
            best = (val, epoch, {k: v.clone() for k, v in net.state_dict().items()})
            since_halved = 0
        else:
            since_halved += 1
            if config.lr_halve_after and since_halved >= config.lr_halve_after:
                for group in opt.param_groups:
                    group["lr"] *= 0.5
                since_halved = 0
        bar.set_postfix(train=f"{train_nll:.3f}", val=f"{val:.3f}", best=best[1])
        if not math.isfinite(train_nll):
            raise ComplyError(f"train: the training NLL became {train_nll} in epoch {epoch}")
        if epoch - best[1] >= config.patience:
            break
    bar.close()
    net.load_state_dict(best[2])
    net.eval()
    val_steps, mean, std = window_log_probs(net, split.val)
    # Σ of the newest k steps, k = 1..L: the score of each judged-samples setting; the last
    # column is the whole window's.
    newest = np.cumsum(val_steps[:, ::-1], axis=1)  # (B, L), column k−1: newest k
    references = [float(x) for x in np.quantile(newest, SCORE_REFERENCE_QUANTILE, axis=0)]
    val_scores = newest[:, -1]
    epoch_s = [h["seconds"] for h in history[1:]]
    metrics = {
        "initial_val_nll_per_step": initial_val,
        "train_nll_per_step": mean_nll(net, split.train),
        "val_nll_per_step": best[0],
        "best_epoch": best[1],
        "epochs_run": len(epoch_s),
        "seconds_per_epoch": float(np.mean(epoch_s)),
        "seconds_total": time.perf_counter() - t_start,
        "windows": {"train": len(split.train), "val": len(split.val)},
        "split": split.describe(),
        "val_coverage_3sigma": coverage_3sigma(mean, std, split.val.f[:, -1].astype(np.float64)),
        # The supervisor's reference (Score.references): the window score held-out normal
        # data stays above, the SCORE_REFERENCE_QUANTILE quantile of validation window scores.
        "score_reference": references[-1],
        "score_reference_quantile": SCORE_REFERENCE_QUANTILE,
        # The same quantile of the score of the newest k samples only, k = 1..L (the
        # predictor's score_samples; entry L is score_reference).
        "score_reference_by_samples": references,
        "val_window_score": {
            q: float(np.quantile(val_scores, x))
            for q, x in (("min", 0.0), ("p01", 0.01), ("p50", 0.5), ("max", 1.0))
        },
    }
    return TrainResult(net, metrics, history, split)


SCORE_REFERENCE_QUANTILE = 0.001
"""Quantile of held-out normal window scores taken as a model's normal-score reference."""


# --------------------------------------------------------------------------- command line


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``comply train``: the datasets, the model's name and every TrainConfig field."""
    p.add_argument("datasets", nargs="+", help="dataset Parquet files (comply collect)")
    p.add_argument("--name", required=True, help="model name: models/<name>/<next version>/")
    p.add_argument("--models-dir", default="models", help="model repository (default models)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--val-datasets",
        nargs="+",
        metavar="DATASET",
        help="episodes among the datasets held out whole for validation and the score "
        "reference (default: drawn with --seed, --val-fraction of them)",
    )
    for f in fields(TrainConfig):
        p.add_argument(
            _flag(f.name),
            type=type(f.default),
            default=None,
            help=f"{field_doc(f)} (default {f.default})",
        )


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of parsed ``comply train`` arguments (unset options keep defaults)."""
    given = {f.name: getattr(args, f.name) for f in fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in given.items() if v is not None})


def train_command(
    datasets, name: str, models_dir: str | Path, config: TrainConfig, val_datasets=None
) -> str:
    """The ``comply train`` command line that trains ``name`` on ``datasets`` with ``config``:
    datasets, name, repository, the named validation datasets and every option that differs
    from its default."""
    parts = ["comply", "train", *map(str, datasets), "--name", name]
    if str(models_dir) != "models":
        parts += ["--models-dir", str(models_dir)]
    if val_datasets:
        parts += ["--val-datasets", *map(str, val_datasets)]
    for f in fields(TrainConfig):
        v = getattr(config, f.name)
        if v != f.default:
            parts += [_flag(f.name), str(v)]
    return shlex.join(parts)


def describe_datasets(paths: list[str], datasets: list[Dataset]) -> list[dict]:
    """What the manifest records of each training dataset."""
    out = []
    for path, ds in zip(paths, datasets, strict=True):
        out.append(
            {
                "file": Path(path).name,
                "path": str(path),
                "sha256": sha256_of(Path(path).read_bytes()),
                "scenario": ds.meta["scenario_name"],
                "seed": ds.meta["seed"],
                "controller": ds.meta["controller"],
                "rows": len(ds),
                "normal_rows": int(np.sum(ds.column("normal"))),
            }
        )
    return out


def validation_indices(paths: list[str], val_paths: list[str]) -> list[int]:
    """The positions in ``paths`` of the files ``val_paths`` (compared as resolved paths); a
    :class:`ComplyError` names a file that is not among them."""
    where = {Path(p).resolve(): i for i, p in enumerate(paths)}
    out = []
    for v in val_paths:
        i = where.get(Path(v).resolve())
        if i is None:
            raise ComplyError(f"train: validation dataset {v} is not among the datasets given")
        out.append(i)
    return sorted(set(out))


def fit_and_save(
    paths: list[str],
    name: str,
    config: TrainConfig,
    *,
    models_dir: str | Path = "models",
    command: str,
    progress: bool = True,
    val_paths: list[str] | None = None,
) -> tuple[Path, dict]:
    """Train ``name`` on the dataset files ``paths`` and save it as the next version in
    ``models_dir``; returns (its directory, its metrics). ``command``: the equivalent command
    line, recorded in the manifest. ``val_paths``: files among ``paths`` to validate on (the
    same file however it is spelt); default: drawn. The version holds the ONNX graph the
    predictor serves too (``repository.save_model``), with four validation windows spread
    over the held-out ones as its check windows."""
    check_name(name)
    val = None if val_paths is None else validation_indices(paths, val_paths)
    datasets = [read_dataset(p) for p in paths]
    print(
        f"training {name!r} on {len(datasets)} dataset(s), {sum(len(d) for d in datasets)} rows",
        flush=True,
    )
    result = train(datasets, config, progress=progress, val=val)
    training = {
        "datasets": describe_datasets(paths, datasets),
        "scenarios": sorted({d.meta["scenario_name"] for d in datasets}),
        "windows": result.metrics["windows"],
        "split": result.metrics["split"],
        "config": config.as_dict(),
        "command": command,
        "argv": sys.argv,
        "history": result.history,
    }
    metrics = {k: v for k, v in result.metrics.items() if k != "split"}
    val_v = result.split.val.v
    # A few validation windows, spread over them: what the loader checks the ONNX graph on.
    check = np.unique(np.linspace(0, len(val_v) - 1, CHECK_WINDOWS).round().astype(int))
    where = save_model(
        Path(models_dir),
        name,
        result.net,
        sample_period_s=config.sample_period_s,
        training=training,
        metrics=metrics,
        inputs=config.input_features,
        check_windows=val_v[check],
    )
    return where, metrics


def main(args: argparse.Namespace) -> int:
    """``comply train``."""
    try:
        config = config_from_args(args)
        where, metrics = fit_and_save(
            list(args.datasets),
            args.name,
            config,
            models_dir=args.models_dir,
            command=train_command(
                args.datasets, args.name, args.models_dir, config, args.val_datasets
            ),
            progress=not args.no_progress,
            val_paths=args.val_datasets,
        )
    except ComplyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {where}")
    print(json.dumps(metrics, indent=2))
    return 0
