"""Training (comply/training/train.py) end to end on synthetic data where the force depends on
the velocity, ``comply train`` writing a model the repository accepts, and ``comply model-eval``
on it (comply/training/evaluate.py)."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch

from common.errors import ConfigError
from common.forcemodel.net import ForceNet
from common.forcemodel.repository import load_model, read_manifest, resolve, save_model
from comply.cli import main as comply
from comply.paths import MODELS_DIR
from comply.training.dataset import Dataset, make_meta, table_from_columns, write_dataset
from comply.training.evaluate import (
    evaluate_models,
    print_table,
    score_dataset,
    window_log_probs,
    window_outputs,
)
from comply.training.train import TrainConfig, mean_nll, train

TINY = {
    "epochs": 25,
    "batch_size": 64,
    "learning_rate": 0.01,
    "patience": 6,
    "hop_ticks": 5,
    "sigma_floor_n": 0.0,  # the fixture's noise is 0.2 N: a 3-N floor would hide what is learned
    "threads": 1,
    "hidden": 8,
    "layers": 1,
    "components": 2,
    "window": 5,
    "sample_period_s": 0.005,
    "inputs": "twist",  # the tool twist only; the commanded force: its own test below
}
NOISE_N = 0.2


def _episode(seed: int, n: int = 8000, bump: tuple[int, int] | None = None) -> Dataset:
    """f_z = 10 + 20·v_x + noise; ``bump`` adds 5 N to f_z on ticks [lo, hi), a "collision"."""
    rng = np.random.default_rng(seed)
    tick = np.arange(n, dtype=np.int64)
    t = tick * 0.001
    phase = 2 * np.pi * t / (1.7 + 0.2 * seed)
    vx, vy = 0.05 * np.sin(phase), 0.05 * np.cos(phase)
    fz = 10.0 + 20.0 * vx + rng.normal(0.0, NOISE_N, n)
    dist = np.full(n, "", dtype=object)
    normal = np.ones(n, dtype=bool)
    if bump is not None:
        fz[bump[0] : bump[1]] += 5.0
        dist[bump[0] : bump[1]] = "collision"
        normal[bump[0] : bump[1] + 500] = False
    zeros = np.zeros(n)
    cols = {
        "tick": tick,
        "t_s": t,
        "mode": ["normal"] * n,
        "phase": t / 2.0,
        "vx": vx,
        "vy": vy,
        "vz": rng.normal(0, 1e-3, n),
        "wx": zeros,
        "wy": zeros,
        "wz": zeros,
        "fx": rng.normal(0.0, NOISE_N, n),
        "fy": rng.normal(0.0, NOISE_N, n),
        "fz": fz,
        "mx": zeros,
        "my": zeros,
        "mz": zeros,
        "f_target_n": np.full(n, 10.0),
        "f_measured_n": fz,
        "stiffness_scale": np.ones(n),
        "friction_mu": np.full(n, 0.3),
        "contact": [True] * n,
        "disturbance": dist.astype(str).tolist(),
        "normal": normal,
    }
    scenario = {"name": "synthetic", "seed": seed, "disturbances": []}
    if bump is not None:
        scenario["disturbances"] = [
            {"kind": "collision", "at_s": bump[0] / 1000, "duration_s": (bump[1] - bump[0]) / 1000}
        ]
    meta = make_meta(scenario, scenario_path="-", controller="none", dt_s=0.001)
    return Dataset(table_from_columns(cols), meta, name=f"synthetic-s{seed}")


HOLD_OUT_ONE = {"val_fraction": 0.5}
"""Half of the fixture's two episodes: one held out whole (at 0.2 each is cut in time blocks)."""


@pytest.fixture(scope="module")
def trained():
    datasets = [_episode(0), _episode(1)]
    config = TrainConfig(**TINY, **HOLD_OUT_ONE)
    return datasets, config, train(datasets, config, progress=False)


def test_training_lowers_the_validation_nll_and_learns_the_velocity_dependence(trained):
    _, config, result = trained
    m = result.metrics
    assert m["val_nll_per_step"] < m["initial_val_nll_per_step"] - 1.0
    assert m["windows"]["train"] > 1000 and m["windows"]["val"] > 1000
    assert m["split"]["method"] == "episodes"
    # Early stopping ran past the best epoch, and the net returned has that epoch's weights:
    # its validation NLL, computed again, is the best one, not the last epoch's.
    assert m["best_epoch"] < m["epochs_run"] <= config.epochs
    assert mean_nll(result.net, result.split.val) == m["val_nll_per_step"]
    assert result.history[-1]["val_nll"] != m["val_nll_per_step"]
    # The predicted mean of f_z follows 10 + 20·v_x: a model blind to v would miss by the
    # signal's spread, 20 · 0.05 / √2 ≈ 0.71 N.
    val = result.split.val
    _, mean, std = window_outputs(result.net, val)
    truth = 10.0 + 20.0 * val.v[:, -1, 0]
    rms = float(np.sqrt(np.mean((mean[:, 2] - truth) ** 2)))
    assert rms < 0.1, rms
    # σ of a 5-tick mean of the noise: 0.2 / √5 ≈ 0.089 N; the model learns about that.
    assert 0.05 < float(np.median(std[:, 2])) < 0.15
    cov = m["val_coverage_3sigma"]
    assert cov["fz"] > 0.95 and cov["all"] > 0.9


def test_training_calibrates_a_reference_per_judged_samples_count(trained):
    _, config, result = trained
    m = result.metrics
    table = m["score_reference_by_samples"]
    assert len(table) == config.window
    # The same quantile of the newest k steps' log-likelihood on the validation windows.
    steps = window_log_probs(result.net, result.split.val)[0]  # (B, L)
    for k in (1, 3, config.window):
        want = np.quantile(steps[:, -k:].sum(axis=1), m["score_reference_quantile"])
        assert table[k - 1] == pytest.approx(want, rel=1e-9)
    # The whole window's is the reference the manifest has always had.
    assert m["score_reference"] == pytest.approx(
        np.quantile(window_outputs(result.net, result.split.val)[0], 0.001), rel=1e-9
    )


def test_model_eval_lists_the_normal_samples_farthest_from_the_prediction(trained, tmp_path):
    from comply.training.evaluate import worst_samples

    _, config, result = trained
    where = save_model(
        tmp_path, "m", result.net, sample_period_s=config.sample_period_s, training={},
        metrics={}, inputs=("vx", "vy", "vz", "wx", "wy", "wz"),
    )  # fmt: skip
    # A 3 N bump on f_z in normal wiping (no disturbance label): the worst samples are there.
    ds = _episode(5, bump=(4000, 4050))
    table = ds.table.set_column(
        ds.table.column_names.index("normal"), "normal", pa.array(np.ones(len(ds), bool))
    )
    ds = Dataset(table, ds.meta, ds.name)
    r = score_dataset([load_model(where)], ds, hop_ticks=5, worst=3)
    (rows,) = r["worst"].values()
    assert len(rows) == 3 and all(3.8 <= w["t_s"] <= 4.1 for w in rows), rows
    assert all(w["error_n"][2] > 1.0 and w["z"][2] > 0 for w in rows)
    assert score_dataset([load_model(where)], ds, hop_ticks=5)["worst"] == {}
    # Ranked by Σ z²; the figures are the sample's error and z per axis.
    mean, std = np.zeros((3, 3)), np.ones((3, 3))
    f = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 0.0], [0.0, -2.0, 0.0]])
    got = worst_samples(np.arange(3.0), np.zeros(3), mean, std, f, 2)
    assert [w["t_s"] for w in got] == [1.0, 2.0] and got[1]["z"] == [0.0, -2.0, 0.0]


def test_training_is_deterministic_for_a_seed(trained):
    datasets, config, result = trained
    again = train(datasets, config, progress=False)
    assert again.metrics["val_nll_per_step"] == result.metrics["val_nll_per_step"]
    for k, v in result.net.state_dict().items():
        assert torch.equal(again.net.state_dict()[k], v), k


def test_train_config_names_the_bad_key():
    with pytest.raises(ConfigError, match=r"train\.batch_size = 0: expected an integer in \[1, "):
        TrainConfig(batch_size=0)
    with pytest.raises(ConfigError, match=r"train\.learning_rate = 'x'"):
        TrainConfig(learning_rate="x")
    with pytest.raises(ConfigError, match=r"train\.sample_period_s = nan"):
        TrainConfig(sample_period_s=float("nan"))


def test_comply_train_writes_a_loadable_model_and_model_eval_scores_it(
    trained, tmp_path: Path, capsys
):
    datasets, _, result = trained
    files = [str(write_dataset(tmp_path / f"{d.name}.parquet", d)) for d in datasets]
    models = tmp_path / "models"
    argv = ["train", *files, "--name", "tiny", "--models-dir", str(models), "--no-progress"]
    for k, v in {**TINY, **HOLD_OUT_ONE}.items():
        argv += ["--" + k.replace("_", "-"), str(v)]
    assert comply(argv) == 0
    assert "wrote" in capsys.readouterr().out
    loaded = load_model(resolve(models, "tiny"))
    manifest = loaded.info.manifest
    assert manifest["metrics"]["val_nll_per_step"] == result.metrics["val_nll_per_step"]
    assert manifest["sample_period_s"] == 0.005
    assert manifest["architecture"]["hidden"] == 8
    t = manifest["training"]
    assert [d["file"] for d in t["datasets"]] == ["synthetic-s0.parquet", "synthetic-s1.parquet"]
    assert len(t["datasets"][0]["sha256"]) == 64 and t["scenarios"] == ["synthetic"]
    assert t["config"]["components"] == 2 and t["command"].startswith("comply train ")
    assert "--hidden 8" in t["command"] and "--window 5" in t["command"]
    assert "--threads" not in t["command"]  # the default (1): left out
    # The served graph beside the weights, checked on four validation windows.
    assert len(manifest["onnx"]["check_windows"]) == 4
    assert load_model(resolve(models, "tiny"), runtime=True).runtime_source == "model.onnx"

    # Offline evaluation: a held-out episode with a 5 N "collision" on f_z.
    test = write_dataset(tmp_path / "test.parquet", _episode(7, bump=(5000, 5600)))
    report = evaluate_models(["tiny"], [str(test)], models_dir=models, hop_ticks=5, threads=1)
    r = report["datasets"][0]
    assert report["models"] == ["tiny@v1"]
    assert r["windows"]["collision"] == 120  # ends on the 5-tick grid in [5000, 5600)
    assert r["auc"]["collision"] > 0.95
    assert r["coverage_3sigma"]["tiny@v1"]["fz"] > 0.95
    # Normal windows: before the bump and from 500 ticks after it; "before" keeps the first part.
    before = evaluate_models(
        ["tiny"], [str(test)], models_dir=models, hop_ticks=5, threads=1, normal_scope="before"
    )["datasets"][0]
    n_before = len(range(25, 5000, 5))  # ends on the grid from the first full window (tick 24)
    assert before["windows"]["normal"] == n_before < r["windows"]["normal"]
    assert before["windows"]["collision"] == 120
    out = tmp_path / "eval.json"
    assert comply(["model-eval", "tiny", str(test), "--models-dir", str(models), "--hop-ticks",
                   "5", "--threads", "1", "--json", str(out)]) == 0  # fmt: skip
    assert json.loads(out.read_text())["datasets"][0]["auc"] == r["auc"]
    assert "| test.parquet |" in capsys.readouterr().out


def test_comply_train_validates_on_the_named_episodes(tmp_path: Path, capsys, monkeypatch):
    """--val-datasets holds out the files named, however spelt, whatever the seed draws; the
    manifest's split and command say so; a file not among the datasets is an error."""
    files = [str(write_dataset(tmp_path / f"e{s}.parquet", _episode(s, n=3000))) for s in range(3)]
    monkeypatch.chdir(tmp_path)
    models = tmp_path / "models"
    base = ["train", *files, "--name", "tiny", "--models-dir", str(models), "--no-progress",
            "--epochs", "1", "--hidden", "4", "--window", "5",
            "--sample-period-s", "0.005"]  # fmt: skip
    assert comply([*base, "--val-datasets", "./e0.parquet"]) == 0
    t = load_model(resolve(models, "tiny")).info.manifest["training"]
    assert t["split"]["method"] == "episodes"
    assert [Path(p).name for p in t["split"]["val_datasets"]] == ["e0.parquet"]
    assert "--val-datasets ./e0.parquet" in t["command"]
    # The seed draws e1 or e2 at 0.2 of three; e0 is held out anyway with another seed.
    assert comply([*base, "--val-datasets", files[0], "--seed", "5"]) == 0
    t = load_model(resolve(models, "tiny")).info.manifest["training"]
    assert [Path(p).name for p in t["split"]["val_datasets"]] == ["e0.parquet"]
    capsys.readouterr()
    assert comply([*base, "--val-datasets", str(tmp_path / "other.parquet")]) == 2
    assert "other.parquet is not among the datasets given" in capsys.readouterr().err
    assert comply([*base, "--val-datasets", *files]) == 2
    assert "name at least one and not all" in capsys.readouterr().err


def test_model_eval_of_a_dataset_without_a_usable_window_reports_no_figures(tmp_path: Path):
    config = TrainConfig(**TINY)
    for name in ("a", "b"):
        save_model(tmp_path, name, ForceNet(config.net_config()), sample_period_s=0.005,
                   training={}, metrics={})  # fmt: skip
    models = [load_model(resolve(tmp_path, n)) for n in ("a", "b")]
    short = _episode(0, n=20)  # shorter than one window's 25 ticks
    r = score_dataset(models, short, hop_ticks=5)
    assert r["windows"] == {"normal": 0}
    assert r["nll_per_step"] == {"a@v1": None, "b@v1": None, "combined": None}
    assert r["coverage_3sigma"]["combined"]["all"] is None and r["auc"] == {}
    out = io.StringIO()
    print_table({"models": ["a@v1", "b@v1"], "hop_ticks": 5, "normal_scope": "all",
                 "datasets": [r]}, out)  # fmt: skip
    assert "| synthetic-s0 | 0 | — |" in out.getvalue()


def test_a_linear_velocity_model_trains_saves_and_is_served_on_the_linear_twist(tmp_path: Path):
    from common.forcemodel.repository import INPUT_SETS
    from services.predictor.buffer import MODE_COL, ROW_WIDTH
    from services.predictor.scorer import ModelSet, model_window, served_model

    datasets = [_episode(0, n=3000), _episode(1, n=3000)]
    config = TrainConfig(**{**TINY, "epochs": 3, "inputs": "linear"})
    result = train(datasets, config, progress=False)
    assert result.net.config.input_dim == 3 and result.split.train.v.shape[-1] == 3
    where = save_model(
        tmp_path, "lin", result.net, sample_period_s=config.sample_period_s,
        training={}, metrics={}, inputs=INPUT_SETS["linear"],
    )  # fmt: skip
    loaded = load_model(where)
    assert loaded.info.inputs == ("vx", "vy", "vz")
    served = served_model(loaded, 0.001)
    assert served.input_cols == (0, 1, 2)
    rows = np.random.default_rng(0).normal(size=(served.need_ticks, ROW_WIDTH))
    rows[:, MODE_COL] = 0  # normal
    s = ModelSet((served,)).score(rows)
    w = rows.reshape(served.window, served.stride_ticks, -1).mean(axis=1)
    ll, _, _ = model_window(loaded.net, w[:, :3], w[:, 6:9])
    assert s.per_model[0] == pytest.approx(ll)
    with pytest.raises(ConfigError, match=r"train\.inputs = 'angular'"):
        TrainConfig(inputs="angular")


def _profile_episode(seed: int, n: int = 8000) -> Dataset:
    """``_episode`` with a commanded force 10 + 5·sin(2π t / 2.3 s) that f_z follows; the motion
    does not tell the phase of the profile (another period)."""
    ds = _episode(seed, n)
    target = 10.0 + 5.0 * np.sin(2 * np.pi * ds.column("t_s") / 2.3 + seed)
    fz = ds.column("fz") - 10.0 + target
    return _with_columns(ds, f_target_n=target, fz=fz, f_measured_n=fz)


def _with_columns(ds: Dataset, **columns: np.ndarray) -> Dataset:
    """``ds`` with the named columns replaced."""
    table = ds.table
    for name, values in columns.items():
        table = table.set_column(table.column_names.index(name), name, pa.array(values))
    return Dataset(table, ds.meta, ds.name)


def test_a_model_given_the_commanded_force_learns_a_profile_the_motion_does_not_show(
    tmp_path: Path,
):
    from common.forcemodel.repository import INPUT_SETS
    from services.predictor.buffer import MODE_COL, ROW_WIDTH
    from services.predictor.scorer import ModelSet, model_window, served_model

    datasets = [_profile_episode(0), _profile_episode(1)]
    with_target = train(datasets, TrainConfig(**{**TINY, "inputs": "twist_target"}), False)
    motion_only = train(datasets, TrainConfig(**TINY), False)
    assert with_target.net.config.input_dim == 7
    # The profile spans ±5 N: guessed from the motion, f_z is predicted to about its spread;
    # with the command, to the noise (0.2 N per tick, ~0.09 N per 5-tick sample).
    val = with_target.split.val
    _, mean, _ = window_outputs(with_target.net, val)
    rms_target = float(np.sqrt(np.mean((mean[:, 2] - val.f[:, -1, 2]) ** 2)))
    _, mean, _ = window_outputs(motion_only.net, motion_only.split.val)
    rms_motion = float(np.sqrt(np.mean((mean[:, 2] - motion_only.split.val.f[:, -1, 2]) ** 2)))
    assert rms_target < 0.5 < 2.0 < rms_motion, (rms_target, rms_motion)
    # Served: the predictor feeds the commanded force from column 10 of its rows.
    where = save_model(
        tmp_path, "tt", with_target.net, sample_period_s=TINY["sample_period_s"],
        training={}, metrics={}, inputs=INPUT_SETS["twist_target"],
    )  # fmt: skip
    loaded = load_model(where)
    served = served_model(loaded, 0.001)
    assert served.input_cols == (0, 1, 2, 3, 4, 5, 10)
    rows = np.random.default_rng(0).normal(size=(served.need_ticks, ROW_WIDTH))
    rows[:, MODE_COL] = 0  # normal
    s = ModelSet((served,)).score(rows)
    w = rows.reshape(served.window, served.stride_ticks, -1).mean(axis=1)
    ll, _, _ = model_window(loaded.net, w[:, [0, 1, 2, 3, 4, 5, 10]], w[:, 6:9])
    assert s.per_model[0] == pytest.approx(ll)
    np.testing.assert_array_equal(
        TrainConfig(inputs="twist_target").input_noise(), [0.0] * 3 + [0.05] * 3 + [0.0]
    )


def _friction_episode(seed: int, n: int = 8000) -> Dataset:
    """``_episode`` on a surface of friction μ = 0.2 + 0.15·seed, which the controller's
    estimate ``friction_mu`` carries: f_x = −μ·f_z·v_x / 0.05 m/s (a friction against the
    motion that grows with its speed, smooth for the tiny test network)."""
    ds = _episode(seed, n)
    mu = 0.2 + 0.15 * seed
    vx, fz = ds.column("vx"), ds.column("fz")
    fx = -mu * fz * vx / 0.05 + np.random.default_rng(seed).normal(0.0, NOISE_N, n)
    return _with_columns(ds, fx=fx, friction_mu=np.full(n, mu))


def test_a_model_given_the_friction_estimate_predicts_the_sliding_force_of_each_surface(
    tmp_path: Path,
):
    from common.forcemodel.repository import INPUT_SETS
    from services.predictor.buffer import FRICTION_COL, MODE_COL, ROW_WIDTH
    from services.predictor.scorer import ModelSet, model_window, served_model

    datasets = [_friction_episode(k) for k in range(5)]  # μ 0.2, 0.35, 0.5, 0.65, 0.8
    config = {**TINY, "inputs": "linear_target_mu"}
    with_mu = train(datasets, TrainConfig(**config), False, val=[1])  # μ 0.35 held out
    without = train(datasets, TrainConfig(**{**config, "inputs": "linear_target"}), False, val=[1])
    assert with_mu.net.config.input_dim == 5

    def fx_rms(result) -> float:
        val = result.split.val
        _, mean, _ = window_outputs(result.net, val)
        return float(np.sqrt(np.mean((mean[:, 0] - val.f[:, -1, 0]) ** 2)))

    # The sliding force's amplitude is 2–8 N across the surfaces: without μ̂ the held-out
    # surface's is guessed from the others' (1 N off), with it predicted to about the noise.
    rms_mu, rms_without = fx_rms(with_mu), fx_rms(without)
    assert rms_mu < 0.3 < 0.8 < rms_without, (rms_mu, rms_without)
    where = save_model(
        tmp_path, "mu", with_mu.net, sample_period_s=TINY["sample_period_s"],
        training={}, metrics={}, inputs=INPUT_SETS["linear_target_mu"],
    )  # fmt: skip
    loaded = load_model(where)
    served = served_model(loaded, 0.001)
    assert served.input_cols == (0, 1, 2, 10, FRICTION_COL)
    rows = np.random.default_rng(0).normal(size=(served.need_ticks, ROW_WIDTH))
    rows[:, MODE_COL] = 0  # normal
    s = ModelSet((served,)).score(rows)
    w = rows.reshape(served.window, served.stride_ticks, -1).mean(axis=1)
    ll, _, _ = model_window(loaded.net, w[:, [0, 1, 2, 10, FRICTION_COL]], w[:, 6:9])
    assert s.per_model[0] == pytest.approx(ll)
    np.testing.assert_array_equal(
        TrainConfig(inputs="linear_target_mu", input_noise_m_s=0.01).input_noise(),
        [0.01] * 3 + [0.0, 0.0],
    )


def test_the_repository_rejects_a_model_of_unknown_inputs(tmp_path: Path):
    from common.errors import ModelError

    net = ForceNet(TrainConfig(**TINY).net_config())
    where = save_model(
        tmp_path, "odd", net, sample_period_s=0.005, training={}, metrics={},
        inputs=("vx", "vy", "vz", "wx", "wy", "fz"),
    )  # fmt: skip
    with pytest.raises(ModelError, match=r"inputs \['vx', 'vy', 'vz', 'wx', 'wy', 'fz'\]"):
        load_model(where)


def test_input_noise_is_per_feature_in_physical_units():
    np.testing.assert_array_equal(TrainConfig().input_noise(), [0.0] * 4)  # linear_target
    twist = TrainConfig(inputs="twist")
    np.testing.assert_array_equal(twist.input_noise(), [0.0] * 3 + [0.05] * 3)
    lin = TrainConfig(inputs="linear", input_noise_m_s=0.01)
    np.testing.assert_array_equal(lin.input_noise(), [0.01] * 3)
    with pytest.raises(ConfigError, match="input_noise_rad_s"):
        TrainConfig(input_noise_rad_s=-1.0)


def test_a_floor_share_needs_the_commanded_force_among_the_inputs():
    config = TrainConfig(inputs="linear_target_mu", sigma_floor_n=3.0, sigma_floor_share=0.15)
    net = config.net_config()
    assert (net.sigma_floor_share, net.target_input) == (0.15, 3)  # vx vy vz f_target_n μ̂
    with pytest.raises(ConfigError, match="sigma_floor_share needs the commanded force"):
        TrainConfig(inputs="twist", sigma_floor_share=0.15)


def test_train_without_options_is_the_recipe_of_the_shipped_wiping_model():
    # `comply train DATA...` trains as the default model of normal wiping was trained: every
    # option its manifest records has TrainConfig's default value.
    shipped = read_manifest(resolve(MODELS_DIR, "wipe")).manifest["training"]["config"]
    defaults = dataclasses.asdict(TrainConfig())
    assert {k: v for k, v in shipped.items() if defaults[k] != v} == {}
