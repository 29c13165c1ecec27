"""Scenario files, their errors, the random generator and the demo's scene."""

from __future__ import annotations

import copy
import math
import tomllib

import pytest

from sewerdrone.errors import SettingsError
from sim.scenario import SCENARIO_DIR, default_scenario, load_scenario, parse_scenario, random_scenario
from sim.world import DISTRACTOR_KINDS, MIN_RADIUS_M, World

GOOD = {
    "seed": 3,
    "ground": {"asphalt_gray": 100, "curbs_y_m": [-4.0, 4.0]},
    "shafts": [
        {
            "name": "a",
            "center_xy_m": [4.0, 0.0],
            "depth_m": 6.0,
            "diameter_m": 0.6,
            "ladder": {"bearing_deg": 90, "width_m": 0.14, "depth_m": 0.1},
        },
        {"name": "b", "center_xy_m": [6.0, 2.0], "depth_m": 4.5, "radius_profile": [[0.0, 0.3], [0.4, 0.3], [1.2, 0.5]]},
    ],
    "distractors": [{"kind": "drain_grate", "center_xy_m": [2.0, 1.0], "diameter_m": 0.3}],
}


def _with(path: tuple, value, base=GOOD) -> dict:
    data = copy.deepcopy(base)
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


_DELETE = object()


def test_good_mapping():
    w = parse_scenario(GOOD)
    assert isinstance(w, World)
    assert w.seed == 3
    a, b = w.shafts
    assert a.radius_profile == ((0.0, 0.3), (6.0, 0.3))
    assert a.ladder is not None and a.ladder.bearing_rad == pytest.approx(math.pi / 2)
    assert b.radius_at(0.8) == pytest.approx(0.4)
    assert b.ladder is None
    assert w.distractors[0].kind == "drain_grate"
    assert w.ground.curbs_y_m == (-4.0, 4.0)


@pytest.mark.parametrize("name", ["default.toml", "constant_600.toml", "varying.toml"])
def test_shipped_files_load(name):
    w = load_scenario(SCENARIO_DIR / name)
    assert w.shafts
    assert all(s.min_radius_m >= MIN_RADIUS_M for s in w.shafts)
    assert all(s.ladder is not None and s.ladder.width_m == pytest.approx(0.14) for s in w.shafts)


def test_default_scenario_is_the_demo_scene():
    w = default_scenario()
    main = w.shafts[0]
    assert main.name == "main"
    assert main.center_xy_m == (4.0, 0.0)
    assert main.depth_m == 6.0
    assert main.radius_at(0) == main.radius_at(6.0) == pytest.approx(0.30)
    assert main.ladder.width_m == pytest.approx(0.14)
    varying = w.shafts[1]
    assert varying.max_radius_m > varying.min_radius_m == pytest.approx(0.30)
    assert varying.depth_m == 4.5
    assert {d.kind for d in w.distractors} == set(DISTRACTOR_KINDS)


@pytest.mark.parametrize(
    "path, value, field, words",
    [
        (("shafts", 0, "depth_m"), 0.0, "shafts[0].depth_m", ["[0.5, 30.0]"]),
        (("shafts", 0, "depth_m"), -2.0, "shafts[0].depth_m", ["[0.5, 30.0]"]),
        (("shafts", 0, "depth_m"), "deep", "shafts[0].depth_m", ["number"]),
        (("shafts", 0, "diameter_m"), 0.5, "shafts[0].diameter_m", ["[0.6, 4.0]"]),
        (("shafts", 1, "radius_profile"), [[0.0, 0.25]], "shafts[1].radius_profile[0].radius_m", ["[0.3, 2.0]"]),
        (("shafts", 1, "radius_profile"), [[0.0, 0.3], [0.0, 0.4]], "shafts[1].radius_profile[1].depth_m", ["greater"]),
        (("shafts", 1, "radius_profile"), [[0.5, 0.3]], "shafts[1].radius_profile[0].depth_m", ["must be 0"]),
        (("shafts", 1, "radius_profile"), "wide", "shafts[1].radius_profile", ["list"]),
        (("shafts", 0, "colour"), "red", "shafts[0].colour", ["unknown", "depth_m"]),
        (("shafts", 0, "center_xy_m"), 3.0, "shafts[0].center_xy_m", ["pair"]),
        (("shafts", 0, "center_xy_m"), [3.0, 500.0], "shafts[0].center_xy_m", ["[-100.0, 100.0]"]),
        (("shafts", 0, "name"), "a b", "shafts[0].name", ["letters"]),
        (("shafts", 0, "ladder"), 5, "shafts[0].ladder", ["table"]),
        (("shafts", 0, "ladder", "width_m"), 1.0, "shafts[0].ladder.width_m", ["[0.02, 0.6]"]),
        (("shafts", 0, "ladder", "bearing_deg"), _DELETE, "shafts[0].ladder.bearing_deg", ["missing"]),
        (("shafts", 0, "water_depth_m"), -0.1, "shafts[0].water_depth_m", ["[0.0, 1.0]"]),
        (("shafts", 0, "depth_m"), _DELETE, "shafts[0].depth_m", ["missing"]),
        (("distractors", 0, "kind"), "pothole", "distractors[0].kind", ["closed_cover", "planter"]),
        (("distractors", 0, "diameter_m"), 2.0, "distractors[0].diameter_m", ["[0.15, 0.6]"]),
        (("ground", "asphalt_gray"), 300, "ground.asphalt_gray", ["[30.0, 220.0]"]),
        (("ground", "sky"), 1, "ground.sky", ["unknown"]),
        (("seed",), -1, "seed", ["integer"]),
        (("shafts",), {"name": "x"}, "shafts", ["array of tables"]),
        (("weather",), "rain", "weather", ["unknown", "shafts"]),
    ],
)
def test_bad_value_names_field_and_range(path, value, field, words):
    with pytest.raises(SettingsError) as e:
        parse_scenario(_with(path, value), source="test.toml")
    assert e.value.field == field
    text = str(e.value)
    for word in words:
        assert word in text
    assert "test.toml" in text


def test_overlapping_shafts_are_refused():
    data = _with(("shafts", 1, "center_xy_m"), [4.5, 0.0])
    with pytest.raises(SettingsError) as e:
        parse_scenario(data)
    assert e.value.field == "shafts[1].center_xy_m"


def test_load_file_errors(tmp_path):
    with pytest.raises(SettingsError, match="not found"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[shafts]\nname = ")
    with pytest.raises(SettingsError, match="invalid TOML"):
        load_scenario(bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[[shafts]]\nname = "m"\ncenter_xy_m = [4.0, 0.0]\ndepth_m = 0\ndiameter_m = 0.6\n')
    with pytest.raises(SettingsError) as e:
        load_scenario(wrong)
    assert e.value.field == "shafts[0].depth_m"
    assert str(wrong) in str(e.value)


def test_file_round_trip(tmp_path):
    text = (SCENARIO_DIR / "default.toml").read_text()
    assert parse_scenario(tomllib.loads(text)) == default_scenario()


def test_random_scenario_is_deterministic():
    a, b = random_scenario(11), random_scenario(11)
    assert a == b
    assert a != random_scenario(12)
    assert len(a.shafts) == 2 and len(a.distractors) == 4


@pytest.mark.parametrize("seed", range(12))
def test_random_scenarios_are_valid(seed):
    w = random_scenario(seed, n_shafts=3, n_distractors=6)
    assert len(w.shafts) == 3
    for s in w.shafts:
        assert 0.30 <= s.opening_radius_m <= 0.40
        assert s.min_radius_m >= MIN_RADIUS_M
        assert 3.0 <= s.depth_m <= 7.0
        assert math.hypot(*s.center_xy_m) > 1.0
    assert {d.kind for d in w.distractors} == set(DISTRACTOR_KINDS)


def test_random_scenario_rejects_bad_arguments():
    with pytest.raises(ValueError, match="seed"):
        random_scenario(-1)
    with pytest.raises(ValueError, match="n_shafts"):
        random_scenario(1, n_shafts=99)
