"""Scenario files: the shipped files load; defaults, round trip, one clear error per mistake."""

import dataclasses
import io
import math
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import ConfigError
from common.messages import InvalidMessage
from common.scenario import (
    DISTURBANCE_KINDS,
    MODES,
    NAME_MAX_CHARS,
    Block,
    Collision,
    Drag,
    FrictionChange,
    LoseContact,
    Scenario,
    ScenarioError,
    Surface,
    Task,
    format_reference,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
    validate_files,
)
from tests.support.paths import REPO

ROOT = REPO
SCENARIO_FILES = sorted((ROOT / "deploy" / "scenarios").glob("*.toml"))
SHAPES_TEXT = "flat, slope, step, half_circle, wave"
PATTERNS_TEXT = "circle, line, figure8, zigzag"
KINDS_TEXT = "collision, block, drag, lose_contact, friction"


def write(tmp_path: Path, text: str, name: str = "x.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_the_shipped_scenario_files_exist():
    names = {p.stem for p in SCENARIO_FILES}
    shapes = ("flat", "slope", "step", "half_circle", "wave")
    kinds = ("collision", "block", "drag", "lose_contact", "friction")
    expected = {*shapes, *(f"{s}_sine" for s in shapes), *(f"flat_{k}" for k in kinds), "demo"}
    assert expected <= names


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.name)
def test_every_shipped_file_loads(path: Path):
    scenario = load_scenario(path)
    assert scenario.name == path.stem
    assert scenario.source == str(path)
    assert path.read_text(encoding="utf-8").startswith("# ")


def test_shipped_files_match_their_names():
    by_name = {p.stem: load_scenario(p) for p in SCENARIO_FILES}
    for shape in ("flat", "slope", "step", "half_circle", "wave"):
        constant, sine = by_name[shape], by_name[f"{shape}_sine"]
        for s in (constant, sine):
            assert s.surface.shape == shape
            assert s.task.pattern == "circle"
            assert s.duration_s == 45.0
            assert s.task.force_n == 10.0
            assert s.disturbances == ()
        assert constant.task.force_amplitude_n == 0.0
        assert sine.task.force_amplitude_n == 5.0
    assert by_name["slope"].surface.angle_deg == 15.0
    for kind in DISTURBANCE_KINDS:
        (disturbance,) = by_name[f"flat_{kind}"].disturbances
        assert disturbance.kind == kind
    demo = by_name["demo"]
    assert (demo.surface.shape, demo.surface.angle_deg, demo.duration_s) == ("slope", 15.0, 40.0)
    assert demo.task.force_amplitude_n == 5.0
    assert [d.kind for d in demo.disturbances] == ["collision", "block", "drag"]


def test_an_empty_file_gives_the_defaults(tmp_path: Path):
    s = load_scenario(write(tmp_path, "", "empty.toml"))
    assert (s.name, s.duration_s, s.seed, s.mode) == ("empty", 30.0, 0, "lockstep")
    assert s.surface == Surface(
        shape="flat",
        angle_deg=15.0,
        step_height_m=0.02,
        radius_m=0.25,
        amplitude_m=0.01,
        wavelength_m=0.3,
        friction=0.5,
        center_m=(0.5, 0.0, 0.2),
    )
    assert s.task == Task(
        pattern="circle", size_m=0.10, period_s=4.0, force_n=10.0, force_amplitude_n=0.0
    )
    assert s.disturbances == ()
    assert s == Scenario(name="empty")


def test_disturbance_defaults():
    d = scenario_from_dict(
        {"disturbances": [{"kind": k, "at_s": 1.0} for k in DISTURBANCE_KINDS]}
    ).disturbances
    assert [type(x) for x in d] == [Collision, Block, Drag, LoseContact, FrictionChange]
    assert all(x.duration_s == 2.0 for x in d)
    assert (d[0].size_m, d[0].lead_s) == (0.04, 0.3)
    assert (d[1].size_m, d[1].lead_s) == (0.09, 0.3)
    assert (d[2].force_n, d[2].direction, d[2].ramp_s) == (30.0, (0.0, 0.0, 1.0), 0.1)
    assert d[3].drop_m == 0.05
    assert d[4].friction == 1.5


def test_values_are_converted_on_load():
    s = scenario_from_dict(
        {
            "duration_s": 20,
            "surface": {"center_m": [0, 0, 0]},
            "disturbances": [{"kind": "drag", "at_s": 1, "direction": [3, 0, 4]}],
        }
    )
    assert isinstance(s.duration_s, float)
    assert s.surface.center_m == (0.0, 0.0, 0.0)
    assert all(isinstance(x, float) for x in s.surface.center_m)
    assert s.disturbances[0].direction == pytest.approx((0.6, 0.0, 0.8))
    assert isinstance(s.disturbances[0].at_s, float)


def test_round_trip_through_dict_and_msgpack():
    for path in SCENARIO_FILES:
        s = load_scenario(path)
        data = scenario_to_dict(s)
        assert scenario_from_dict(data) == s
        assert scenario_from_dict(msgpack.unpackb(msgpack.packb(data))) == s


def test_to_dict_uses_plain_types_only():
    def plain(x: object) -> bool:
        if isinstance(x, dict):
            return all(isinstance(k, str) and plain(v) for k, v in x.items())
        if isinstance(x, list):
            return all(plain(v) for v in x)
        return type(x) in (str, int, float, bool)

    assert plain(scenario_to_dict(load_scenario(ROOT / "deploy/scenarios/demo.toml")))


@given(
    duration_s=st.floats(10.0, 3600.0),
    at_frac=st.floats(0.0, 0.9),
    direction=st.tuples(*[st.floats(-5.0, 5.0)] * 3).filter(lambda v: math.hypot(*v) > 1e-3),
    force=st.floats(0.0, 40.0),
    amp_frac=st.floats(0.0, 1.0),
)
@settings(max_examples=200, deadline=None)
def test_round_trip_is_exact_for_arbitrary_values(duration_s, at_frac, direction, force, amp_frac):
    at_s = at_frac * duration_s
    s = scenario_from_dict(
        {
            "duration_s": duration_s,
            "task": {"force_n": force, "force_amplitude_n": amp_frac * force},
            "disturbances": [
                {"kind": "drag", "at_s": at_s, "duration_s": 1.0, "direction": list(direction)}
            ],
        }
    )
    again = scenario_from_dict(scenario_to_dict(s))
    assert again == s
    assert scenario_to_dict(again) == scenario_to_dict(s)


JSON_LIKE = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats()
    | st.text(max_size=8)
    | st.sampled_from(["flat", "circle", "drag", "lockstep", "kind", "at_s"]),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(
            st.sampled_from(["surface", "task", "disturbances", "kind", "at_s", "shape", "x"]),
            inner,
            max_size=4,
        )
    ),
    max_leaves=20,
)


@given(data=JSON_LIKE)
@settings(max_examples=300, deadline=None)
def test_any_input_gives_a_scenario_or_a_scenario_error(data):
    try:
        scenario_from_dict(data)
    except ScenarioError:
        pass


# (toml text, strings the single error message must contain)
BAD_SCENARIOS = {
    "unknown top-level key": ("durration_s = 3.0", ["durration_s", "allowed keys: name,"]),
    "unknown surface key": (
        "[surface]\nangle = 3.0",
        ["[surface].angle is not a known key", "angle_deg", "center_m"],
    ),
    "unknown task key": (
        "[task]\npatern = 'line'",
        ["[task].patern is not a known key", "pattern, size_m, period_s, force_n"],
    ),
    "unknown key of a disturbance kind": (
        "[[disturbances]]\nkind = 'drag'\nat_s = 1.0\nsize_m = 0.1",
        ["disturbances[0].size_m", "'drag'", "force_n, direction, ramp_s"],
    ),
    "key of another kind": (
        "[[disturbances]]\nkind = 'collision'\nat_s = 1.0\ndrop_m = 0.1",
        ["disturbances[0].drop_m", "size_m, lead_s"],
    ),
    "str for a float": ("duration_s = 'long'", ["duration_s must be a number, got str 'long'"]),
    "bool for a float": ("[task]\nforce_n = true", ["[task].force_n must be a number", "bool"]),
    "float for an int": ("seed = 1.0", ["seed must be an integer", "float"]),
    "negative duration": (
        "duration_s = -1.0",
        ["duration_s = -1.0 is out of range: must be > 0"],
    ),
    "duration too long": ("duration_s = 4000", ["duration_s", "must be <= 3600"]),
    "unknown shape": ("[surface]\nshape = 'cube'", ["[surface].shape = 'cube'", SHAPES_TEXT]),
    "shape of a wrong type": ("[surface]\nshape = 3", ["[surface].shape", SHAPES_TEXT]),
    "unknown pattern": ("[task]\npattern = 'spiral'", ["[task].pattern", PATTERNS_TEXT]),
    "unknown mode": ("mode = 'fast'", ["mode = 'fast'", "lockstep, realtime"]),
    "unknown disturbance kind": (
        "[[disturbances]]\nkind = 'earthquake'\nat_s = 1.0",
        ["disturbances[0].kind = 'earthquake'", KINDS_TEXT],
    ),
    "missing kind": (
        "[[disturbances]]\nkind = 'drag'\nat_s = 1.0\n[[disturbances]]\nat_s = 2.0",
        ["disturbances[1].kind is missing", KINDS_TEXT],
    ),
    "missing at_s": ("[[disturbances]]\nkind = 'block'", ["disturbances[0].at_s is missing"]),
    "disturbance starts after the end": (
        "duration_s = 10.0\n[[disturbances]]\nkind = 'block'\nat_s = 10.0",
        ["disturbances[0].at_s = 10.0", "duration_s (10)"],
    ),
    "disturbance ends after the end": (
        "duration_s = 10.0\n[[disturbances]]\nkind = 'block'\nat_s = 9.0\nduration_s = 1.5",
        ["disturbances[0].duration_s = 1.5", "at_s + duration_s = 10.5", "duration_s (10)"],
    ),
    "negative start": (
        "[[disturbances]]\nkind = 'friction'\nat_s = -1.0",
        ["disturbances[0].at_s = -1.0", ">= 0"],
    ),
    "amplitude above force": (
        "[task]\nforce_n = 10.0\nforce_amplitude_n = 12.0",
        ["[task].force_amplitude_n = 12.0", "force_n (10)"],
    ),
    "NaN": ("[surface]\nfriction = nan", ["[surface].friction must be finite"]),
    "infinity": ("duration_s = inf", ["duration_s must be finite"]),
    "zero-norm direction": (
        "[[disturbances]]\nkind = 'drag'\nat_s = 1.0\ndirection = [0.0, 0.0, 0.0]",
        ["disturbances[0].direction", "non-zero norm"],
    ),
    "direction of two numbers": (
        "[[disturbances]]\nkind = 'drag'\nat_s = 1.0\ndirection = [1.0, 0.0]",
        ["disturbances[0].direction must be a list of 3 numbers"],
    ),
    "center out of range": (
        "[surface]\ncenter_m = [0.5, 0.0, 0.9]",
        ["[surface].center_m[2] = 0.9", "[0, 0.8]"],
    ),
    "drag ramps longer than the drag": (
        "[[disturbances]]\nkind = 'drag'\nat_s = 1.0\nduration_s = 1.0\nramp_s = 0.6",
        ["disturbances[0].ramp_s = 0.6", "duration_s / 2"],
    ),
    "zero drop": (
        "[[disturbances]]\nkind = 'lose_contact'\nat_s = 1.0\ndrop_m = 0",
        ["disturbances[0].drop_m = 0.0", "(0, 0.3]"],
    ),
    "surface not a table": ("surface = 'flat'", ["surface must be a table"]),
    "disturbances not an array of tables": (
        "disturbances = 3",
        ["disturbances must be an array of tables"],
    ),
    "empty name": ("name = ''", ["name must be a non-empty string"]),
    "name longer than the wire limit": (
        f"name = '{'n' * 201}'",
        ["name = 'nnn", "201 characters long; at most 200 allowed", "EpisodeEvent.scenario"],
    ),
    "name with a slash": ("name = 'runs/x'", ["name = 'runs/x' contains '/' at position 4"]),
    "name with a backslash": ("name = 'a\\\\b'", ["contains '\\\\' at position 1"]),
    "name with a NUL": ('name = "a\\u0000b"', ["contains U+0000 at position 1", "control"]),
    "name with a newline": ('name = "a\\nb"', ["contains U+000A at position 1"]),
    "name with DEL": ('name = "a\\u007Fb"', ["contains U+007F at position 1"]),
    "name '..'": ("name = '..'", ["name = '..' starts with '.'", "runs/<name>/"]),
    "hidden name": ("name = '.x'", ["name = '.x' starts with '.'"]),
    "name too long in UTF-8": (
        f"name = '{'é' * 101}'",
        ["202 bytes long in UTF-8; at most 200 allowed"],
    ),
    "bad TOML syntax": ("duration_s = 3.0\n[task\nforce_n = 1", ["invalid TOML", "line 2"]),
    "bad TOML value": ("duration_s = \nseed = 1", ["invalid TOML", "line 1"]),
    "duplicate key": ("seed = 1\nseed = 2", ["invalid TOML"]),
}


@pytest.mark.parametrize("text, expected", BAD_SCENARIOS.values(), ids=BAD_SCENARIOS.keys())
def test_a_bad_scenario_raises_one_clear_error(tmp_path: Path, text: str, expected: list[str]):
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as raised:
        load_scenario(path)
    message = str(raised.value)
    assert message.startswith(f"{path}: ")
    assert "\n" not in message
    for part in expected:
        assert part in message
    assert isinstance(raised.value, ConfigError)


def test_the_first_error_is_reported_with_the_format_of_the_design():
    with pytest.raises(ScenarioError) as raised:
        scenario_from_dict({"surface": {"shape": "cube"}}, source="deploy/x.toml")
    assert str(raised.value) == (
        "deploy/x.toml: [surface].shape = 'cube' is not allowed; "
        "allowed: flat, slope, step, half_circle, wave"
    )
    assert raised.value.key == "[surface].shape"
    with pytest.raises(ScenarioError) as raised:
        scenario_from_dict({"task": {"patern": "line"}}, source="deploy/x.toml")
    assert str(raised.value) == (
        "deploy/x.toml: [task].patern is not a known key; "
        "allowed keys: pattern, size_m, period_s, force_n, force_amplitude_n"
    )


def test_a_missing_file_is_a_scenario_error(tmp_path: Path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError, match=r"nope\.toml: file not found"):
        load_scenario(path)


def test_a_directory_or_binary_file_is_a_scenario_error(tmp_path: Path):
    with pytest.raises(ScenarioError, match="cannot read file"):
        load_scenario(tmp_path)
    path = tmp_path / "binary.toml"
    path.write_bytes(b"name = '\xff\xfe'")
    with pytest.raises(ScenarioError, match=r"binary\.toml"):
        load_scenario(path)


def test_absurd_nesting_is_a_scenario_error(tmp_path: Path):
    path = write(tmp_path, "a = " + "[" * 5000 + "]" * 5000)
    with pytest.raises(ScenarioError):
        load_scenario(path)


def test_a_top_level_that_is_not_a_table_is_a_scenario_error():
    with pytest.raises(ScenarioError, match="top level must be a table"):
        scenario_from_dict([1, 2])  # type: ignore[arg-type]


def test_sections_built_in_code_are_validated_too():
    with pytest.raises(ScenarioError, match=r"^Task: force_amplitude_n = 6.0"):
        Task(force_n=5.0, force_amplitude_n=6.0)
    with pytest.raises(ScenarioError, match=r"^Surface: shape = 'cube'"):
        Surface(shape="cube")
    with pytest.raises(ScenarioError, match=r"disturbances\[0\].duration_s"):
        Scenario(duration_s=5.0, disturbances=(Block(at_s=4.0),))
    with pytest.raises(ScenarioError, match="surface must be a Surface"):
        Scenario(surface={"shape": "flat"})  # type: ignore[arg-type]


def test_keys_of_other_shapes_are_accepted():
    s = scenario_from_dict({"surface": {"shape": "flat", "radius_m": 0.5, "angle_deg": -10}})
    assert (s.surface.shape, s.surface.radius_m, s.surface.angle_deg) == ("flat", 0.5, -10.0)


def test_the_mode_values():
    for mode in MODES:
        assert scenario_from_dict({"mode": mode}).mode == mode


def test_target_force_against_the_closed_form():
    task = Task(force_n=10.0, force_amplitude_n=5.0, period_s=4.0)
    for t_s, expected in [(0.0, 10.0), (1.0, 5.0), (2.0, 10.0), (3.0, 15.0), (4.0, 10.0)]:
        assert task.target_force_n(t_s) == pytest.approx(expected, abs=1e-12)
    for t_s in (0.3, 1.7, 12.25):
        closed_form = 10.0 - 5.0 * math.sin(2.0 * math.pi * t_s / 4.0)
        assert task.target_force_n(t_s) == pytest.approx(closed_form, rel=1e-15)
    constant = Task(force_n=7.0)
    assert all(constant.target_force_n(t) == 7.0 for t in (0.0, 0.9, 33.0))


def test_target_force_never_goes_negative_at_full_amplitude():
    task = Task(force_n=8.0, force_amplitude_n=8.0, period_s=2.0)
    assert min(task.target_force_n(0.01 * i) for i in range(1000)) >= -1e-12


def test_disturbance_is_active_on_a_half_open_window():
    d = Collision(at_s=5.0, duration_s=2.0)
    assert d.end_s == 7.0
    assert [d.active(t) for t in (4.999, 5.0, 6.0, 6.999, 7.0, 8.0)] == [
        False,
        True,
        True,
        True,
        False,
        False,
    ]


def test_drag_magnitude_ramps_up_holds_and_ramps_down():
    drag = Drag(at_s=1.0, duration_s=1.0, force_n=20.0, ramp_s=0.2)
    assert drag.magnitude_n(0.99) == 0.0
    assert drag.magnitude_n(1.0) == 0.0
    assert drag.magnitude_n(1.1) == pytest.approx(10.0)
    assert drag.magnitude_n(1.5) == 20.0
    assert drag.magnitude_n(1.9) == pytest.approx(10.0)
    assert drag.magnitude_n(2.0) == 0.0
    assert Drag(at_s=0.0, ramp_s=0.0).magnitude_n(0.0) == 30.0


def test_drag_force_prescribed_or_a_hand_capped_at_force_n():
    pull = Drag(at_s=1.0, duration_s=1.0, force_n=20.0, ramp_s=0.2, direction=(0.0, 0.6, 0.8))
    np.testing.assert_allclose(pull.force_at(1.5, np.zeros(3), np.ones(3)), [0, 12, 16])
    hand = Drag(
        at_s=1.0,
        duration_s=1.0,
        force_n=20.0,
        ramp_s=0.2,
        direction=(0.0, 0.0, 1.0),
        hand_stiffness_n_per_m=1000.0,
        hand_speed_m_s=0.1,
    )
    grip = np.array([0.5, 0.0, 0.2])
    # 0.5 s later the hand is 5 cm above the grip; the tool followed 4 cm: 10 N.
    np.testing.assert_allclose(
        hand.force_at(1.5, grip, grip + np.array([0, 0, 0.04])), [0, 0, 10.0]
    )
    # The tool stayed: 50 N asked, capped at 20 N; in the ramps at the ramped force.
    np.testing.assert_allclose(hand.force_at(1.5, grip, grip), [0, 0, 20.0])
    np.testing.assert_allclose(hand.force_at(1.9, grip, grip), [0, 0, 10.0])
    assert not np.any(hand.force_at(2.0, grip, grip))
    # It stops after hand_travel_m: 1 cm of lead, 10 N, however late.
    short = dataclasses.replace(hand, hand_travel_m=0.01)
    np.testing.assert_allclose(short.force_at(1.7, grip, grip), [0, 0, 10.0])


def test_validate_files_reports_each_file(tmp_path: Path):
    good = write(tmp_path, "duration_s = 5.0", "good.toml")
    bad = write(tmp_path, "duration_s = 'long'", "bad.toml")
    out, err = io.StringIO(), io.StringIO()
    assert validate_files([str(good)], out=out, err=err) == 0
    assert out.getvalue() == f"ok   {good}\n"
    assert err.getvalue() == ""

    out, err = io.StringIO(), io.StringIO()
    assert validate_files([str(good), str(bad), str(tmp_path / "gone.toml")], out, err) == 1
    assert out.getvalue() == f"ok   {good}\n"
    assert err.getvalue().splitlines() == [
        f"{bad}: duration_s must be a number, got str 'long'",
        f"{tmp_path / 'gone.toml'}: file not found",
    ]


def test_validate_files_with_no_files_fails():
    err = io.StringIO()
    assert validate_files([], out=io.StringIO(), err=err) == 1
    assert "no scenario files" in err.getvalue()


def test_validate_files_on_the_shipped_files():
    out = io.StringIO()
    assert validate_files([str(p) for p in SCENARIO_FILES], out=out, err=io.StringIO()) == 0
    assert len(out.getvalue().splitlines()) == len(SCENARIO_FILES)


def test_the_docs_hold_the_generated_reference():
    docs = (ROOT / "docs" / "scenarios.md").read_text(encoding="utf-8")
    assert format_reference() in docs


def _comply_validate(*paths: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "comply", "validate", *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )


def test_comply_validate_refuses_a_name_the_wire_or_a_folder_cannot_take(tmp_path: Path):
    longest = write(tmp_path, f"name = '{'n' * 200}'", "longest.toml")
    ok = _comply_validate(longest)
    assert ok.returncode == 0, ok.stderr
    too_long = write(tmp_path, f"name = '{'n' * 300}'", "too_long.toml")
    slash = write(tmp_path, "name = 'runs/../x'", "slash.toml")
    bad = _comply_validate(too_long, slash)
    assert bad.returncode == 1
    errors = bad.stderr.splitlines()
    assert errors[0].startswith(f"{too_long}: name = 'nnn")
    assert "is 300 characters long; at most 200 allowed" in errors[0]
    assert errors[1].startswith(f"{slash}: name = 'runs/../x' contains '/'")


def test_the_name_limit_is_the_wire_limit():
    from services.supervisor.task import task_message

    scenario = Scenario(name="n" * NAME_MAX_CHARS)
    task = task_message(scenario, 0)
    assert task.episode == scenario.name
    with pytest.raises(InvalidMessage, match="at most"):  # one more would not go on the wire
        dataclasses.replace(task, episode="n" * (NAME_MAX_CHARS + 1))
    with pytest.raises(ScenarioError, match=r"^Scenario: name = .* 201 characters long"):
        Scenario(name="n" * (NAME_MAX_CHARS + 1))


@pytest.mark.parametrize("name", ["wipe 2 é 🧽", "a..b", "x.", 'it\'s "quoted" [1]', "-"])
def test_names_that_make_good_folders_are_accepted(name: str):
    assert scenario_from_dict({"name": name}).name == name


def test_a_name_of_a_lone_surrogate_is_a_scenario_error():
    with pytest.raises(ScenarioError, match=r"U\+D800 at position 0"):
        scenario_from_dict({"name": "\ud800"})


# --- [robot]: where the arm starts ------------------------------------------------------------


def test_the_robot_table_is_optional_and_round_trips(tmp_path: Path):
    s = load_scenario(write(tmp_path, "", "empty.toml"))
    assert s.robot.start == "path" and "robot" not in scenario_to_dict(s)
    text = '[robot]\nstart = "joints"\nstart_joints_rad = [0, -0.3, 0, -2.2, 0, 1.9, 0.78]\n'
    s = load_scenario(write(tmp_path, text))
    assert s.robot.start_joints_rad == (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.78)
    assert scenario_from_dict(scenario_to_dict(s)) == s
    from common.scenario import scenario_file_text

    assert load_scenario(write(tmp_path, scenario_file_text(s), "again.toml")).robot == s.robot


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ('[robot]\nstart = "home"\n', "[robot].start = 'home' is not allowed"),
        ('[robot]\nstart = "joints"\n', "[robot].start_joints_rad is missing"),
        ("[robot]\nstart_joints_rad = [0, 7.0]\n", "[robot].start_joints_rad[1] = 7.0 is out"),
        ('[robot]\nstart_joints_rad = "up"\n', "[robot].start_joints_rad must be a list"),
        ("[robot]\nspeed = 1\n", "[robot].speed is not a known key"),
    ],
)
def test_a_bad_robot_table_is_one_clear_error(tmp_path: Path, text: str, error: str):
    with pytest.raises(ScenarioError) as info:
        load_scenario(write(tmp_path, text))
    assert error in str(info.value)


@pytest.mark.parametrize(
    ("joints", "error"),
    [
        ([0.0] * 6, "has 6 values: the arm has 7 joints"),
        ([0.0, 0.0, 0.0, 0.0, 0.0, 1.9, 0.0], "[robot].start_joints_rad[3] = 0 is out of joint 4"),
    ],
)
def test_the_sim_refuses_start_joints_the_arm_does_not_have(joints, error):
    from services.sim.bridge import SimRobot

    s = scenario_from_dict({"robot": {"start": "joints", "start_joints_rad": joints}})
    with pytest.raises(ScenarioError) as info:
        SimRobot(s)
    assert error in str(info.value)


def test_the_sim_starts_where_the_robot_table_says():
    from common.robot import Q_READY
    from services.sim.bridge import SimRobot

    ready = SimRobot(scenario_from_dict({"robot": {"start": "ready"}})).state().q
    np.testing.assert_array_equal(ready, Q_READY)
    joints = [1.2, 0.2, 0.3, -1.6, 0.4, 1.4, 0.0]
    s = scenario_from_dict({"robot": {"start": "joints", "start_joints_rad": joints}})
    np.testing.assert_allclose(SimRobot(s).state().q, joints)
