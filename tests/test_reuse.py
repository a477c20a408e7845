"""Incremental reruns after an obstacle edit (plan.reuse: valid, train.reuse: warm):
real OMPL, real files, the real runner and run-cache."""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import subprocess

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from conftest import PIPELINE, TINY_2D, Workspace, make_workspace, wait_for
from pipeline import artifacts as art
from pipeline import reuse
from pipeline.env import parse_env

# a disc touching few of TINY_2D's paths (the goal region's lower edge), and one to remove
EXTRA = {"sphere": {"center": [0.62, -0.97], "radius": 0.03}}
BASE = {**TINY_2D, "obstacles": TINY_2D["obstacles"] + [EXTRA]}


def _env(doc):
    return parse_env(copy.deepcopy(doc))


class TestGeometry:
    def test_freed_points_cover_removed_obstacle_only(self):
        old, new = _env(BASE), _env(TINY_2D)
        pts, slack = reuse.freed_points(old, new)
        assert len(pts) > 0
        c = np.asarray(EXTRA["sphere"]["center"])
        r = EXTRA["sphere"]["radius"] + old.inflation + slack
        assert np.all(np.linalg.norm(pts - c, axis=1) <= r + 1e-9)
        assert len(reuse.freed_points(old, old)[0]) == 0      # no edit, nothing freed
        assert len(reuse.freed_points(new, old)[0]) == 0      # an added obstacle frees nothing

    def test_detour_bound_is_a_lower_bound(self):
        rng = np.random.default_rng(0)
        old, new = _env(BASE), _env(TINY_2D)
        pts, slack = reuse.freed_points(old, new)
        s, g = rng.uniform(-1, 1, (50, 2)), rng.uniform(-1, 1, (50, 2))
        bound = reuse.detour_bound(s, g, pts, slack)
        # any point of the freed disc (free in the new environment)
        c = np.asarray(EXTRA["sphere"]["center"])
        x = c + np.array([0.0, old.inflation + 0.01])
        through = np.linalg.norm(s - x, axis=1) + np.linalg.norm(x - g, axis=1)
        assert np.all(bound <= through + 1e-9)

    def test_paths_free_and_near_are_exact(self):
        env = _env(TINY_2D)
        obs = reuse.inflated_obstacles(env)
        through = np.array([[-0.8, 0.0], [0.8, -0.2]])     # crosses the central box
        around = np.array([[0.7, -0.6], [0.9, -0.9]])           # clear of everything
        assert reuse.paths_free(obs, [through, around, np.zeros((0, 2))], 2).tolist() == [False, True, False]
        pts = np.array([[0.83, -0.78]])
        assert reuse.near_points([through, around], pts, 0.05, 2).tolist() == [False, True]


def _ws(tmp_path, name, env_doc, **over):
    (tmp_path / name).mkdir(parents=True)
    ws = make_workspace(tmp_path / name)
    rel = ws.write_env(env_doc, "edit")
    ws.write_params(rel, plan={"reuse": "valid"}, **over)
    return ws, rel


def _edit(ws, rel, doc):
    (ws.path / rel).write_text(yaml.safe_dump(doc, sort_keys=False))


def _meta(path):
    return art.decode_metadata(pq.read_schema(path).metadata)


def _lock_md5(ws, stage, rel):
    lock = yaml.safe_load((ws.path / "dvc.lock").read_text())["stages"][stage]
    return next(o["md5"] for o in lock["outs"] if o["path"] == rel)


@pytest.fixture(scope="module")
def edited(tmp_path_factory):
    """A finished plan+smooth on BASE, then the disc moved onto some paths and rerun."""
    tmp = tmp_path_factory.mktemp("reuse")
    ws, rel = _ws(tmp, "inc", BASE)
    ws.cli("run", "smooth", check=True)
    before = pq.read_table(ws.file("data/paths_raw.parquet"))
    base_md5 = _lock_md5(ws, "plan", "data/paths_raw.parquet")
    moved = copy.deepcopy(BASE)
    moved["obstacles"][-1] = {"sphere": {"center": [0.55, 0.0], "radius": 0.04}}
    _edit(ws, rel, moved)
    run = ws.cli("run", "smooth", check=True)
    return {"ws": ws, "rel": rel, "before": before, "base_md5": base_md5, "moved": moved,
            "out": run.stdout + run.stderr, "tmp": tmp}


def test_incremental_plan_keeps_valid_solves_and_says_so(edited):
    ws = edited["ws"]
    meta = _meta(ws.file("data/paths_raw.parquet"))
    src, counts = meta["extra"]["derived_from"], meta["extra"]["reuse"]
    assert src["md5"] == edited["base_md5"] and src["path"] == "data/paths_raw.parquet"
    assert counts["solves_kept"] > 0 and counts["solves_replanned"] > 0
    assert counts["solves_kept"] + counts["solves_replanned"] == 40 * 2
    assert "plan: reused" in edited["out"] and "replanned" in edited["out"]
    after = pq.read_table(ws.file("data/paths_raw.parquet"))
    env = _env(edited["moved"])
    ok = after.column("status").to_pylist()
    paths = art.column_paths(after, "states")
    exact = [p for p, s in zip(paths, ok) if s == "exact"]
    assert reuse.paths_free(reuse.inflated_obstacles(env), exact, 2).all()
    # every kept solve is the previous row, unchanged
    old = {(r["pair_id"], r["restart"]): r for r in edited["before"].to_pylist()}
    same = sum(1 for r in after.to_pylist() if old.get((r["pair_id"], r["restart"])) == r)
    assert same >= counts["solves_kept"]
    smooth = _meta(ws.file("data/paths_smooth.parquet"))["extra"]
    assert smooth["derived_from"]["path"] == "data/paths_smooth.parquet"
    assert smooth["reuse"]["pairs_kept"] + smooth["reuse"]["pairs_partly"] > 0
    sm = art.column_paths(pq.read_table(ws.file("data/paths_smooth.parquet")), "states")
    assert reuse.paths_free(reuse.inflated_obstacles(env), sm, 2).all()


def _by_pair(table):
    out = {}
    for p, ln, st in zip(table.column("pair_id").to_pylist(), table.column("length").to_pylist(),
                         art.column_paths(table, "states")):
        out.setdefault(p, []).append((ln, st))
    return out


def test_incremental_smooth_takes_restarts_smoothed_before_and_keeps_them_all(edited, tmp_path):
    ws = edited["ws"]
    env = _env(edited["moved"])
    counts = _meta(ws.file("data/paths_smooth.parquet"))["extra"]["reuse"]
    every = pq.read_table(ws.file("data/smooth_restarts.parquet"))
    meta = _meta(ws.file("data/smooth_restarts.parquet"))["extra"]
    assert meta["derived_from"]["path"] == "data/smooth_restarts.parquet"
    # the pairs chosen again took their unchanged restarts from the previous run, smoothed
    # only the rest; every restart smoothed now or before is kept for the next edit
    assert counts["pairs_redone"] > 0 and counts["restarts_reused"] > 0
    assert counts["restarts_smoothed"] + counts["restarts_reused"] <= counts["restarts"]
    assert len(every) >= counts["restarts_smoothed"] + counts["restarts_reused"]
    assert reuse.paths_free(reuse.inflated_obstacles(env), art.column_paths(every, "states"), 2).all()
    # each pair's path is the shortest of its restarts' smoothed paths
    best = pq.read_table(ws.file("data/paths_smooth.parquet"))
    rows = _by_pair(every)
    for p, ln, st in zip(best.column("pair_id").to_pylist(), best.column("length").to_pylist(),
                         art.column_paths(best, "states")):
        shortest = min(rows[p], key=lambda r: r[0])
        assert ln == shortest[0] and np.array_equal(st, shortest[1])
    # a fresh run keeps every restart of its input, smoothed
    fresh, _ = _ws(tmp_path, "fresh", edited["moved"])
    fresh.cli("run", "smooth", check=True)
    n_in = len(pq.read_table(fresh.file("data/paths_filtered.parquet"), columns=["pair_id"]))
    assert len(pq.read_table(fresh.file("data/smooth_restarts.parquet"))) == n_in


def test_incremental_smooth_needs_the_same_params(edited, tmp_path):
    """Paths smoothed with other steps are not what this run would make: a fresh smoothing."""
    ws = type(edited["ws"])(tmp_path / "steps")
    shutil.copytree(edited["ws"].path, ws.path)
    params = yaml.safe_load(ws.file("params.yaml").read_text())
    params["smooth"]["steps"] = ["reduce_vertices"]
    ws.file("params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    out = ws.cli("run", "smooth", check=True)
    assert "made with other smooth or plan params" in out.stdout + out.stderr
    assert "derived_from" not in _meta(ws.file("data/paths_smooth.parquet"))["extra"]
    assert "derived_from" not in _meta(ws.file("data/smooth_restarts.parquet"))["extra"]


def test_incremental_plan_needs_the_same_plan_params_but_not_the_same_reuse_settings(edited, tmp_path):
    ws = type(edited["ws"])(tmp_path / "gain")
    shutil.copytree(edited["ws"].path, ws.path)
    _edit(ws, edited["rel"], BASE)
    params = yaml.safe_load(ws.file("params.yaml").read_text())
    params["plan"]["reuse_gain"] = 0.05  # how to reuse: the previous solves still stand
    ws.file("params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    ws.cli("run", "plan", check=True)
    assert "derived_from" in _meta(ws.file("data/paths_raw.parquet"))["extra"]
    params["plan"]["goal_bias"] = 0.1  # what a solve is: plan every pair again
    ws.file("params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    out = ws.cli("run", "plan", check=True)
    assert "planned with other plan params" in out.stdout + out.stderr
    assert "derived_from" not in _meta(ws.file("data/paths_raw.parquet"))["extra"]


def test_status_and_diff_explain_the_incremental_version(edited):
    ws = edited["ws"]
    ws2 = type(ws)(edited["tmp"] / "copy")
    shutil.copytree(ws.path, ws2.path)
    _edit(ws2, edited["rel"], BASE)
    status = ws2.cli("status").stdout      # exit 1: stale
    assert "next run: incremental" in status
    ws2.cli("run", "plan", check=True)
    diff = ws2.cli("diff", check=True).stdout
    assert "made: incrementally, from data/paths_raw.parquet md5" in diff
    assert "reuse: kept" in diff


def test_incremental_bytes_do_not_depend_on_workers(edited, tmp_path):
    ws = edited["ws"]
    ws1, rel1 = _ws(tmp_path, "one", BASE, resources={"n_jobs": 1})
    ws1.cli("run", "plan", check=True)
    _edit(ws1, rel1, edited["moved"])
    ws1.cli("run", "plan", check=True)
    assert ws1.file("data/paths_raw.parquet").read_bytes() == ws.file("data/paths_raw.parquet").read_bytes()


def test_force_and_reuse_none_are_fresh_and_never_mixed_in_the_run_cache(edited, tmp_path):
    ws, rel = edited["ws"], edited["rel"]
    # a fresh workspace on the moved layout, planned from nothing
    fresh, frel = _ws(tmp_path, "fresh", edited["moved"])
    fresh.cli("run", "plan", check=True)
    want = fresh.file("data/paths_raw.parquet").read_bytes()
    assert "derived_from" not in _meta(fresh.file("data/paths_raw.parquet"))["extra"]
    incremental = ws.file("data/paths_raw.parquet").read_bytes()
    assert incremental != want
    # --force in the workspace that has a previous version: fresh, byte for byte
    out = ws.cli("run", "plan", "--force", check=True)
    assert "reused" not in out.stdout + out.stderr
    assert ws.file("data/paths_raw.parquet").read_bytes() == want
    # an incremental request is never answered with that fresh result from the run-cache
    _edit(ws, rel, BASE)
    ws.cli("run", "plan", check=True)          # incremental: BASE, derived from the fresh moved run
    base_inc = _lock_md5(ws, "plan", "data/paths_raw.parquet")
    _edit(ws, rel, edited["moved"])
    out = ws.cli("run", "plan", check=True)
    assert "Stage 'plan' restored" not in out.stdout and "Running stage 'plan'" in out.stdout
    meta = _meta(ws.file("data/paths_raw.parquet"))["extra"]
    assert meta["derived_from"]["md5"] == base_inc
    # nor a fresh request with an incremental one
    params = yaml.safe_load(ws.file("params.yaml").read_text())
    params["plan"]["reuse"] = "none"
    ws.file("params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    ws.cli("run", "plan", check=True)
    assert "derived_from" not in _meta(ws.file("data/paths_raw.parquet"))["extra"]
    assert "incremental" not in ws.cli("status").stdout


def test_warm_start_trains_from_the_previous_model(tmp_path):
    ws, rel = _ws(tmp_path, "train", TINY_2D, train={"reuse": "warm", "max_epochs": 40,
                                                    "warm_patience": 3})
    ws.cli("run", "train", check=True)
    cold = json.loads(ws.file("reports/train_timing.json").read_text())
    assert cold["warm_start"] is None and cold["epochs_run"] == 40
    prev = _lock_md5(ws, "train", "models/lmln")
    params = yaml.safe_load(ws.file("params.yaml").read_text())
    cold_val = json.loads(ws.file("models/lmln/card.json").read_text())["training"]["val_loss_at_best"]
    params["train"]["warm_patience"] = 2
    params["train"]["warm_lr"] = 1e-7      # no gain to be had: it must stop after 2 epochs
    ws.file("params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    out = ws.cli("run", "train", check=True)
    warm = json.loads(ws.file("reports/train_timing.json").read_text())
    assert warm["warm_start"]["derived_from"]["md5"] == prev
    assert "warm start from the previous model" in out.stdout + out.stderr
    assert warm["epochs_run"] == 2
    # the warm start is every network's first candidate: no network ends worse than it started
    warm_val = json.loads(ws.file("models/lmln/card.json").read_text())["training"]["val_loss_at_best"]
    start = _meta(ws.file("models/lmln/learning_curves.parquet"))["extra"]["warm_start_val"]
    assert len(start) == len(warm_val) == len(cold_val)
    assert all(v <= s0 * (1 + 1e-6) for v, s0 in zip(warm_val, start))
    assert warm["warm_start"]["gate"] == "warm"  # the gate starts from the previous gate too
    # the count of pairs with another valid route: the midpoints stage's, in the card, and the
    # previous model's read back from the run-cache (the same dataset: no note)
    routes = _meta(ws.file("data/midpoints.parquet"))["extra"]["alternatives"]["pairs_with_alternatives"]
    card_routes = json.loads(ws.file("models/lmln/card.json").read_text())["training"]["route_pairs"]
    assert card_routes == routes
    assert warm["warm_start"]["route_pairs"] == {"previous": routes, "now": routes}
    assert "another valid route" not in out.stdout + out.stderr
    # with gains to be had, the schedule's length bounds the epochs: warm_epochs, not max_epochs
    params["train"].update(warm_epochs=4, warm_patience=50, warm_lr=1e-3)
    ws.file("params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    ws.cli("run", "train", check=True)
    short = json.loads(ws.file("reports/train_timing.json").read_text())
    assert short["epochs_run"] == 4 and short["warm_start"]["epochs"] == 4


def test_dvc_repro_reuses_the_version_its_lock_records(tmp_path):
    """DVC deletes a stage's outputs before running it: the previous version comes from the
    cache that dvc.lock points into, so `dvc repro` derives from it as `pipeline run` does."""
    from test_dvc_interop import dvc, flagged

    ws, rel = _ws(tmp_path, "dvc", BASE)
    ws.cli("run", "plan", check=True)
    dvc(ws.path, "init", "--no-scm", "-q")
    ws.cli("status")                             # links .pipeline/cache into DVC's cache
    prev = _lock_md5(ws, "plan", "data/paths_raw.parquet")
    moved = copy.deepcopy(BASE)
    moved["obstacles"][-1] = {"sphere": {"center": [0.55, 0.0], "radius": 0.04}}
    _edit(ws, rel, moved)
    dvc(ws.path, "repro", "plan")
    meta = _meta(ws.file("data/paths_raw.parquet"))["extra"]
    assert meta["derived_from"]["md5"] == prev
    assert meta["reuse"]["solves_kept"] > 0
    assert not {"sample", "plan"} & flagged(ws.cli("status").stdout)


# a disc across the corridor above the central box: a good share of the solves collide
BLOCKER = {"sphere": {"center": [0.5, 0.05], "radius": 0.12}}


def _replan_chunks(ws):
    base = ws.file(".pipeline/partial/plan")
    return list(base.glob("*/chunk-*.parquet")) if base.is_dir() else []


def test_killed_incremental_plan_resumes_to_the_bytes_of_an_uninterrupted_run(tmp_path):
    """SIGKILL mid-replan, rerun: the same bytes as an uninterrupted incremental run, which
    ran with one worker where the killed and resumed runs had two."""
    (tmp_path / "killed").mkdir()
    ws = make_workspace(tmp_path / "killed")
    rel = ws.write_env(BASE, "edit")
    ws.write_params(rel, sample={"n_pairs": 240}, plan={"reuse": "valid", "restarts": 4})
    ws.cli("run", "plan", check=True)
    one = Workspace(tmp_path / "one")
    shutil.copytree(ws.path, one.path, symlinks=True)
    params = yaml.safe_load(one.file("params.yaml").read_text())
    params["resources"]["n_jobs"] = 1
    one.file("params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    edited = copy.deepcopy(BASE)
    edited["obstacles"][-1] = BLOCKER
    for w in (ws, one):
        _edit(w, rel, edited)
    one.cli("run", "plan", check=True)
    want = one.file("data/paths_raw.parquet").read_bytes()
    report = json.loads(one.file("reports/plan_timing.json").read_text())
    n_chunks = report["chunks"]
    assert n_chunks >= 8, report["reuse"]  # enough replan chunks to stop in the middle
    assert report["reuse"]["solves_kept"] > 0

    proc = subprocess.Popen([*PIPELINE, "run", "plan"], cwd=ws.path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    assert wait_for(lambda: len(_replan_chunks(ws)) >= 2, timeout=120)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = len(_replan_chunks(ws))
    assert 2 <= finished < n_chunks, finished
    assert _meta(ws.file("data/paths_raw.parquet"))["extra"].get("derived_from") is None  # the base
    out = ws.cli("run", "plan", check=True)
    assert f"plan: resuming: {finished} of {n_chunks} replan chunks" in out.stderr, out.stderr
    assert "plan: reused" in out.stderr
    assert ws.file("data/paths_raw.parquet").read_bytes() == want
    assert not _replan_chunks(ws)


def test_route_switch_note_says_when_the_experts_train_another_way():
    """A warm start whose dataset gained (or lost) every pair's other valid routes: the
    experts switch between winner-takes-all and learning every pair on its nearest route,
    and the stage says so (the "moved" edit of bench/obstacle_edit.py: 0 -> 4,914 pairs)."""
    from stages.train import route_switch_note

    gained = route_switch_note(0, 4914, 10000)
    assert gained is not None and "4914 of 10000 pairs" in gained and "against 0" in gained
    assert "every expert now learns every pair" in gained and "--force" in gained
    lost = route_switch_note(4914, 0, 10000)
    assert lost is not None and "winner-takes-all" in lost
    for prev, now in ((0, 0), (5, 4914), (None, 4914), (None, 0)):  # nothing switched, or unknown
        assert route_switch_note(prev, now, 10000) is None
