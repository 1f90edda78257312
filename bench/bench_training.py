"""Training bench: what one epoch of force-model training costs on this CPU.

Run: ``.venv/bin/python -m bench.bench_training [--quick] [--episodes N] [--epochs N]``.

The windows are those ``comply train`` cuts (``comply.training.dataset.split_windows``, the
default :class:`~comply.training.train.TrainConfig`: L = 20 samples of 33 ticks, a window end
every 10 ticks, whole episodes held out for validation) from synthetic episodes of the flat
scenario's size and shape: 45 s at 1 kHz, the first 2 s not normal, the tool circling at
0.0785 m/s and friction of 5 N against the motion. Epoch cost depends only on the number of
windows and the network, not on the values, so no simulation is needed.

Rows, measured in one run, the variants interleaved epoch by epoch so that a change in the
machine's load hits every row alike:
  threads T   one training epoch (``train.train_epoch``, as ``comply train`` runs it: shuffled
              Adam steps over every training window, batch 256, the default net: Bi-GRU
              2 × 64, 5 components) with ``torch.set_num_threads(T)``, and the validation
              pass that follows it (``train.mean_nll``)
Each variant trains its own net from the same seed; the first epoch of each is a warm-up and
not counted.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bench.stats import OtherLoad, load_average
from common.forcemodel.net import ForceNet
from common.forcemodel.windows import sample_ticks
from comply.training.dataset import Dataset, make_meta, split_windows, table_from_columns
from comply.training.train import TrainConfig, mean_nll, train_epoch

DT_S = 0.001


def synthetic_episode(seed: int, duration_s: float = 45.0) -> Dataset:
    """One episode of the flat scenario's shape: 10 cm circle every 4 s, 10 N, μ = 0.5."""
    rng = np.random.default_rng(seed)
    n = round(duration_s / DT_S)
    t = np.arange(n) * DT_S
    phase = 2 * np.pi * t / 4.0
    speed = np.pi * 0.10 / 4.0
    vx, vy = -speed * np.sin(phase), speed * np.cos(phase)
    noise = rng.normal(0.0, 0.05, size=(6, n))
    zeros = np.zeros(n)
    cols = {
        "tick": np.arange(n, dtype=np.int64),
        "t_s": t,
        "mode": ["normal"] * n,
        "phase": t / 4.0,
        "vx": vx,
        "vy": vy,
        "vz": 1e-4 * noise[0],
        "wx": 0.02 * noise[1],
        "wy": 0.02 * noise[2],
        "wz": zeros,
        "fx": -5.0 * vx / speed + noise[3],
        "fy": -5.0 * vy / speed + noise[4],
        "fz": -10.0 + noise[5],
        "mx": zeros,
        "my": zeros,
        "mz": zeros,
        "f_target_n": np.full(n, 10.0),
        "f_measured_n": 10.0 + noise[5],
        "stiffness_scale": np.ones(n),
        "friction_mu": np.full(n, 0.3),
        "contact": [True] * n,
        "disturbance": [""] * n,
        "normal": t >= 2.0,
    }
    meta = make_meta({"name": "bench", "seed": seed}, scenario_path="-", controller="-", dt_s=DT_S)
    return Dataset(table_from_columns(cols), meta, name=f"bench-s{seed}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 episodes, 3 epochs")
    parser.add_argument("--episodes", type=int, default=5, help="synthetic 45 s episodes")
    parser.add_argument("--epochs", type=int, default=6, help="epochs per variant (+1 warm-up)")
    parser.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    args = parser.parse_args(argv)
    episodes, epochs = (2, 3) if args.quick else (args.episodes, args.epochs)
    threads = [int(x) for x in args.threads.split(",") if x]
    print(f"bench_training: load average {load_average()}", flush=True)
    cfg = TrainConfig()
    split = split_windows(
        [synthetic_episode(s) for s in range(episodes)],
        window=cfg.window,
        stride=sample_ticks(cfg.sample_period_s, DT_S),
        hop_ticks=cfg.hop_ticks,
        val_fraction=cfg.val_fraction,
        seed=cfg.seed,
        inputs=cfg.input_features,
    )
    v, f = torch.from_numpy(split.train.v), torch.from_numpy(split.train.f)
    print(
        f"{episodes} episodes of 45 s, hop {cfg.hop_ticks} ticks: {len(split.train)} training "
        f"and {len(split.val)} validation windows of {cfg.window} samples; batch "
        f"{cfg.batch_size}, Bi-GRU {cfg.layers} × {cfg.hidden}, {cfg.components} components",
        flush=True,
    )
    variants = {}
    for t in threads:
        torch.manual_seed(0)
        net = ForceNet(cfg.net_config())
        net.set_normalisation(v.reshape(-1, v.shape[-1]), f.reshape(-1, 3))
        opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate)
        variants[t] = (net, opt, torch.Generator().manual_seed(0), [], [])
    load = OtherLoad().start()
    for epoch in range(epochs + 1):
        for t, (net, opt, gen, train_s, val_s) in variants.items():
            torch.set_num_threads(t)
            t0 = time.perf_counter()
            train_epoch(net, opt, v, f, gen, cfg)
            t1 = time.perf_counter()
            net.eval()
            mean_nll(net, split.val)
            t2 = time.perf_counter()
            if epoch > 0:  # the first epoch warms up allocator and kernels
                train_s.append(t1 - t0)
                val_s.append(t2 - t1)
        print(f"  epoch {epoch} done", flush=True)
    print(f"\n{load.text()}\n")
    print("| torch threads | train epoch p50 [s] | min / max [s] | validation pass p50 [s] |")
    print("|---|---|---|---|")
    for t, (_, _, _, train_s, val_s) in variants.items():
        print(
            f"| {t} | {np.median(train_s):.2f} | {min(train_s):.2f} / {max(train_s):.2f} | "
            f"{np.median(val_s):.2f} |"
        )
    n_win = len(split.train)
    for t, (_, _, _, train_s, _) in variants.items():
        print(f"threads {t}: {1e6 * np.median(train_s) / n_win:.0f} µs per training window")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
