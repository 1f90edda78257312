"""comply.toml: one table per service, checked as each service checks it; the shipped file."""

from __future__ import annotations

import argparse
import re
from dataclasses import fields, replace

import pytest

from common.errors import ConfigError
from comply import config as comply_config
from comply.config import SHIPPED, ComplyConfig, load, render
from comply.launcher.detection import config_arg, detection_args, detection_from_args


def test_the_shipped_file_holds_every_key_at_its_default() -> None:
    assert SHIPPED.read_text() == render(ComplyConfig())  # `comply config --defaults --out`
    assert load(SHIPPED) == ComplyConfig()


def _leaf_keys(config, prefix: str = "") -> set[str]:
    keys = set()
    for f in fields(config):
        value = getattr(config, f.name)
        if hasattr(value, "__dataclass_fields__"):
            keys |= _leaf_keys(value, f"{prefix}{f.name}.")
        elif value is not None:
            keys.add(f"{prefix}{f.name}")
    return keys


def test_every_key_of_every_table_is_written_and_read_back(tmp_path) -> None:
    text = render(ComplyConfig())
    c = ComplyConfig()
    tables = {
        "sim": c.sim,
        "controller": c.controller,
        "controller.timing": c.controller_timing,
        "predictor": c.predictor,
        "supervisor": c.supervisor,
        "recorder": c.recorder,
    }
    for table, config in tables.items():
        assert f"[{table}]\n" in text
        for key in _leaf_keys(config):
            assert f"\n{key.rpartition('.')[2]} = " in text, f"{table}.{key}"
    changed = replace(
        c,
        controller=replace(c.controller, k_trans_n_per_m=1500.0, moment_target_nm=(0.1, 0.0)),
        controller_timing=replace(c.controller_timing, telemetry_every_ticks=1),
        supervisor=replace(
            c.supervisor, modes=replace(c.supervisor.modes, interrupt_recovery=False)
        ),
        recorder=replace(c.recorder, run_name="x"),
    )
    path = tmp_path / "comply.toml"
    path.write_text(render(changed))
    assert load(path) == changed


def test_a_file_may_leave_out_tables_and_keys(tmp_path) -> None:
    path = tmp_path / "comply.toml"
    path.write_text("[controller]\nk_trans_n_per_m = 1500\n")
    config = load(path)
    assert config.controller.k_trans_n_per_m == 1500.0  # an integer where a number goes
    assert replace(config, controller=ComplyConfig().controller) == ComplyConfig()


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ("k_trans_n_per_m = 1.0\n", "top-level key 'k_trans_n_per_m' is not allowed"),
        ("[planner]\n", "top-level key 'planner' is not allowed"),
        ("controller = 1\n", "top-level key 'controller' is not allowed"),
        ("[controller]\nk_trans = 1.0\n", "unknown key controller.k_trans; allowed in controller"),
        (
            "[controller]\nkp_force = -1\n",
            "controller.kp_force = -1.0: expected a finite number ≥ 0",
        ),
        ("[controller]\nkp_force = nan\n", "controller.kp_force = nan"),
        ("[controller]\nvmp_kernels = 4.0\n", "controller.vmp_kernels = 4.0: expected an integer"),
        ("[controller.timing]\nmode_timeout_s = 0\n", "controller.timing.mode_timeout_s = 0"),
        ("[controller]\ntiming = 3\n", "controller.timing: expected a table"),
        ("[sim]\nawait_services = 'controller'\n", "sim.await_services = 'controller': expected a"),
        (
            "[sim]\nawait_services = ['controler']\n",
            "sim.await_services: 'controler' is no service",
        ),
        ("[predictor]\nmodels = ['a', 'a@v2']\n", "predictor.models: a listed twice"),
        ("[supervisor.detector]\nthreshold = 0.1\n", "supervisor.detector.threshold = 0.1"),
        ("[supervisor.modes]\nprobe_s = 0.1\n", "supervisor.modes.probe_s = 0.1: must be ≥ hold_s"),
        ("[supervisor.modes]\ninterrupt_recovery = 0\n", "expected true or false"),
        ("[recorder]\nout_dir = ''\n", "recorder.out_dir = '': expected a path"),
        ("[recorder.mapping]\nscene_hz = 0\n", "recorder.mapping.scene_hz = 0.0"),
        ("[controller\n", "invalid TOML"),
    ],
)
def test_a_bad_file_is_refused_naming_the_file_and_key(tmp_path, text, error) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load(path)
    assert str(info.value).startswith(f"{path}: ")
    assert error in str(info.value)


def test_files_that_are_not_config_files_are_refused(tmp_path) -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        load(tmp_path / "none.toml")
    with pytest.raises(ConfigError, match="a directory"):
        load(tmp_path)
    binary = tmp_path / "model.bin"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match="not a text file"):
        load(binary)


def test_comply_config_prints_a_checked_file_whole_or_names_its_error(tmp_path, capsys) -> None:
    parser = argparse.ArgumentParser()
    comply_config.add_arguments(parser)
    path = tmp_path / "comply.toml"
    path.write_text("[supervisor.detector]\nthreshold = -0.01\n")
    assert comply_config.main(parser.parse_args(["--config", str(path)])) == 0
    text = capsys.readouterr().out
    assert "threshold = -0.01\n" in text and "k_trans_n_per_m = 2000.0\n" in text
    out = tmp_path / "full.toml"
    assert comply_config.main(parser.parse_args(["--defaults", "--out", str(out)])) == 0
    assert out.read_text() == SHIPPED.read_text()
    path.write_text("[supervisor.detector]\nthreshold = 1\n")
    assert comply_config.main(parser.parse_args(["--config", str(path)])) == 2
    assert "supervisor.detector.threshold = 1.0: expected a finite number < 0" in (
        capsys.readouterr().err
    )


def test_the_detection_options_default_to_the_files_predictor_table(tmp_path) -> None:
    parser = argparse.ArgumentParser()
    detection_args(parser)
    config_arg(parser)
    plain = detection_from_args(parser.parse_args([]))
    assert (plain.score_every_ticks, plain.force_threshold_n) == (11, 5.0)
    path = tmp_path / "comply.toml"
    path.write_text("[predictor]\nscore_every_ticks = 22\nforce_threshold_n = 3.0\n")
    from_file = detection_from_args(parser.parse_args(["--config", str(path)]))
    assert (from_file.score_every_ticks, from_file.force_threshold_n) == (22, 3.0)
    given = ["--config", str(path), "--score-every-ticks", "33"]
    assert detection_from_args(parser.parse_args(given)).score_every_ticks == 33
    path.write_text("[predictor]\nscore_every_ticks = 0\n")
    with pytest.raises(ConfigError, match=r"predictor\.score_every_ticks = 0"):
        detection_from_args(parser.parse_args(["--config", str(path)]))


def test_every_key_is_documented_where_it_is_defined() -> None:
    import inspect

    def undocumented(config, path: str) -> list[str]:
        doc = inspect.getdoc(type(config)) or ""
        missing = []
        for f in fields(config):
            value = getattr(config, f.name)
            if not re.search(rf"\b{f.name}\b", doc):
                missing.append(f"{path}.{f.name}")
            if hasattr(value, "__dataclass_fields__"):
                missing += undocumented(value, f"{path}.{f.name}")
        return missing

    c = ComplyConfig()
    missing = [key for f in fields(c) for key in undocumented(getattr(c, f.name), f.name)]
    assert missing == []
