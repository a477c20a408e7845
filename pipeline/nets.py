"""The networks N_k and their training.

All 2^d - 1 networks of the hierarchy train *together* as one batched model:
every layer is a stack of K weight matrices applied with one ``baddbmm``.
The parameters of different networks are disjoint and Adam is element-wise,
so this is exactly K separate trainings that share a mini-batch order, at
the per-step cost of one.  At this size a step's cost is framework overhead,
not arithmetic (FINDINGS.md), so batching the networks is the main speed-up.

Training is teacher-forced as in the paper (eq. 6-11): network k learns from
the *true* endpoints of its interval, not from its parents' recalls.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class TrainConfig:
    hidden_layers: int = 4
    hidden_units: int = 30
    batch_size: int = 50
    lr: float = 3e-3
    max_epochs: int = 300
    patience: int = 0
    lr_decay: bool = True
    seed: int = 1
    experts: int = 1          # K hierarchies trained winner-takes-all (1: plain regression)
    expert_nodes: int = 0     # nodes 1..E (heap order) have K copies; deeper ones one, shared
    relax: float = 0.05       # share of each pair's weight spread over the losing experts
    cover: float = 1.0        # with routes: a losing expert's weight on a pair (the winner's: 1)
    repick_every: int = 5     # with routes: epochs between re-choosing each expert's routes (a
                              # pass over every route of every pair costs R forward epochs)
    patience_on_mean: bool = False  # patience counts epochs without a 0.1% gain of the mean
                                    # validation loss (a warm start), not of any one network


class BatchedMLP:
    """K independent MLPs (in -> hidden x L -> out, ReLU) evaluated as one.

    All weights and biases live in one flat tensor (views per layer), so Adam
    updates every parameter of every network with a handful of element-wise
    ops.  Gradients are computed by hand (:meth:`backward`), which costs a
    third of autograd's per-step overhead at this size; a test checks them
    against autograd.
    """

    def __init__(self, k: int, n_in: int, n_out: int, hidden_layers: int, hidden_units: int,
                 generator: torch.Generator | None = None):
        self.sizes = [n_in] + [hidden_units] * hidden_layers + [n_out]
        self.k = k
        self.shapes = []
        for a, b in zip(self.sizes, self.sizes[1:]):
            self.shapes += [(k, a, b), (k, 1, b)]
        n = sum(math.prod(s) for s in self.shapes)
        self.flat = torch.empty(n)
        self.grad = torch.zeros(n)
        self.params = self._views(self.flat)
        self.grads = self._views(self.grad)
        for i, (a, _b) in enumerate(zip(self.sizes, self.sizes[1:])):
            bound = 1.0 / math.sqrt(a)  # torch.nn.Linear's init, per network
            for t in self.params[2 * i:2 * i + 2]:
                t.uniform_(-bound, bound, generator=generator)

    def _views(self, buf):
        out, o = [], 0
        for s in self.shapes:
            n = math.prod(s)
            out.append(buf[o:o + n].view(s))
            o += n
        return out

    @property
    def n_layers(self) -> int:
        return len(self.shapes) // 2

    def forward(self, x, keep: bool = False):
        """x: (K, B, n_in) -> (K, B, n_out); with ``keep``, also every layer's output."""
        acts = [x]
        last = self.n_layers - 1
        for i in range(self.n_layers):
            x = torch.baddbmm(self.params[2 * i + 1], x, self.params[2 * i])
            if i < last:
                x = torch.relu(x)
            if keep:
                acts.append(x)
        return (x, acts) if keep else x

    def backward(self, acts, dout) -> None:
        """Write d(loss)/d(params) into ``self.grad`` given d(loss)/d(output)."""
        d = dout
        for i in reversed(range(self.n_layers)):
            torch.bmm(acts[i].transpose(1, 2), d, out=self.grads[2 * i])
            torch.sum(d, dim=1, keepdim=True, out=self.grads[2 * i + 1])
            if i > 0:
                d = torch.bmm(d, self.params[2 * i].transpose(1, 2))
                d.mul_(acts[i] > 0)

    def forward_np(self, x: np.ndarray) -> np.ndarray:
        """Forward on a numpy array (K, B, in) -> (K, B, out), no gradients."""
        with torch.no_grad():
            return self.forward(torch.as_tensor(x, dtype=torch.float32)).numpy()

    def numpy_layers(self):
        return [(self.params[2 * i].numpy().copy(), self.params[2 * i + 1].numpy()[:, 0, :].copy())
                for i in range(self.n_layers)]

    def state_dict(self) -> dict:
        out = {}
        for i in range(self.n_layers):
            out[f"layers.{i}.weight"] = self.params[2 * i].clone()
            out[f"layers.{i}.bias"] = self.params[2 * i + 1][:, 0, :].clone()
        return out


class Adam:
    """Adam (Kingma & Ba) on one flat parameter tensor; the update of torch.optim.Adam, except
    that the second moment is kept >= 1e-30.

    The floor keeps the moments of rarely-updated weights (dead ReLU units) from decaying
    into subnormal floats, which the CPU handles a hundred times slower: measured here,
    it halves the optimiser's time (6.9 -> 3.3 s of a 32 s training).  Its effect on the
    step is below float precision: sqrt(1e-30) = 1e-15, against eps = 1e-8.
    """

    def __init__(self, flat, grad, lr, betas=(0.9, 0.999), eps=1e-8):
        self.flat, self.grad = flat, grad
        self.lr, self.b1, self.b2, self.eps = lr, betas[0], betas[1], eps
        self.m = torch.zeros_like(flat)
        self.v = torch.zeros_like(flat)
        self.t = 0

    def step(self, lr: float | None = None) -> None:
        self.t += 1
        lr = self.lr if lr is None else lr
        self.m.mul_(self.b1).add_(self.grad, alpha=1 - self.b1)
        self.v.mul_(self.b2).addcmul_(self.grad, self.grad, value=1 - self.b2).clamp_min_(1e-30)
        denom = (self.v / (1 - self.b2 ** self.t)).sqrt_().add_(self.eps)
        self.flat.addcdiv_(self.m, denom, value=-lr / (1 - self.b1 ** self.t))


def train_batched(x_train, y_train, x_val, y_val, cfg: TrainConfig, assign_init=None, init_flat=None,
                  routes=None, val_routes=None, threads: int = 1):
    """Train K networks on (K, N, in) -> (K, N, out) arrays (already normalised).

    Returns (model, curves, info): curves holds per-epoch train and validation
    MSE per network; each network's returned weights are those of its epoch of
    lowest validation loss (the last epoch if there is no validation set), so
    the epoch count is chosen by validation loss, per network.

    With experts over only the top nodes, the experts' networks and the shared deeper
    ones are two independent trainings (:func:`_parts`), each with its own seed; with
    ``threads`` >= 2 they run side by side in two threads (torch releases the GIL in its
    kernels).  They advance one epoch at a time in lockstep, and one rule, on all networks'
    validation losses, decides when to stop (:func:`_lockstep`), so patience means what it
    means for one piece.  Either way each part runs the same operations in the same order,
    so the result never depends on ``threads``.
    """
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matrices: one thread is faster, and results never depend on it
    torch.set_flush_denormal(True)  # Adam's tiny second moments: denormals are slow
    try:
        with torch.no_grad():
            parts = _parts(x_train, y_train, x_val, y_val, cfg, assign_init, init_flat, routes,
                           val_routes)
            if parts is None:
                parts = [(x_train, y_train, x_val, y_val, cfg, assign_init, init_flat, routes,
                          val_routes)]
            t0 = time.perf_counter()
            done = _lockstep([_epochs(*a) for a in parts], cfg, threads)
            if len(done) == 1:
                return done[0]
            return _merge(*done, time.perf_counter() - t0)
    finally:
        torch.set_num_threads(prev_threads)
        torch.set_flush_denormal(False)


def _thread_setup() -> None:
    """A training thread's own state: flushing denormals is a per-thread CPU flag, and
    torch's gradient mode is per thread too."""
    torch.set_flush_denormal(True)
    torch.set_grad_enabled(False)


def _advance(gen, stop):
    """One step of an :func:`_epochs` generator: (finished, its yield or its result)."""
    try:
        return False, gen.send(stop)
    except StopIteration as end:
        return True, end.value


def _lockstep(gens, cfg, threads):
    """Run :func:`_epochs` generators (every part of one training) an epoch at a time, all
    together, and stop them together by one patience rule over all their networks (as
    if they were one batched model): with ``cfg.patience_on_mean``, after ``patience``
    epochs without a 0.1% gain of the mean of every network's best validation loss;
    otherwise after ``patience`` epochs in which no network improved.  Returns each
    part's (model, curves, info)."""
    pool = None
    if threads >= 2 and len(gens) > 1:
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(len(gens) - 1, initializer=_thread_setup)
    try:
        def step(stop):
            if pool is None:
                return [_advance(g, stop) for g in gens]
            futures = [pool.submit(_advance, g, stop) for g in gens[1:]]
            return [_advance(gens[0], stop)] + [f.result() for f in futures]

        out = step(None)  # set-up: each part's best validation losses before any epoch
        best = [v for _, (v, _) in out]
        best_mean = float(torch.cat(best).mean()) if best[0] is not None else math.inf
        since_best = 0
        stop = False
        while True:
            out = step(stop)
            if all(fin for fin, _ in out):
                return [r for _, r in out]
            best = [r[0] for _, r in out]
            improved = any(r[1] for _, r in out)
            if best[0] is None:  # no validation set: nothing to be patient about
                continue
            if cfg.patience_on_mean:
                mean_val = float(torch.cat(best).mean())
                if mean_val < best_mean * (1 - 1e-3):
                    best_mean, since_best = mean_val, 0
                else:
                    since_best += 1
            else:
                since_best = 0 if improved else since_best + 1
            stop = bool(cfg.patience) and since_best >= cfg.patience
    finally:
        if pool is not None:
            pool.shutdown()


SHARED_SEED_OFFSET = 2  # the shared networks' own seed: cfg.seed + 2 (the gate has cfg.seed + 1)


def _parts(x_train, y_train, x_val, y_val, cfg, assign_init, init_flat, routes, val_routes):
    """The arguments of two independent :func:`_epochs` trainings, the experts' top nodes and the
    shared deeper nodes, or None where the training is one piece.

    The shared networks never depend on the experts: they learn every pair's own route
    with weight 1 and are judged on it (see :func:`_cover_weights`, :func:`_weights`), so
    they are a plain regression of their own.  The experts' networks are coupled to one
    another (which route each expert takes) but not to the shared ones.  Stopping early
    (patience) is decided over both together, by :func:`_lockstep`."""
    m = x_train.shape[0]
    m_e = min(m, cfg.expert_nodes or m)
    if cfg.experts < 2 or m_e >= m:
        return None
    k_e = cfg.experts * m_e
    flat_e = flat_s = None
    if init_flat is not None:
        sizes = [x_train.shape[2]] + [cfg.hidden_units] * cfg.hidden_layers + [y_train.shape[2]]
        flat_e, flat_s = _split_flat(np.asarray(init_flat, dtype=np.float32).reshape(-1), sizes,
                                     k_e + m - m_e, k_e)

    def rows(a, sl):
        return None if a is None else a[sl]

    top, deep = slice(0, m_e), slice(m_e, m)
    r_e = None if routes is None else (routes[0][:, top], routes[1][:, top], *routes[2:])
    v_e = None if val_routes is None else (val_routes[0][:, top], val_routes[1][:, top],
                                           *val_routes[2:])
    cfg_s = dataclasses.replace(cfg, experts=1, expert_nodes=0,
                                seed=cfg.seed + SHARED_SEED_OFFSET)
    return ((x_train[top], y_train[top], rows(x_val, top), rows(y_val, top), cfg, assign_init,
             flat_e, r_e, v_e),
            (x_train[deep], y_train[deep], rows(x_val, deep), rows(y_val, deep), cfg_s, None,
             flat_s, None, None))


def _split_flat(flat, sizes, k, k_first):
    """A flat parameter vector of k networks (BatchedMLP's order) as the vectors of networks
    [:k_first] and [k_first:], read through BatchedMLP's own per-layer views."""
    full = BatchedMLP(k, sizes[0], sizes[-1], len(sizes) - 2, sizes[1],
                      generator=torch.Generator())  # every weight is overwritten
    full.flat.copy_(torch.as_tensor(flat))
    return tuple(torch.cat([p[part].reshape(-1) for p in full.params]).numpy()
                 for part in (slice(0, k_first), slice(k_first, None)))


def _merge(first, second, seconds):
    """One model, curves and info from the experts' part and the shared part, the networks
    in :func:`network_layout`'s order (every expert's top nodes, then the shared ones)."""
    (ma, ca, ia), (mb, cb, ib) = first, second
    model = BatchedMLP(ma.k + mb.k, ma.sizes[0], ma.sizes[-1], len(ma.sizes) - 2, ma.sizes[1],
                       generator=torch.Generator())  # every weight is overwritten
    for p, pa_, pb in zip(model.params, ma.params, mb.params):
        p.copy_(torch.cat([pa_, pb]))
    curves = {"epoch": ca["epoch"],
              "train": [a + b for a, b in zip(ca["train"], cb["train"])],
              "val": [a + b for a, b in zip(ca["val"], cb["val"])]}
    info = {**ia, "best_epochs": ia["best_epochs"] + ib["best_epochs"],
            "best_epoch": max(ia["best_epoch"], ib["best_epoch"]), "train_seconds": seconds}
    if "warm_start_val" in ia:
        info["warm_start_val"] = ia["warm_start_val"] + ib["warm_start_val"]
    return model, curves, info


def network_layout(m: int, k_exp: int, m_e: int):
    """(node of each network, expert of each network or -1 if shared), 0-based nodes.

    Nodes 0 .. m_e - 1 (the top levels, where routes part) have one copy per expert,
    network j * m_e + node; deeper nodes are shared by all experts, network
    k_exp * m_e + node - m_e: given its two endpoints a deep interval is short
    and seldom ambiguous, and sharing keeps training and recall cheap.
    """
    if k_exp == 1:
        return np.arange(m), np.zeros(m, dtype=np.int64)
    node = np.r_[np.tile(np.arange(m_e), k_exp), np.arange(m_e, m)]
    expert = np.r_[np.repeat(np.arange(k_exp), m_e), np.full(m - m_e, -1)]
    return node, expert


def assign_pairs(model, x, y, cfg) -> np.ndarray:
    """Per pair (x (M, N, in), y (M, N, out) per-node tables): the expert whose own networks
    fit its path best (teacher-forced), as the experts' gate learns to predict it."""
    m = x.shape[0]
    node, expert = network_layout(m, cfg.experts, min(m, cfg.expert_nodes or m))
    with torch.no_grad():
        xt = torch.as_tensor(x[node], dtype=torch.float32)
        yt = torch.as_tensor(y[node], dtype=torch.float32)
        return _pair_errors(model, xt, yt, torch.as_tensor(expert), cfg.experts).argmin(dim=0).numpy()


def _pair_errors(model, x, y, expert, k_exp):
    """Teacher-forced squared error per (expert, pair): (K, N), summed over the expert's own
    networks."""
    err = ((model.forward(x) - y) ** 2).mean(dim=2)  # (nets, N)
    return torch.stack([err[expert == j].sum(dim=0) for j in range(k_exp)])


def _weights(assign, expert, k_exp, relax):
    """(nets, N) loss weights: a pair's expert 1 - relax, the others share relax; shared 1."""
    n = assign.shape[0]
    w = torch.ones(len(expert), n)
    if k_exp > 1:
        mine = torch.as_tensor(expert)[:, None] == assign[None, :]
        own = torch.as_tensor(expert)[:, None] >= 0
        w = torch.where(own, torch.where(mine, 1.0 - relax, relax / (k_exp - 1)), w)
    return w


def _cover_weights(assign, expert, cover):
    """(nets, N) loss weights with routes: the pair's winning expert 1, the others ``cover``
    (each towards its own nearest valid route); shared networks 1."""
    e = torch.as_tensor(expert)[:, None]
    return torch.where((e >= 0) & (e != assign[None, :]), torch.tensor(float(cover)),
                       torch.tensor(1.0)).expand(len(expert), len(assign)).clone()


def _val_loss(model, xv, yv, expert_t, expert, k_exp):
    """Per network, the validation MSE (an expert's networks on the pairs its expert wins)."""
    sq = ((model.forward(xv) - yv) ** 2).mean(dim=2)  # (K*M, Nv)
    if k_exp == 1:
        return sq.mean(dim=1)
    won = torch.stack([sq[expert_t == j].sum(dim=0) for j in range(k_exp)]).argmin(dim=0)
    wv = _weights(won, expert, k_exp, 0.0)
    n_won = wv.sum(dim=1)
    # an expert that wins no validation pair is judged on all of them
    return torch.where(n_won > 0, (sq * wv).sum(dim=1) / n_won.clamp(min=1.0), sq.mean(dim=1))


def _route_errors(model, xr, yr, valid, expert_t, k_exp):
    """(K, R, N) teacher-forced error of each expert on each alternative route of each pair
    (inf where the pair has no such route); xr, yr: (R, nets, N, .) tables of every network.
    Only the experts' own networks run, on all routes at once."""
    own = torch.nonzero(expert_t >= 0).flatten()
    r, _, n, _ = xr.shape
    x = xr[:, own].permute(1, 0, 2, 3).reshape(len(own), r * n, -1)
    y = yr[:, own].permute(1, 0, 2, 3).reshape(len(own), r * n, -1)
    last = model.n_layers - 1
    for i in range(model.n_layers):
        x = torch.baddbmm(model.params[2 * i + 1][own], x, model.params[2 * i][own])
        if i < last:
            x = torch.relu(x)
    err = ((x - y) ** 2).mean(dim=2).reshape(len(own), r, n)
    ex = expert_t[own]
    err = torch.stack([err[ex == j].sum(dim=0) for j in range(k_exp)])  # (K, R, N)
    return torch.where(valid[None], err, torch.full_like(err, math.inf))


def _gather_routes(xr, pick, expert, base):
    """Per network, each pair's rows from the route its expert picked ((K, N) indices); shared
    networks keep ``base`` (the primary route)."""
    out = base.clone()
    n = base.shape[1]
    cols = torch.arange(n)
    for net, e in enumerate(expert):
        if e >= 0:
            out[net] = xr[pick[e], net, cols]
    return out


def _val_loss_routes(model, xvr, yvr, vvalid, expert_t, expert, k_exp, xv, yv):
    """Per network, validation MSE on the valid route nearest each expert's recall (shared
    networks: the primary route)."""
    rerr = _route_errors(model, xvr, yvr, vvalid, expert_t, k_exp)
    pick = rerr.argmin(dim=1)
    xs, ys = _gather_routes(xvr, pick, expert, xv), _gather_routes(yvr, pick, expert, yv)
    return ((model.forward(xs) - ys) ** 2).mean(dim=(1, 2))


def _epochs(x_train, y_train, x_val, y_val, cfg, assign_init=None, init_flat=None, routes=None,
            val_routes=None):
    """One training as a generator, driven by :func:`_lockstep`: it yields (best validation
    loss per network so far (None without a validation set), whether any network improved)
    after its set-up and after every epoch, and is sent whether to stop; it returns
    (model, curves, info).

    x, y: (M, N, .) per-node tables; with ``cfg.experts`` K > 1 every node has K copies
    (network j * M + k), each pair is weighted towards the expert whose whole path fits it
    best (re-decided every epoch, starting from ``assign_init``): multiple-choice learning,
    so each expert learns one consistent route instead of the average of several.

    With ``routes`` (x (R, M, N, in), y (R, M, N, out), valid (R, N), first pick (K, N):
    every pair's valid routes, route 0 its own) each expert instead learns, on *every*
    pair, the valid route nearest its own recall (re-decided every epoch): a complete
    planner that keeps to one route wherever that route stays valid, so that where the
    pair's own route switches, some expert does not.  Shared deeper networks learn the
    pairs' own routes.  ``val_routes`` (x, y, valid) judge the experts the same way."""
    k_exp = cfg.experts
    m, n, n_in = x_train.shape
    n_out = y_train.shape[2]
    m_e = min(m, cfg.expert_nodes or m)
    node, expert = network_layout(m, k_exp, m_e)
    k = len(node)
    expert_t = torch.as_tensor(expert)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = BatchedMLP(k, n_in, n_out, cfg.hidden_layers, cfg.hidden_units, generator=gen)
    xt = torch.as_tensor(x_train[node], dtype=torch.float32)
    yt = torch.as_tensor(y_train[node], dtype=torch.float32)
    if init_flat is not None:  # warm start: every parameter from an earlier model of this shape
        model.flat.copy_(torch.as_tensor(np.asarray(init_flat, dtype=np.float32).reshape(-1)))
        if assign_init is None and k_exp > 1:  # each pair to the warm expert that fits it best
            assign_init = _pair_errors(model, xt, yt, expert_t, k_exp).argmin(dim=0)
    has_val = x_val is not None and x_val.shape[1] > 0
    xv = torch.as_tensor(x_val[node], dtype=torch.float32) if has_val else None
    yv = torch.as_tensor(y_val[node], dtype=torch.float32) if has_val else None
    assign = (torch.as_tensor(assign_init, dtype=torch.int64) if assign_init is not None
              else torch.zeros(n, dtype=torch.int64))
    w = _weights(assign, expert, k_exp, cfg.relax)
    multi = routes is not None and k_exp > 1
    if multi:  # every expert learns, on every pair, the valid route nearest its own recall
        xr = torch.as_tensor(routes[0][:, node], dtype=torch.float32)
        yr = torch.as_tensor(routes[1][:, node], dtype=torch.float32)
        valid = torch.as_tensor(routes[2])
        pick = torch.as_tensor(routes[3], dtype=torch.int64)  # (K, N) first choice per expert
        if init_flat is not None:  # a warm start: each expert's nearest route by its own weights
            pick = _route_errors(model, xr, yr, valid, expert_t, k_exp).argmin(dim=1)
        xt0, yt0 = xt, yt
        xt, yt = _gather_routes(xr, pick, expert, xt0), _gather_routes(yr, pick, expert, yt0)
        w = _cover_weights(torch.as_tensor(assign_init if assign_init is not None
                                           else np.zeros(n), dtype=torch.int64), expert, cfg.cover)
        if has_val and val_routes is not None:
            xvr = torch.as_tensor(val_routes[0][:, node], dtype=torch.float32)
            yvr = torch.as_tensor(val_routes[1][:, node], dtype=torch.float32)
            vvalid = torch.as_tensor(val_routes[2])
    opt = Adam(model.flat, model.grad, cfg.lr)
    steps_per_epoch = max(1, math.ceil(n / cfg.batch_size))
    total_steps = steps_per_epoch * cfg.max_epochs
    curves = {"epoch": [], "train": [], "val": []}
    # each network keeps the weights of its own best validation epoch, so the
    # networks stay independent trainings (no shared choice of epoch)
    best_val = torch.full((k,), math.inf)
    best_params = [p.clone() for p in model.params]
    best_epoch = torch.zeros(k, dtype=torch.int64)
    if init_flat is not None and has_val:  # the warm start itself is the first candidate (epoch 0)
        if multi and val_routes is not None:  # judged as every later epoch is
            best_val = _val_loss_routes(model, xvr, yvr, vvalid, expert_t, expert, k_exp, xv, yv)
        else:
            best_val = _val_loss(model, xv, yv, expert_t, expert, k_exp)
        warm_val = best_val.tolist()
    step = 0
    stop = yield (best_val if has_val else None), False
    t0 = time.perf_counter()
    for epoch in range(cfg.max_epochs):
        if stop:
            break
        perm = torch.randperm(n, generator=gen)
        train_sum = torch.zeros(k)
        for s in range(steps_per_epoch):
            idx = perm[s * cfg.batch_size:(s + 1) * cfg.batch_size]
            x, y, wb = xt[:, idx], yt[:, idx], w[:, idx, None]
            pred, acts = model.forward(x, keep=True)
            err = pred - y
            train_sum += (wb * err * err).sum(dim=(1, 2)) / n_out
            model.backward(acts, err * wb * (2.0 / (len(idx) * n_out)))  # d(sum of per-net MSE)
            lr = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / total_steps)) if cfg.lr_decay else None
            opt.step(lr)
            step += 1
        if multi:
            if (epoch + 1) % max(1, cfg.repick_every) == 0 or epoch + 1 == cfg.max_epochs:
                rerr = _route_errors(model, xr, yr, valid, expert_t, k_exp)
                best, pick = rerr.min(dim=1)
                xt, yt = _gather_routes(xr, pick, expert, xt0), _gather_routes(yr, pick, expert, yt0)
                assign = best.argmin(dim=0)  # the expert nearest any valid route of the pair
                w = _cover_weights(assign, expert, cfg.cover)
        elif k_exp > 1:  # winner takes all, decided on the expert's whole part of the path
            assign = _pair_errors(model, xt, yt, expert_t, k_exp).argmin(dim=0)
            w = _weights(assign, expert, k_exp, cfg.relax)
        curves["epoch"].append(epoch + 1)
        curves["train"].append((train_sum / w.sum(dim=1)).tolist())
        if has_val:
            if multi and val_routes is not None:
                val = _val_loss_routes(model, xvr, yvr, vvalid, expert_t, expert, k_exp, xv, yv)
            else:
                val = _val_loss(model, xv, yv, expert_t, expert, k_exp)
            curves["val"].append(val.tolist())
            better = val < best_val
            if bool(better.any()):
                best_val = torch.where(better, val, best_val)
                best_epoch = torch.where(better, epoch + 1, best_epoch)
                for bp, p in zip(best_params, model.params):
                    bp[better] = p[better]
            stop = yield best_val, bool(better.any())
        else:
            stop = yield None, False
    seconds = time.perf_counter() - t0
    if has_val:
        for bp, p in zip(best_params, model.params):
            p.copy_(bp)
        best_epochs = best_epoch.tolist()
    else:
        best_epochs = [len(curves["epoch"])] * k
    share = torch.bincount(assign, minlength=k_exp).tolist()
    info = {"epochs_run": len(curves["epoch"]), "best_epoch": max(best_epochs),
            "best_epochs": best_epochs, "steps": step, "train_seconds": seconds,
            "experts": k_exp, "expert_nodes": int(m_e), "expert_pairs": share}
    if init_flat is not None and has_val:  # best epoch 0: the warm start's own weights were kept
        info["warm_start_val"] = warm_val
    return model, curves, info


def forward_numpy(layers, x):
    """Reference numpy forward of K networks: x (K, B, in) -> (K, B, out)."""
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        x = np.matmul(x, w) + b[:, None, :]
        if i < last:
            x = np.maximum(x, 0.0)
    return x
