"""Issue 9: recall that works on layouts nobody drew.  Generated layouts, route sharing,
the depth chosen from the data, experts that pick one route, the compiled exact check,
and every dimension end to end."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import yaml

from conftest import TINY_2D, make_workspace
from pipeline import feasibility, layouts, paths
from pipeline.env import load_env, parse_env
from pipeline.evaluation import batch_of, collides
from pipeline.fastpath import MIXED, PLAN_BLOCK, STITCHED, Obstacles, knn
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

    def test_cli_never_replaces_a_file_that_holds_something_else(self, ws2d):
        workspace = ws2d
        target = workspace.path / "data" / "envs" / "rooms2d-s5.yaml"
        args = ("layout", "rooms", "--dim", "2", "--seed", "5")
        workspace.cli(*args, check=True)
        made = target.read_bytes()
        workspace.cli(*args, check=True)  # the same command again: the same bytes, no error
        assert target.read_bytes() == made
        edited = made + b"# a hand edit\n"
        target.write_bytes(edited)
        again = workspace.cli(*args)
        assert again.returncode == 2 and "pass --force" in again.stderr, again.stderr
        assert target.read_bytes() == edited  # the edit is kept
        assert workspace.cli(*args, "--force", check=True).stdout.strip().endswith("rooms2d-s5.yaml")
        assert target.read_bytes() == made
        for name in ("params.yaml", "dvc.yaml"):  # the workspace's own files, named by mistake
            before = (workspace.path / name).read_bytes()
            out = workspace.cli("layout", "block", "-o", name)
            assert out.returncode == 2 and "Traceback" not in out.stderr
            assert (workspace.path / name).read_bytes() == before
        suite = workspace.path / "suite"
        suite.mkdir()
        (suite / "rooms2d-s1.yaml").write_text("mine\n")
        out = workspace.cli("layout", "--suite", "suite")
        assert out.returncode == 2 and sorted(p.name for p in suite.iterdir()) == ["rooms2d-s1.yaml"]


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
        assert verified.mean() > 0.9 and {0, 1} <= set(chosen.tolist())  # each expert one side


def _rescaled(env: dict, factor: float, shift) -> dict:
    """env in other units, its origin elsewhere: every coordinate x -> factor * x + shift."""
    def move(p):
        return [factor * v + o for v, o in zip(p, shift)]

    out = copy.deepcopy(env)
    for key in ("bounds", "start_region", "goal_region"):
        out[key] = {"low": move(env[key]["low"]), "high": move(env[key]["high"])}
    out["inflation"] = factor * env["inflation"]
    for ob, new in zip(env["obstacles"], out["obstacles"]):
        if "box" in ob:
            new["box"] = {"low": move(ob["box"]["low"]), "high": move(ob["box"]["high"])}
        else:
            new["sphere"] = {"center": move(ob["sphere"]["center"]),
                             "radius": factor * ob["sphere"]["radius"]}
    return out


@pytest.mark.parametrize("factor, shift", [(1000.0, (5000.0, -3000.0)), (0.001, (0.0, 0.0))],
                         ids=["millimetres-elsewhere", "micrometres"])
def test_the_units_of_the_environment_change_nothing(finished, workspace, factor, shift):
    """A user's environment in millimetres with its origin off to one side, or in
    micrometres: the same problem as TINY_2D, and every decision of the pipeline the same.
    The endpoints are the scaled ones, the RRT solves the same solves (OMPL's range and
    motion-check resolution scale with the bounds), the depth, the ceiling and the
    evaluation the same: no tolerance in the code is an absolute length.  The smooth
    stage's report keeps 3 significant digits at any scale."""
    import pyarrow.parquet as pq

    rel = workspace.write_env(_rescaled(TINY_2D, factor, shift), "scaled")
    workspace.write_params(rel)
    proc = workspace.cli("run", "all", check=True)
    shift = np.asarray(shift)

    def table(ws, rel):
        return pq.read_table(ws.file(rel))

    a, b = table(finished, paths.ENDPOINTS), table(workspace, paths.ENDPOINTS)
    for col in ("start", "goal"):
        want = factor * np.array(a.column(col).to_pylist()) + shift
        assert np.allclose(np.array(b.column(col).to_pylist()), want, rtol=0, atol=1e-12 * factor * 1e3)
    a, b = table(finished, paths.PATHS_RAW), table(workspace, paths.PATHS_RAW)
    assert a.column("status").to_pylist() == b.column("status").to_pylist()
    same = ((a.column("n_states").to_numpy() == b.column("n_states").to_numpy())
            & np.isclose(factor * a.column("length").to_numpy(), b.column("length").to_numpy(),
                         rtol=1e-6, atol=0))
    assert same.mean() >= 0.95, same.mean()  # a check at a boundary may round the other way
    ref = json.loads(finished.file(paths.EVAL_METRICS).read_text())
    got = json.loads(workspace.file(paths.EVAL_METRICS).read_text())
    for key in ("depth", "n_queries", "oracle_collision_free_rate", "collision_free_rate_repaired",
                "rrt_solved_rate"):
        assert got[key] == ref[key], key
    one = 1 / ref["n_queries"]  # a smoothed path that rounds differently may move one answer
    assert abs(got["collision_free_rate"] - ref["collision_free_rate"]) <= one + 1e-12
    assert abs(got["path_length_ratio_median"] - ref["path_length_ratio_median"]) <= 0.02
    line = next(ln for ln in proc.stderr.splitlines() if ln.startswith("smooth: ") and "mean length" in ln)
    mean = float(line.split("mean length ")[1].split()[0])
    ref_mean = pq.read_table(workspace.file(paths.PATHS_SMOOTH)).column("length").to_numpy().mean()
    assert abs(mean - ref_mean) <= 0.005 * ref_mean, line  # 3 significant digits, not "0.002"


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


NET_SHAPES = pytest.mark.parametrize("n_in, hidden, layers, n_out", [
    (4, 30, 4, 2),   # the default 2D network: one run of 32 outputs
    (6, 40, 3, 3),   # 3D, a width of 40: a run of 32 and a single vector of 8
    (8, 70, 2, 4),   # 4D, 72 after padding: two runs and a single vector
    (5, 6, 1, 9),    # an odd input count, a width below one vector, the gate's many outputs
])


def _random_mlp(rng, k, n_in, hidden, layers, n_out):
    """k random networks of the given shape, as [(W (k, in, out), b (k, out))] float32."""
    sizes = [n_in] + [hidden] * layers + [n_out]
    return [(rng.normal(size=(k, a, b)).astype(np.float32) / np.sqrt(a),
             rng.normal(size=(k, b)).astype(np.float32)) for a, b in zip(sizes[:-1], sizes[1:])]


@NET_SHAPES
def test_compiled_network_equals_numpy(n_in, hidden, layers, n_out):
    """fastpath._net (hidden layers as vector code, stored (in, out); the output layer as dot
    products) gives each network's numpy forward pass, for every width the padding makes."""
    from pipeline.fastpath import _net, pack_layers

    rng = np.random.default_rng(n_in * 100 + hidden)
    k = 5
    mlp = _random_mlp(rng, k, n_in, hidden, layers, n_out)
    W, b = pack_layers(mlp)
    h0 = np.empty(W.shape[2], np.float32)
    h1 = np.empty(W.shape[2], np.float32)
    for net in range(k):
        for _ in range(3):
            x = rng.normal(size=n_in).astype(np.float32)
            ref = x.astype(np.float64)
            for i, (w, bias) in enumerate(mlp):
                ref = ref @ w[net] + bias[net]
                if i < len(mlp) - 1:
                    ref = np.maximum(ref, 0.0)
            got = (h1 if _net(net, x, W, b, n_in, n_out, h0, h1) else h0)[:n_out]
            assert np.allclose(got, ref, rtol=1e-5, atol=1e-5), (net, got, ref)


@NET_SHAPES
def test_grouped_network_is_the_one_query_network_to_the_bit(n_in, hidden, layers, n_out):
    """fastpath._net_g (GROUP queries through one network at once, each row of weights read
    once for the group) gives each query the bits of fastpath._net, at every width the
    padding makes: Model.plan's grouped tries rely on it to answer as plan_one does."""
    from pipeline.fastpath import GROUP, _net, _net_g, pack_layers

    rng = np.random.default_rng(n_in * 10 + hidden)
    k = 3
    W, b = pack_layers(_random_mlp(rng, k, n_in, hidden, layers, n_out))
    h0, h1 = np.empty(W.shape[2], np.float32), np.empty(W.shape[2], np.float32)
    H0, H1, Y = (np.empty((GROUP, W.shape[2]), np.float32) for _ in range(3))
    for net in range(k):
        X = rng.normal(size=(GROUP, n_in)).astype(np.float32)
        _net_g(net, X, W, b, n_in, n_out, H0, H1, Y)
        for q in range(GROUP):
            one = (h1 if _net(net, X[q].copy(), W, b, n_in, n_out, h0, h1) else h0)[:n_out]
            assert np.array_equal(Y[q, :n_out], one), (net, q, Y[q, :n_out], one)


def _assert_plan_is_plan_one(model, s, g):
    """Model.plan (its tries grouped over blocks of queries, fastpath._grouped_tries) gives
    each query what the one-query kernel gives it, to the bit: the path, the verdict and
    the expert.  Returns plan's experts."""
    from pipeline.fastpath import _plan_one

    out, verified, chosen = model.plan(s, g)
    args = model._one_args(True, True)
    for i in range(len(s)):
        args[8][0], args[8][1] = s[i], g[i]
        e, ok = _plan_one(*args)
        assert ok == verified[i] and e == chosen[i] and np.array_equal(args[-1], out[i]), i
    return chosen


def test_the_batch_rate_is_measured_on_distinct_queries_in_every_block():
    """The evaluate stage's batch (and the benchmarks') holds the queries one after another,
    so that each block of Model.plan holds as many different queries as a user's batch:
    copies of one query side by side would go through the same networks together."""
    rng = np.random.default_rng(3)
    starts, goals = rng.uniform(-1, 1, (500, 2)), rng.uniform(-1, 1, (500, 2))
    big_s, big_g = batch_of(starts, goals)
    assert len(big_s) == len(big_g) == 20_000
    for lo in range(0, len(big_s), PLAN_BLOCK):
        block = np.unique(np.c_[big_s[lo:lo + PLAN_BLOCK], big_g[lo:lo + PLAN_BLOCK]], axis=0)
        assert len(block) == min(PLAN_BLOCK, len(big_s) - lo)
    _, counts = np.unique(np.c_[big_s, big_g], axis=0, return_counts=True)
    assert len(counts) == 500 and (counts == 40).all()
    assert np.array_equal(batch_of(starts[:3], goals[:3], 10)[0], np.tile(starts[:3], (3, 1)))


def test_compiled_plan_matches_blas_candidates_and_one_query_at_a_time(ws2d):
    """The compiled kernel (packed, padded layers) recalls what the BLAS path recalls for the
    expert it chose, and the batched and one-query entry points give the same answers;
    the adaptive recall (the default) answers every query the full hierarchy answers."""
    from pipeline.recall import load_model
    from pipeline.sampling import sample_endpoints

    ws2d.write_params(ws2d.params().env, train={"experts": 3, "max_epochs": 10})
    ws2d.cli("run", "train", check=True)
    model = load_model(ws2d.file(paths.MODEL_DIR))
    assert model._use_gate
    s, g, _ = sample_endpoints(model.env, 400, 3, 10)
    out, verified, chosen = model.plan(s, g, adaptive=False)
    cand = model.candidates(s, g)  # (n, K, m, dim), numpy matmuls: an independent forward pass
    one = chosen >= 0  # -1: a mix of the experts' top levels (checked below)
    assert np.allclose(out[one], cand[np.arange(len(s)), chosen][one], atol=1e-4)
    assert len(set(chosen.tolist())) > 1  # the check exercises more than one expert's nets
    for i in range(0, 400, 7):
        p, ok = model.plan_one(s[i], g[i], adaptive=False)
        assert ok == verified[i] and np.allclose(p, out[i], atol=1e-5)
    unanswered = _check_adaptive(model, s, g, out, verified, chosen)
    # the batched entry point, grouped, against the one-query kernel: every query, with
    # answers from the first try, from later tries and from what follows them (a mix, a
    # stitch or none), in blocks of 64 queries and a short last one (400 = 6 x 64 + 16)
    got = _assert_plan_is_plan_one(model, s, g)
    rank = np.array([list(o).index(c) if c >= 0 else -1 for o, c in zip(model.try_order(s, g), got)])
    assert (rank == 0).any() and (rank > 0).any() and (got < 0).any()
    # one expert, no gate: the grouped tries have one round
    e, m_all = model.m_e, model.m
    solo_nets = np.r_[np.arange(e), model.experts * e + np.arange(m_all - e)]
    solo = Model(model.depth, model.dim, model.low, model.high,
                 [(w[solo_nets], bias[solo_nets]) for w, bias in model.layers], card=model.card,
                 env_json=model.env_json, out_scale=np.asarray(model.out_scale)[solo_nets])
    assert solo.experts == 1 and not solo._use_gate
    _assert_plan_is_plan_one(solo, s, g)
    # without a gate (experts ordered by their top levels' lengths, recalled before the rest)
    bare = Model(model.depth, model.dim, model.low, model.high, model.layers, card=model.card,
                 env_json=model.env_json, experts=model.experts,
                 expert_nodes=model.expert_nodes, out_scale=model.out_scale)
    assert not bare._use_gate
    _assert_plan_is_plan_one(bare, s, g)  # (not grouped: the one-query kernel in blocks)
    bare_full = bare.plan(s, g, adaptive=False)
    unanswered += _check_adaptive(bare, s, g, *bare_full, saves=False)
    assert unanswered > 0  # the fallback to the full hierarchy's answer was exercised
    assert np.array_equal(verified, ~collides(out.astype(float), model.env))
    free = ~collides(cand.reshape(-1, *cand.shape[2:]).astype(float), model.env).reshape(cand.shape[:2])
    # a verified answer is a clear candidate or a clear mix where no candidate is clear;
    # an unverified one means no candidate is clear
    assert np.all(free[np.arange(len(s)), chosen][one] == verified[one])
    assert not free[~verified].any() and verified[~one].all() and not free[~one].any()
    for i in np.flatnonzero(~one):  # (this model may stitch no query: the tests above do)
        assert (_points_are_recalls(model, out[i]) if chosen[i] == MIXED else
                _stitch_is_recalls(model, out[i], cand[i]))
    # without stitching, the same answers where no stitch was made, the rest unverified
    plain = model.plan(s, g, adaptive=False, stitch=False)
    kept = chosen != -2
    assert np.array_equal(plain[0][kept], out[kept]) and np.array_equal(plain[2][kept], chosen[kept])
    assert not plain[1][~kept].any()
    # the same with the adaptive recall, whose full pass comes after the stitch where one is
    # tried (fastpath._unanswered) and in its place without: an answer of its own where no
    # stitch was made (the unanswered ones included), and none that the stitch took over
    assert _assert_stitch_takes_only_unanswered(model, s, g) + \
        _assert_stitch_takes_only_unanswered(bare, s, g) > 0  # the full pass came last
    # the order of the tries, as Model.try_order reports it: the answer is the first clear
    # candidate in that order (with and without a gate)
    _assert_first_clear_in_try_order(model, s, g, free, chosen)
    _assert_first_clear_in_try_order(bare, s, g, free, bare_full[2])
    # ties go by index, in the kernel and in try_order: expert 1 a twin of expert 0
    e = model.m_e
    twin_layers = [(w.copy(), b.copy()) for w, b in model.layers]
    for w, b in twin_layers:
        w[e:2 * e], b[e:2 * e] = w[:e], b[:e]
    scale = np.asarray(model.out_scale).copy()
    scale[e:2 * e] = scale[:e]
    twin = Model(model.depth, model.dim, model.low, model.high, twin_layers, card=model.card,
                 env_json=model.env_json, experts=model.experts,
                 expert_nodes=model.expert_nodes, out_scale=scale)
    order = twin.try_order(s, g)
    assert (np.argmax(order == 0, axis=1) < np.argmax(order == 1, axis=1)).all()
    assert not (twin.plan(s, g, adaptive=False)[2] == 1).any()


def _assert_stitch_takes_only_unanswered(model, s, g):
    """Model.plan with stitching (the default) against stitch=False: the same answer, to the
    bit, wherever no stitch was made, and a stitch only where there was no verified answer.
    Returns how many queries neither answered."""
    out, verified, chosen = model.plan(s, g)
    plain, plain_ok, plain_e = model.plan(s, g, stitch=False)
    kept = chosen != STITCHED
    assert np.array_equal(out[kept], plain[kept]) and np.array_equal(verified[kept], plain_ok[kept])
    assert np.array_equal(chosen[kept], plain_e[kept]) and not plain_ok[~kept].any()
    for i in np.flatnonzero(~verified)[:5]:
        one, ok = model.plan_one(s[i], g[i])
        assert not ok and np.array_equal(one, out[i])
    return int((~verified).sum())


def _assert_first_clear_in_try_order(model, s, g, free, chosen):
    """free (n, K): each expert's full candidate clear.  Where any is, plan's answer is the
    first of them in try_order's order (up to 2 of the queries apart: two near-equal keys
    may order apart by float rounding, numpy against the compiled kernel)."""
    order = model.try_order(s, g)
    assert order.shape == free.shape and (np.sort(order, axis=1) == np.arange(free.shape[1])).all()
    some = free.any(axis=1)
    first = np.array([o[f[o]][0] for o, f in zip(order[some], free[some])])
    assert (first != chosen[some]).sum() <= 2
    assert (order[:, 0] != order[0, 0]).any()  # the order depends on the query


def _check_adaptive(model, s, g, full, full_ok, full_chosen, saves=True):
    """The adaptive recall against the full hierarchy's answers (full, full_ok, full_chosen)
    and an independent walk of its spans (numpy networks, the reference segment test).
    ``saves``: it keeps fewer recalled points than the full hierarchy (not so without a
    gate where every level is an expert level: those are all recalled first, to order
    the experts)."""
    from pipeline.geometry import segments_collide

    out, verified, chosen = model.plan(s, g)
    assert np.array_equal(verified, ~collides(out.astype(float), model.env))
    assert verified[full_ok].all()  # every query the full hierarchy answers
    # an unanswered query gets the full hierarchy's answer
    assert np.array_equal(out[~verified], full[~verified])
    assert np.array_equal(chosen[~verified], full_chosen[~verified])
    for i in range(0, len(s), 7):
        p, ok = model.plan_one(s[i], g[i])
        assert ok == verified[i] and np.array_equal(p, out[i])
    layers = model._fold_norm()
    grown = model.env.inflated()
    m = 2**model.depth
    runs = []
    for q in np.flatnonzero(verified & (chosen >= 0)):
        path, e = out[q].astype(np.float64), int(chosen[q])
        spans, n_run = [(0, m, 1)], 0
        while spans:
            ia, ib, node = spans.pop()
            clear = not segments_collide(path[ia][None], path[ib][None], grown)[0]
            if clear:  # straightened: the inner points evenly on the chord, no network below
                f = (np.arange(ia, ib + 1) - ia) / (ib - ia)
                line = path[ia] + f[:, None] * (path[ib] - path[ia])
                assert np.allclose(path[ia:ib + 1], line, atol=1e-5)
                continue
            if ib - ia == 1:
                continue
            n_run += 1  # the node's network ran: its point is that network's recall
            net = e * model.m_e + node - 1 if node <= model.m_e else \
                model.experts * model.m_e + node - 1 - model.m_e
            x = np.r_[out[q, ia], out[q, ib]].astype(np.float32)
            h = x
            for li, (w, b) in enumerate(layers):
                h = h @ w[net] + b[net]
                h = np.maximum(h, 0) if li < len(layers) - 1 else h
            t = (ia + ib) // 2
            assert np.allclose(out[q, t], 0.5 * (x[:model.dim] + x[model.dim:]) + h, atol=1e-4)
            spans += [(ia, t, 2 * node), (t, ib, 2 * node + 1)]
        runs.append(n_run)
        if full_ok[q] and full_chosen[q] == e:  # the same points where it ran, chords elsewhere
            assert path_length(out[q]) <= path_length(full[q]) + 1e-5
    # the networks run only where a chord needs them: fewer than the full hierarchy's
    assert len(runs) > 100
    assert not saves or np.mean(runs) < (m - 1) - 0.5, np.mean(runs)
    # a query whose chord keeps the clearance is answered by no network at all: the line
    a = s[0].astype(np.float32)
    b = (a + np.float32(0.01)).astype(np.float32)
    assert not segments_collide(a[None].astype(float), b[None].astype(float), grown)[0]
    line, ok = model.plan_one(a, b)
    f = np.linspace(0.0, 1.0, m + 1)[:, None]
    assert ok and np.allclose(line, a + f * (b - a), atol=1e-6)
    return int((~verified).sum())


def _stitch_is_recalls(model, path, cand):
    """A stitched answer (expert -2): its midpoint is one expert's level-1 point of the
    query (``cand``: the experts' candidates) and each half is a recall of the half's own
    query at one level less."""
    h = len(path) // 2
    if not any(np.allclose(path[h], c[h], atol=1e-4) for c in cand):
        return False
    return all(_points_are_recalls(model, part, depth=model.depth - 1)
               for part in (path[:h + 1], path[h:]))


def _points_are_recalls(model, path, atol=1e-4, depth=None):
    """Every point of ``path`` is some expert's network (or the shared one) applied to the
    path's own points of its interval: an independent numpy forward pass (``depth``: the
    levels the path has, the model's by default)."""
    layers = model._fold_norm()
    depth = model.depth if depth is None else depth
    m = 2**depth
    for level in range(1, depth + 1):
        n = 2 ** (level - 1)
        step = m // n
        for i in range(n):
            node, ia = n + i, i * step
            nets = ([e * model.m_e + node - 1 for e in range(model.experts)] if node <= model.m_e
                    else [model.experts * model.m_e + node - 1 - model.m_e])
            x = np.r_[path[ia], path[ia + step]].astype(np.float32)
            outs = []
            for net in nets:
                h = x
                for li, (w, b) in enumerate(layers):
                    h = h @ w[net] + b[net]
                    h = np.maximum(h, 0) if li < len(layers) - 1 else h
                outs.append(0.5 * (x[:model.dim] + x[model.dim:]) + h)
            if not any(np.allclose(path[ia + step // 2], o, atol=atol) for o in outs):
                return False
    return True


@pytest.mark.parametrize("expert_levels", [1, 2])
def test_recall_mixes_experts_where_no_one_expert_is_clear(expert_levels):
    """Two hand-built experts: one passes above both walls, one below; the left wall leaves
    only its lower side free, the right wall only its upper.  Neither expert's path is
    clear, but expert 1's left half and expert 0's right half are (every network is
    trained teacher-forced, so it accepts the other's midpoint).  With two expert levels
    recall finds that mix; with one, the halves cannot be chosen apart."""
    env = parse_env({"name": "two-walls", "dimension": 2,
                     "bounds": {"low": [-1.0, -1.0], "high": [1.0, 1.0]},
                     "start_region": {"low": [-0.95, -0.05], "high": [-0.85, 0.05]},
                     "goal_region": {"low": [0.85, -0.05], "high": [0.95, 0.05]}, "inflation": 0.0,
                     "obstacles": [{"box": {"low": [-0.55, -0.1], "high": [-0.35, 0.9]}},
                                   {"box": {"low": [0.35, -0.9], "high": [0.55, 0.1]}}]})
    depth, k, hidden = 3, 2, 8
    m_e = 2**expert_levels - 1
    n_nets = k * m_e + 2**depth - 1 - m_e
    # constant networks: zero weights, the output bias is the offset from the chord's middle
    layers = [(np.zeros((n_nets, a, b), np.float32), np.zeros((n_nets, b), np.float32))
              for a, b in [(4, hidden), (hidden, hidden), (hidden, 2)]]
    for e, side in ((0, 1.0), (1, -1.0)):  # quarter points 0.5 above (expert 0) or below
        for node in (2, 3):
            net = e * m_e + node - 1 if node <= m_e else k * m_e + node - 1 - m_e
            layers[-1][1][net] = (0.0, 0.5 * side)
    if expert_levels == 1:  # the quarter points are shared: both go above
        for node in (2, 3):
            layers[-1][1][k * m_e + node - 1 - m_e] = (0.0, 0.5)
    model = Model(depth, 2, np.full(2, -1.0), np.full(2, 1.0), layers, card={},
                  env_json=json.dumps(env.to_json()), experts=k, expert_nodes=m_e)
    s, g = np.array([[-0.9, 0.0]]), np.array([[0.9, 0.0]])
    cand = model.candidates(s, g)[0].astype(float)
    assert collides(cand, env).all()  # no single expert's path is clear
    out, verified, chosen = model.plan(s, g)
    one, ok = model.plan_one(s[0], g[0])
    assert ok == verified[0] and np.allclose(one, out[0])
    # inflation 0: no clearance to keep, so recall straightens nothing (adaptive = full)
    full, full_ok, full_chosen = model.plan(s, g, adaptive=False)
    assert np.array_equal(full, out) and np.array_equal(full_ok, verified)
    assert np.array_equal(full_chosen, chosen)
    if expert_levels == 1:
        assert not verified[0] and chosen[0] >= 0
        return
    assert verified[0] and chosen[0] == MIXED and not collides(out.astype(float), env)[0]
    assert out[0, 2, 1] < 0 < out[0, 6, 1]  # below on the left, above on the right
    assert _points_are_recalls(model, out[0])


@pytest.mark.parametrize("inflation", [0.0, 0.01])
def test_recall_stitches_two_halves_where_no_candidate_is_clear(inflation):
    """One hand-built expert of depth 2 whose path cuts through a box on its first quarter:
    its midpoint lies 0.5 above the chord's middle, its quarter points on their chords.
    Recalled as a query of its own, one level shallower, the first half (start ->
    midpoint) gets the midpoint network's point 0.5 above its chord, which clears the box:
    the stitched path is verified (expert -2), and without stitching the query stays
    unanswered.  With an inflation to keep, the adaptive recall straightens the second
    half, whose chord is clear."""
    env = parse_env({"name": "box-low", "dimension": 2,
                     "bounds": {"low": [-1.0, -1.0], "high": [1.0, 1.0]},
                     "start_region": {"low": [-0.95, -0.05], "high": [-0.85, 0.05]},
                     "goal_region": {"low": [0.85, -0.05], "high": [0.95, 0.05]},
                     "inflation": inflation,
                     "obstacles": [{"box": {"low": [-0.7, 0.0], "high": [-0.6, 0.2]}}]})
    hidden = 8
    layers = [(np.zeros((3, a, b), np.float32), np.zeros((3, b), np.float32))
              for a, b in [(4, hidden), (hidden, hidden), (hidden, 2)]]
    layers[-1][1][0] = (0.0, 0.5)  # node 1, the midpoint; nodes 2 and 3 on their chords
    model = Model(2, 2, np.full(2, -1.0), np.full(2, 1.0), layers, card={},
                  env_json=json.dumps(env.to_json()))
    s, g = np.array([[-0.9, 0.0]]), np.array([[0.9, 0.0]])
    cand = model.candidates(s, g)[0, 0].astype(float)
    assert np.allclose(cand, [[-0.9, 0], [-0.45, 0.25], [0, 0.5], [0.45, 0.25], [0.9, 0]])
    assert collides(cand[None], env)[0]
    plain, plain_ok, plain_e = model.plan(s, g, stitch=False)
    assert not plain_ok[0] and plain_e[0] == 0 and np.allclose(plain[0], cand)
    out, ok, chosen = model.plan(s, g)
    second = 0.25 if inflation else 0.75  # straightened where there is a clearance to keep
    assert ok[0] and chosen[0] == STITCHED
    assert np.allclose(out[0], [[-0.9, 0], [-0.45, 0.75], [0, 0.5], [0.45, second], [0.9, 0]])
    assert not collides(out.astype(float), env)[0]
    one, one_ok = model.plan_one(s[0], g[0])
    assert one_ok and np.allclose(one, out[0])
    assert not model.plan_one(s[0], g[0], stitch=False)[1]
    # recall and recall_one: the hierarchy's own answer, never stitched
    assert np.allclose(model.recall(s, g)[0], cand) and np.allclose(model.recall_one(s[0], g[0]), cand)
    full, full_ok, full_e = model.plan(s, g, adaptive=False)
    assert full_ok[0] and full_e[0] == STITCHED and np.allclose(full[0, 3], [0.45, 0.75])
    # a box on the stitched path's first quarter point too: nothing is clear, and the answer
    # is the full hierarchy's candidate, unverified, from the full pass that comes after the
    # stitch (fastpath._unanswered), as from the one in its place without stitching
    spec = env.to_json()
    spec["obstacles"] = spec["obstacles"] + [{"box": {"low": [-0.5, 0.7], "high": [-0.4, 0.8]}}]
    blocked = Model(2, 2, np.full(2, -1.0), np.full(2, 1.0), layers, card={},
                    env_json=json.dumps(parse_env(spec).to_json()))
    for adaptive in (True, False):
        for stitch in (True, False):
            out, ok, chosen = blocked.plan(s, g, adaptive=adaptive, stitch=stitch)
            assert not ok[0] and chosen[0] == 0 and np.array_equal(out[0], cand.astype(np.float32))
            one, one_ok = blocked.plan_one(s[0], g[0], adaptive=adaptive, stitch=stitch)
            assert not one_ok and np.array_equal(one, out[0])


def test_a_mix_passes_over_a_point_that_no_completion_can_clear():
    """fastpath._points_blocked (a mix's points outside the bounds or in a box: the choice
    is passed over) says so exactly where a point is outside the bounds (or NaN) or in a
    closed box, and only where the exact check of every segment ending at that point
    fails: points inside boxes, on their faces and corners, outside the bounds or NaN,
    each the end of segments from many directions, some of them just outside."""
    from pipeline.fastpath import _point_blocked, _points_blocked, _segments_hit, _vertex_blocked

    def inside(p, lo, hi):  # in the closed box lo..hi (rows: any of several boxes); NaN is not
        return bool(((lo <= p) & (p <= hi)).all(axis=-1).any())

    rng = np.random.default_rng(5)
    for dim in (2, 3, 4):
        box_lo = np.sort(rng.uniform(-0.8, 0.8, (6, 2, dim)), axis=1)[:, 0]
        box_hi = box_lo + rng.uniform(0.05, 0.4, (6, dim))
        low, high = np.full(dim, -1.0), np.full(dim, 1.0)
        blocked = 0
        for trial in range(400):
            o = rng.integers(6)
            u = rng.uniform(-0.2, 1.2, dim)  # inside, outside, and (clipped) on faces
            if trial % 3 == 0:
                u = np.clip(np.round(u), 0, 1)  # a corner
            p = (box_lo[o] + np.clip(u, 0, 1) * (box_hi[o] - box_lo[o]) if trial % 2 else
                 rng.uniform(-1.1, 1.1, dim))
            if trial % 50 == 7:
                p[rng.integers(dim)] = np.nan
            p = p.astype(np.float32)
            pts = np.stack([rng.uniform(-1, 1, dim), p, rng.uniform(-1, 1, dim)]).astype(np.float32)
            got = _points_blocked(pts, 1, low, high, box_lo, box_hi)
            in_bounds = inside(p, low, high)
            assert got == (not in_bounds or inside(p, box_lo, box_hi)), (dim, p)
            # a try's own test of a recalled point (fastpath._refine's ``early``), and the
            # exact check's own test of the segment from p to itself (no spheres): the same
            assert _vertex_blocked(p, low, high, box_lo, box_hi) == got, (dim, p)
            assert _point_blocked(p, np.empty((2, dim)), low, high, box_lo, box_hi,
                                  np.empty((0, dim)), np.empty(0)) == got, (dim, p)
            if not got:
                continue
            blocked += 1
            for _ in range(20):  # segments from anywhere (near the point too) ending at it
                a = (p + rng.normal(0, 10.0 ** rng.uniform(-6, 0), dim)).astype(np.float32)
                seg = np.stack([a, p]).astype(np.float64)
                assert not in_bounds or _segments_hit(seg, 0, 1, 1, box_lo, box_hi,
                                                      np.empty((0, dim)), np.empty(0)), (dim, p, a)
        assert blocked > 100
        # a point in no box and inside the bounds is not blocked
        free = np.array([[-1.0] * dim, [0.99] * dim, [1.0] * dim], np.float32)
        assert not _points_blocked(free, 1, low, high, box_lo[:0], box_hi[:0])
        # the stitch's test of a midpoint (fastpath._point_blocked) adds spheres: a point
        # well inside one is blocked, one well outside every sphere and box is not
        sph_c, sph_r2 = rng.uniform(-0.8, 0.8, (4, dim)), rng.uniform(0.01, 0.09, 4)
        seen = [0, 0]
        for trial in range(400):
            j = rng.integers(4)  # every other point near a sphere, inside or just outside
            p = (sph_c[j] + rng.uniform(-1.5, 1.5, dim) * np.sqrt(sph_r2[j] / dim) if trial % 2
                 else rng.uniform(-1, 1, dim)).astype(np.float32)
            d2 = ((p - sph_c) ** 2).sum(axis=1)
            if (np.abs(d2 - sph_r2) < 1e-4).any():
                continue  # on a sphere's surface: rounding decides
            want = (not inside(p, low, high) or inside(p, box_lo, box_hi)
                    or bool((d2 < sph_r2).any()))
            got = _point_blocked(p, np.empty((2, dim)), low, high, box_lo, box_hi, sph_c, sph_r2)
            assert got == want, (dim, p)
            seen[want] += 1
        assert min(seen) > 20


@pytest.mark.parametrize("dim", [2, 3])
def test_a_try_stops_early_only_where_the_exact_check_would_fail(dim):
    """fastpath._refine with ``early`` (the mix search, the stitch's halves, the grouped
    tries after the first) stops a try at its first point recalled outside the bounds or in
    a box.  On random networks among random boxes and spheres, each try completed with and
    without it: where it does not stop, the same points and the same open spans, to the
    bit; where it stops, the try without it ends not clear by the exact check.  Both
    happen, stops in a box (every point in the bounds) among them."""
    from pipeline.fastpath import _refine, _refined_free, _scratch

    rng = np.random.default_rng(40 + dim)
    depth, hidden = 4, 16
    m, n_nets = 2**depth, 2**depth - 1
    sizes = [(2 * dim, hidden), (hidden, hidden), (hidden, dim)]
    layers = [(rng.normal(0, 1 / np.sqrt(a), (n_nets, a, b)).astype(np.float32),
               rng.normal(0, 0.1, (n_nets, b)).astype(np.float32)) for a, b in sizes]
    layers[-1] = (0.25 * layers[-1][0], layers[-1][1])  # offsets of a fraction of the chord
    box_lo = rng.uniform(-0.8, 0.6, (6, dim))
    obstacles = ([{"box": {"low": lo.tolist(), "high": (lo + rng.uniform(0.1, 0.35, dim)).tolist()}}
                  for lo in box_lo]
                 + [{"sphere": {"center": rng.uniform(-0.7, 0.7, dim).tolist(), "radius": 0.15}}
                    for _ in range(2)])
    env = parse_env({"name": "random", "dimension": dim,
                     "bounds": {"low": [-1.0] * dim, "high": [1.0] * dim},
                     "start_region": {"low": [-1.0] * dim, "high": [1.0] * dim},
                     "goal_region": {"low": [-1.0] * dim, "high": [1.0] * dim},
                     "inflation": 0.02, "obstacles": obstacles})
    model = Model(depth, dim, np.full(dim, -1.0), np.full(dim, 1.0), layers, card={},
                  env_json=json.dumps(env.to_json()))
    W, b = model._nets
    low, high, blo, bhi, sph_c, sph_r2 = model.obstacles.args()
    seen = {"same": 0, "same and clear": 0, "stopped": 0, "stopped in a box": 0}
    for _ in range(400):
        ends = rng.uniform(-0.95, 0.95, (2, dim)).astype(np.float32)
        runs = []
        for early in (False, True):
            h0, h1, x, pts64, open_, _, _ = _scratch(W, model._gate[0], 1, m + 1, dim)
            pts = np.zeros((m + 1, dim), np.float32)
            pts[0], pts[m] = ends
            done = _refine(W, b, 0, 1, model.m_e, depth, 0, 0, 1, pts, pts64, x, h0, h1,
                           model.margin, blo, bhi, sph_c, sph_r2, open_, early, low, high)
            runs.append((done, pts, open_.copy(), pts64))
        (full_done, ref, ref_open, ref64), (done, pts, open_, _) = runs
        assert full_done  # without ``early`` every try is completed
        clear = _refined_free(ref, ref64, ref_open, low, high, blo, bhi, sph_c, sph_r2)
        if done:
            assert np.array_equal(pts, ref) and np.array_equal(open_, ref_open)
            seen["same"] += 1
            seen["same and clear"] += bool(clear)
        else:
            assert not clear
            seen["stopped"] += 1
            seen["stopped in a box"] += bool(((ref >= low) & (ref <= high)).all())
    assert min(seen.values()) >= 10, seen


@pytest.mark.parametrize("first, box_on_m1", [(0, False), (1, False), (1, True)])
def test_stitch_tries_the_experts_midpoints_in_order_and_passes_over_blocked_ones(first, box_on_m1):
    """Two hand-built experts (one expert level): expert 0's midpoint 0.5 above the chord,
    expert 1's 0.5 below, the quarter points shared and on their chords.  A box on each
    candidate's path (expert 0's first quarter point, expert 1's third) leaves neither
    clear, and with one expert level there is no mix.  Both midpoints stitch, so the
    stitched path passes through the midpoint of the expert the gate ranks first; where
    that midpoint lies in a box, through the other's."""
    boxes = [{"box": {"low": [-0.5, 0.15], "high": [-0.4, 0.35]}},   # on expert 0's (-0.45, 0.25)
             {"box": {"low": [0.4, -0.35], "high": [0.5, -0.15]}}]   # on expert 1's (0.45, -0.25)
    if box_on_m1:
        boxes.append({"box": {"low": [-0.1, -0.6], "high": [0.1, -0.4]}})  # round (0, -0.5)
    env = parse_env({"name": "two-boxes", "dimension": 2,
                     "bounds": {"low": [-1.0, -1.0], "high": [1.0, 1.0]},
                     "start_region": {"low": [-0.95, -0.05], "high": [-0.85, 0.05]},
                     "goal_region": {"low": [0.85, -0.05], "high": [0.95, 0.05]},
                     "inflation": 0.0, "obstacles": boxes})
    hidden = 8
    layers = [(np.zeros((4, a, b), np.float32), np.zeros((4, b), np.float32))
              for a, b in [(4, hidden), (hidden, hidden), (hidden, 2)]]
    layers[-1][1][0] = (0.0, 0.5)  # expert 0's midpoint network
    layers[-1][1][1] = (0.0, -0.5)  # expert 1's; networks 2 and 3: the shared quarter points
    pref = np.zeros((1, 2), np.float32)
    pref[0, first] = 1.0  # a constant gate: expert ``first`` tried first, on every query
    gate = [(np.zeros((1, 4, hidden), np.float32), np.zeros((1, hidden), np.float32)),
            (np.zeros((1, hidden, 2), np.float32), pref)]
    model = Model(2, 2, np.full(2, -1.0), np.full(2, 1.0), layers, card={},
                  env_json=json.dumps(env.to_json()), experts=2, expert_nodes=1, gate=gate)
    s, g = np.array([[-0.9, 0.0]]), np.array([[0.9, 0.0]])
    assert model.try_order(s, g)[0, 0] == first
    assert collides(model.candidates(s, g)[0].astype(float), env).all()
    assert not model.plan(s, g, stitch=False)[1][0]
    via = 0 if box_on_m1 else first
    for adaptive in (True, False):
        out, ok, chosen = model.plan(s, g, adaptive=adaptive)
        assert ok[0] and chosen[0] == STITCHED and not collides(out.astype(float), env)[0]
        assert np.allclose(out[0, 2], [0.0, 0.5 if via == 0 else -0.5])
        one, one_ok = model.plan_one(s[0], g[0], adaptive=adaptive)
        assert one_ok and np.array_equal(one, out[0])


class TestAlternativeRoutes:
    """Every pair's other valid routes, and experts that each learn one route on every pair."""

    def _paths(self, n=80, seed=2):
        rng = np.random.default_rng(seed)
        starts = np.c_[rng.uniform(-1.0, -0.8, n), rng.uniform(-0.2, 0.2, n)]
        goals = np.c_[rng.uniform(0.8, 1.0, n), rng.uniform(-0.2, 0.2, n)]
        sides = np.where(np.arange(n) < n // 2, 1, -1)  # one half above the block, one below
        return [_detour(s, g, side) for s, g, side in zip(starts, goals, sides)], sides

    def test_each_pair_gets_the_other_side_checked_and_bounded(self):
        from pipeline.dataset import hierarchical_points
        from pipeline.routes import alternative_routes

        env = parse_env(copy.deepcopy(BLOCK))
        paths_, sides = self._paths()
        alts, stats = alternative_routes(env, paths_, depth=3, neighbours=6, donors=4, ratio=1.3,
                                         max_alternatives=5, seed=0)
        assert stats["pairs_with_alternatives"] == len(paths_)
        infl = Obstacles(type("E", (), {"dimension": 2, "obstacles": env.inflated(),
                                        "bounds": env.bounds})())
        for p, side, a in zip(paths_, sides, alts):
            own = hierarchical_points(p, 3)
            assert a.shape[1:] == own.shape and len(a) <= 5
            assert np.allclose(a[:, 0], p[0]) and np.allclose(a[:, -1], p[-1])  # its own endpoints
            # the other side is among them, and nothing is a copy of its own route
            assert (np.sign(a[:, 4, 1]) == -side).any()
            assert (np.abs(a - own).max(axis=(1, 2)) > 0.1).all()
            lengths = np.linalg.norm(np.diff(a, axis=1), axis=2).sum(axis=1)
            assert (lengths <= 1.3 * path_length(p) + 1e-9).all()
            assert infl.paths_free(a).all()  # these points lie on exactly checked paths
        again, _ = alternative_routes(env, paths_, 3, 6, 4, 1.3, 5, 0)
        assert all(np.array_equal(x, y) for x, y in zip(alts, again))  # deterministic
        none, _ = alternative_routes(env, paths_, 3, 6, 4, 1.3, 0, 0)
        assert all(len(x) == 0 for x in none)

    def test_distinct_routes_is_the_greedy_rule(self):
        """The compiled choice of distinct routes answers as the numpy loop it replaced,
        NaN included (numpy's max of a NaN difference is NaN: not far)."""
        from pipeline.fastpath import distinct_routes

        rng = np.random.default_rng(5)
        n, n_r, m, dim, tol = 300, 9, 5, 2, 0.1
        half = np.array([1.0, 2.0])
        primary = rng.uniform(-1, 1, (n, m, dim))
        # candidates near the pair's own route, near each other, or far: all three occur
        hps = primary[:, None] + rng.choice([0.0, 0.05, 0.3], (n, n_r, 1, 1)) * rng.normal(size=(n, n_r, m, dim))
        cc = rng.integers(0, 3, (n, n_r))
        hps[7, 0], cc[7, 0] = primary[7] + 1.0, 1  # far from everything, but one NaN difference
        hps[7, 0, 1, 0] = np.nan
        for max_alt in (1, 3, 9):
            keep = np.zeros((n, max_alt), dtype=np.int64)
            counts = distinct_routes(primary, hps, cc, half, max_alt, tol, keep)
            for a in range(n):
                kept, idx = [primary[a]], []
                for r in range(n_r):
                    if cc[a, r] == 0 or len(kept) > max_alt:
                        continue
                    if all(np.abs((hps[a, r] - k) / half).max() > tol for k in kept):
                        kept.append(hps[a, r])
                        idx.append(r)
                assert keep[a, :counts[a]].tolist() == idx
            assert (counts == 0).any() and (counts.max() > 1) == (max_alt > 1)  # the cases differ

    def test_table_round_trip(self):
        from pipeline.dataset import midpoint_table
        from pipeline.routes import alternative_routes
        from pipeline.training import MidpointData

        env = parse_env(copy.deepcopy(BLOCK))
        paths_, _ = self._paths(30)
        alts, _ = alternative_routes(env, paths_, 2, 4, 3, 1.3, 3, 0)
        alts[3] = alts[3][:0]  # a pair without other routes
        ids = np.arange(100, 130)[::-1]  # not in sorted order
        data = MidpointData(midpoint_table(ids, paths_, 2, 2, alts), 2)
        r = max(len(a) for a in alts)
        assert data.alt_x.shape == (r, 3, 30, 4) and data.alt_y.shape == (r, 3, 30, 2)
        for row, pid in enumerate(data.pair_ids):
            a = alts[list(ids).index(pid)]
            assert data.alt_valid[:, row].sum() == len(a)
            # network 1: the midpoint of each route from its start and goal
            assert np.allclose(data.alt_y[:len(a), 0, row], a[:, 2])
            assert np.allclose(data.alt_x[:len(a), 0, row], np.c_[a[:, 0], a[:, 4]])
        plain = MidpointData(midpoint_table(ids, paths_, 2, 2), 2)
        assert plain.alt_x.shape[0] == 0 and np.array_equal(plain.y, data.y)

    def test_each_expert_alone_plans_every_pair(self):
        """With every pair's two routes given, each of two experts learns one side on all
        pairs (a complete planner), even though each pair's own route is a coin toss."""
        from pipeline.training import first_routes

        from pipeline.dataset import hierarchical_points, node_fractions

        rng = np.random.default_rng(1)
        depth, n, m_pts = 2, 300, 4
        env = parse_env(copy.deepcopy(BLOCK))
        s = np.c_[rng.uniform(-1.0, -0.8, n), rng.uniform(-0.2, 0.2, n)]
        g = np.c_[rng.uniform(0.8, 1.0, n), rng.uniform(-0.2, 0.2, n)]
        side = rng.choice([-1, 1], n)  # each pair's own route: a coin toss
        pts = [np.stack([hierarchical_points(_detour(a, b, sd * flip), depth)
                         for a, b, sd in zip(s, g, side)]) for flip in (1, -1)]
        nodes = node_fractions(depth)
        xr = np.stack([np.stack([np.c_[p[:, round(fa * m_pts)], p[:, round(fb * m_pts)]]
                                 for _l, fa, fb, _t in nodes]) for p in pts])
        yr = np.stack([np.stack([p[:, round(ft * m_pts)] for *_x, ft in nodes]) for p in pts])
        rows = np.arange(n)
        _, scale = offset_targets(xr[0], yr[0], rows)
        yo_r = (yr - (xr[..., :2] + xr[..., 2:]) / 2) / scale[None, :, None, None]
        valid = np.ones((2, n), dtype=bool)
        init = route_clusters(xr[0], yo_r[0], 2, 0)
        pick = first_routes(yo_r, valid, init, rows, 2)
        cfg = TrainConfig(hidden_layers=2, hidden_units=24, batch_size=30, lr=3e-3, max_epochs=100,
                          lr_decay=True, seed=4, experts=2)
        model, _c, info = train_batched(xr[0], yo_r[0], xr[0][:, :0], yo_r[0][:, :0], cfg, init,
                                        routes=(xr, yo_r, valid, pick))
        node, _ = network_layout(3, 2, info["expert_nodes"])
        m = Model(depth, 2, np.full(2, -1.0), np.full(2, 1.0), model.numpy_layers(), card={},
                  env_json=json.dumps(env.to_json()), experts=2,
                  expert_nodes=info["expert_nodes"], out_scale=scale[node])
        q_s = np.c_[rng.uniform(-1.0, -0.8, 200), rng.uniform(-0.2, 0.2, 200)]
        q_g = np.c_[rng.uniform(0.8, 1.0, 200), rng.uniform(-0.2, 0.2, 200)]
        cand = m.candidates(q_s, q_g)  # (n, 2, 5, 2)
        free = ~collides(cand.reshape(-1, 5, 2).astype(float), env).reshape(200, 2)
        assert free.mean(axis=0).min() > 0.9  # each expert alone answers nearly every query
        mid_side = np.sign(cand[:, :, 2, 1]).mean(axis=0)
        assert mid_side.min() < -0.9 and mid_side.max() > 0.9  # one above, one below


def test_train_reports_the_share_of_pairs_its_networks_answer_clear(workspace):
    """The card's clear_share is the share of training (and validation) pairs that recall
    answers with an exactly collision-free path (checked here on the saved model, with the
    reference check), with a gate (3 experts) and with one hierarchy; fit_rounds trains
    more where it is below fit_target, and below 98% the stage says that they underfit."""
    import pyarrow.parquet as pq

    from pipeline.recall import load_model
    from pipeline.training import split_pairs

    rel = workspace.write_env(copy.deepcopy(TINY_2D))
    for experts, rounds in ((3, 1), (1, 0)):  # the second run retrains only
        doc = workspace.write_params(rel, sample={"n_pairs": 60},
                                     train={"experts": experts, "max_epochs": 3,
                                            "fit_rounds": rounds})
        proc = workspace.cli("run", "train", check=True)
        card = json.loads(workspace.file(f"{paths.MODEL_DIR}/card.json").read_text())
        share = card["training"]["clear_share"]
        assert set(share) == {"train", "val"} and card["experts"] == experts
        curves = pq.read_table(workspace.file(paths.LEARNING_CURVES)).to_pydict()
        done = card["training"]["fit_rounds"] or []
        assert len(done) == rounds  # three epochs do not fit: the one round ran
        kept = [r for r in done if r["kept"]]
        assert all(r["clear_share_after"] > r["clear_share_before"] for r in kept)
        if rounds:
            assert done[0]["clear_share_before"] < 0.98 and "more epochs from the weights" in proc.stderr
            weights = workspace.file(paths.MODEL_WEIGHTS).read_bytes()
            workspace.write_params(rel, sample={"n_pairs": 60}, resources={"n_jobs": 1},
                                   train={"experts": experts, "max_epochs": 3, "fit_rounds": rounds})
            workspace.cli("run", "train", "--single", "--force", check=True)
            assert workspace.file(paths.MODEL_WEIGHTS).read_bytes() == weights  # 1 thread or 2
        epochs = 3 + sum(r["epochs"] for r in kept)  # a round that did not help is dropped
        assert card["training"]["epochs_run"] == epochs == max(curves["epoch"])
        constant = set(card["training"]["constant_networks"])  # never trained: epoch 0
        assert all((e == 0) if j in constant else 1 <= e <= epochs
                   for j, e in enumerate(card["training"]["best_epochs"]))
        model = load_model(workspace.file(paths.MODEL_DIR))
        smooth = pq.read_table(workspace.file(paths.PATHS_SMOOTH)).to_pydict()
        ends = {pid: (s, g) for pid, s, g in zip(smooth["pair_id"], smooth["start"], smooth["goal"])}
        tr, va, _te = split_pairs(np.array(sorted(ends)), doc["train"]["n_test"],
                                  doc["train"]["val_fraction"], doc["seed"])
        env = load_env(workspace.file(rel))
        for name, ids in (("train", tr), ("val", va)):
            s = np.array([ends[i][0] for i in ids])
            g = np.array([ends[i][1] for i in ids])
            # the saved model, with its gate; the share is the networks' fit, so no stitching
            paths_, verified, _ = model.plan(s, g, stitch=False)
            assert np.array_equal(verified, ~collides(paths_.astype(float), env))
            assert share[name] == pytest.approx(verified.mean())
            assert model.plan(s, g)[1].mean() >= verified.mean()  # stitching only adds answers
            cand = model.candidates(s, g).astype(float)  # (n, K, 2^d + 1, dim): each expert's
            hit = collides(cand.reshape(-1, *cand.shape[2:]), env).reshape(cand.shape[:2])
            assert share[name] >= (~hit).any(axis=1).mean()  # ... and mixes of them
        if not rounds:  # three epochs on 60 pairs do not fit
            assert share["train"] < 0.98 and "the networks underfit this layout" in proc.stderr
        else:
            assert (share["train"] < 0.98) == ("the networks underfit this layout" in proc.stderr)


def test_run_all_grows_the_pairs_where_the_networks_underfit(workspace):
    """Where recall answers fewer than train.fit_target of the training pairs after the
    training, `pipeline run all` doubles sample.n_pairs in params.yaml (that line alone
    changes, its comment says from what) up to run.max_pairs and runs again on the new
    pairs, saying so even with -q; dvc.lock records the new count, the next run grows no
    further, and changing run.max_pairs makes no stage stale."""
    import pyarrow.parquet as pq

    from pipeline import grow
    from pipeline.lockfile import read_lock

    rel = workspace.write_env(copy.deepcopy(TINY_2D))
    # two epochs cannot answer every training pair: fit_target 1.0 is not reached
    workspace.write_params(rel, sample={"n_pairs": 30}, train={"max_epochs": 2, "fit_target": 1.0},
                           run={"max_pairs": 50})
    before = workspace.file("params.yaml").read_text().splitlines()
    proc = workspace.cli("run", "all", "-q", check=True)
    assert "sample.n_pairs 30 -> 50 in params.yaml (run.max_pairs 50)" in proc.stderr  # capped
    after = workspace.file("params.yaml").read_text().splitlines()
    changed = [(a, b) for a, b in zip(before, after) if a != b]
    assert len(before) == len(after) and len(changed) == 1
    assert changed[0][1] == "  n_pairs: 50  # grown from 30 by pipeline run all (run.max_pairs)"
    assert workspace.params().sample.n_pairs == 50
    # the stages ran again on 50 pairs, and the lock says so
    assert pq.read_table(workspace.file(paths.ENDPOINTS)).num_rows == 50
    assert read_lock(workspace.path)["sample"]["params"]["params.yaml"]["sample"]["n_pairs"] == 50
    card = json.loads(workspace.file(paths.MODEL_CARD).read_text())
    split = card["split"]
    mids = pq.read_table(workspace.file(paths.MIDPOINTS), columns=["pair_id"]).column(0)
    assert split["n_train"] + split["n_val"] + split["n_test"] == len(set(mids.to_pylist())) > 30
    assert card["training"]["clear_share"]["train"] < 1.0  # still short: the cap stops it
    assert "the networks underfit this layout" in proc.stderr
    again = workspace.cli("run", "all", check=True)
    assert "->" not in again.stderr and "Running stage" not in again.stdout
    # the verdict reads the card and params as they are; run.max_pairs is no stage's param
    assert grow.decide(workspace.path) is None  # at the cap
    workspace.write_params(rel, sample={"n_pairs": 50}, train={"max_epochs": 2, "fit_target": 1.0},
                           run={"max_pairs": 200})
    more = grow.decide(workspace.path)
    assert (more.old, more.new, more.cap, more.blocked) == (50, 100, 200, None)
    assert more.share == card["training"]["clear_share"]["train"]
    from pipeline.runner import StageResult

    assert grow.decide(workspace.path, [StageResult("midpoints", "skipped", detail="imported")]) is None
    status = workspace.cli("status", "--json")  # exits 1 if any stage were stale
    assert status.returncode == 0 and json.loads(status.stdout) == {"up_to_date": True, "stale": {}}
    dry = workspace.cli("run", "all", "--no-grow", check=True)  # up to date, and no growth
    assert "->" not in dry.stderr and workspace.params().sample.n_pairs == 50
    workspace.write_params(rel, sample={"n_pairs": 50}, train={"max_epochs": 2, "fit_target": 0.0},
                           run={"max_pairs": 200})
    assert grow.decide(workspace.path) is None  # the share reaches the target
    workspace.write_params(rel, sample={"n_pairs": 10**11}, train={"max_epochs": 2, "fit_target": 1.0},
                           run={"max_pairs": 10**12})
    huge = grow.decide(workspace.path)  # twice these pairs cannot fit in memory: said, not done
    assert huge.new == 2 * 10**11 and "lower sample.n_pairs" in huge.blocked
    assert "sample.n_pairs stays 100000000000" in huge.message()


def test_run_all_widens_the_networks_where_more_pairs_are_not_allowed(workspace):
    """With sample.n_pairs at run.max_pairs and the networks still below train.fit_target,
    `pipeline run all` doubles train.hidden_units in params.yaml (that line alone), up to
    run.max_hidden_units, and trains again without planning again; the card has the new
    width, the next run grows nothing, and the pairs grow first where they still may."""
    from pipeline import grow

    rel = workspace.write_env(copy.deepcopy(TINY_2D))
    train = {"max_epochs": 2, "fit_target": 1.0, "hidden_units": 6}
    workspace.write_params(rel, sample={"n_pairs": 30}, train=train,
                           run={"max_pairs": 30, "max_hidden_units": 12})
    before = workspace.file("params.yaml").read_text().splitlines()
    proc = workspace.cli("run", "all", check=True)
    assert ("train.hidden_units 6 -> 12 in params.yaml (run.max_hidden_units 12), and the "
            "networks train again, wider") in proc.stderr
    after = workspace.file("params.yaml").read_text().splitlines()
    changed = [(a, b) for a, b in zip(before, after) if a != b]
    assert len(before) == len(after) and len(changed) == 1
    assert changed[0][1] == ("  hidden_units: 12  # grown from 6 by pipeline run all "
                             "(run.max_hidden_units)")
    runs = [ln.split("'")[1] for ln in proc.stdout.splitlines() if ln.startswith("Running stage")]
    assert runs[-2:] == ["train", "evaluate"] and runs.count("plan") == 1  # not planned again
    card = json.loads(workspace.file(paths.MODEL_CARD).read_text())
    assert card["architecture"]["hidden_units"] == 12
    assert card["training"]["clear_share"]["train"] < 1.0  # still short: the cap stops it
    again = workspace.cli("run", "all", check=True)
    assert "->" not in again.stderr and "Running stage" not in again.stdout
    assert grow.decide(workspace.path) is None  # both at their caps
    # the pairs first, while they may grow; then the width
    workspace.write_params(rel, sample={"n_pairs": 30}, train={**train, "hidden_units": 12},
                           run={"max_pairs": 60, "max_hidden_units": 48})
    more = grow.decide(workspace.path)
    assert (more.key, more.old, more.new) == ("sample.n_pairs", 30, 60)
    workspace.write_params(rel, sample={"n_pairs": 60}, train={**train, "hidden_units": 12},
                           run={"max_pairs": 60, "max_hidden_units": 48})
    more = grow.decide(workspace.path)
    assert (more.key, more.old, more.new, more.cap) == ("train.hidden_units", 12, 24, 48)
    assert more.cap_key == "run.max_hidden_units" and more.blocked is None
    assert "sample.n_pairs 60 grows no further (run.max_pairs 60)" in more.message()
    workspace.write_params(rel, sample={"n_pairs": 60}, train={**train, "hidden_units": 12},
                           run={"max_pairs": 0, "max_hidden_units": 48})  # pairs never grow
    more = grow.decide(workspace.path)
    assert (more.key, more.new) == ("train.hidden_units", 24)
    assert "sample.n_pairs 60 grows no further (run.max_pairs 0)" in more.message()


def test_growing_the_pairs_edits_params_files_of_every_shape(tmp_path):
    """set_n_pairs changes the value of sample.n_pairs alone, adds the key where the file
    leaves it to its default (in the block's own indent and line ending), and refuses,
    leaving the file as it was, a layout it cannot edit line by line."""
    from pipeline.errors import ParamsError
    from pipeline.grow import set_n_pairs
    from pipeline.params import load_params

    p = tmp_path / "params.yaml"
    p.write_text("env: e.yaml\nseed: 3\nsample:\n  n_pairs: 100   # ours\n  max_redraws: 5\n"
                 "train:\n  n_test: 4\n")
    set_n_pairs(p, 100, 200)
    set_n_pairs(p, 200, 400)  # the note keeps the first count
    assert p.read_text() == ("env: e.yaml\nseed: 3\nsample:\n  n_pairs: 400   # grown from 100 by "
                             "pipeline run all (run.max_pairs); ours\n  max_redraws: 5\n"
                             "train:\n  n_test: 4\n")
    p.write_bytes(b"\xef\xbb\xbfenv: e.yaml\r\nsample:\r\n    max_redraws: 5\r\n")  # BOM, CRLF, 4
    set_n_pairs(p, 1100, 2200)
    assert p.read_bytes() == (b"\xef\xbb\xbfenv: e.yaml\r\nsample:\r\n    n_pairs: 2200  # grown "
                              b"from 1100 by pipeline run all (run.max_pairs)\r\n    max_redraws: 5\r\n")
    p.write_text("env: e.yaml\ntrain:\n  n_test: 4")  # no sample section, no final newline
    set_n_pairs(p, 1100, 2200)
    assert load_params(p).sample.n_pairs == 2200 and load_params(p).train.n_test == 4
    for text in ("env: e.yaml\nsample: {n_pairs: 100}\n",  # inline
                 "env: e.yaml\nsample:\n  n_pairs:\n    100\n",  # the value on the next line
                 "env: e.yaml\nsample: &s\n  n_pairs: 100\n"):  # an anchor
        p.write_text(text)
        with pytest.raises(ParamsError, match="could not set sample.n_pairs to 200"):
            set_n_pairs(p, 100, 200)
        assert p.read_text() == text  # untouched
    # the width, the same way: its line alone, in its own section
    from pipeline.grow import set_param

    p.write_text("env: e.yaml\nsample:\n  n_pairs: 100\ntrain:\n  hidden_units: 30  # ours\n"
                 "  n_test: 4\n")
    set_param(p, "train.hidden_units", 30, 60, "run.max_hidden_units")
    assert p.read_text() == ("env: e.yaml\nsample:\n  n_pairs: 100\ntrain:\n  hidden_units: 60  "
                             "# grown from 30 by pipeline run all (run.max_hidden_units); ours\n"
                             "  n_test: 4\n")
    p.write_text("env: e.yaml\ntrain: {hidden_units: 30}\n")
    with pytest.raises(ParamsError, match="could not set train.hidden_units to 60 .*"
                                          "run.max_hidden_units: 0"):
        set_param(p, "train.hidden_units", 30, 60, "run.max_hidden_units")
    assert p.read_text() == "env: e.yaml\ntrain: {hidden_units: 30}\n"  # untouched
    p.write_text("env: e.yaml\ntrain:\n  n_test: 4\n")  # the width left to its default
    set_param(p, "train.hidden_units", 30, 60, "run.max_hidden_units")
    assert load_params(p).train.hidden_units == 60 and load_params(p).train.n_test == 4


def test_no_growth_where_the_depth_is_the_limit(tmp_path):
    """Where the dataset's own points at the chosen depth keep fewer paths clear than
    train.fit_target (auto capped by midpoints.max_depth, or a fixed depth) and recall already
    answers as many training pairs, more pairs or wider networks cannot help: no growth, and
    the warning names the depth (found by a user: max_depth 1 grew the pairs in vain)."""
    import pyarrow as pa

    from pipeline import artifacts as art
    from pipeline import grow
    from stages.train import underfit_note

    env = parse_env(copy.deepcopy(TINY_2D))

    def dataset(rule, ceiling):
        choice = {"rule": rule, "target": 0.995, "clearance": 0.5, "oracle_by_depth": {"1": 0.3},
                  "oracle_real_obstacles": ceiling}
        meta = art.make_metadata("midpoints", "midpoints", {}, env, 7,
                                 {"depth": 1, "networks": 1, "depth_choice": choice})
        (tmp_path / "data").mkdir(exist_ok=True)
        art.write_table(tmp_path / paths.MIDPOINTS, pa.table({"pair_id": pa.array([], pa.int64())}),
                        meta)

    from pipeline.training import depth_limit

    assert depth_limit(tmp_path, 0.84, 0.99) is None  # no dataset: nothing to say
    dataset("auto", 0.787)
    limit = depth_limit(tmp_path, 0.844, 0.99)
    assert "at depth 1 the dataset's own points keep only 78.7%" in limit
    assert "raise midpoints.max_depth" in limit
    assert depth_limit(tmp_path, 0.70, 0.99) is None  # below the ceiling: the fit, not the depth
    dataset("fixed", 0.787)
    assert "raise midpoints.depth" in depth_limit(tmp_path, 0.80, 0.99)
    dataset("auto", 0.995)
    assert depth_limit(tmp_path, 0.90, 0.99) is None  # the ceiling is above the target
    (tmp_path / "w").mkdir()
    ws = make_workspace(tmp_path / "w")  # and in a real run: a fixed depth 1 on TINY_2D
    rel = ws.write_env(copy.deepcopy(TINY_2D))
    over = {"midpoints": {"depth": 1}, "train": {"fit_target": 0.99}}
    ws.write_params(rel, **over, run={"max_pairs": 80})
    ws.cli("run", "all", check=True)  # (the pairs may grow first: below the ceiling, the fit)
    n = ws.params().sample.n_pairs
    ceiling = art.read_metadata(ws.file(paths.MIDPOINTS))["extra"]["depth_choice"]
    ceiling = ceiling["oracle_real_obstacles"]
    share = json.loads(ws.file(paths.MODEL_CARD).read_text())["training"]["clear_share"]["train"]
    assert ceiling < 0.99  # the layout bends: one point per path is too few
    assert share >= ceiling, (share, ceiling)  # (this run's numbers: 83.1% against 78.8%)
    ws.write_params(rel, **over, sample={"n_pairs": n}, run={"max_pairs": 4 * n})
    proc = ws.cli("run", "all", check=True)  # nothing is stale, and the pairs may grow: no
    assert f"sample.n_pairs stays {n}: the depth is the limit" in proc.stderr, proc.stderr
    assert "raise midpoints.depth" in proc.stderr and "Running stage" not in proc.stdout
    assert ws.params().sample.n_pairs == n
    note = underfit_note({"train": 0.844}, 0.99, 300, 600, 30, 60, limit)
    assert "the depth is the limit" in note and "doubles" not in note
    msg = grow.Growth(old=300, new=300, share=0.844, target=0.99, cap=600, blocked=limit,
                      depth_limited=True).message()
    assert "sample.n_pairs stays 300: the depth is the limit" in msg and "underfit" not in msg


def test_the_underfit_warning_names_the_growth_that_comes():
    """The train stage's warning says what `pipeline run all` will grow (the pairs while
    they may, then the width), or, with both at their caps, what the user can raise."""
    from stages.train import underfit_note

    clear = {"train": 0.95, "val": 0.9}
    assert underfit_note({"train": 0.995}, 0.99, 1100, 4400, 30, 60) is None
    pairs = underfit_note(clear, 0.99, 1100, 4400, 30, 60)
    assert "95.0% of the training pairs, 90.0% of the validation pairs" in pairs
    assert "`pipeline run all` doubles sample.n_pairs, up to run.max_pairs (4400)" in pairs
    width = underfit_note(clear, 0.99, 4400, 4400, 30, 60)
    assert ("sample.n_pairs (4400) grows no further (run.max_pairs 4400), so `pipeline run all` "
            "doubles train.hidden_units, up to run.max_hidden_units (60)") in width
    off = underfit_note(clear, 0.99, 1100, 0, 30, 0)  # no growth at all
    assert ("raise sample.n_pairs (1100) or train.hidden_units (30) yourself, or run.max_pairs "
            "or run.max_hidden_units above them") in off
    assert "doubles" not in off
