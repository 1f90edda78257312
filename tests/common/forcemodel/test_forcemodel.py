"""Force model core: the net's density, the shared window definition, the sum rule, the model
repository's validation, and the offline metrics (common/forcemodel/)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import resource
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from common.errors import ModelError, ModelFileError
from common.forcemodel.net import ForceNet, NetConfig
from common.forcemodel.repository import (
    MANIFEST_FILE,
    MAX_MANIFEST_BYTES,
    WEIGHTS_FILE,
    load_model,
    read_manifest,
    resolve,
    save_model,
    sha256_of,
)
from common.forcemodel.sumrule import mixture_log_likelihood, mode_span, weights_in_mode
from common.forcemodel.windows import window_of_recent, windows_at
from comply.training.dataset import Windows
from comply.training.evaluate import (
    average_ranks,
    coverage_3sigma,
    roc_auc,
    standardised_rms,
    window_outputs,
)

# --------------------------------------------------------------------------- NetConfig


@pytest.mark.parametrize(
    ("key", "value"),
    [("hidden", 0), ("layers", 9), ("components", "5"), ("window", 1), ("input_dim", True)],
)
def test_net_config_rejects_bad_values_naming_the_key_and_range(key, value):
    with pytest.raises(ModelError, match=rf"architecture\.{key} = .*expected an int in \["):
        NetConfig(**{key: value})


# --------------------------------------------------------------------------- ForceNet density


def _tiny_net(output_dim: int = 3, seed: int = 0) -> ForceNet:
    torch.manual_seed(seed)
    net = ForceNet(NetConfig(output_dim=output_dim, hidden=4, layers=1, components=3, window=4))
    g = torch.Generator().manual_seed(seed + 1)
    v = torch.randn(200, 6, generator=g) * torch.tensor([0.1, 0.2, 0.01, 0.5, 0.3, 0.2]) + 0.05
    f = torch.randn(200, output_dim, generator=g) * 4.0 + 10.0  # out_std ≈ 4: correction ≠ 0
    net.set_normalisation(v, f)
    with torch.no_grad():  # larger head weights: components that differ visibly
        net.head.weight.mul_(3.0)
    net.eval()
    return net


def test_log_prob_equals_a_direct_mixture_computation_in_physical_units():
    net = _tiny_net()
    c = net.config
    g = torch.Generator().manual_seed(7)
    v = torch.randn(5, c.window, 6, generator=g) * 0.1
    f = torch.randn(5, c.window, 3, generator=g) * 3.0 + 10.0
    with torch.no_grad():
        h, _ = net.gru((v - net.in_mean) / net.in_std)
        out = net.head(h)  # (B, L, K(1 + 2D))
        k, d = c.components, c.output_dim
        logits = out[..., :k]
        mu = out[..., k : k + k * d].reshape(5, c.window, k, d)
        sigma = (
            out[..., k + k * d :]
            .reshape(5, c.window, k, d)
            .clamp(math.log(1e-3), math.log(1e2))
            .exp()
        )
        f_n = (f - net.out_mean) / net.out_std
        per_comp = torch.distributions.Normal(mu, sigma).log_prob(f_n[..., None, :]).sum(-1)
        direct = torch.logsumexp(torch.log_softmax(logits, -1) + per_comp, -1)
        direct = direct - torch.log(net.out_std).sum()  # density of f, not of f_n
        got = net.log_prob(v, f)
    assert got.shape == (5, c.window)
    assert torch.log(net.out_std).sum() > 1.0  # the correction is not negligible here
    torch.testing.assert_close(got, direct, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(net.window_score(v, f), direct.sum(-1), rtol=1e-5, atol=1e-4)


def test_log_prob_integrates_to_one_over_the_physical_force():
    """exp(log_prob) is a density in N⁻¹ (1-D output): its integral over f is 1."""
    net = _tiny_net(output_dim=1)
    v = torch.randn(1, net.config.window, 6, generator=torch.Generator().manual_seed(3)) * 0.1
    grid = torch.linspace(-60.0, 80.0, 40001)  # f [N]; out_std ≈ 4 N, mixture well inside
    with torch.no_grad():
        lp = net.log_prob(v.expand(grid.numel(), -1, -1), grid[:, None, None].expand(-1, 4, 1))
    integral = torch.trapezoid(lp.exp().double(), grid.double(), dim=0)  # (L,)
    torch.testing.assert_close(integral, torch.ones_like(integral), rtol=0, atol=1e-4)


# --------------------------------------------------------------------------- windows


@pytest.mark.parametrize(("window", "stride"), [(20, 33), (4, 1), (3, 7)])
def test_windows_at_equals_window_of_recent(window, stride):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(window * stride + 500, 5))
    ends = np.array([window * stride - 1, window * stride + 17, x.shape[0] - 1])
    batch = windows_at(x, ends, window, stride)  # (3, L, 5)
    for b, e in enumerate(ends):
        recent = x[e - window * stride + 1 : e + 1]
        np.testing.assert_allclose(batch[b], window_of_recent(recent, window, stride), atol=1e-12)


def test_windows_at_rejects_ends_without_a_full_history():
    x = np.zeros((100, 2))
    assert windows_at(x, np.array([8, 99]), 3, 3).shape == (2, 3, 2)  # L·S − 1 = 8: the first
    for bad in (7, 100):
        with pytest.raises(ValueError, match="outside the data"):
            windows_at(x, np.array([bad]), 3, 3)


# --------------------------------------------------------------------------- sum rule


def test_mixture_log_likelihood_equals_the_direct_log_sum_exp():
    ll = [-3.2, -1.1, -7.5]
    w = [0.2, 0.5, 0.3]
    direct = math.log(sum(wi * math.exp(li) for wi, li in zip(w, ll, strict=True)))
    assert mixture_log_likelihood(ll, w) == pytest.approx(direct, rel=1e-12)
    uniform = math.log(sum(math.exp(li) for li in ll) / 3)
    assert mixture_log_likelihood(ll) == pytest.approx(uniform, rel=1e-12)


def test_the_newest_half_of_a_window_decides_who_judges():
    assert mode_span(660) == 330  # 20 samples of 33 ticks
    assert mode_span(7) == 4 and mode_span(1) == 1  # never empty


def test_weights_in_mode_zero_the_models_that_do_not_judge_the_window():
    modes = [None, ("adaptive", "recovery"), None]  # normal wiping, recovery, no selection
    w = [0.5, 0.3, 0.2]
    # stiff wiping: the recovery model does not judge
    np.testing.assert_allclose(weights_in_mode(w, modes, {"normal"}), [5 / 7, 0, 2 / 7])
    # any window reaching into adaptive or recovery: every model judges
    np.testing.assert_allclose(weights_in_mode(w, modes, {"recovery"}), w)
    np.testing.assert_allclose(weights_in_mode(w, modes, {"recovery", "normal"}), w)
    # nobody judges: every model does, with its own weight
    only_rec = [("adaptive", "recovery"), ("recovery",)]
    np.testing.assert_allclose(weights_in_mode([3.0, 1.0], only_rec, {"normal"}), [0.75, 0.25])
    with pytest.raises(ModelError, match="mode lists"):
        weights_in_mode([1.0], modes, {"normal"})


def test_manifest_select_gives_the_model_its_modes(saved):
    info = load_model(saved[0]).info
    assert info.modes is None  # its training says nothing about a selection
    manifest = dict(info.manifest, training={"config": {"select": "normal"}})
    assert dataclasses.replace(info, manifest=manifest).modes is None  # judges everywhere
    manifest = dict(info.manifest, training={"config": {"select": "misbehaviour"}})
    assert dataclasses.replace(info, manifest=manifest).modes == ("adaptive", "recovery")
    assert dataclasses.replace(info, manifest=dict(info.manifest, training=[1])).modes is None


def test_mixture_log_likelihood_is_stable_for_very_negative_scores_and_exact_for_one_model():
    ll = [-5000.0, -5001.0]
    assert mixture_log_likelihood(ll) == pytest.approx(
        -5000.0 + math.log((1 + math.exp(-1.0)) / 2), rel=1e-12
    )
    assert mixture_log_likelihood([-123.456789]) == -123.456789  # exactly, not approximately
    assert mixture_log_likelihood([-123.456789], [4.0]) == -123.456789


# --------------------------------------------------------------------------- repository


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Path, ForceNet]:
    net = _tiny_net()
    d = save_model(
        tmp_path, "tiny", net, sample_period_s=0.033, training={"x": 1}, metrics={"val": -1.0}
    )
    return d, net


def _manifest(d: Path) -> dict:
    return json.loads((d / MANIFEST_FILE).read_text())


def _write_manifest(d: Path, m: dict) -> None:
    (d / MANIFEST_FILE).write_text(json.dumps(m))


def _rewrite_weights(d: Path, blob: bytes) -> None:
    """Replace the weights and fix the manifest's sha256 so only a later check can object."""
    (d / WEIGHTS_FILE).write_bytes(blob)
    m = _manifest(d)
    m["weights"]["sha256"] = sha256_of(blob)
    m["weights"]["bytes"] = len(blob)
    _write_manifest(d, m)


def test_save_load_round_trip_gives_identical_outputs(saved):
    d, net = saved
    loaded = load_model(resolve(d.parent.parent, "tiny"))
    assert loaded.info.ref == "tiny@v1"
    assert loaded.info.manifest["metrics"] == {"val": -1.0}
    v = torch.randn(3, 4, 6) * 0.1
    f = torch.randn(3, 4, 3) + 10.0
    # Parameters without gradients, like the loaded ones: torch's GRU then takes the same
    # kernel on both sides and the results are bit-identical (with gradients on they differ
    # by ~1e-6).
    net.requires_grad_(False)
    with torch.no_grad():
        assert torch.equal(loaded.net.log_prob(v, f), net.log_prob(v, f))
        m1, s1 = loaded.net.predict(v)
        m0, s0 = net.predict(v)
    assert torch.equal(m1, m0) and torch.equal(s1, s0)
    for k, t in net.state_dict().items():
        assert torch.equal(loaded.net.state_dict()[k], t), k


def test_truncated_weights_are_rejected(saved):
    d, _ = saved
    _rewrite_weights(d, (d / WEIGHTS_FILE).read_bytes()[:-100])
    with pytest.raises(ModelError, match="not a valid safetensors file"):
        load_model(d)


def test_altered_weights_fail_the_sha256(saved):
    d, _ = saved
    blob = bytearray((d / WEIGHTS_FILE).read_bytes())
    blob[-1] ^= 0x01
    (d / WEIGHTS_FILE).write_bytes(bytes(blob))
    with pytest.raises(ModelError, match=r"sha256 .* does not match"):
        load_model(d)


def test_manifest_architecture_that_does_not_match_the_tensors_is_rejected(saved):
    d, _ = saved
    m = _manifest(d)
    m["architecture"]["hidden"] = 5
    _write_manifest(d, m)
    with pytest.raises(ModelError, match=r"tensor 'gru\..*' has shape .* architecture needs"):
        load_model(d)


def test_a_nan_weight_is_rejected_even_with_a_matching_sha(saved):
    d, _ = saved
    tensors = st_load((d / WEIGHTS_FILE).read_bytes())
    tensors["head.bias"][1] = float("nan")
    _rewrite_weights(d, st_save(tensors, metadata={"format": "comply.force_model"}))
    with pytest.raises(ModelError, match=r"tensor 'head\.bias' has 1 non-finite value"):
        load_model(d)


@pytest.mark.parametrize("key", ["sample_period_s", "inputs", "weights", "architecture"])
def test_a_missing_manifest_key_is_named(saved, key):
    d, _ = saved
    m = _manifest(d)
    del m[key]
    _write_manifest(d, m)
    with pytest.raises(ModelError, match=f"missing key '{key}'"):
        load_model(d)


def test_normalisation_in_the_manifest_must_match_the_weights(saved):
    d, _ = saved
    m = _manifest(d)
    m["normalisation"]["out_std"][0] *= 1.01
    _write_manifest(d, m)
    with pytest.raises(ModelError, match=r"normalisation\.out_std differs"):
        load_model(d)


# --------------------------------------------------------------------------- checked before read


def test_a_sparse_1_gib_weights_file_is_refused_by_its_size_before_reading(saved):
    d, _ = saved
    declared = _manifest(d)["weights"]["bytes"]
    os.truncate(d / WEIGHTS_FILE, 1 << 30)  # sparse: costs no disk
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ModelFileError, match=rf"{1 << 30} bytes, the manifest says {declared}"):
        load_model(d)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak_kib < 50 << 10  # < 50 MiB


def test_weights_bytes_the_architecture_cannot_have_are_refused_before_reading(saved):
    d, _ = saved
    m = _manifest(d)
    m["weights"]["bytes"] = 1 << 30
    _write_manifest(d, m)
    os.truncate(d / WEIGHTS_FILE, 1 << 30)  # the file agrees with the manifest
    with pytest.raises(ModelError, match=r"weights\.bytes = 1073741824; the architecture's"):
        load_model(d)


def test_a_size_that_differs_from_the_manifest_is_refused(saved):
    d, _ = saved
    m = _manifest(d)
    m["weights"]["bytes"] += 1
    _write_manifest(d, m)
    with pytest.raises(ModelFileError, match=r"model\.safetensors: \d+ bytes, the manifest says"):
        load_model(d)


def test_an_oversized_manifest_is_refused_before_it_is_parsed(saved):
    d, _ = saved
    os.truncate(d / MANIFEST_FILE, MAX_MANIFEST_BYTES + 1)
    with pytest.raises(ModelFileError, match=rf"manifest\.json: {MAX_MANIFEST_BYTES + 1} bytes"):
        read_manifest(d)


def _move_out(path: Path, outside: Path) -> None:
    """Move ``path`` out of the repository to ``outside`` and leave a symbolic link to it."""
    outside.parent.mkdir(parents=True, exist_ok=True)
    path.rename(outside)
    path.symlink_to(outside)


@pytest.mark.parametrize("which", ["weights", "manifest", "version", "name"])
def test_a_symbolic_link_below_the_root_is_refused(saved, tmp_path, which):
    d, _ = saved  # tmp_path/tiny/v1
    target = {
        "weights": d / WEIGHTS_FILE,
        "manifest": d / MANIFEST_FILE,
        "version": d,
        "name": d.parent,
    }[which]
    _move_out(target, tmp_path / "outside" / target.name)
    assert resolve(tmp_path, "tiny@v1") == d  # listed (the folders are followed there) ...
    with pytest.raises(ModelFileError, match=rf"{target.name}: a symbolic link"):
        load_model(d)  # ... but not loaded
    if which != "weights":  # the predictor reads the manifest alone first
        with pytest.raises(ModelFileError, match=rf"{target.name}: a symbolic link"):
            read_manifest(d)


@pytest.mark.usefixtures("saved")
def test_the_repository_root_itself_may_be_a_symbolic_link(tmp_path):
    link = tmp_path / "link"  # the repository root is tmp_path
    link.symlink_to(tmp_path, target_is_directory=True)
    assert load_model(resolve(link, "tiny")).info.ref == "tiny@v1"


def test_a_fifo_for_weights_is_refused_without_blocking(saved):
    d, _ = saved
    (d / WEIGHTS_FILE).unlink()
    os.mkfifo(d / WEIGHTS_FILE)
    with pytest.raises(ModelFileError, match=r"model\.safetensors: not a regular file"):
        load_model(d)


@pytest.mark.parametrize(
    ("file", "text"),
    [
        ("../../../../etc/passwd", "is not a plain file name"),
        ("..", "is not a plain file name"),
        ("sub/model.safetensors", "is not a plain file name"),
        ("other.safetensors", "is not 'model.safetensors'"),
    ],
)
def test_a_weights_file_other_than_the_versions_own_is_refused(saved, file, text):
    d, _ = saved
    m = _manifest(d)
    m["weights"]["file"] = file
    _write_manifest(d, m)
    with pytest.raises(ModelError, match=re.escape(f"weights.file {file!r} ") + ".*" + text):
        load_model(d)


def test_tensor_shapes_listed_in_the_manifest_must_be_the_architectures(saved):
    d, _ = saved
    m = _manifest(d)
    m["weights"]["tensors"]["head.bias"] = [1]
    _write_manifest(d, m)
    with pytest.raises(ModelError, match=r"weights\.tensors: tensor 'head\.bias' has shape \[1\]"):
        load_model(d)
    del m["weights"]["tensors"]["head.bias"]
    _write_manifest(d, m)
    with pytest.raises(
        ModelError, match=r"weights\.tensors are not the architecture's: missing \['head\.bias'\]"
    ):
        load_model(d)


def test_a_malformed_sha256_is_refused(saved):
    d, _ = saved
    m = _manifest(d)
    m["weights"]["sha256"] = m["weights"]["sha256"].upper()
    _write_manifest(d, m)
    with pytest.raises(ModelError, match=r"weights\.sha256 .* is not 64 lowercase hex digits"):
        load_model(d)


# --------------------------------------------------------------------------- offline metrics


def test_window_outputs_equal_the_nets_window_score_and_predict():
    """The one-pass helper of training and model-eval gives what ForceNet's own methods give."""
    net = _tiny_net()
    g = torch.Generator().manual_seed(5)
    v = torch.randn(7, net.config.window, 6, generator=g) * 0.1
    f = torch.randn(7, net.config.window, 3, generator=g) * 3.0 + 10.0
    w = Windows(v.numpy(), f.numpy(), np.zeros(7, np.int64), np.arange(7))
    scores, mean, std = window_outputs(net, w, batch=3)  # batches of 3, 3 and 1 windows
    with torch.no_grad():
        m, s = net.predict(v)
        np.testing.assert_allclose(scores, net.window_score(v, f).numpy(), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(mean, m[:, -1].numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(std, s[:, -1].numpy(), rtol=1e-6, atol=1e-6)
    assert scores.dtype == mean.dtype == np.float64 and mean.shape == (7, 3)
    empty = window_outputs(net, Windows(w.v[:0], w.f[:0], w.source[:0], w.end_tick[:0]))
    assert [a.shape for a in empty] == [(0,), (0, 3), (0, 3)]


def test_roc_auc_equals_the_pairwise_definition_with_ties():
    rng = np.random.default_rng(1)
    pos = rng.integers(0, 6, size=40).astype(float) + 1.0  # many ties, shifted up
    neg = rng.integers(0, 6, size=55).astype(float)
    pairs = pos[:, None] - neg[None, :]
    direct = (np.sum(pairs > 0) + 0.5 * np.sum(pairs == 0)) / pairs.size
    assert roc_auc(pos, neg) == pytest.approx(direct, abs=1e-12)
    assert roc_auc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 1.0
    assert roc_auc(np.array([0.0]), np.array([1.0])) == 0.0
    assert roc_auc(np.array([1.0, 1.0]), np.array([1.0])) == 0.5
    assert roc_auc(np.array([]), neg) is None


def test_average_ranks_share_ties():
    np.testing.assert_array_equal(average_ranks(np.array([3.0, 1.0, 3.0, 2.0])), [3.5, 1, 3.5, 2])


def test_coverage_counts_per_axis_and_jointly():
    mean = np.zeros((4, 3))
    std = np.ones((4, 3))
    f = np.array([[0, 0, 0], [3.0, 0, 0], [3.01, 0, 0], [0, -4, 2.9]])
    c = coverage_3sigma(mean, std, f)
    assert c == {"fx": 0.75, "fy": 0.75, "fz": 1.0, "all": 0.5}


def test_standardised_rms_is_one_for_samples_of_the_predicted_gaussian():
    rng = np.random.default_rng(2)
    mean = rng.normal(size=(200_000, 3))
    std = np.array([0.5, 2.0, 10.0]) * np.ones((200_000, 3))
    f = mean + std * rng.normal(size=(200_000, 3))
    z = standardised_rms(mean, std, f)
    assert all(abs(z[a] - 1.0) < 0.01 for a in ("fx", "fy", "fz"))  # standard error 0.0016
    half = standardised_rms(mean, 2.0 * std, f)  # σ twice too wide
    assert all(abs(half[a] - 0.5) < 0.005 for a in ("fx", "fy", "fz"))
