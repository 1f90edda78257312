"""The model repository: saving, loading and refusing model files (forcemodel/repository.py)."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import resource
from pathlib import Path

import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from common.errors import ModelError, ModelFileError
from common.forcemodel.net import ForceNet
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
from tests.support.forcemodel import tiny_net


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Path, ForceNet]:
    net = tiny_net()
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


def _move_out(path: Path, outside: Path) -> None:
    """Move ``path`` out of the repository to ``outside`` and leave a symbolic link to it."""
    outside.parent.mkdir(parents=True, exist_ok=True)
    path.rename(outside)
    path.symlink_to(outside)


def test_manifest_select_gives_the_model_its_modes(saved):
    info = load_model(saved[0]).info
    assert info.modes is None  # its training says nothing about a selection
    manifest = dict(info.manifest, training={"config": {"select": "normal"}})
    assert dataclasses.replace(info, manifest=manifest).modes is None  # judges everywhere
    manifest = dict(info.manifest, training={"config": {"select": "misbehaviour"}})
    assert dataclasses.replace(info, manifest=manifest).modes == ("adaptive", "recovery")
    assert dataclasses.replace(info, manifest=dict(info.manifest, training=[1])).modes is None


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
