"""dvc.yaml: loading, interpolation, validation and planning, on tiny graphs."""

from __future__ import annotations

import copy

import pytest

from conftest import ROOT
from pipeline.dag import load_dag, parse_dag, plan_order, topo_order
from pipeline.errors import DagError, InputError

PARAMS = {"env": "data/envs/x.yaml", "seed": 1, "a": {"k": 2}, "b": {"k": 3}}


def dag(stages, tmp_path, params=PARAMS):
    (tmp_path / "data" / "envs").mkdir(parents=True, exist_ok=True)
    (tmp_path / "data" / "envs" / "x.yaml").write_text("x")
    (tmp_path / "src.txt").write_text("s")
    return parse_dag({"stages": stages}, params, tmp_path)


CHAIN = {
    "one": {"cmd": "c1", "deps": ["${env}", "src.txt"], "params": ["a"], "outs": ["o1"]},
    "two": {"cmd": "c2", "deps": ["o1"], "params": ["b.k"], "outs": ["o2"]},
    "three": {"cmd": "c3", "deps": ["o2", "o1"], "outs": [{"o3": {"cache": False}}],
              "metrics": [{"m.json": {"cache": False}}]},
    "side": {"cmd": "c4", "deps": ["o1"], "outs": ["o4"]},
}


def test_interpolation_order_and_planning(tmp_path):
    d = dag(copy.deepcopy(CHAIN), tmp_path)
    assert d.stages["one"].deps == ("data/envs/x.yaml", "src.txt")
    assert d.stages["three"].outs == ("o3", "m.json") and d.stages["three"].uncached == ("o3", "m.json")
    assert topo_order(d) == ["one", "two", "three", "side"]
    assert plan_order(d, "three") == ["one", "two", "three"]
    assert plan_order(d, "three", single=True) == ["three"]
    assert plan_order(d, "one", downstream=True) == ["one", "two", "three", "side"]
    assert plan_order(d, "two", downstream=True) == ["two", "three"]
    assert d.upstream("three") == ["two", "one"] and d.downstream("one") == ["two", "three", "side"]


def _err(stages, tmp_path, params=PARAMS):
    with pytest.raises(DagError) as info:
        dag(stages, tmp_path, params)
    return str(info.value)


def test_cycle(tmp_path):
    s = copy.deepcopy(CHAIN)
    s["one"]["deps"].append("o3")
    assert "cycle" in _err(s, tmp_path) and "one" in _err(s, tmp_path)


def test_duplicate_output(tmp_path):
    s = copy.deepcopy(CHAIN)
    s["side"]["outs"] = ["o2"]
    msg = _err(s, tmp_path)
    assert "stage 'side'" in msg and "'o2' is also an output of stage 'two'" in msg


def test_missing_dependency(tmp_path):
    s = copy.deepcopy(CHAIN)
    s["two"]["deps"].append("nowhere.parquet")
    msg = _err(s, tmp_path)
    assert "stage 'two'" in msg and "nowhere.parquet" in msg and "no stage produces it" in msg


def test_unknown_stage_key_and_param(tmp_path):
    s = copy.deepcopy(CHAIN)
    s["two"]["outputs"] = ["x"]
    assert "stage 'two': unknown key 'outputs'" in _err(s, tmp_path)
    s = copy.deepcopy(CHAIN)
    s["two"]["params"] = ["b.missing"]
    assert "stage 'two': param 'b.missing' is not a key of params.yaml" in _err(s, tmp_path)
    s = copy.deepcopy(CHAIN)
    s["one"]["deps"] = ["${nope}"]
    assert "stage 'one'" in _err(s, tmp_path) and "${nope}" in _err(s, tmp_path)


def test_unknown_target(tmp_path):
    d = dag(copy.deepcopy(CHAIN), tmp_path)
    with pytest.raises(InputError, match="unknown stage 'four'; stages are: one, two, three, side"):
        plan_order(d, "four")


def test_output_that_is_also_a_dependency(tmp_path):
    s = copy.deepcopy(CHAIN)
    s["side"]["deps"].append("o4")
    assert "both a dependency and an output" in _err(s, tmp_path)


def test_shipped_dvc_yaml_loads():
    d = load_dag(ROOT)
    assert topo_order(d) == ["sample", "plan", "filter", "smooth", "midpoints", "train", "evaluate"]
    assert all("data/envs/" in st.deps[0] for st in d.stages.values())
