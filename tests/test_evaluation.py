"""Evaluation: exact collision checks, repair with real OMPL, the MCAP file, and the
whole pipeline end to end through the CLI."""

from __future__ import annotations

import copy
import json
from types import SimpleNamespace

import jsonschema
import numpy as np
import polars as pl
import pytest
import yaml
from mcap.reader import make_reader

from conftest import TINY_2D
from pipeline import paths
from pipeline.env import parse_env
from pipeline.errors import InputError
from pipeline.evaluation import METRIC_KEYS, TIMING_KEYS, collides, path_ok
from pipeline.fastpath import MIXED, STITCHED
from pipeline.parallel import run_in_subprocess
from pipeline.mcap_export import write_evaluation_mcap
from pipeline.repair import repair_chunk


def test_planted_colliding_path_is_detected_and_repaired():
    env = parse_env(copy.deepcopy(TINY_2D))
    # straight through the central block, with a vertex inside it
    planted = np.array([[-0.8, 0.8], [-0.2, -0.2], [0.8, -0.8]])
    clean = np.array([[-0.8, 0.8], [-0.2, 0.4], [0.3, 0.35], [0.6, 0.0], [0.8, -0.8]])
    # a start within the inflation of the central block but outside the block itself: a
    # user's query can lie there, and the inflated obstacles' solve rejects it
    block = [o for o in env.obstacles if hasattr(o, "low")][0]
    near = [block.low[0] - env.inflation / 2, (block.low[1] + block.high[1]) / 2]
    hugging = np.array([near, [0.8, -0.8]])
    assert env.free(np.array([near]), inflated=False)[0] and not env.free(np.array([near]))[0]
    assert collides(np.stack([planted[[0, 2]], planted[[0, 2]]]), env).all()
    assert collides(planted[None], env)[0] and not collides(clean[None], env)[0]
    assert collides(hugging[None], env)[0]
    job = {"op": repair_chunk, "env": env.canonical_json(), "seed": 5,
           "planner": {"planner": "RRT", "max_checks": 20000, "time_limit": 10.0},
           "steps": ["reduce_vertices", "partial_shortcut"],
           "items": [(0, planted.tolist(), []), (1, clean.tolist(), []), (2, hugging.tolist(), [])],
           "chunk": "t"}
    (_, fixed, how0, s0), (_, same, how1, s1), (_, near_fix, how2, s2) = run_in_subprocess(job)
    assert s0 > 0 and s1 > 0 and s2 > 0  # every item is timed
    fixed = np.asarray(fixed)
    assert how0 == "replanned" and path_ok(fixed, env)
    assert np.allclose(fixed[0], planted[0]) and np.allclose(fixed[-1], planted[-1])
    # the replanned query keeps the clearance of the training paths: clear of the inflated
    # obstacles too, not just of the real ones
    grown = SimpleNamespace(obstacles=env.inflated(), bounds=env.bounds)
    assert not collides(fixed[None], grown)[0]
    assert how1 == "none" and np.allclose(same, clean)
    near_fix = np.asarray(near_fix)
    assert how2 == "replanned" and path_ok(near_fix, env)
    assert np.allclose(near_fix[0], near) and np.allclose(near_fix[-1], [0.8, -0.8])


def test_repair_falls_back_to_the_rrt_path_when_the_query_cannot_be_planned():
    env = parse_env(copy.deepcopy(TINY_2D))
    planted = np.array([[-0.8, 0.8], [-0.2, -0.2], [0.8, -0.8]])
    fallback = [[-0.8, 0.8], [-0.2, 0.4], [0.3, 0.35], [0.6, 0.0], [0.8, -0.8]]
    job = {"op": repair_chunk, "env": env.canonical_json(), "seed": 5,
           "planner": {"planner": "RRT", "max_checks": 10, "time_limit": 10.0},  # hopeless budget
           "steps": [], "items": [(0, planted.tolist(), fallback)], "chunk": "t"}
    [(_, path, how, _s)] = run_in_subprocess(job)
    assert how == "fallback" and np.allclose(path, fallback)


def _read_mcap(path):
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        return list(reader.iter_messages())


def test_mcap_messages_validate_against_their_schema(tmp_path):
    env = parse_env(copy.deepcopy(TINY_2D))
    rows = [{"pair_id": i, "recalled": np.array([[-0.8, 0.8], [0.3, 0.4], [0.8, -0.8]]),
             "collided": i == 1, "repaired": np.array([[-0.8, 0.8], [0.8, -0.8]]),
             "rrt": np.array([[-0.8, 0.8], [0.35, 0.45], [0.8, -0.8]])} for i in range(3)]
    target = tmp_path / "eval.mcap"
    write_evaluation_mcap(target, env, rows)
    messages = _read_mcap(target)
    assert len(messages) == 4
    topics = [ch.topic for _, ch, _ in messages]
    assert topics == ["/environment", "/paths", "/paths", "/paths"]
    for schema, channel, message in messages:
        assert schema.name == "foxglove.SceneUpdate" and schema.encoding == "jsonschema"
        assert channel.message_encoding == "json"
        doc = json.loads(message.data)
        jsonschema.validate(doc, json.loads(schema.data))
    env_msg = json.loads(messages[0][2].data)
    assert len(env_msg["entities"][0]["cubes"]) == 2 + 2  # two boxes + two regions
    assert len(env_msg["entities"][0]["spheres"]) == 1
    # the schema itself rejects a malformed message
    bad = json.loads(messages[1][2].data)
    bad["entities"][0]["lines"][0]["points"][0] = {"x": "one"}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, json.loads(messages[1][0].data))
    write_evaluation_mcap(tmp_path / "again.mcap", env, rows)
    assert (tmp_path / "again.mcap").read_bytes() == target.read_bytes()


@pytest.mark.parametrize("fixture", ["ws2d", "ws3d"])
def test_run_all_end_to_end(request, fixture, tmp_path):
    if fixture == "ws2d":  # the session's run all on ws2d's problem: the same run, made once
        run = request.getfixturevalue("finished")
        ws, proc = run.copy_to(tmp_path / "copy"), run.proc
    else:
        ws = request.getfixturevalue(fixture)
        proc = ws.cli("run", "all", check=True)
    assert "nanobind" not in proc.stderr and "Traceback" not in proc.stderr  # no noise at exit
    for stage in ("sample", "plan", "filter", "smooth", "midpoints", "train", "evaluate"):
        assert f"Running stage '{stage}'" in proc.stdout
    metrics = json.loads(ws.file(paths.EVAL_METRICS).read_text())
    assert list(metrics)[:0] == [] and set(METRIC_KEYS) <= set(metrics)
    assert metrics["n_test"] == 8
    assert 0 <= metrics["collision_free_rate"] <= metrics["collision_free_rate_repaired"] <= 1
    assert metrics["collision_free_rate_repaired"] == 1.0  # RRT solved every test pair here
    assert metrics["rrt_solved_rate"] == 1.0
    assert metrics["n_queries"] == 8 and metrics["depth"] == 2
    assert 0 <= metrics["oracle_collision_free_rate"] <= 1
    # how the verified answers came, as the per-query table's expert column says
    table = pl.read_parquet(ws.file(paths.EVAL_TABLE))
    ok = table.filter(~pl.col("collided"))["expert"].to_list()
    by = metrics["answered_by"]
    assert sum(by.values()) == len(ok) == round(metrics["collision_free_rate"] * metrics["n_queries"])
    assert (by["expert"], by["mix"], by["stitched"]) == (sum(e >= 0 for e in ok), ok.count(MIXED),
                                                         ok.count(STITCHED))
    assert not set(TIMING_KEYS) & set(metrics)  # wall-clock figures are no result
    timing = json.loads(ws.file(paths.EVAL_TIMING).read_text())
    assert set(TIMING_KEYS) <= set(timing) and timing["train_seconds"] > 0
    assert timing["recall_us_per_path"] > 0 and timing["speedup_vs_rrt"] > 1
    assert timing["verified_us_per_path"] <= timing["verified_us_p95"]
    assert timing["speedup_verified_vs_rrt"] > 0
    assert len(timing["per_query"]["verified_us"]) == metrics["n_queries"]
    # every query the network could not answer has a reason, and only those
    unanswered = round((1 - metrics["collision_free_rate"]) * metrics["n_queries"])
    assert sum(metrics["failure_reasons"].values()) == unanswered
    for png in ("paths.png", "midpoints.png", "learning_curves.png"):
        data = ws.file(f"{paths.PLOTS}/{png}").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    # the learning curves, drawn once by the train stage's child process: the bytes that
    # drawing them here from the model's learning_curves.parquet gives
    from pipeline.plots import learning_curves_png

    lc = pl.read_parquet(ws.file(paths.LEARNING_CURVES)).sort(["epoch", "network"])
    k = lc["network"].max()
    curves = {"epoch": lc["epoch"].unique(maintain_order=True).to_list(),
              "train": lc["train_loss"].to_numpy().reshape(-1, k).tolist(),
              "val": lc["val_loss"].to_numpy().reshape(-1, k).tolist()}
    constant = json.loads(ws.file(paths.MODEL_CARD).read_text())["training"]["constant_networks"]
    drawn = learning_curves_png(curves, k, constant)
    assert ws.file(f"{paths.MODEL_DIR}/learning_curves.png").read_bytes() == drawn
    assert ws.file(f"{paths.PLOTS}/learning_curves.png").read_bytes() == drawn
    card = json.loads(ws.file(paths.MODEL_CARD).read_text())
    # depth 2 lies within the experts' own levels: every expert has all 3 networks
    assert card["networks"] == 3 * card["experts"] and card["split"]["n_test"] == 8
    curves = pl.read_parquet(ws.file(paths.LEARNING_CURVES))
    assert curves.height == 15 * card["networks"]
    table = pl.read_parquet(ws.file(paths.EVAL_TABLE))
    assert table.height == 8
    assert set(table["failure"].to_list()) <= {"", "corner_cut", "route", "imprecise", "no_reference"}
    assert (table["failure"] == "").to_list() == (~table["collided"]).to_list()
    for _schema, _ch, msg in _read_mcap(ws.file(paths.EVAL_MCAP)):
        jsonschema.validate(json.loads(msg.data), json.loads(_schema.data))
    # the recall command on the trained model
    env = json.loads(ws.file(paths.MODEL_CARD).read_text())["environment"]
    s = ",".join(str(v) for v in env["start_region"]["low"])
    g = ",".join(str(v) for v in env["goal_region"]["high"])
    proc = ws.cli("recall", "--start", s, "--goal", g, "--json")
    answer = json.loads(proc.stdout)
    assert proc.returncode == (0 if answer["verified"] else 1)  # scripts can gate on it
    path = answer["path"]
    assert len(path) == 5 and len(path[0]) == len(env["start_region"]["low"])
    # adaptive by default; --full-depth runs every network (the paper's recall)
    from pipeline.recall import load_model

    from pipeline.sampling import sample_endpoints

    model = load_model(ws.file(paths.MODEL_DIR))
    ss, gg, _ = sample_endpoints(model.env, 50, 3, 10)
    answers = [[model.recall_checked(a, b, adaptive=ad) for ad in (True, False)]
               for a, b in zip(ss, gg)]
    i = next(i for i, (ad, full) in enumerate(answers)  # a query where the two differ
             if not np.allclose(ad[0], full[0], atol=1e-3))
    s, g = (",".join(repr(float(v)) for v in p) for p in (ss[i], gg[i]))
    for flags, (expect, ok) in zip(((), ("--full-depth",)), answers[i]):
        answer = json.loads(ws.cli("recall", "--start", s, "--goal", g, "--json", *flags).stdout)
        assert answer["verified"] == ok and np.allclose(answer["path"], expect, atol=1e-6)


def test_training_is_reproducible_through_the_cli(finished, tmp_path):
    ws2d = finished.copy_to(tmp_path / "copy")
    first = ws2d.file(paths.MODEL_WEIGHTS).read_bytes()
    card = ws2d.file(paths.MODEL_CARD).read_bytes()
    out = ws2d.cli("run", "train", "--single", "--force", check=True).stdout  # trained again
    assert "Running stage 'train' (forced)" in out
    assert ws2d.file(paths.MODEL_WEIGHTS).read_bytes() == first
    assert ws2d.file(paths.MODEL_CARD).read_bytes() == card


def test_recall_rejects_points_outside_or_in_obstacles(finished, tmp_path):
    ws2d = finished.copy_to(tmp_path / "copy")  # a trained model
    out = ws2d.cli("recall", "--start", "-3,0.8", "--goal", "0.8,-0.8")
    assert out.returncode == 2 and "outside the bounds" in out.stderr and "Traceback" not in out.stderr
    out = ws2d.cli("recall", "--start", "-0.2,-0.2", "--goal", "0.8,-0.8")
    assert out.returncode == 2 and "inside an obstacle" in out.stderr
    out = ws2d.cli("recall", "--start", "a,b", "--goal", "0.8,-0.8")
    assert out.returncode == 2 and "comma-separated numbers" in out.stderr
    out = ws2d.cli("recall", "--start", "-0.8,0.8,0", "--goal", "0.8,-0.8")
    assert out.returncode == 2 and "expected 2 coordinates" in out.stderr
    out = ws2d.cli("recall", "--start", "0.3", "-0.3", "--goal", "0.8,-0.8")  # a space, not a comma
    assert out.returncode == 2 and "one comma-separated value, e.g. --start -0.8,0.8" in out.stderr


def test_recall_checks_the_path_against_an_environment_edited_since_training(finished, tmp_path):
    """A model whose environment is not params.yaml's any more (an obstacle added since it was
    trained): recall says so and verifies against the file as it is, not the model's copy."""
    ws2d = finished.copy_to(tmp_path / "copy")
    query = ("recall", "--start", "-0.8,0.8", "--goal", "0.8,-0.8", "--json")
    before = ws2d.cli(*query)
    assert json.loads(before.stdout)["environment_changed"] is False
    assert "has changed" not in before.stderr
    rel = yaml.safe_load(ws2d.file("params.yaml").read_text())["env"]
    doc = yaml.safe_load(ws2d.file(rel).read_text())
    # a wall from bottom to top at x in [0.3, 0.4]: every path from start to goal crosses it
    doc["obstacles"].append({"box": {"low": [0.3, -1.0], "high": [0.4, 1.0]}})
    ws2d.file(rel).write_text(yaml.safe_dump(doc, sort_keys=False))
    after = ws2d.cli(*query)
    answer = json.loads(after.stdout)
    assert answer["environment_changed"] is True and answer["verified"] is False
    assert after.returncode == 1 and "is not the one this model was trained for" in after.stderr
    assert answer["path"] == json.loads(before.stdout)["path"]  # the same networks' answer
    text = ws2d.cli(*query[:-1])
    assert text.returncode == 1 and "collides with" in text.stderr and "as the file is now" in text.stderr
    inside = ws2d.cli("recall", "--start", "0.35,0.8", "--goal", "0.8,-0.8")  # in the new wall only
    assert inside.returncode == 2 and "inside an obstacle of" in inside.stderr
    assert inside.stderr.index("warning") < inside.stderr.index("error")  # said first
    # the first box removed since the training: a start inside it is a fair query now, and its
    # answer is judged in the file's world (where only the remaining obstacles count)
    doc["obstacles"] = doc["obstacles"][1:-1]
    ws2d.file(rel).write_text(yaml.safe_dump(doc, sort_keys=False))
    freed = ws2d.cli("recall", "--start", "-0.2,-0.2", "--goal", "0.8,-0.8", "--json")
    assert freed.returncode in (0, 1) and "inside an obstacle" not in freed.stderr, freed.stderr
    got = json.loads(freed.stdout)
    from pipeline.env import load_env
    from pipeline.fastpath import Obstacles

    clear = bool(Obstacles(load_env(ws2d.file(rel))).paths_free(np.asarray([got["path"]]))[0])
    assert got["environment_changed"] is True and got["verified"] is clear
    assert freed.returncode == (0 if clear else 1)
    ws2d.file(rel).write_text("obstacles: [[[\n")  # a file that does not load: the model's stands
    broken = ws2d.cli(*query)
    assert "does not load" in broken.stderr and "model's own environment" in broken.stderr
    assert json.loads(broken.stdout)["environment_changed"] is True
    assert broken.returncode == before.returncode
    from pipeline.recall import load_model

    model = load_model(ws2d.file(paths.MODEL_DIR))
    with pytest.raises(InputError, match="2 coordinates"):  # the fast path: a clear error too
        model.plan_one([-0.8, 0.8, 0.0, 0.0], [0.8, -0.8])


def test_recall_repair_plans_the_query_again_where_the_path_collides(finished, tmp_path):
    """`pipeline recall --repair`: where the recalled path meets an obstacle (here one added to
    the environment file since the training, round the path's middle point), the query is
    planned with RRT in the file's world, and the answer says how it came."""
    from pipeline.env import load_env
    from pipeline.fastpath import Obstacles

    ws2d = finished.copy_to(tmp_path / "copy")
    query = ("recall", "--start", "-0.8,0.8", "--goal", "0.8,-0.8", "--json")
    before = json.loads(ws2d.cli(*query).stdout)
    assert before["verified"] is True and before["source"] == "network"
    mid = np.asarray(before["path"])[len(before["path"]) // 2]
    rel = yaml.safe_load(ws2d.file("params.yaml").read_text())["env"]
    doc = yaml.safe_load(ws2d.file(rel).read_text())
    doc["obstacles"].append({"box": {"low": (mid - 0.05).tolist(), "high": (mid + 0.05).tolist()}})
    ws2d.file(rel).write_text(yaml.safe_dump(doc, sort_keys=False))
    now = Obstacles(load_env(ws2d.file(rel)))
    plain = ws2d.cli(*query)
    assert plain.returncode == 1 and json.loads(plain.stdout)["verified"] is False
    assert not now.paths_free(np.asarray([json.loads(plain.stdout)["path"]]))[0]
    fixed = ws2d.cli(*query, "--repair")
    assert fixed.returncode == 0, fixed.stderr
    got = json.loads(fixed.stdout)
    assert got["verified"] is True and got["source"] == "replanned"
    path = np.asarray(got["path"])
    assert now.paths_free(path[None])[0]  # clear in the file's world, the new box included
    assert np.allclose(path[0], [-0.8, 0.8]) and np.allclose(path[-1], [0.8, -0.8])


def test_curves_plot_child_draws_the_same_bytes_and_a_failed_child_falls_back(monkeypatch):
    import sys

    from pipeline.plots import learning_curves_png
    from pipeline.training import CurvesPlot

    rng = np.random.default_rng(0)
    curves = {"epoch": [1, 2, 3], "train": rng.uniform(0.01, 1, (3, 2)).tolist(),
              "val": rng.uniform(0.01, 1, (3, 2)).tolist()}
    inline = learning_curves_png(curves, 2)
    assert CurvesPlot(curves, 2).result() == inline  # a real child process
    monkeypatch.setattr(sys, "executable", "/bin/false")  # a child that fails at once
    failed = CurvesPlot(curves, 2)
    assert failed.result() is None
    failed.close()  # closing twice is harmless
