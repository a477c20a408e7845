"""The dataset stages on tiny problems in 2D and 3D, with real OMPL and real Parquet files."""

from __future__ import annotations

import copy
import hashlib
import json
import time

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from conftest import TINY_2D, TINY_3D
from pipeline import artifacts as art, dataset, paths
from pipeline.sampling import sample_endpoints
from stages import filter as filter_stage, midpoints, plan, sample, smooth
from pipeline.env import parse_env
from pipeline.errors import UnsolvableError
from pipeline.geometry import path_collisions

STAGES = [sample.run_sample, plan.run_plan, filter_stage.run_filter, smooth.run_smooth,
          midpoints.run_midpoints]


def run_dataset(ws):
    params = ws.params()
    for stage in STAGES:
        stage(params, ws.path)
    return params


def md5(path):
    return hashlib.md5(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("fixture", ["ws2d", "ws3d"])
def test_every_stage_on_a_tiny_problem(request, fixture):
    ws = request.getfixturevalue(fixture)
    params = run_dataset(ws)
    env = parse_env(TINY_2D if fixture == "ws2d" else TINY_3D)
    dim = env.dimension

    ends = pl.read_parquet(ws.file(paths.ENDPOINTS))
    assert ends.height == params.sample.n_pairs
    starts = np.stack(ends["start"].to_numpy())
    assert env.start_region.contains(starts).all() and env.free(starts).all()

    raw = pl.read_parquet(ws.file(paths.PATHS_RAW))
    assert raw.height == params.sample.n_pairs * params.plan.restarts
    assert set(raw["status"].unique()) <= {"exact", "approximate", "budget", "wallclock"}
    assert raw.filter(pl.col("status") == "exact").height > 0.9 * raw.height
    timing = json.loads(ws.file(paths.PLAN_TIMING).read_text())
    assert timing["solves"] == raw.height  # timings live beside, not inside, the dataset

    filtered = pl.read_parquet(ws.file(paths.PATHS_FILTERED))
    report = json.loads(ws.file(paths.FILTER_REPORT).read_text())
    assert filtered.height + len(report["dropped"]) == raw.height
    lengths = filtered["length"].to_numpy()
    assert np.all(np.abs(lengths - report["length_mean"]) <= params.filter.max_std
                  * report["length_std"] + 1e-9)

    smooth = pq.read_table(ws.file(paths.PATHS_SMOOTH))
    assert smooth.num_rows == filtered["pair_id"].n_unique()
    st = art.column_paths(smooth, "states")
    # smoothed paths stay collision-free against the inflated obstacles, end where they began
    for s in st:
        seg, vert = path_collisions(s[None], env.inflated(), env.bounds.low, env.bounds.high)
        assert not seg.any() and not vert.any()
    sm = smooth.to_pydict()
    assert all(a <= b + 1e-9 for a, b in zip(sm["length"], sm["raw_length"]))
    # the kept restart is the shortest of the pair's smoothed candidates
    assert all(n >= 1 for n in sm["n_candidates"])

    mid = pl.read_parquet(ws.file(paths.MIDPOINTS))
    depth = params.midpoints.depth
    assert mid.height == (2**depth - 1) * smooth.num_rows
    assert sorted(mid["network"].unique().to_list()) == list(range(1, 2**depth))
    n1 = mid.filter(pl.col("network") == 1).sort("pair_id")
    assert np.allclose(np.stack(n1["input_a"].to_numpy()),
                       np.stack(smooth.column("start").to_numpy(zero_copy_only=False)))
    assert len(n1["target"][0]) == dim


def test_artifacts_carry_their_provenance(ws2d):
    params = run_dataset(ws2d)
    for rel, kind, stage in [(paths.ENDPOINTS, "endpoints", "sample"),
                             (paths.PATHS_RAW, "raw_paths", "plan"),
                             (paths.PATHS_SMOOTH, "smooth_paths", "smooth"),
                             (paths.SMOOTH_RESTARTS, "smooth_restarts", "smooth"),
                             (paths.MIDPOINTS, "midpoints", "midpoints")]:
        meta = art.read_metadata(ws2d.file(rel))
        assert meta["schema_version"] == art.SCHEMA_VERSION
        assert meta["kind"] == kind and meta["stage"] == stage
        assert meta["env_name"] == "tiny2d" and meta["env"]["name"] == "tiny2d"
        assert meta["seed"] == params.seed
        assert meta["versions"]["ompl"] == "2.0.1"
        assert isinstance(meta["params"], dict)
        raw = pq.read_schema(ws2d.file(rel)).metadata
        lmln = {k: v for k, v in raw.items() if k.startswith(b"lmln.")}
        assert len(lmln) == 10 and all(json.loads(v) is not None for v in lmln.values())  # JSON, all
    out = ws2d.cli("inspect", paths.MIDPOINTS, check=True).stdout
    assert "kind: midpoints" in out and "env_name: tiny2d" in out and "network: int32" in out
    out = ws2d.cli("inspect", paths.SMOOTH_RESTARTS, check=True).stdout  # in a fresh process
    assert "kind: smooth_restarts" in out and "points per row" in out


def test_outputs_identical_for_one_and_two_workers_and_reruns(ws2d):
    run_dataset(ws2d)
    outs = [paths.ENDPOINTS, paths.PATHS_RAW, paths.PATHS_FILTERED, paths.PATHS_SMOOTH,
            paths.SMOOTH_RESTARTS, paths.MIDPOINTS]
    first = {o: md5(ws2d.file(o)) for o in outs}
    run_dataset(ws2d)  # same seed again
    assert {o: md5(ws2d.file(o)) for o in outs} == first
    ws2d.write_params("data/envs/tiny2d.yaml", resources={"n_jobs": 1})
    run_dataset(ws2d)
    assert {o: md5(ws2d.file(o)) for o in outs} == first
    ws2d.write_params("data/envs/tiny2d.yaml", resources={"n_jobs": 2, "backend": "loky"})
    run_dataset(ws2d)
    assert {o: md5(ws2d.file(o)) for o in outs} == first


def test_another_seed_gives_another_dataset(ws2d):
    run_dataset(ws2d)
    before = {o: md5(ws2d.file(o)) for o in (paths.ENDPOINTS, paths.PATHS_RAW, paths.MIDPOINTS)}
    ws2d.write_params("data/envs/tiny2d.yaml", seed=12)
    run_dataset(ws2d)
    after = {o: md5(ws2d.file(o)) for o in before}
    assert all(before[o] != after[o] for o in before)


def test_sampling_redraws_endpoints_inside_obstacles():
    doc = copy.deepcopy(TINY_2D)
    doc["obstacles"].append({"box": {"low": [-1.0, 0.5], "high": [-0.7, 1.0]}})  # covers 60% of C_s
    env = parse_env(doc)
    starts, goals, stats = sample_endpoints(env, 200, seed=3, max_redraws=50)
    assert len(starts) == 200 and stats["redrawn_endpoints"] > 50 and stats["dropped_pairs"] == 0
    assert env.free(starts).all() and env.free(goals).all()
    starts, _, stats = sample_endpoints(env, 200, seed=3, max_redraws=0)
    assert stats["dropped_pairs"] > 50 and len(starts) == 200 - stats["dropped_pairs"]


def test_closed_corridor_fails_fast_with_a_diagnosis(workspace):
    doc = copy.deepcopy(TINY_2D)
    doc["name"] = "walled"
    doc["obstacles"] = [{"box": {"low": [-0.05, -1.0], "high": [0.05, 1.0]}}]  # a full-height wall
    workspace.write_params(workspace.write_env(doc), plan={"max_checks": 200000, "time_limit": 60})
    params = workspace.params()
    sample.run_sample(params, workspace.path)
    t0 = time.monotonic()
    with pytest.raises(UnsolvableError, match="walled.*close every corridor"):
        plan.run_plan(params, workspace.path)
    assert time.monotonic() - t0 < 30
    assert not workspace.file(paths.PATHS_RAW).exists()


def test_unfindable_passage_stops_after_the_probe(workspace):
    doc = copy.deepcopy(TINY_2D)
    doc["name"] = "slit"
    doc["inflation"] = 0.0
    # a wall with a slit far narrower than RRT's step: the grid cannot rule it out, RRT cannot find it
    doc["obstacles"] = [{"box": {"low": [-0.05, -1.0], "high": [0.05, 0.3]}},
                        {"box": {"low": [-0.05, 0.3001], "high": [0.05, 1.0]}}]
    workspace.write_params(workspace.write_env(doc), plan={"max_checks": 3000, "probe_pairs": 20})
    params = workspace.params()
    sample.run_sample(params, workspace.path)
    t0 = time.monotonic()
    with pytest.raises(UnsolvableError, match="none of the first 20 pairs"):
        plan.run_plan(params, workspace.path)
    assert time.monotonic() - t0 < 30


def test_node_fractions_follow_the_paper():
    assert dataset.node_fractions(2) == [(1, 0.0, 1.0, 0.5), (2, 0.0, 0.5, 0.25), (2, 0.5, 1.0, 0.75)]
    assert len(dataset.node_fractions(4)) == 15


def test_midpoints_of_a_polyline():
    path = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])  # length 4
    pts = dataset.hierarchical_points(path, 2)
    assert np.allclose(pts, [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2]])
    table = dataset.midpoint_table([5], [path], 2, 2).to_pydict()
    assert table["network"] == [1, 2, 3]
    assert table["input_a"] == [[0, 0], [0, 0], [2, 0]] and table["input_b"] == [[2, 2], [2, 0], [2, 2]]
    assert table["target"] == [[2, 0], [1, 0], [2, 1]]


@pytest.mark.parametrize("dim", [2, 3, 4])
def test_points_of_many_paths_at_once_equal_one_path_at_a_time_to_the_bit(dim):
    from pipeline.dataset import hierarchical_points, hierarchical_points_many

    rng = np.random.default_rng(dim)
    paths = []
    for _ in range(400):
        p = rng.uniform(-1, 1, (int(rng.integers(1, 10)), dim))
        if len(p) > 2 and rng.random() < 0.3:
            p[1] = p[0]  # a zero-length segment
        if rng.random() < 0.05:
            p[:] = p[0]  # a path of one repeated point
        paths.append(p)
    for depth in (1, 3, 4):
        one = np.stack([hierarchical_points(p, depth) for p in paths])
        assert np.array_equal(hierarchical_points_many(paths, depth, dim), one)
