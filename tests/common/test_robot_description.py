"""common.robot_description: the shipped descriptions load, both models are built from each and
agree, and every mistake in a description file is one clear error naming the file and key."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from common.errors import ConfigError
from common.robot import RobotModel, build_urdf, scenario_robot
from common.robot_description import (
    load_description,
    shipped_descriptions,
)
from common.scenario import Scenario, ScenarioError, scenario_from_dict
from services.sim.world import build_world
from tests.support.paths import REPO

PANDA_FILE = (REPO / "deploy" / "robots" / "panda.toml").read_text(encoding="utf-8")


def test_the_shipped_descriptions_are_the_panda_and_the_ur5():
    assert shipped_descriptions() == ("panda", "ur5")
    panda, ur5 = load_description("panda"), load_description("ur5")
    assert (panda.dof, ur5.dof) == (7, 6)
    assert panda.flange == "panda_link8" and ur5.flange == "tool0"


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_pinocchio_and_mujoco_built_from_a_description_agree(name):
    description = load_description(name)
    robot = RobotModel(description)
    world = build_world(Scenario(), description)
    assert [world.model.joint(int(j)).name for j in range(robot.dof)] == list(description.joints)
    rng = np.random.default_rng(7)
    m, d = world.model, world.data
    for _ in range(10):
        q = rng.uniform(robot.limits.q_min, robot.limits.q_max)
        dq = rng.normal(size=robot.dof)
        mujoco.mj_resetData(m, d)
        d.qpos[world.qpos_adr], d.qvel[world.dof_adr] = q, dq
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.qfrc_bias[world.dof_adr], robot.nonlinear_effects(q, dq),
                                   atol=1e-9)  # fmt: skip
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(M[np.ix_(world.dof_adr, world.dof_adr)], robot.mass_matrix(q),
                                   atol=1e-9)  # fmt: skip
        p, _ = robot.tool_pose(q)
        np.testing.assert_allclose(d.site_xpos[world.tool_site], p, atol=1e-12)


def test_the_tool_is_the_description_s(tmp_path: Path):
    text = PANDA_FILE.replace(
        "sponge_size_m = [0.09, 0.07, 0.03]", "sponge_size_m = [0.09, 0.07, 0.05]"
    )
    path = tmp_path / "thick.toml"
    path.write_text(text, encoding="utf-8")
    thick, panda = RobotModel(load_description(path)), RobotModel()
    q = panda.ready
    (p_thick, R), (p_panda, _) = thick.tool_pose(q), panda.tool_pose(q)
    np.testing.assert_allclose(p_thick - p_panda, 0.02 * R[:, 2], atol=1e-12)  # 2 cm longer


def test_a_scenario_picks_its_arm(tmp_path: Path):
    (tmp_path / "mine.toml").write_text(PANDA_FILE, encoding="utf-8")
    scenario_file = tmp_path / "s.toml"
    scenario_file.write_text('[robot]\ndescription = "mine.toml"\n', encoding="utf-8")
    from common.scenario import load_scenario

    assert scenario_robot(load_scenario(scenario_file)).source == tmp_path / "mine.toml"
    assert scenario_robot(scenario_from_dict({"robot": {"description": "ur5"}})).dof == 6
    with pytest.raises(ScenarioError, match=r"\[robot\].description: .*'kuka' is not shipped"):
        scenario_robot(scenario_from_dict({"robot": {"description": "kuka"}}))


@pytest.mark.parametrize(
    ("change", "error"),
    [
        (("gravity = \"controller\"", "gravity = \"motor\""), "gravity = 'motor': expected one of"),
        (("flange = \"panda_link8\"", "flange = \"panda_link9\""), "flange: 'panda_link9'"),
        (("ready_rad = [0.0, ", "ready_rad = ["), "ready_rad has 6 values: expected one per joint"),
        (("name = \"panda\"", "name = \"panda\"\ncolour = 1"), "unknown key colour"),
        (("urdf = \"example-robot-data:panda_description/urdf/panda.urdf\"", "urdf = \"no.urdf\""),
         "urdf = 'no.urdf': no such file"),
        (("sponge_mass_kg = 0.03", "sponge_mass_kg = -1"), "tool.sponge_mass_kg = -1"),
        (("[ft]\ncompensated = true", "[ft]\ncompensated = 1"), "ft.compensated = 1: expected"),
        (("joints = [\"panda_joint1\", ", "joints = [\"panda_joint9\", "), "'panda_joint9'"),
    ],
)  # fmt: skip
def test_a_bad_description_is_one_clear_error_naming_the_file(tmp_path: Path, change, error):
    old, new = change
    assert old in PANDA_FILE
    path = tmp_path / "bad.toml"
    path.write_text(PANDA_FILE.replace(old, new), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        build_urdf(load_description(path))
    assert str(path) in str(info.value) and error in str(info.value)


def test_a_missing_or_unreadable_file_is_named(tmp_path: Path):
    with pytest.raises(ConfigError, match="no such robot description file"):
        load_description(tmp_path / "none.toml")
    (tmp_path / "bad.toml").write_text("name = ", encoding="utf-8")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_description(tmp_path / "bad.toml")


def test_a_deployment_names_its_robot_in_the_config_file(tmp_path: Path):
    from common.robot import configured_robot

    assert configured_robot(None).name == "panda"
    config = tmp_path / "comply.toml"
    config.write_text('[robot]\ndescription = "ur5"\n', encoding="utf-8")
    assert configured_robot(config).name == "ur5"
    assert configured_robot(config, "panda").name == "panda"  # the command line's wins
    config.write_text('[robot]\ndescription = "kuka"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match="'kuka' is not shipped; shipped: panda, ur5"):
        configured_robot(config)
