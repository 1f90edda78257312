"""The served network in ONNX Runtime: export, the loader's checks of the graph, the closed-form
log-likelihood, and the equality of the ONNX Runtime and torch scoring paths."""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from common.errors import ModelError, ModelFileError
from common.forcemodel import onnxnet
from common.forcemodel.net import ForceNet, NetConfig
from common.forcemodel.onnxnet import (
    ONNX_FILE,
    OnnxForceNet,
    check_against_torch,
    export_onnx,
    mixture_log_prob,
    mixture_moments,
    synthetic_windows,
)
from common.forcemodel.repository import (
    MANIFEST_FILE,
    list_models,
    load_model,
    resolve,
    save_model,
    sha256_of,
)
from services.predictor.buffer import ROW_WIDTH
from services.predictor.config import SHIPPED_MODELS
from services.predictor.scorer import (
    ModelSet,
    ServedModel,
    served_model,
    torch_model_window,
    warm_up,
)
from tests.support.paths import MODELS

DT_S = 0.001


def _net(seed: int = 0, **arch) -> ForceNet:
    torch.manual_seed(seed)
    config = {"hidden": 8, "layers": 2, "components": 3, "window": 6, **arch}
    net = ForceNet(NetConfig(**config))
    g = torch.Generator().manual_seed(seed)
    d = net.config.input_dim
    net.set_normalisation(
        torch.randn(200, d, generator=g) * 0.05 + 0.01, torch.randn(200, 3, generator=g) * 3 + 5
    )
    return net.eval().requires_grad_(False)


def _manifest(d: Path) -> dict:
    return json.loads((d / MANIFEST_FILE).read_text())


def _write_manifest(d: Path, m: dict) -> None:
    (d / MANIFEST_FILE).write_text(json.dumps(m))


def _replace_onnx(d: Path, blob: bytes) -> None:
    """Write ``blob`` as the version's ONNX file with the manifest's size and sha256 fixed, so
    only a later check can object."""
    (d / ONNX_FILE).write_bytes(blob)
    m = _manifest(d)
    m["onnx"]["sha256"], m["onnx"]["bytes"] = sha256_of(blob), len(blob)
    _write_manifest(d, m)


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    return save_model(tmp_path, "tiny", _net(), sample_period_s=0.004, training={}, metrics={})


# --------------------------------------------------------------------------- closed form


@pytest.mark.parametrize("k, d", [(1, 1), (3, 3), (5, 2)])
def test_the_closed_form_log_likelihood_is_torch_distributions(k, d):
    """Random mixtures (some components nearly weightless, some sharp): log p, mean and
    variance as MixtureSameFamily(Categorical, Independent(Normal)) computes them, float64."""
    rng = np.random.default_rng(k * 10 + d)
    shape = (7, 4)
    logits = rng.normal(0, 4, (*shape, k))
    mu = rng.normal(0, 2, (*shape, k, d))
    log_sigma = rng.uniform(math.log(1e-3), math.log(1e2), (*shape, k, d))
    x = rng.normal(0, 3, (*shape, d))
    t = [torch.from_numpy(a) for a in (logits, mu, log_sigma, x)]
    mix = MixtureSameFamily(Categorical(logits=t[0]), Independent(Normal(t[1], t[2].exp()), 1))
    np.testing.assert_allclose(
        mixture_log_prob(logits, mu, log_sigma, x), mix.log_prob(t[3]).numpy(), rtol=1e-12
    )
    mean, var = mixture_moments(logits, mu, log_sigma)
    np.testing.assert_allclose(mean, mix.mean.numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(var, mix.variance.numpy(), rtol=1e-12)


def test_the_closed_form_is_stable_far_out_and_nan_on_nan():
    logits, mu, log_sigma = np.zeros(2), np.zeros((2, 1)), np.full((2, 1), math.log(1e-3))
    far = mixture_log_prob(logits, mu, log_sigma, np.array([1e3]))  # z = 1e6: no underflow
    assert far == pytest.approx(-0.5e12 - math.log(1e-3) - 0.5 * math.log(2 * math.pi))
    assert math.isnan(mixture_log_prob(np.array([0.0, math.nan]), mu, log_sigma, np.zeros(1)))


# --------------------------------------------------------------------------- export


@pytest.mark.parametrize(
    "arch",
    [
        {"layers": 1},
        {"layers": 2},
        {"layers": 3, "input_dim": 4, "sigma_floor_n": 2.5},
        {"layers": 2, "components": 1, "window": 2, "input_dim": 7},
        {"layers": 2, "input_dim": 4, "sigma_floor_n": 0.5, "sigma_floor_share": 0.3,
         "target_input": 3},
    ],
)  # fmt: skip
def test_the_exported_graph_is_the_torch_network(arch):
    """Mixture parameters of every judged count, and the window's (ℓ, μ, σ) as the torch
    path computes them."""
    net = _net(1, **arch)
    served = OnnxForceNet(export_onnx(net), net, "test")
    windows = synthetic_windows(net, 6)
    if net.config.sigma_floor_share:  # commanded forces of 5-40 N: the share's floor binds
        t = net.config.target_input
        for i, v in enumerate(windows):
            v[:, t] = np.linspace(5.0, 40.0, v.shape[0]) * (1 + 0.1 * i)
    assert check_against_torch(served, net, windows, "test") < 1e-6
    rng = np.random.default_rng(2)
    f = 5 + 3 * rng.standard_normal((net.config.window, 3))
    for v in windows:
        for k in sorted({0, 1, net.config.window - 1, net.config.window}):
            got, want = served.window(v, f, k), torch_model_window(net, v, f, k)
            # The floor share's correction is the same float64 number on both paths; the
            # log-density it is added to is what float32 rounds (relative to it).
            corr = served.scale_correction(v[-(k or net.config.window) :])
            assert got[0] - corr == pytest.approx(want[0] - corr, rel=1e-6)
            np.testing.assert_allclose(got[1], want[1], rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(got[2], want[2], rtol=1e-6, atol=1e-6)


def test_the_floor_share_bounds_each_samples_sigma_by_its_commanded_force():
    net = _net(1, input_dim=4, sigma_floor_n=1.0, sigma_floor_share=0.25, target_input=3)
    v = torch.zeros(1, net.config.window, 4)
    v[0, :, 3] = torch.linspace(2.0, 40.0, net.config.window)  # |f_target| 2 … 40 N
    sigma = net.mixture(v).component_distribution.base_dist.scale * net.out_std  # (1, L, K, D)
    least = sigma.amin(dim=(-1, -2))[0]  # per sample [N]
    want = torch.maximum(0.25 * v[0, :, 3], torch.tensor(1.0))
    assert torch.all(least >= want * (1 - 1e-5)), (least, want)
    assert torch.isclose(least[-1], torch.tensor(10.0), rtol=1e-4)  # 40 N → 10 N: it binds
    # The log-likelihood is of the force in units of the floor: + D·log(floor / floor_n).
    corr = net.scale_correction(v)[0]
    np.testing.assert_allclose(corr.numpy(), 3 * np.log(np.maximum(want.numpy(), 1.0)), rtol=1e-6)
    served = OnnxForceNet(export_onnx(net), net, "test")
    assert served.scale_correction(v[0, -2:].numpy()) == pytest.approx(float(corr[-2:].sum()))
    with pytest.raises(ModelError, match="sigma_floor_share needs the commanded force"):
        NetConfig(input_dim=4, sigma_floor_share=0.1)
    with pytest.raises(ModelError, match="target_input"):
        NetConfig(input_dim=4, target_input=4)


def test_the_export_is_deterministic():
    assert export_onnx(_net(3)) == export_onnx(_net(3)) != export_onnx(_net(4))


def test_a_non_finite_network_output_is_nan_and_refused_by_the_warm_up():
    net = _net()
    with torch.no_grad():
        net.head.bias[0] = math.nan
    served = OnnxForceNet(export_onnx(net), net, "nan")
    ll, mean, sigma = served.window(np.zeros((6, 6)), np.zeros((6, 3)), 1)
    assert math.isnan(ll) and np.isnan(mean).all() and np.isnan(sigma).all()
    model = ServedModel("nan", "v1", served, window=6, stride_ticks=4, sample_period_s=0.004)
    with pytest.raises(ModelError, match="non-finite"):
        warm_up(model)


# --------------------------------------------------------------------------- repository


def test_save_writes_the_graph_beside_the_weights_and_the_loader_serves_it(saved):
    m = _manifest(saved)["onnx"]
    blob = (saved / ONNX_FILE).read_bytes()
    assert m["file"] == ONNX_FILE and m["bytes"] == len(blob) and m["sha256"] == sha256_of(blob)
    assert m["graph"] == onnxnet.GRAPH and "check_windows" not in m and m["max_abs_error"] < 1e-6
    plain = load_model(saved)
    assert plain.runtime is None and plain.runtime_source == ""
    loaded = load_model(saved, runtime=True)
    assert loaded.runtime_source == ONNX_FILE
    assert served_model(loaded, DT_S).net is loaded.runtime
    assert served_model(plain, DT_S).net is plain.net


def test_check_windows_are_recorded_and_checked(tmp_path):
    net = _net()
    windows = synthetic_windows(net, 3) + 0.5
    d = save_model(
        tmp_path, "w", net, sample_period_s=0.004, training={}, metrics={}, check_windows=windows
    )
    recorded = np.asarray(_manifest(d)["onnx"]["check_windows"], dtype=np.float32)
    np.testing.assert_array_equal(recorded, windows)  # exact: float32 through JSON
    assert load_model(d, runtime=True).runtime is not None
    m = _manifest(d)
    m["onnx"]["check_windows"] = [[[0.0] * 6] * 5]  # 5 samples, the window has 6
    _write_manifest(d, m)
    with pytest.raises(ModelError, match=r"onnx\.check_windows is not a list of 1–64 windows"):
        load_model(d)


def test_a_version_without_a_graph_is_exported_at_load(saved):
    """As the versions shipped before the graph: no ``onnx`` in the manifest, no file."""
    m = _manifest(saved)
    del m["onnx"]
    _write_manifest(saved, m)
    (saved / ONNX_FILE).unlink()
    loaded = load_model(saved, runtime=True)
    assert loaded.runtime_source == "exported at load"
    v, f = synthetic_windows(loaded.net, 2)[1], np.full((6, 3), 5.0)
    assert loaded.runtime.window(v, f, 1)[0] == pytest.approx(
        torch_model_window(loaded.net, v, f, 1)[0], rel=1e-6
    )


def test_an_altered_graph_fails_its_sha256_naming_the_model(saved):
    blob = bytearray((saved / ONNX_FILE).read_bytes())
    blob[-10] ^= 0xFF
    (saved / ONNX_FILE).write_bytes(bytes(blob))
    load_model(saved)  # the torch model does not read it
    with pytest.raises(ModelError, match=r"tiny@v1: .*model\.onnx: sha256 .* does not match"):
        load_model(saved, runtime=True)


def test_a_file_that_is_not_onnx_is_refused_naming_the_model(saved):
    _replace_onnx(saved, b"\x08\x07garbage, not a protobuf of a model" * 50)
    with pytest.raises(ModelError, match=r"tiny@v1: .*model\.onnx: not an ONNX model"):
        load_model(saved, runtime=True)


def test_another_models_graph_is_refused_naming_the_model_and_the_error(saved):
    """A valid graph of the same architecture, its sha256 in the manifest: only the check
    against the torch network can tell, and it does."""
    _replace_onnx(saved, export_onnx(_net(seed=9)))
    with pytest.raises(
        ModelError,
        match=r"tiny@v1: .*model\.onnx: the ONNX graph differs from the torch network by "
        r"[0-9.e+-]+ in the (mixture weights|means|log-sigmas) \(check window \d, [16] judged\), "
        r"more than the 1e-05 allowed",
    ):
        load_model(saved, runtime=True)


def test_a_graph_of_another_architecture_is_refused(saved):
    _replace_onnx(saved, export_onnx(_net(window=7)))
    with pytest.raises(ModelError, match=r"tiny@v1: .*the graph takes .* comply\.force_model"):
        load_model(saved, runtime=True)


def test_a_graph_with_external_data_is_refused(saved):
    import onnx

    model = onnx.load_from_string((saved / ONNX_FILE).read_bytes())
    tensor = model.graph.initializer[0]
    tensor.data_location = onnx.TensorProto.EXTERNAL
    entry = tensor.external_data.add()
    entry.key, entry.value = "location", "../../../../etc/passwd"
    _replace_onnx(saved, model.SerializeToString())
    with pytest.raises(ModelError, match="stored outside the file"):
        load_model(saved, runtime=True)


def test_a_graph_whose_size_is_not_the_manifests_is_refused_before_reading(saved):
    declared = _manifest(saved)["onnx"]["bytes"]
    os.truncate(saved / ONNX_FILE, 1 << 30)  # sparse: nothing allocated
    with pytest.raises(ModelFileError, match=f"{1 << 30} bytes, the manifest says {declared}"):
        load_model(saved, runtime=True)
    m = _manifest(saved)
    m["onnx"]["bytes"] = 1 << 30
    _write_manifest(saved, m)
    with pytest.raises(ModelError, match=r"onnx\.bytes = 1073741824; .* at most"):
        load_model(saved)  # the manifest's size itself is checked whether or not it is read


def test_a_graph_behind_a_symbolic_link_is_refused(saved, tmp_path):
    outside = tmp_path / "elsewhere.onnx"
    (saved / ONNX_FILE).rename(outside)
    (saved / ONNX_FILE).symlink_to(outside)
    with pytest.raises(ModelFileError, match=r"model\.onnx: a symbolic link"):
        load_model(saved, runtime=True)


def test_a_missing_graph_file_is_named(saved):
    (saved / ONNX_FILE).unlink()
    with pytest.raises(ModelFileError, match=r"model\.onnx: ONNX file missing"):
        load_model(saved, runtime=True)


@pytest.mark.parametrize(
    "key, value, text",
    [
        ("file", "../model.onnx", "onnx.file '../model.onnx' is not 'model.onnx'"),
        ("sha256", "ABC", "onnx.sha256 'ABC' is not 64 lowercase hex digits"),
        ("graph", "other/2", "onnx.graph 'other/2'; this comply serves"),
        ("bytes", "12", "manifest.onnx.bytes: expected"),
    ],
)
def test_the_manifests_graph_entry_is_checked(saved, key, value, text):
    m = _manifest(saved)
    m["onnx"][key] = value
    _write_manifest(saved, m)
    with pytest.raises(ModelError, match=re.escape(text)):
        load_model(saved, runtime=True)


# --------------------------------------------------------------------------- shipped models


def test_every_shipped_version_passes_the_check_of_its_exported_graph():
    """A version trained before the graph was written has no ONNX file: it is exported at load
    and checked on synthetic windows; a later one (envelope/v1) serves its file, checked on
    the windows its manifest names."""
    refs = [f"{n}@{v}" for n, vs in list_models(MODELS).items() for v in vs]
    assert len(refs) >= 3
    with_file = []
    for ref in refs:
        path = resolve(MODELS, ref)
        loaded = load_model(path, runtime=True)
        has_file = (path / ONNX_FILE).is_file()
        assert loaded.runtime_source == ("model.onnx" if has_file else "exported at load"), ref
        with_file += [ref] if has_file else []
    assert with_file == ["envelope@v1"]


def _rows(n: int, push_n: float = 0.0) -> np.ndarray:
    """Buffer rows of a wiped circle at 10 N (the bench's telemetry), the last ``n // 4``
    ticks pushed by ``push_n`` along f_z."""
    t = np.arange(n)[:, None] * DT_S
    rows = np.zeros((n, ROW_WIDTH))
    rows[:, 0:2] = 0.08 * np.concatenate([np.cos(t), np.sin(t)], axis=1)
    rows[:, 5:6] = 0.1
    rows[:, 6:9] = np.concatenate([0.5 * np.sin(t), 0.5 * np.cos(t), -10 + 0.3 * np.sin(7 * t)], 1)
    rows[-n // 4 :, 8] -= push_n
    rows[:, 9], rows[:, 10] = -rows[:, 8], 10.0
    return rows


@pytest.mark.parametrize("samples", [1, 0])
def test_the_shipped_set_scores_the_same_with_onnx_runtime_and_with_torch(samples):
    """``wipe,recovery`` (the newest of each, the served default): per-model
    scores within 1e-6 relative, the mixed mean and σ within 1e-6 N, on normal and on pushed
    windows."""
    refs = SHIPPED_MODELS.split(",")
    paths = [resolve(MODELS, r) for r in refs]
    by_torch = ModelSet(tuple(served_model(load_model(p), DT_S, samples) for p in paths))
    by_onnx = ModelSet(
        tuple(served_model(load_model(p, runtime=True), DT_S, samples) for p in paths)
    )
    assert all(isinstance(m.net, OnnxForceNet) for m in by_onnx.models)
    need = by_torch.need_ticks
    for push in (0.0, 2.0, 15.0):
        rows = _rows(need + 200, push)
        for end in range(need, need + 200, 37):
            a, b = by_torch.score(rows[:end]), by_onnx.score(rows[:end])
            np.testing.assert_allclose(b.per_model, a.per_model, rtol=1e-6)
            np.testing.assert_allclose(b.f_mean_tool, a.f_mean_tool, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(b.f_sigma_tool, a.f_sigma_tool, rtol=1e-6, atol=1e-6)
            np.testing.assert_array_equal(b.weights, a.weights)
