"""Episode datasets (comply/training/dataset.py): the Parquet round trip, validation errors,
window selection and the train / validation split."""

from __future__ import annotations

import io
import json
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from common.forcemodel.repository import INPUT_FEATURES, OUTPUT_FEATURES
from common.forcemodel.windows import windows_at
from common.scenario import load_scenario, scenario_from_dict, scenario_to_dict
from comply.training.dataset import (
    COLUMNS,
    META_KEY,
    Dataset,
    DatasetError,
    disturbance_labels,
    eligible_ends,
    make_meta,
    read_dataset,
    split_windows,
    table_from_columns,
    window_ends,
    write_dataset,
)

SCENARIO = {
    "name": "synthetic",
    "duration_s": 6.0,
    "seed": 3,
    "disturbances": [{"kind": "drag", "at_s": 3.0, "duration_s": 0.5}],
}


def _columns(n: int, seed: int = 0, first_tick: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    tick = np.arange(first_tick, first_tick + n, dtype=np.int64)
    t = tick * 0.001
    sc = scenario_from_dict(SCENARIO)
    cols = {
        "tick": tick,
        "t_s": t,
        "mode": ["normal"] * n,
        "phase": np.maximum(0.0, (t - 0.5) / 4.0),
        "f_target_n": np.full(n, 10.0),
        "f_measured_n": 10.0 + rng.normal(0, 0.05, n),
        "stiffness_scale": np.ones(n),
        "friction_mu": np.full(n, 0.3),
        "contact": [True] * n,
        "disturbance": disturbance_labels(t, sc.disturbances).tolist(),
        "normal": (t >= 2.0) & ~((t >= 3.0) & (t < 8.5)),  # as normal_mask: drag + 5 s
    }
    for name in ("vx", "vy", "vz", "wx", "wy", "wz", "fx", "fy", "fz", "mx", "my", "mz"):
        cols[name] = rng.normal(size=n)
    return cols


def _dataset(n: int = 6000, seed: int = 0, **overrides) -> Dataset:
    cols = {**_columns(n, seed), **overrides}
    meta = make_meta(
        scenario_to_dict(scenario_from_dict({**SCENARIO, "seed": seed})),
        scenario_path="synthetic.toml",
        controller="fixed_stiff",
        dt_s=0.001,
    )
    return Dataset(table_from_columns(cols), meta, name=f"synthetic-s{seed}")


# --------------------------------------------------------------------------- files


def test_write_read_round_trip(tmp_path: Path):
    contact = [True] * 6000
    contact[10] = None  # a state that was not recorded
    contact[11] = False
    ds = _dataset(contact=contact)
    path = write_dataset(tmp_path / "a.parquet", ds)
    back = read_dataset(path)
    assert back.table.equals(ds.table)
    assert back.meta == ds.meta
    assert back.meta["scenario"]["disturbances"][0]["kind"] == "drag"
    assert back.dt_s == 0.001
    assert tuple(back.table.schema.names) == COLUMNS
    c = back.column("contact")
    assert np.isnan(c[10]) and c[11] == 0.0 and c[12] == 1.0
    assert back.column("disturbance")[3200] == "drag" and back.column("disturbance")[2999] == ""
    np.testing.assert_array_equal(back.column("fz"), ds.column("fz"))
    assert back.column("tick").dtype == np.int64 and back.column("normal").dtype == bool


def test_a_missing_column_is_named(tmp_path: Path):
    ds = _dataset()
    table = ds.table.drop_columns(["fz"]).replace_schema_metadata(
        {META_KEY: json.dumps(ds.meta).encode()}
    )
    pq.write_table(table, tmp_path / "b.parquet")
    with pytest.raises(DatasetError, match=r"b\.parquet: missing column\(s\) fz; a dataset has"):
        read_dataset(tmp_path / "b.parquet")


def test_bad_files_are_rejected_with_the_reason(tmp_path: Path):
    with pytest.raises(DatasetError, match="no such dataset file"):
        read_dataset(tmp_path / "none.parquet")
    (tmp_path / "junk.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(DatasetError, match="not a readable Parquet file"):
        read_dataset(tmp_path / "junk.parquet")
    ds = _dataset()
    pq.write_table(ds.table, tmp_path / "nometa.parquet")  # no comply metadata
    with pytest.raises(DatasetError, match="not a comply dataset"):
        read_dataset(tmp_path / "nometa.parquet")
    retyped = ds.table.set_column(
        COLUMNS.index("fz"), "fz", pa.array(ds.column("fz").astype(str))
    ).replace_schema_metadata({META_KEY: json.dumps(ds.meta).encode()})
    pq.write_table(retyped, tmp_path / "retyped.parquet")
    with pytest.raises(DatasetError, match="column 'fz' is string, expected double"):
        read_dataset(tmp_path / "retyped.parquet")


def test_metadata_and_rows_are_validated():
    cols = _columns(100)
    with pytest.raises(DatasetError, match="metadata misses dt_s"):
        meta = make_meta({"name": "x", "seed": 0}, scenario_path="", controller="c", dt_s=0.001)
        del meta["dt_s"]
        Dataset(table_from_columns(cols), meta)
    meta = make_meta({"name": "x", "seed": 0}, scenario_path="", controller="c", dt_s=0.001)
    with pytest.raises(DatasetError, match="strictly increasing"):
        Dataset(table_from_columns({**cols, "tick": cols["tick"][::-1].copy()}), meta)
    fz = cols["fz"].copy()
    fz[5] = np.nan
    with pytest.raises(DatasetError, match="'fz' has non-finite values"):
        Dataset(table_from_columns({**cols, "fz": fz}), meta)
    with pytest.raises(DatasetError, match="unknown column"):
        table_from_columns({**cols, "extra": np.zeros(100)})


# --------------------------------------------------------------------------- windows


def _brute_force_eligible(ticks, select, span):
    out = np.zeros(ticks.size, dtype=bool)
    for i in range(span - 1, ticks.size):
        rows = slice(i - span + 1, i + 1)
        out[i] = bool(select[rows].all()) and ticks[i] - ticks[i - span + 1] == span - 1
    return out


def test_eligible_ends_equal_a_brute_force_check():
    rng = np.random.default_rng(4)
    ticks = np.cumsum(rng.choice([1, 1, 1, 1, 1, 1, 1, 2], size=400))  # some ticks missing
    select = rng.random(400) > 0.05
    for span in (1, 3, 10):
        np.testing.assert_array_equal(
            eligible_ends(ticks, select, span), _brute_force_eligible(ticks, select, span)
        )


def test_windows_use_only_normal_consecutive_ticks_on_the_hop_grid():
    ds = _dataset()
    normal = ds.column("normal")
    span = 5 * 33
    ends = window_ends(ds, span=span, hop_ticks=10, select=normal)
    ticks = ds.column("tick")
    assert ends.size > 0 and np.all(ticks[ends] % 10 == 0)
    for e in ends:
        assert normal[e - span + 1 : e + 1].all()
    # Every qualifying tick on the grid is used: the first is the first full normal window.
    first_normal = np.flatnonzero(normal)[0]
    assert ticks[ends[0]] == int(np.ceil((first_normal + span - 1) / 10) * 10)
    # Around the drag (3.0–3.5 s, then 5 s of recovery) nothing is normal until the end.
    assert ticks[ends].max() < 3000


def test_split_by_episode_keeps_whole_episodes_apart():
    sets = [_dataset(seed=s, normal=np.arange(6000) >= 500) for s in range(5)]
    split = split_windows(sets, window=5, stride=33, hop_ticks=10, val_fraction=0.4, seed=1)
    assert split.method == "episodes"
    train_src, val_src = set(split.train.source.tolist()), set(split.val.source.tolist())
    assert len(val_src) == 2 and len(train_src) == 3 and not train_src & val_src
    assert split.val_datasets == [sets[i].name for i in sorted(val_src)]
    assert split.train.v.shape[1:] == (5, 6) and split.train.f.shape[1:] == (5, 3)
    assert split.train.v.dtype == np.float32
    # Windows are the shared definition's, for the episode they come from.
    i = 0
    src, end_tick = split.train.source[i], split.train.end_tick[i]
    x = sets[src].features(INPUT_FEATURES)
    np.testing.assert_allclose(
        split.train.v[i], windows_at(x, np.array([end_tick]), 5, 33)[0], rtol=1e-6
    )
    f = sets[src].features(OUTPUT_FEATURES)
    np.testing.assert_allclose(
        split.train.f[i], windows_at(f, np.array([end_tick]), 5, 33)[0], rtol=1e-6
    )


def test_split_in_time_blocks_leaves_a_window_of_unused_ticks_between_train_and_val():
    n = 20000
    ds = _dataset(n=n, normal=np.arange(n) >= 300)
    span = 5 * 33
    split = split_windows(
        [ds], window=5, stride=33, hop_ticks=10, val_fraction=0.3, seed=2, blocks=10
    )
    assert split.method == "time_blocks" and len(split.val_blocks) == 3
    assert len(split.train) > 0 and len(split.val) > 0

    def covered(end_ticks):
        used = np.zeros(n, dtype=bool)
        for e in end_ticks:
            used[e - span + 1 : e + 1] = True
        return used

    tr, va = covered(split.train.end_tick), covered(split.val.end_tick)
    assert not (tr & va).any()
    # Between any train tick and any val tick lie at least `span` unused ticks.
    t_tr, t_va = np.flatnonzero(tr), np.flatnonzero(va)
    gap = np.abs(t_tr[:, None] - t_va[None, :]).min()
    assert gap >= span + 1
    # Validation windows lie in the held-out blocks, training windows outside them.
    for e in split.val.end_tick:
        assert any(lo <= e < hi for lo, hi in split.val_blocks)
    for e in split.train.end_tick:
        assert not any(lo <= e < hi for lo, hi in split.val_blocks)


def test_two_episodes_are_split_in_time_blocks_each_not_one_held_out():
    # comply learn's recovery models: a judged episode and one with whole recoveries. Held out
    # whole, one of the two would be validated on a situation its training never saw.
    sets = [_dataset(seed=s, n=20000, normal=np.arange(20000) >= 300) for s in range(2)]
    split = split_windows(sets, window=5, stride=33, hop_ticks=10, val_fraction=0.2, seed=3)
    assert split.method == "time_blocks" and len(split.val_blocks) == 4  # 2 of 10 per episode
    assert split.val_datasets == [sets[0].name] * 2 + [sets[1].name] * 2
    for part in (split.train, split.val):
        assert set(part.source.tolist()) == {0, 1}  # both episodes in both parts
    for src, e in zip(split.val.source, split.val.end_tick, strict=True):
        mine = [b for b, n in zip(split.val_blocks, split.val_datasets, strict=True)
                if n == sets[src].name]  # fmt: skip
        assert any(lo <= e < hi for lo, hi in mine)
    # At 0.4 one whole episode of the two is held out, as with more episodes.
    assert (
        split_windows(sets, window=5, stride=33, hop_ticks=10, val_fraction=0.4, seed=3).method
        == "episodes"
    )


def test_named_validation_episodes_are_held_out_whatever_the_seed():
    sets = [_dataset(seed=s, normal=np.arange(6000) >= 500) for s in range(5)]
    for seed in (0, 1, 2):
        split = split_windows(
            sets, window=5, stride=33, hop_ticks=10, val_fraction=0.2, seed=seed, val=[3, 0]
        )
        assert split.method == "episodes"
        assert set(split.val.source.tolist()) == {0, 3}
        assert set(split.train.source.tolist()) == {1, 2, 4}
        assert split.val_datasets == [sets[0].name, sets[3].name]
    for bad in ([], [0, 1, 2, 3, 4], [5], [-1]):
        with pytest.raises(DatasetError, match="name at least one and not all"):
            split_windows(
                sets, window=5, stride=33, hop_ticks=10, val_fraction=0.2, seed=0, val=bad
            )


def test_split_arguments_are_checked():
    with pytest.raises(DatasetError, match="no datasets"):
        split_windows([], window=5, stride=33, hop_ticks=10, val_fraction=0.2, seed=0)
    with pytest.raises(DatasetError, match="val_fraction"):
        split_windows([_dataset()], window=5, stride=33, hop_ticks=10, val_fraction=1.0, seed=0)
    with pytest.raises(DatasetError, match="hop_ticks"):
        window_ends(_dataset(), span=10, hop_ticks=0)


def test_disturbance_labels_use_half_open_windows():
    sc = scenario_from_dict(SCENARIO)
    labels = disturbance_labels(np.array([2.999, 3.0, 3.499, 3.5]), sc.disturbances)
    assert labels.tolist() == ["", "drag", "drag", ""]


# --------------------------------------------------------------------------- comply collect


@pytest.mark.parametrize("path", sorted(Path("deploy/scenarios").glob("*.toml")), ids=str)
def test_seeded_scenario_copy_loads_as_the_scenario_with_that_seed(path: Path):
    from comply.launcher.collect import scenario_toml, with_seed

    scenario = load_scenario(path)
    text = scenario_toml(with_seed(scenario, 12345))
    assert scenario_from_dict(tomllib.loads(text)) == replace(scenario, seed=12345)


def test_seeded_scenario_copy_keeps_any_name():
    from comply.launcher.collect import scenario_toml, with_seed

    # TOML's special characters; a backslash or a control character is no scenario name
    scenario = scenario_from_dict({"name": 'wipe "🧽" é \'#[x] = {y}'})
    text = scenario_toml(with_seed(scenario, 1))
    assert scenario_from_dict(tomllib.loads(text)).name == scenario.name


@pytest.mark.processes
def test_collect_runs_episodes_over_zenoh_with_consecutive_seeds(tmp_path: Path):
    from comply.launcher.collect import collect

    scenario = tmp_path / "short.toml"
    scenario.write_text(
        'name = "short"\nduration_s = 2.5\nseed = 0\n[surface]\nshape = "flat"\n'
        '[[disturbances]]\nkind = "drag"\nat_s = 2.2\nduration_s = 0.2\n'
    )
    out = tmp_path / "data"
    lines = io.StringIO()
    code, files = collect(str(scenario), 2, out, seed0=7, out=lines)
    assert code == 0
    assert [f.name for f in files] == ["short-s7.parquet", "short-s8.parquet"]
    assert not list(out.glob(".scenario-*"))  # the seeded copies are gone
    for f, seed in zip(files, (7, 8), strict=True):
        ds = read_dataset(f)
        assert ds.meta["seed"] == seed and ds.meta["scenario"]["seed"] == seed
        assert ds.meta["scenario_path"] == str(scenario) and ds.meta["controller"] == "fixed_stiff"
        assert 2400 <= len(ds) <= 2500 and ds.dt_s == 0.001
        t, normal = ds.column("t_s"), ds.column("normal")
        np.testing.assert_array_equal(normal, (t >= 2.0) & (t < 2.2))  # warm-up, then the drag
        assert set(ds.column("disturbance")[(t >= 2.2) & (t < 2.4)]) == {"drag"}
        assert f"{f}: {len(ds)} rows, {int(normal.sum())} normal" in lines.getvalue()
    # The sensor noise follows the seed: the two episodes differ.
    a, b = (read_dataset(f).column("fz")[:2000] for f in files)
    assert not np.array_equal(a, b)


def test_offline_evaluation_weighs_each_window_as_the_predictor_does():
    """model-eval and replay use ``judging_weights``: the recovery model gets weight 0 in a
    window whose newest half (``sumrule.mode_span``) is all normal, both models judge a
    window whose newest half reaches into recovery."""
    from types import SimpleNamespace

    from comply.training.evaluate import judging_weights

    def model(modes):
        cfg = SimpleNamespace(window=20)
        return SimpleNamespace(info=SimpleNamespace(modes=modes, sample_period_s=0.01, config=cfg))

    modes = ["normal"] * 3000 + ["recovery"] * 1000 + ["normal"] * 2000
    ds = _dataset(mode=modes)  # windows span 20 · 10 = 200 ticks
    ends = np.array([2999, 3100, 4050, 4099, 4100, 4250])
    w = judging_weights([model(None), model(("adaptive", "recovery"))], ds, ends)
    # 4099: its newest 100 ticks 4000–4099 are normal, recovery only in the older half
    np.testing.assert_array_equal(w, [[1, 0], [0.5, 0.5], [0.5, 0.5], [1, 0], [1, 0], [1, 0]])


def test_a_version_1_file_reads_without_the_friction_estimate_and_a_model_needing_it_refuses_it(
    tmp_path: Path,
):
    from common.forcemodel.repository import INPUT_SETS
    from comply.training.dataset import cut_windows

    ds = _dataset()
    old = ds.table.drop_columns(["friction_mu"]).replace_schema_metadata(
        {META_KEY: json.dumps({**ds.meta, "schema_version": 1}).encode()}
    )
    pq.write_table(old, tmp_path / "v1.parquet")
    back = read_dataset(tmp_path / "v1.parquet")
    assert tuple(back.table.schema.names) == COLUMNS
    assert np.isnan(back.column("friction_mu")).all()
    assert back.meta["schema_version"] == 2 and back.meta["read_from_version"] == 1
    ends = window_ends(back, span=25, hop_ticks=10)
    w = cut_windows(back, ends, 5, 5, inputs=INPUT_SETS["linear_target"])  # no μ̂: fine
    assert w.v.shape == (ends.size, 5, 4)
    with pytest.raises(
        DatasetError,
        match=r"v1\.parquet: input column\(s\) friction_mu not "
        r"finite \(a version-1 file",
    ):
        cut_windows(back, ends, 5, 5, inputs=INPUT_SETS["linear_target_mu"])
    # A version the reader does not know is named.
    future = ds.table.replace_schema_metadata(
        {META_KEY: json.dumps({**ds.meta, "schema_version": 7}).encode()}
    )
    pq.write_table(future, tmp_path / "v7.parquet")
    with pytest.raises(DatasetError, match="schema_version 7; this comply reads versions 1, 2"):
        read_dataset(tmp_path / "v7.parquet")
