"""Issue 9: recall that works on layouts nobody drew.  Generated layouts, route sharing,
the depth chosen from the data, experts that pick one route, the compiled exact check,
and every dimension end to end."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import yaml

from conftest import TINY_2D
from pipeline import feasibility, layouts, paths
from pipeline.env import load_env, parse_env
from pipeline.evaluation import collides
from pipeline.fastpath import Obstacles, knn
from pipeline.geometry import path_length
from pipeline.nets import TrainConfig, network_layout, train_batched
from pipeline.recall import Model
from pipeline.routes import choose_depth, consistent_routes, oracle_rates
from pipeline.training import offset_targets, route_clusters

BLOCK = {"name": "block", "dimension": 2, "bounds": {"low": [-1.0, -1.0], "high": [1.0, 1.0]},
         "start_region": {"low": [-1.0, -0.2], "high": [-0.8, 0.2]},
         "goal_region": {"low": [0.8, -0.2], "high": [1.0, 0.2]}, "inflation": 0.05,
         "obstacles": [{"box": {"low": [-0.3, -0.3], "high": [0.3, 0.3]}}]}


class TestLayouts:
    @pytest.mark.parametrize("family", layouts.FAMILIES)
    @pytest.mark.parametrize("dim", [2, 3])
    def test_seeded_valid_and_not_proven_unsolvable(self, family, dim):
        doc = layouts.generate(family, dim, 3)
        assert doc == layouts.generate(family, dim, 3)  # same seed, same layout
        assert doc != layouts.generate(family, dim, 4)
        env = parse_env(copy.deepcopy(doc))
        assert env.dimension == dim and len(env.obstacles) > 0
        assert feasibility.check(env) != feasibility.PROVEN_UNSOLVABLE

    def test_four_dimensions(self):
        for family in ("walls", "block"):
            env = parse_env(layouts.generate(family, 4, 1))
            assert env.dimension == 4

    def test_cli_writes_a_loadable_file_and_refuses_bad_input(self, workspace):
        out = workspace.cli("layout", "rooms", "--dim", "2", "--seed", "5", check=True)
        env = load_env(workspace.path / out.stdout.strip())
        assert env.name == "rooms2d-s5"
        bad = workspace.cli("layout", "mountains")
        assert bad.returncode == 2 and "unknown layout family" in bad.stderr
        assert "Traceback" not in bad.stderr
        suite = workspace.cli("layout", "--suite", "suite", check=True).stdout.split()
        assert len(suite) == len(layouts.SUITE) >= 12


def _detour(start, goal, side):
    """A path around the central block, above (side 1) or below (side -1)."""
    y = 0.42 * side
    return np.array([start, [-0.38, y], [0.38, y], goal])


class TestRoutes:
    def _pairs(self, n=60, seed=0):
        rng = np.random.default_rng(seed)
        starts = np.c_[rng.uniform(-1.0, -0.8, n), rng.uniform(-0.2, 0.2, n)]
        goals = np.c_[rng.uniform(0.8, 1.0, n), rng.uniform(-0.2, 0.2, n)]
        return starts, goals

    def test_neighbours_share_the_shorter_route(self):
        env = parse_env(copy.deepcopy(BLOCK))
        starts, goals = self._pairs()
        # every third pair found a long detour far above; the rest the tight one
        paths = []
        for i, (s, g) in enumerate(zip(starts, goals)):
            p = _detour(s, g, 1 if i % 2 else -1)
            if i % 3 == 0:
                p[1:3, 1] = 0.9
            paths.append(p)
        before = np.array([path_length(p) for p in paths])
        new, stats = consistent_routes(env, paths, rounds=10, neighbours=8)
        after = np.array([path_length(p) for p in new])
        assert np.all(after <= before + 1e-12)  # never longer
        assert (after < before - 0.1).sum() >= 15  # the long detours took a neighbour's route
        infl = Obstacles(type("E", (), {"dimension": 2, "obstacles": env.inflated(),
                                        "bounds": env.bounds})())
        assert infl.paths_free(np.stack([np.resize(p, (4, 2)) for p in new if len(p) == 4])).all()
        for p, q in zip(new, paths):  # endpoints untouched
            assert np.allclose(p[0], q[0]) and np.allclose(p[-1], q[-1])
        again, _ = consistent_routes(env, paths, rounds=10, neighbours=8)
        assert all(np.array_equal(a, b) for a, b in zip(new, again))  # deterministic
        assert stats["changes_per_round"][-1] == 0 or stats["rounds_run"] == 10

    def test_zero_rounds_keeps_every_path(self):
        env = parse_env(copy.deepcopy(BLOCK))
        starts, goals = self._pairs(10)
        paths = [_detour(s, g, 1) for s, g in zip(starts, goals)]
        new, stats = consistent_routes(env, paths, rounds=0, neighbours=4)
        assert stats["rounds_run"] == 0 and all(np.array_equal(a, b) for a, b in zip(new, paths))

    def test_depth_grows_until_the_points_follow_the_bends(self):
        # an S through two walls: few points cut its corners
        doc = layouts.generate("rooms", 2, 1)
        env = parse_env(doc)
        s = [-0.8, 0.8]
        xs = sorted({o.low[0] for o in env.obstacles})
        wall_x = [(o.low[0] + o.high[0]) / 2 for o in sorted(env.obstacles, key=lambda o: o.low[0])]
        assert len(xs) >= 2
        ys = [0.85 if i % 2 == 0 else -0.85 for i in range(len(wall_x))]
        verts = [s]
        for x, y in zip(wall_x, ys):
            verts += [[x - 0.12, y], [x + 0.12, y]]
        verts.append([0.8, -0.8])
        path = np.array(verts)
        assert not collides(path[None], env)[0]
        depth, rates = choose_depth(env, [path], target=1.0, max_depth=7, clearance=0.0)
        assert rates[depth] == 1.0 and depth > 1
        assert all(rates[d] < 1.0 for d in range(1, depth))
        assert oracle_rates(env, [path], [depth])[depth] == 1.0


class TestCompiledCheck:
    def test_agrees_with_the_reference_check(self):
        env = parse_env(copy.deepcopy(TINY_2D))
        rng = np.random.default_rng(3)
        pts = rng.uniform(-1.1, 1.1, (3000, 3, 2))
        pts[:50, :, 0] = -0.6  # segments along a box face: touching collides
        free = Obstacles(env).paths_free(pts)
        assert np.array_equal(free, ~collides(pts, env))
        assert 0.05 < free.mean() < 0.95

    def test_knn_matches_brute_force(self):
        rng = np.random.default_rng(0)
        f = rng.random((200, 4))
        d = ((f[:, None] - f[None]) ** 2).sum(2)
        np.fill_diagonal(d, np.inf)
        want = np.argsort(d, axis=1, kind="stable")[:, :7]
        assert np.array_equal(knn(f, 7), want)


def _two_route_data(n, rng, depth=2):
    """Pairs across the block whose path goes above or below it at random: the worst
    case for a regressor, which averages the two into the block."""
    env = parse_env(copy.deepcopy(BLOCK))
    s = np.c_[rng.uniform(-1.0, -0.8, n), rng.uniform(-0.2, 0.2, n)]
    g = np.c_[rng.uniform(0.8, 1.0, n), rng.uniform(-0.2, 0.2, n)]
    from pipeline.dataset import hierarchical_points, node_fractions

    m = 2**depth
    pts = np.stack([hierarchical_points(_detour(a, b, rng.choice([-1, 1])), depth) for a, b in zip(s, g)])
    nodes = node_fractions(depth)
    x = np.stack([np.c_[pts[:, round(fa * m)], pts[:, round(fb * m)]] for _l, fa, fb, _t in nodes])
    y = np.stack([pts[:, round(ft * m)] for *_x, ft in nodes])
    return env, x, y, s, g


@pytest.mark.parametrize("experts", [1, 2])
def test_experts_choose_one_route_where_regression_averages(experts):
    rng = np.random.default_rng(1)
    depth = 2
    env, x, y, s, g = _two_route_data(300, rng, depth)
    xn, yn = x.copy(), y.copy()  # bounds are [-1, 1]: normalised already
    rows = np.arange(300)
    yo, scale = offset_targets(xn, yn, rows)
    cfg = TrainConfig(hidden_layers=2, hidden_units=24, batch_size=30, lr=3e-3, max_epochs=100,
                      lr_decay=True, seed=4, experts=experts)
    init = route_clusters(xn, yo, experts, 0)
    model, _curves, info = train_batched(xn, yo, xn[:, :0], yo[:, :0], cfg, init)
    node, _ = network_layout(3, experts, info["expert_nodes"])
    m = Model(depth, 2, np.full(2, -1.0), np.full(2, 1.0), model.numpy_layers(), card={},
              env_json=json.dumps(env.to_json()), experts=experts,
              expert_nodes=info["expert_nodes"], out_scale=scale[node])
    q_s = np.c_[rng.uniform(-1.0, -0.8, 200), rng.uniform(-0.2, 0.2, 200)]
    q_g = np.c_[rng.uniform(0.8, 1.0, 200), rng.uniform(-0.2, 0.2, 200)]
    out, verified, chosen = m.plan(q_s, q_g)
    assert np.array_equal(verified, ~collides(out.astype(float), env))
    one = [m.plan_one(a, b) for a, b in zip(q_s[:20], q_g[:20])]
    assert all(np.allclose(p, out[i], atol=1e-5) and ok == verified[i] for i, (p, ok) in enumerate(one))
    if experts == 1:
        assert verified.mean() < 0.5  # the average of above and below runs through the block
    else:
        assert verified.mean() > 0.9 and set(chosen.tolist()) == {0, 1}  # each expert one side


def test_four_dimensions_end_to_end(workspace):
    rel = workspace.write_env(layouts.generate("block", 4, 2), "block4d")
    workspace.write_params(rel, sample={"n_pairs": 40}, midpoints={"depth": "auto", "max_depth": 3})
    proc = workspace.cli("run", "all", check=True)
    assert "Traceback" not in proc.stderr
    metrics = json.loads(workspace.file(paths.EVAL_METRICS).read_text())
    assert metrics["depth"] <= 3 and metrics["collision_free_rate_repaired"] == 1.0
    for png in ("paths.png", "midpoints.png"):
        assert workspace.file(f"{paths.PLOTS}/{png}").read_bytes()[:4] == b"\x89PNG"
    meta = yaml.safe_load(workspace.file("params.yaml").read_text())
    assert meta["midpoints"]["depth"] == "auto"


def test_batched_gated_plan_matches_one_query_at_a_time(ws2d):
    """The BLAS path for many queries and the compiled one-query kernel give the same answers."""
    from pipeline.recall import load_model
    from pipeline.sampling import sample_endpoints

    ws2d.write_params(ws2d.params().env, train={"experts": 3, "max_epochs": 10})
    ws2d.cli("run", "train", check=True)
    model = load_model(ws2d.file(paths.MODEL_DIR))
    assert model._use_gate
    s, g, _ = sample_endpoints(model.env, 400, 3, 10)
    out, verified, chosen = model.plan(s, g)  # >= 256 queries: the gated BLAS path
    for i in range(0, 400, 7):
        p, ok = model.plan_one(s[i], g[i])
        assert ok == verified[i] and np.allclose(p, out[i], atol=1e-4)
    assert np.array_equal(verified, ~collides(out.astype(float), model.env))
