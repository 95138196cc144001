"""Scenario loading: built-ins, inheritance, overrides, and one clear error per kind of bad input."""

from __future__ import annotations

import re

import pytest
import tomllib

from quadfleet.errors import ScenarioError
from quadfleet.scenarios.loader import builtin_names, deep_merge, dumps, load_scenario, parse_value


def test_builtins_load_and_validate():
    names = builtin_names()
    for required in ("paper-sim1", "paper-sim1-ccfc", "paper-sim1-ftc", "physical", "literal"):
        assert required in names
    for name in names:
        sc = load_scenario(name)
        assert sc["name"] == name
        assert "extends" not in sc


def test_default_is_paper_sim1_with_aftntsc():
    sc = load_scenario(None)
    assert sc["name"] == "paper-sim1"
    assert sc["method"] == "aftntsc"
    assert sc["duration"] == 75.0
    assert sc["formation"]["offsets"][4] == [-0.2, 6.0, -3.0]


def test_extends_merges_tables():
    sc = load_scenario("literal")
    assert sc["formation"]["offsets"][4] == [-0.2, 6.0, 3.0]
    assert sc["avoidance"]["repulsion_inner_radius"] == 8.0
    assert sc["avoidance"]["obstacle_weight"] == [0.001, 0.0015, 0.0015]  # inherited
    assert sc["controllers"]["aftntsc"]["outer"]["lump_gravity"] is True


def test_overrides():
    sc = load_scenario("paper-sim1", ["outer.k1=0.1", "method=ftc", "duration=2", "timing.scheme=jacobi"])
    assert sc["method"] == "ftc" and sc["duration"] == 2
    assert sc["timing"]["scheme"] == "jacobi"
    # outer.k1 was addressed to the method active when it was applied (aftntsc)
    assert sc["controllers"]["aftntsc"]["outer"]["k1"] == 0.1
    sc = load_scenario("paper-sim1", ["method=ftc", "outer.beta_f=3"])
    assert sc["controllers"]["ftc"]["outer"]["beta_f"] == 3


def test_parse_value():
    assert parse_value("0.1") == 0.1
    assert parse_value("true") is True
    assert parse_value("[1, 2]") == [1, 2]
    assert parse_value("ftc") == "ftc"


def test_dumps_round_trip():
    sc = load_scenario("paper-sim1")
    assert tomllib.loads(dumps(sc)) == sc


def test_deep_merge_replaces_arrays():
    assert deep_merge({"a": {"x": [1, 2], "y": 1}}, {"a": {"x": [3]}}) == {"a": {"x": [3], "y": 1}}


def _write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize(
    "body, field, reason",
    [
        ('duration = "long"', "duration", "expected a number"),
        ("duration = -1.0", "duration", "must be > 0"),
        ("bogus = 1", "bogus", "unknown key"),
        ("[timing]\nstep = 0.0", "timing.step", "must be > 0"),
        ("[fleet]\nmass = [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]", "fleet.mass", "every mass must be > 0"),
        ("[fleet]\nmass = [1.0, 1.0]", "fleet.mass", "expected an array of shape 6"),
        ("[fleet]\ninitial_position = [[0.0, 1.0]]", "fleet.initial_position", "expected an array of shape N x 3"),
        (
            "[graph]\nedges = [[1, 2], [2, 3], [4, 5], [5, 6]]\npinned = [1]",
            "graph.edges",
            r"follower\(s\) \[4, 5, 6\] cannot be reached",
        ),
        ("[graph]\npinned = [7]", "graph.pinned", "follower numbers run from 1 to 6"),
        (
            "[[obstacles]]\ncenter = [0.0, 0.0, 0.0]\ninner_radius = 2.5\nouter_radius = 1.5\nbody_radius = 0.5",
            r"obstacles\[4\].inner_radius",
            r"must be smaller than obstacles\[4\].outer_radius = 1.5",
        ),
        ("[avoidance]\nrepulsion_inner_radius = 3.0", "avoidance.repulsion_inner_radius", "must be smaller"),
        ('method = "pid"', "method", "must be one of aftntsc, ccfc, ftc"),
        (
            "[fleet]\ninitial_quaternion = [[0.0, 0.0, 0.6, 0.9], [0.0, 0.0, 0.6, 0.8], [0.0, 0.0, 0.6, 0.8],"
            " [0.0, 0.0, 0.6, 0.8], [0.0, 0.0, 0.6, 0.8], [0.0, 0.0, 0.6, 0.8]]",
            r"fleet.initial_quaternion\[1\]",
            "must be a unit quaternion",
        ),
    ],
)
def test_bad_input_names_field(tmp_path, body, field, reason):
    text = 'extends = "paper-sim1"\n' + body
    if body.startswith("[[obstacles]]"):
        # obstacles is an array of tables: a file's list replaces the parent's, so give three valid ones first
        base = load_scenario("paper-sim1")["obstacles"]
        pre = "".join(
            f"[[obstacles]]\ncenter = {o['center']}\ninner_radius = 1.5\nouter_radius = 2.5\nbody_radius = 0.5\n"
            for o in base
        )
        text = 'extends = "paper-sim1"\n' + pre + body
    with pytest.raises(ScenarioError, match=reason) as info:
        load_scenario(_write(tmp_path, text))
    assert re.match(field, info.value.field), (info.value.field, field)


def test_malformed_toml(tmp_path):
    with pytest.raises(ScenarioError, match="malformed TOML"):
        load_scenario(_write(tmp_path, "duration = = 3"))


def test_missing_file_and_unknown_name():
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario("does/not/exist.toml")
    with pytest.raises(ScenarioError, match="neither a file nor a built-in"):
        load_scenario("paper-sim9")


def test_override_errors():
    with pytest.raises(ScenarioError, match="unknown scenario key"):
        load_scenario("paper-sim1", ["timing.stepp=0.1"])
    with pytest.raises(ScenarioError, match="expected key=value"):
        load_scenario("paper-sim1", ["timing.step"])
    with pytest.raises(ScenarioError, match="must be > 0"):
        load_scenario("paper-sim1", ["timing.step=-0.001"])
    with pytest.raises(ScenarioError, match="unknown method"):
        load_scenario("paper-sim1", ["controllers.pid.outer.k=1"])
