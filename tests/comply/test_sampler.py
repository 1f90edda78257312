"""comply.sampler and `comply sample`: scenarios drawn from the envelope of normal wiping."""

from __future__ import annotations

import argparse
import io
import itertools
import math
import os
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from common.errors import ConfigError
from common.pattern import PATTERNS
from common.scenario import load_scenario, scenario_file_text
from common.surface import SHAPES
from comply.launcher import sample as sample_cli
from comply.sampler import (
    DISTURBANCE_KINDS,
    Envelope,
    envelope_from_toml,
    envelope_toml,
    sample_scenarios,
    wave_min_radius,
)


def test_every_draw_is_a_valid_scenario_inside_the_envelope():
    env = Envelope()
    scenarios = sample_scenarios(300, seed=11, env=env)
    shapes = Counter(s.surface.shape for s in scenarios)
    patterns = Counter(s.task.pattern for s in scenarios)
    assert set(shapes) == set(SHAPES) and set(patterns) == set(PATTERNS)
    for s in scenarios:
        assert s.duration_s == env.duration_s and not s.disturbances
        surf, task = s.surface, s.task
        assert env.friction[0] <= surf.friction <= env.friction[1]
        assert env.size_m[0] <= task.size_m <= env.size_m[1]
        assert env.period_s[0] <= task.period_s <= env.period_s[1]
        assert env.force_n[0] <= task.force_n <= env.force_n[1]
        assert 0.0 <= task.force_amplitude_n <= 0.5 * task.force_n + 1e-9
        if surf.shape == "slope":
            assert env.angle_deg[0] <= surf.angle_deg <= env.angle_deg[1]
        if surf.shape == "step":
            assert env.step_height_m[0] <= surf.step_height_m <= env.step_height_m[1]
        if surf.shape == "half_circle":
            assert env.radius_m[0] <= surf.radius_m <= env.radius_m[1]
        if surf.shape == "wave":
            assert wave_min_radius(surf.amplitude_m, surf.wavelength_m) >= env.wave_min_radius_m
    # The draws spread over the ranges, not one corner of them.
    forces = np.array([s.task.force_n for s in scenarios])
    assert forces.min() < 7.0 and forces.max() > 23.0
    angles = [s.surface.angle_deg for s in scenarios if s.surface.shape == "slope"]
    assert min(angles) < -15.0 and max(angles) > 15.0


def test_the_same_seed_gives_the_same_files_and_another_seed_others():
    a = sample_scenarios(8, seed=5)
    assert a == sample_scenarios(8, seed=5)
    assert a[:3] == sample_scenarios(3, seed=5)  # the first files of a seed whatever n
    b = sample_scenarios(8, seed=6)
    assert all(x.task != y.task for x, y in zip(a, b, strict=True))
    assert len({s.name for s in a}) == 8 and len({s.seed for s in a}) == 8


def test_disturbances_are_of_the_kinds_and_spaced_so_the_robot_can_resume():
    env = Envelope()
    scenarios = sample_scenarios(200, seed=2, env=env, disturbances=True)
    kinds = Counter()
    counts = Counter(len(s.disturbances) for s in scenarios)
    assert set(counts) == {1, 2, 3}
    for s in scenarios:
        ds = s.disturbances
        assert ds[0].at_s >= env.first_at_s
        assert ds[-1].end_s <= s.duration_s - env.end_margin_s + 1e-9
        for prev, nxt in itertools.pairwise(ds):
            assert nxt.at_s >= prev.end_s + env.gap_s - 1e-9
        for d in ds:
            lo, hi = env.disturbance_duration_s
            assert lo - 1e-3 <= d.duration_s <= hi + 1e-3
            if d.kind == "drag":
                kinds["hand_drag" if d.hand_stiffness_n_per_m > 0 else "drag"] += 1
                assert env.drag_force_n[0] <= d.force_n <= env.drag_force_n[1]
                elevation = math.degrees(math.asin(d.direction[2]))
                assert env.drag_elevation_deg[0] - 0.5 <= elevation <= 90.0
            else:
                kinds[d.kind] += 1
    assert set(kinds) == set(DISTURBANCE_KINDS)


def test_a_narrowed_envelope_is_kept_and_a_held_value_holds():
    env = Envelope(shapes=("wave",), patterns=("zigzag",), force_n=(12.0, 12.0), count=(2, 2))
    for s in sample_scenarios(20, seed=1, env=env, disturbances=True):
        assert s.surface.shape == "wave" and s.task.pattern == "zigzag"
        assert s.task.force_n == 12.0 and len(s.disturbances) == 2


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('shapes = ["cube"]', "shapes"),
        ('shapes = "flat"', "shapes"),
        ("force_n = 10.0", "force_n"),
        ('force_n = [1.0, "a"]', "force_n"),
        ("count = [1.5, 2]", "count"),
        ("force_n = [20.0, 10.0]", "force_n"),
        ("force_n = [5.0, 50.0]", "force_n"),  # a scenario allows at most 40 N
        ("angle_deg = [-40.0, 0.0]", "angle_deg"),
        ("colour = 3", "colour is not an envelope key"),
        ("count = [1, 9]", "need duration_s"),
        ("friction = [0.2, nan]", "friction"),
        ("mode = 3", "mode"),
        ("duration_s = true", "duration_s"),
        ("force_n = [", "cannot read the envelope"),
    ],
)
def test_a_bad_envelope_file_is_refused_naming_the_key(tmp_path, text, message):
    path = tmp_path / "env.toml"
    path.write_text(text + "\n")
    with pytest.raises(ConfigError, match=message) as info:
        envelope_from_toml(path)
    assert str(path) in str(info.value)


def test_the_printed_envelope_reads_back_as_the_defaults(tmp_path):
    path = tmp_path / "env.toml"
    path.write_text(envelope_toml(Envelope()))
    assert envelope_from_toml(path) == Envelope()


def test_a_wave_the_sponge_cannot_follow_is_never_drawn_and_an_envelope_of_only_such_is_refused():
    sharp = Envelope(shapes=("wave",), amplitude_m=(0.02, 0.03), wavelength_m=(0.1, 0.15))
    with pytest.raises(ConfigError, match="radius"):
        sample_scenarios(1, seed=0, env=sharp)


def test_the_written_file_reads_back_as_drawn(tmp_path):
    for s in sample_scenarios(10, seed=4, disturbances=True):
        path = tmp_path / f"{s.name}.toml"
        path.write_text(scenario_file_text(s, "a comment\nover two lines"))
        assert load_scenario(path) == s
        assert path.read_text().startswith("# a comment\n# over two lines\n")


def _args(**kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    sample_cli.add_arguments(p)
    argv = []
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return p.parse_args(argv)


def test_comply_sample_writes_valid_files_and_replaces_a_symlink_without_following_it(tmp_path):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    os.symlink(victim, out_dir / "sample-s9-d000.toml")
    out, err = io.StringIO(), io.StringIO()
    assert sample_cli.main(_args(n=4, seed=9, disturbances=True, out=out_dir), out, err) == 0
    assert "wrote 4 scenarios" in out.getvalue()
    files = sorted(out_dir.glob("*.toml"))
    assert [f.name for f in files] == [f"sample-s9-d{i:03d}.toml" for i in range(4)]
    assert victim.read_text() == "keep me" and not (out_dir / "sample-s9-d000.toml").is_symlink()
    assert [load_scenario(f) for f in files] == sample_scenarios(4, 9, disturbances=True)
    assert not list(out_dir.glob(".*"))  # no temporary file left


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"n": 0, "out": "x"}, "--n must be"),
        ({"out": "x"}, "--n and --out are required"),
        ({"n": 3}, "--n and --out are required"),
        ({"n": 3, "out": "x", "seed": -1}, "seed must be"),
    ],
)
def test_comply_sample_refuses_bad_arguments(tmp_path, kw, message):
    kw = {k: (tmp_path / v if k == "out" else v) for k, v in kw.items()}
    err = io.StringIO()
    assert sample_cli.main(_args(**kw), io.StringIO(), err) == 2
    assert message in err.getvalue()


def test_comply_sample_prints_the_envelope(tmp_path):
    out = io.StringIO()
    assert sample_cli.main(_args(print_envelope=True), out, io.StringIO()) == 0
    path = Path(tmp_path / "e.toml")
    path.write_text(out.getvalue())
    assert envelope_from_toml(path) == Envelope()
