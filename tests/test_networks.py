"""Training and recall: gradients, determinism, the split, and the hierarchical order."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.nets import Adam, BatchedMLP, TrainConfig, forward_numpy, train_batched
from pipeline.recall import Model, level_plan
from pipeline.training import split_pairs


def test_hand_written_gradients_match_autograd():
    gen = torch.Generator().manual_seed(0)
    model = BatchedMLP(3, 4, 2, hidden_layers=3, hidden_units=7, generator=gen)
    x = torch.randn(3, 11, 4, generator=gen)
    y = torch.randn(3, 11, 2, generator=gen)
    params = [p.clone().requires_grad_(True) for p in model.params]
    h = x
    for i in range(model.n_layers):
        h = torch.baddbmm(params[2 * i + 1], h, params[2 * i])
        if i < model.n_layers - 1:
            h = torch.relu(h)
    loss = ((h - y) ** 2).mean(dim=(1, 2)).sum()
    loss.backward()
    pred, acts = model.forward(x, keep=True)
    model.backward(acts, (pred - y) * (2.0 / (11 * 2)))
    for p, g in zip(params, model.grads):
        assert torch.allclose(p.grad, g, atol=1e-6)


def _toy(k=3, n=120, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (k, n, 4)).astype(np.float32)
    y = np.stack([(x[j, :, :2] + x[j, :, 2:]) / 2 + 0.1 * np.sin(3 * x[j, :, :2]) for j in range(k)])
    return x, y.astype(np.float32)


def _adam_run(step, grad, n, offset=0, steps=200):
    """A fixed gradient sequence into grad[offset:offset + n], and the cosine decay's changing
    rate, ``step(lr)`` after each."""
    gen = torch.Generator().manual_seed(2)
    for i in range(steps):
        grad[offset:offset + n] = torch.randn(n, generator=gen)
        step(1e-3 * (1 - i / steps))


def test_adam_is_torchs_fused_adam_and_close_to_the_plain_one():
    from pipeline.nets import ADAM_ALIGN

    gen = torch.Generator().manual_seed(3)
    start = torch.randn(512, generator=gen)
    flat, grad = start.clone(), torch.zeros(512)
    fused, plain = torch.nn.Parameter(start.clone()), torch.nn.Parameter(start.clone())
    t_fused = torch.optim.Adam([fused], lr=1e-3, fused=True)
    t_plain = torch.optim.Adam([plain], lr=1e-3)
    ours = Adam(flat, grad, 1e-3)
    for i in range(200):
        lr = 1e-3 * (1 - i / 200)
        g = torch.randn(512, generator=gen)
        grad.copy_(g)
        fused.grad, plain.grad = g.clone(), g.clone()
        for opt in (t_fused, t_plain):
            opt.param_groups[0]["lr"] = lr
            opt.step()
        ours.step(lr)
    assert torch.equal(flat, fused.detach())  # the same kernel, the same bytes
    assert torch.equal(ours.v, t_fused.state[fused]["exp_avg_sq"])
    assert not torch.equal(flat, start)  # the steps moved every byte-compared parameter
    # torch's plain (for-each) Adam rounds differently on some CPUs and not on others (equal
    # bytes on an AVX-512 machine, not on the machine this test was written on): only close
    assert torch.allclose(flat, plain.detach(), atol=1e-6, rtol=1e-5)
    with pytest.raises(ValueError, match="multiple of"):
        Adam(torch.zeros(ADAM_ALIGN + 3), torch.zeros(ADAM_ALIGN + 3), 1e-3)


def test_padded_adam_gives_a_parameter_the_same_bytes_wherever_it_sits():
    """The training groups put a network's parameters at other places of other buffers; the
    padding keeps every parameter on the kernel's vector path, so its bytes stay its own."""
    from pipeline.nets import ADAM_ALIGN

    n = 127  # parameters of interest, at offset 0 of one buffer and 37 of another
    start = torch.randn(n, generator=torch.Generator().manual_seed(0))
    out = []
    for offset, size in ((0, ADAM_ALIGN * 2), (37, ADAM_ALIGN * 3)):
        flat, grad = torch.zeros(size), torch.zeros(size)
        flat[offset:offset + n] = start
        _adam_run(Adam(flat, grad, 1e-3).step, grad, n, offset=offset)
        out.append(flat[offset:offset + n].clone())
        assert not flat[:offset].any() and not flat[offset + n:].any()  # the padding stays zero
    assert torch.equal(out[0], out[1])
    # unpadded, the same parameters end the buffer: its last 7 (AVX2's 8-float vectors) or
    # 15 (AVX-512's 16) take the scalar path
    raw, grad = start.clone(), torch.zeros(n)
    m, v, steps = torch.zeros(n), torch.zeros(n), torch.zeros(())

    def step(lr):
        steps.add_(1)
        torch._fused_adam_([raw], [grad], [m], [v], [], [steps], lr=lr, beta1=0.9, beta2=0.999,
                           weight_decay=0.0, eps=1e-8, amsgrad=False, maximize=False)

    _adam_run(step, grad, n)
    assert torch.equal(raw[:112], out[0][:112])  # whole vectors of either width: the same bytes
    assert torch.allclose(raw[112:], out[0][112:], atol=1e-6)
    assert not torch.equal(raw[112:], out[0][112:])  # the tail's rounding differs: why the padding


def test_training_keeps_adams_moments_out_of_subnormals():
    """Subnormal floats cost the CPU a hundred times more; training flushes them to zero."""
    x, y = _toy(k=1, n=60)
    cfg = TrainConfig(hidden_layers=2, hidden_units=8, batch_size=20, lr=3e-3, max_epochs=2, seed=1)
    seen = []
    real_step = Adam.step

    def step(self, lr=None):
        self.grad[: len(self.grad) // 2] = 1e-19  # (1 - beta2) g^2 = 1e-41: subnormal, unflushed
        real_step(self, lr)
        seen.append(self.v.clone())

    def subnormal(v):
        return int(((v != 0) & (v.abs() < 1.1754944e-38)).sum())  # below float32's smallest normal

    Adam.step = step
    try:
        train_batched(x[:, :40], y[:, :40], x[:, 40:], y[:, 40:], cfg)
        assert len(seen) == 4 and subnormal(torch.cat(seen)) == 0
        seen.clear()
        outside = Adam(torch.zeros(64), torch.zeros(64), 1e-3)  # the same step, no flushing
        outside.step()
        assert subnormal(seen[0]) == 32  # (the check can fail)
    finally:
        Adam.step = real_step


def test_training_is_deterministic_and_learns():
    x, y = _toy()
    cfg = TrainConfig(hidden_layers=2, hidden_units=16, batch_size=20, lr=3e-3, max_epochs=40, seed=5)
    m1, c1, _ = train_batched(x[:, :100], y[:, :100], x[:, 100:], y[:, 100:], cfg)
    m2, c2, _ = train_batched(x[:, :100], y[:, :100], x[:, 100:], y[:, 100:], cfg)
    assert torch.equal(m1.flat, m2.flat)
    assert c1 == c2
    assert np.mean(c1["val"][-1]) < 0.2 * np.mean(c1["val"][0])
    cfg.seed = 6
    m3, _, _ = train_batched(x[:, :100], y[:, :100], x[:, 100:], y[:, 100:], cfg)
    assert not torch.equal(m1.flat, m3.flat)


def test_networks_trained_together_do_not_interact():
    """K networks trained as one batched model are K independent trainings: changing the
    data of one network leaves every other network's weights bit-identical."""
    x, y = _toy(k=3)
    cfg = TrainConfig(hidden_layers=2, hidden_units=8, batch_size=30, lr=1e-2, max_epochs=5, seed=9)
    a, _, _ = train_batched(x, y, None, None, cfg)
    y2 = y.copy()
    y2[1] = -y2[1] + 0.3
    b, _, _ = train_batched(x, y2, None, None, cfg)
    for pa_, pb in zip(a.params, b.params):
        assert torch.equal(pa_[0], pb[0]) and torch.equal(pa_[2], pb[2])
        assert not torch.equal(pa_[1], pb[1])


def test_each_network_keeps_its_best_validation_epoch():
    x, y = _toy()
    cfg = TrainConfig(hidden_layers=2, hidden_units=16, batch_size=20, lr=3e-2, max_epochs=200,
                      patience=5, seed=1)
    model, curves, info = train_batched(x[:, :100], y[:, :100], x[:, 100:], y[:, 100:], cfg)
    val = np.asarray(curves["val"])
    assert info["best_epochs"] == (np.argmin(val, axis=0) + 1).tolist()
    assert info["epochs_run"] < 200  # patience stopped it
    pred = forward_numpy(model.numpy_layers(), x[:, 100:])
    per_net = np.mean((pred - y[:, 100:]) ** 2, axis=(1, 2))
    assert np.allclose(per_net, val.min(axis=0), rtol=1e-4)


def test_split_is_deterministic_disjoint_and_complete():
    ids = np.arange(0, 300, 3)
    tr, va, te = split_pairs(ids, 10, 0.1, seed=4)
    assert len(te) == 10 and len(va) == 9 and len(tr) == 81
    assert not (set(tr) & set(te)) and not (set(va) & set(te)) and not (set(tr) & set(va))
    assert set(tr) | set(va) | set(te) == set(ids)
    again = split_pairs(ids[::-1], 10, 0.1, seed=4)
    assert all(np.array_equal(a, b) for a, b in zip((tr, va, te), again))
    assert not np.array_equal(split_pairs(ids, 10, 0.1, seed=5)[2], te)


def _random_model(depth, dim, seed=0):
    rng = np.random.default_rng(seed)
    k = 2**depth - 1
    sizes = [2 * dim, 9, 9, dim]
    layers = [(rng.normal(0, 0.6, (k, a, b)).astype(np.float32), rng.normal(0, 0.2, (k, b)).astype(np.float32))
              for a, b in zip(sizes, sizes[1:])]
    low = np.full(dim, -2.0)
    high = np.full(dim, 3.0)
    return Model(depth, dim, low, high, layers, card={})


def _reference_recall(model, s, g):
    """The paper's procedure written out: N1(s, g) -> a, N2(s, a) -> b1, N3(a, g) -> b2, ..."""
    c, h = (model.low + model.high) / 2, (model.high - model.low) / 2
    m = 2**model.depth
    pts = {0: (s - c) / h, m: (g - c) / h}

    def net(k, a, b):
        x = np.concatenate([a, b])[None, None, :]
        one = [(w[k - 1:k], b_[k - 1:k]) for w, b_ in model.layers]
        return (a + b) / 2 + forward_numpy(one, x)[0, 0]  # an offset from the chord's middle

    def fill(k, lo, hi):
        if hi - lo < 2:
            return
        mid = (lo + hi) // 2
        pts[mid] = net(k, pts[lo], pts[hi])
        fill(2 * k, lo, mid)
        fill(2 * k + 1, mid, hi)

    fill(1, 0, m)
    return np.stack([pts[i] for i in range(m + 1)]) * h + c


@pytest.mark.parametrize("depth, dim", [(1, 2), (2, 2), (3, 2), (2, 3), (4, 3)])
def test_recall_shape_and_hierarchical_order(depth, dim):
    model = _random_model(depth, dim)
    rng = np.random.default_rng(1)
    s = rng.uniform(-2, 3, (37, dim))
    g = rng.uniform(-2, 3, (37, dim))
    batch = model.recall(s, g, chunk=8)
    assert batch.shape == (37, 2**depth + 1, dim)
    for i in range(37):
        ref = _reference_recall(model, s[i], g[i])
        assert np.allclose(batch[i], ref, atol=1e-4)
        assert np.allclose(model.recall_one(s[i], g[i]), ref, atol=1e-4)
    assert np.allclose(batch[:, 0], s, atol=1e-5) and np.allclose(batch[:, -1], g, atol=1e-5)


def test_level_plan_indices():
    plan = level_plan(2)
    assert [p[0].tolist() for p in plan] == [[1], [2, 3]]
    assert [(p[1].tolist(), p[2].tolist(), p[3].tolist()) for p in plan] == [
        ([0], [4], [2]), ([0, 2], [2, 4], [1, 3])]


def test_experts_and_shared_networks_train_apart_in_threads_with_the_same_bytes():
    """With experts over the top node only, the experts' networks and the shared deeper ones
    are two trainings: run side by side in two threads or one after the other, the bytes are
    the same; the shared networks are a plain regression of their own (the same weights as
    training them alone with their seed), and the experts' part never sees them."""
    import dataclasses

    from pipeline.nets import SHARED_SEED_OFFSET

    x, y = _toy(k=3, n=160)
    cfg = TrainConfig(hidden_layers=2, hidden_units=8, batch_size=20, lr=1e-2, max_epochs=8,
                      seed=3, experts=2, expert_nodes=1)
    init = (np.arange(140) % 2)
    args = (x[:, :140], y[:, :140], x[:, 140:], y[:, 140:], cfg, init)
    one, c1, i1 = train_batched(*args, threads=1)
    two, c2, i2 = train_batched(*args, threads=2)
    assert torch.equal(one.flat, two.flat) and c1 == c2 and i1["best_epochs"] == i2["best_epochs"]
    assert one.k == 2 * 1 + 2 and len(c1["val"][0]) == 4  # 2 experts x node 1, then nodes 2, 3
    alone, _, _ = train_batched(x[1:, :140], y[1:, :140], x[1:, 140:], y[1:, 140:],
                                dataclasses.replace(cfg, experts=1, expert_nodes=0,
                                                    seed=cfg.seed + SHARED_SEED_OFFSET))
    for p, q in zip(one.params, alone.params):
        assert torch.equal(p[2:], q)
    y2 = y.copy()
    y2[2] = -y2[2]  # other targets for a shared network: the experts' weights do not move
    other, _, _ = train_batched(x[:, :140], y2[:, :140], x[:, 140:], y2[:, 140:], cfg, init)
    for p, q in zip(one.params, other.params):
        assert torch.equal(p[:3], q[:3]) and not torch.equal(p[3], q[3])


@pytest.mark.parametrize("on_mean", [False, True])
def test_parts_stop_together_by_one_patience_rule_over_all_networks(on_mean):
    """The experts' part and the shared part advance in lockstep and stop at the same epoch,
    decided over all networks as for one batched model: recomputed here from the curves."""
    x, y = _toy(k=3, n=160)
    cfg = TrainConfig(hidden_layers=2, hidden_units=16, batch_size=20, lr=3e-2, max_epochs=200,
                      patience=4, patience_on_mean=on_mean, seed=1, experts=2, expert_nodes=1)
    init = np.arange(140) % 2
    args = (x[:, :140], y[:, :140], x[:, 140:], y[:, 140:], cfg, init)
    model, curves, info = train_batched(*args, threads=2)
    other, curves1, info1 = train_batched(*args, threads=1)
    assert torch.equal(model.flat, other.flat) and curves == curves1
    val = np.asarray(curves["val"])  # (epochs, 4 networks), every part's rows of every epoch
    assert val.shape == (info["epochs_run"], 4)
    best = np.minimum.accumulate(val, axis=0)
    since, best_mean, expected = 0, np.inf, cfg.max_epochs
    for e in range(len(val)):
        if on_mean:
            gain = best[e].mean() < best_mean * (1 - 1e-3)
            best_mean = best[e].mean() if gain else best_mean
        else:
            gain = e == 0 or bool((val[e] < best[e - 1]).any())
        since = 0 if gain else since + 1
        if since >= cfg.patience:
            expected = e + 1
            break
    assert info["epochs_run"] == expected < cfg.max_epochs


def _toy_routes(m=7, n=90, r=3, seed=2):
    """Per-node tables (M, N, 4) -> (M, N, 2) of every route of every pair, as the train stage
    builds them: route 0 always valid, N1's inputs (start, goal) the same on every route."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (r, m, n, 4)).astype(np.float32)
    x[:, 0] = x[0, 0]
    y = (0.3 * np.sin(2 * x[..., :2] + x[..., 2:]) + rng.normal(0, 0.05, (r, m, n, 2))).astype(np.float32)
    valid = rng.uniform(size=(r, n)) < 0.6
    valid[0] = True
    x[~np.broadcast_to(valid[:, None, :], (r, m, n))] = 0.0  # no such route: zeros, as stored
    return x, y, valid


def test_route_table_errors_are_those_of_a_forward_pass_over_every_route():
    """The experts' route errors from the valid rows alone (N1 once per pair) are, to the bit,
    those of a forward pass over every route of every pair; invalid routes are inf."""
    from pipeline.nets import _RouteTable, network_layout

    xr, yr, valid = _toy_routes()
    node, expert = network_layout(7, 3, 3)
    gen = torch.Generator().manual_seed(0)
    model = BatchedMLP(len(node), 4, 2, 2, 8, generator=gen)
    xt, yt = torch.as_tensor(xr[:, node]), torch.as_tensor(yr[:, node])
    expert_t, vt = torch.as_tensor(expert), torch.as_tensor(valid)
    table = _RouteTable(xt, yt, vt, expert_t)
    assert table.once.tolist() == [0, 3, 6]  # every expert's N1
    got = table.errors(model, 3)
    own = np.flatnonzero(expert >= 0)
    full = torch.stack([((model.forward(xt[q]) - yt[q]) ** 2).mean(dim=2) for q in range(3)])
    want = torch.stack([full[:, own][:, expert[own] == j].sum(dim=1) for j in range(3)], dim=0)
    want = torch.where(vt[None], want, torch.full_like(want, np.inf))
    assert got.shape == (3, 3, 90) and torch.equal(got, want)


@pytest.mark.parametrize("threads", [1, 2])
def test_training_groups_change_the_time_not_the_numbers(monkeypatch, threads):
    """With routes the experts are independent, so the networks may train in any grouping
    (each network with its own training's initial weights and mini-batch order): one batched
    model or two, one thread or two, the weights, curves and info are the same bytes."""
    from pipeline import nets

    monkeypatch.setattr(nets, "SPLIT_MIN_NETWORKS", 0)  # toy sizes: split them all the same

    xr, yr, valid = _toy_routes()
    vx, vy, vv = _toy_routes(n=30, seed=5)
    pick = np.zeros((3, 90), dtype=np.int64)
    pick[1] = np.where(valid[1], 1, 0)
    pick[2] = np.where(valid[2], 2, 0)
    cfg = TrainConfig(hidden_layers=2, hidden_units=8, batch_size=20, lr=1e-2, max_epochs=12,
                      seed=6, experts=3, expert_nodes=3, repick_every=5)
    args = (xr[0], yr[0], vx[0], vy[0], cfg, np.arange(90) % 3)
    kw = dict(routes=(xr, yr, valid, pick), val_routes=(vx, vy, vv))
    results = {}
    for groups in (1, 2, 3):
        monkeypatch.setattr(nets, "GROUPS", groups)
        gs = nets._groups(xr[0], yr[0], cfg, np.arange(90) % 3, None, kw["routes"])
        assert len(gs) == groups
        for g in gs:  # whole experts: an expert's networks are in one group
            for e in set(g.expert.tolist()) - {-1}:
                assert (g.expert == e).sum() == 3
        results[groups] = train_batched(*args, **kw, threads=threads)
    (m1, c1, i1) = results[1]
    for m, c, i in (results[2], results[3]):
        assert torch.equal(m.flat, m1.flat) and c == c1 and i == {**i1, "train_seconds": i["train_seconds"]}
    assert sum(i1["expert_pairs"]) == 90 and len(c1["val"][0]) == 3 * 3 + 4
    # the two trainings on their own: the experts' top nodes (seed), the shared nodes (seed + 2)
    import dataclasses

    top = (xr[:, :3], yr[:, :3], valid, pick)
    experts, _, _ = train_batched(xr[0, :3], yr[0, :3], vx[0, :3], vy[0, :3], cfg, np.arange(90) % 3,
                                  routes=top, val_routes=(vx[:, :3], vy[:, :3], vv))
    shared, _, _ = train_batched(xr[0, 3:], yr[0, 3:], vx[0, 3:], vy[0, 3:],
                                 dataclasses.replace(cfg, experts=1, expert_nodes=0,
                                                     seed=cfg.seed + nets.SHARED_SEED_OFFSET))
    for p, a, b in zip(m1.params, experts.params, shared.params):
        assert torch.equal(p[:9], a) and torch.equal(p[9:], b)


@pytest.mark.parametrize("threads", [1, 2])
def test_constant_networks_stay_zero_and_leave_every_other_network_the_same_bytes(monkeypatch,
                                                                               threads):
    """A shared node whose target is 0 on every training pair (the paths run straight through
    it) gets an all-zero network, never trained: it outputs exactly 0, best epoch 0, the same
    losses every epoch; every other network keeps the bytes of the training that trains it
    too (each network's arithmetic is its own), whatever the grouping.  An expert's node is
    never made constant, and a warm start revives a network that was constant and is no
    longer from its own initial weights."""
    import dataclasses

    from pipeline import nets
    from pipeline.training import constant_nodes, train_at_best, val_at_best

    monkeypatch.setattr(nets, "SPLIT_MIN_NETWORKS", 0)  # toy sizes: two groups
    xr, yr, valid = _toy_routes()
    vx, vy, vv = _toy_routes(n=30, seed=5)
    for y in (yr, vy):
        y[:, 5] = 0.0  # node 6 (heap order): the chord's middle on every pair
    pick = np.zeros((3, 90), dtype=np.int64)
    cfg = TrainConfig(hidden_layers=2, hidden_units=8, batch_size=20, lr=1e-2, max_epochs=6,
                      seed=6, experts=3, expert_nodes=3)
    mid = (xr[0, ..., :2] + xr[0, ..., 2:]) / 2  # the toy's targets are offsets from it
    assert constant_nodes(xr[0], yr[0] + mid, np.arange(90)) == (5,)
    args = (xr[0], yr[0], vx[0], vy[0])
    kw = dict(routes=(xr, yr, valid, pick), val_routes=(vx, vy, vv), threads=threads)
    plain, c0, i0 = train_batched(*args, cfg, np.arange(90) % 3, **kw)
    fixed_cfg = dataclasses.replace(cfg, constant=(5, 1))  # node 2 is an expert's: trained
    model, curves, info = train_batched(*args, fixed_cfg, np.arange(90) % 3, **kw)
    net = 3 * 3 + 5 - 3  # network_layout: the experts' 9 networks, then nodes 4..7
    assert info["constant_networks"] == [net]
    rows, rows0 = nets._per_net(model), nets._per_net(plain)
    assert not rows[net].any() and rows0[net].any()
    others = [j for j in range(model.k) if j != net]
    assert torch.equal(rows[others], rows0[others])
    assert info["best_epochs"][net] == 0 and i0["best_epochs"][net] >= 1
    assert [b for j, b in enumerate(info["best_epochs"]) if j != net] == \
        [b for j, b in enumerate(i0["best_epochs"]) if j != net]
    for e in range(len(curves["epoch"])):
        assert curves["train"][e][net] == 0.0 and curves["val"][e][net] == 0.0
        assert [v for j, v in enumerate(curves["val"][e]) if j != net] == \
            [v for j, v in enumerate(c0["val"][e]) if j != net]
    assert val_at_best(curves, info, net, 0) == 0.0 == train_at_best(curves, info, net, 0)
    out = model.forward(torch.as_tensor(xr[0][np.r_[np.tile(np.arange(3), 3), 3:7]]))
    assert not out[net].any()  # exactly the middle of its two inputs
    # the node's paths bend after an edit: a warm start trains it again from its own initial
    # weights (from all zero no gradient would reach its hidden layers), so it ends as a
    # cold start's network does (a shared network's draws are its own training's)
    yr2, vy2 = yr.copy(), vy.copy()
    yr2[:, 5], vy2[:, 5] = yr[:, 4], vy[:, 4]
    kw2 = dict(routes=(xr, yr2, valid, pick), val_routes=(vx, vy2, vv), threads=threads)
    warm, _, wi = train_batched(xr[0], yr2[0], vx[0], vy2[0], cfg, init_flat=model.flat.numpy(),
                                **kw2)
    cold, _, _ = train_batched(xr[0], yr2[0], vx[0], vy2[0], cfg, np.arange(90) % 3, **kw2)
    assert wi["constant_networks"] == [] and nets._per_net(warm)[net].any()
    assert torch.equal(nets._per_net(warm)[net], nets._per_net(cold)[net])


def test_few_networks_train_as_one_model():
    """Small trainings are all per-step overhead, and two threads only contend for the GIL:
    below SPLIT_MIN_NETWORKS networks the training is one batched model (the grouping
    never changes the bytes, the test above)."""
    from pipeline import nets

    rng = np.random.default_rng(0)
    for k, want in ((3, 1), (nets.SPLIT_MIN_NETWORKS - 1, 1), (nets.SPLIT_MIN_NETWORKS, 2), (28, 2)):
        x = rng.uniform(-1, 1, (k, 40, 4)).astype(np.float32)
        gs = nets._groups(x, x[:, :, :2], TrainConfig(hidden_layers=1, hidden_units=4), None, None,
                          None)
        assert len(gs) == want and sorted(np.concatenate([g.nets for g in gs]).tolist()) == list(range(k))


def test_groups_keep_coupled_experts_together_and_stop_as_one_model(monkeypatch):
    """Where validation judges each expert on the pairs it wins among all experts (routes
    without validation routes), or ``cover`` weighs pairs by the winner, the experts stay
    in one group; winner-takes-all without routes splits them and exchanges each epoch's
    winners; a patience rule on the mean stops every grouping at the same epoch, with the
    same bytes."""
    import dataclasses

    from pipeline import nets

    monkeypatch.setattr(nets, "SPLIT_MIN_NETWORKS", 0)  # toy sizes: split them all the same

    xr, yr, valid = _toy_routes()
    vx, vy, vv = _toy_routes(n=30, seed=5)
    pick = np.zeros((3, 90), dtype=np.int64)
    cfg = TrainConfig(hidden_layers=2, hidden_units=8, batch_size=20, lr=3e-2, max_epochs=60,
                      seed=6, experts=3, expert_nodes=3, repick_every=5, patience=3,
                      patience_on_mean=True)
    routes = (xr, yr, valid, pick)
    for judged_alone, c, together in ((False, cfg, True), (True, dataclasses.replace(cfg, cover=0.5), True),
                                      (True, cfg, False)):
        gs = nets._groups(xr[0], yr[0], c, np.arange(90) % 3, None, routes, judged_alone)
        holders = [g for g in gs if (g.expert >= 0).any()]
        assert (len(holders) == 1) == together
    gs = nets._groups(xr[0], yr[0], cfg, np.arange(90) % 3, None, None, False)
    assert all(g.exchange for g in gs) and sum((g.expert >= 0).any() for g in gs) == 2
    for kw in (dict(routes=routes), dict(routes=routes, val_routes=(vx, vy, vv)), dict()):
        out = {}
        for groups in (1, 2):
            monkeypatch.setattr(nets, "GROUPS", groups)
            out[groups] = train_batched(xr[0], yr[0], vx[0], vy[0], cfg, np.arange(90) % 3,
                                        **kw, threads=2)
        (m1, c1, i1), (m2, c2, i2) = out[1], out[2]
        assert torch.equal(m1.flat, m2.flat) and c1 == c2
        assert i1["epochs_run"] == i2["epochs_run"] < cfg.max_epochs  # patience stopped both
