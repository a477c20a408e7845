"""Environment files: the shipped ones load, and every bad file gets one clear error."""

from __future__ import annotations

import copy
import math

import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from conftest import ROOT, TINY_2D, TINY_3D
from pipeline.env import EnvironmentFileError, load_env, parse_env
from pipeline.geometry import Box, Sphere


@pytest.mark.parametrize("name, dim", [("paper2d", 2), ("paper3d", 3)])
def test_shipped_environments_load(name, dim):
    env = load_env(ROOT / "data" / "envs" / f"{name}.yaml")
    assert env.name == name and env.dimension == dim
    assert len(env.obstacles) >= 4
    assert env.inflation > 0


def test_paper_regions_match_the_paper():
    e2 = load_env(ROOT / "data/envs/paper2d.yaml")
    assert e2.bounds.low == (-1, -1) and e2.bounds.high == (1, 1)
    assert e2.start_region.low == (-1, 0.5) and e2.start_region.high == (-0.5, 1)
    assert e2.goal_region.low == (0.5, -1) and e2.goal_region.high == (1, -0.5)
    e3 = load_env(ROOT / "data/envs/paper3d.yaml")
    assert e3.bounds.low == (0, 0, 0) and e3.bounds.high == (20, 20, 20)
    assert e3.start_region.low == (0, 15, 15) and e3.start_region.high == (5, 20, 20)
    assert e3.goal_region.low == (15, 0, 0) and e3.goal_region.high == (20, 5, 5)


def test_canonical_json_and_hash_are_stable():
    a = parse_env(copy.deepcopy(TINY_2D))
    b = parse_env(yaml.safe_load(yaml.safe_dump(TINY_2D)))
    assert a.canonical_json() == b.canonical_json() and a.hash == b.hash
    moved = copy.deepcopy(TINY_2D)
    moved["obstacles"][0]["box"]["low"][0] = -0.61
    assert parse_env(moved).hash != a.hash


def test_any_dimension_works():
    doc = {"name": "cube5", "dimension": 5, "bounds": {"low": [0] * 5, "high": [1] * 5},
           "start_region": {"low": [0] * 5, "high": [0.2] * 5},
           "goal_region": {"low": [0.8] * 5, "high": [1] * 5},
           "obstacles": [{"sphere": {"center": [0.5] * 5, "radius": 0.2}},
                         {"box": {"low": [0.4] * 5, "high": [0.6] * 5}}]}
    env = parse_env(doc)
    assert env.dimension == 5 and env.inflation == 0.0


def test_empty_obstacle_list_is_valid():
    doc = copy.deepcopy(TINY_2D)
    doc["obstacles"] = []
    assert parse_env(doc).obstacles == ()


def _mut(fn):
    doc = copy.deepcopy(TINY_2D)
    fn(doc)
    return doc


BAD = {
    "unknown top key": (lambda d: d.update(colour="red"), "colour", "unknown key"),
    "missing key": (lambda d: d.pop("goal_region"), "goal_region", "missing required key"),
    "unknown region key": (lambda d: d["bounds"].update(mid=[0, 0]), "bounds.mid", "unknown key"),
    "wrong dimension": (lambda d: d["start_region"].update(low=[-1, 0.5, 0]), "start_region.low",
                        "expected 2 numbers"),
    "wrong obstacle dimension": (lambda d: d["obstacles"][2]["sphere"].update(center=[0.3]),
                                 "obstacles[2].sphere.center", "expected 2 numbers"),
    "low > high": (lambda d: d["obstacles"][0]["box"].update(low=[0.5, -0.6]), "obstacles[0].box",
                   "greater than"),
    "region outside bounds": (lambda d: d["goal_region"].update(high=[1.5, -0.5]), "goal_region",
                              "outside the bounds"),
    "negative radius": (lambda d: d["obstacles"][2]["sphere"].update(radius=-0.1),
                        "obstacles[2].sphere.radius", ">= 0"),
    "negative inflation": (lambda d: d.update(inflation=-0.1), "inflation", ">= 0"),
    "nan": (lambda d: d["bounds"].update(low=[float("nan"), -1]), "bounds.low[0]", "finite"),
    "infinity": (lambda d: d["obstacles"][0]["box"].update(high=[math.inf, 0.2]),
                 "obstacles[0].box.high[0]", "finite"),
    "string number": (lambda d: d.update(inflation="0.1"), "inflation", "expected a number"),
    "bad name": (lambda d: d.update(name="Paper 2D"), "name", "lowercase"),
    "bad dimension": (lambda d: d.update(dimension=1), "dimension", "integer >= 2"),
    "unknown obstacle": (lambda d: d["obstacles"].append({"cone": {}}), "obstacles[3].cone",
                         "unknown obstacle type"),
    "start inside obstacle": (lambda d: d["obstacles"].append({"box": {"low": [-1, 0.4],
                                                                       "high": [-0.45, 1]}}),
                              "start_region", "inside inflated obstacles"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_environment_names_file_and_key(tmp_path, case):
    mutate, key, text = BAD[case]
    path = tmp_path / "env.yaml"
    path.write_text(yaml.safe_dump(_mut(mutate)))
    with pytest.raises(EnvironmentFileError) as info:
        load_env(path)
    msg = str(info.value)
    assert str(path) in msg
    assert f"key '{key}'" in msg, msg
    assert text in msg, msg


@pytest.mark.parametrize("text, expected", [
    ("name: [unclosed\n", "malformed YAML"),
    ("just a string\n", "expected a YAML mapping"),
    ("name: a\nname: b\n", "duplicate key"),
    ("", "expected a YAML mapping"),
])
def test_unparseable_files(tmp_path, text, expected):
    path = tmp_path / "env.yaml"
    path.write_text(text)
    with pytest.raises(EnvironmentFileError, match=expected):
        load_env(path)


def test_binary_and_huge_and_missing_files(tmp_path):
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\x00\x81" * 10)
    with pytest.raises(EnvironmentFileError, match="not a text file"):
        load_env(binary)
    huge = tmp_path / "huge.yaml"
    huge.write_text("# " + "x" * (2 << 20))
    with pytest.raises(EnvironmentFileError, match="bytes"):
        load_env(huge)
    with pytest.raises(EnvironmentFileError, match="file not found"):
        load_env(tmp_path / "absent.yaml")


def test_inflation_grows_obstacles():
    env = parse_env(copy.deepcopy(TINY_2D))
    box, _, sphere = env.inflated()
    assert isinstance(box, Box) and box.low == pytest.approx((-0.7, -0.7))
    assert isinstance(sphere, Sphere) and sphere.radius == pytest.approx(0.22)


# -- fuzz: any mutation of a valid document gives a valid env or EnvironmentFileError

_leaf = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True),
                  st.text(max_size=4), st.lists(st.floats(-2, 2), max_size=4))


def _paths(doc, prefix=()):
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


ALL_PATHS = list(_paths(TINY_3D))


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(st.lists(st.tuples(st.sampled_from(ALL_PATHS), _leaf), min_size=1, max_size=3))
def test_fuzzed_environment_never_crashes(mutations):
    doc = copy.deepcopy(TINY_3D)
    for path, value in mutations:
        cur = doc
        try:
            for p in path[:-1]:
                cur = cur[p]
            cur[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue
    try:
        env = parse_env(doc, "fuzz.yaml")
    except EnvironmentFileError as exc:
        assert str(exc).startswith("fuzz.yaml")
    else:
        assert env.dimension >= 2
