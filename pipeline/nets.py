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
    constant: tuple = ()      # nodes (0-based) whose target is 0 on every training pair: their
                              # shared networks are not trained (:func:`constant_networks`)


class BatchedMLP:
    """K independent MLPs (in -> hidden x L -> out, ReLU) evaluated as one.

    All weights and biases live in one flat tensor (views per layer), so Adam
    updates every parameter of every network in one fused kernel call.  Gradients
    are computed by hand (:meth:`backward`), which costs a third of autograd's
    per-step overhead at this size; a test checks them against autograd.
    """

    def __init__(self, k: int, n_in: int, n_out: int, hidden_layers: int, hidden_units: int,
                 generator: torch.Generator | None = None):
        self.sizes = [n_in] + [hidden_units] * hidden_layers + [n_out]
        self.k = k
        self.shapes = _shapes(self.sizes, k)
        n = sum(math.prod(s) for s in self.shapes)
        # the parameters and their gradients, each the head of a buffer padded to a whole
        # number of the fused Adam kernel's vectors (zeros after: :class:`Adam`)
        pad = -n % ADAM_ALIGN
        self.flat_buf, self.grad_buf = torch.zeros(n + pad), torch.zeros(n + pad)
        self.flat, self.grad = self.flat_buf[:n], self.grad_buf[:n]
        self.params = self._views(self.flat)
        self.grads = self._views(self.grad)
        # each weight's transpose, a view made once (backward's products; a view per step
        # costs 10 us of dispatch, a fifth of a product)
        self.weights_t = [w.transpose(1, 2) for w in self.params[0::2]]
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
                x = torch.relu_(x)  # in place: the product's own fresh output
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
                d = torch.ops.aten.threshold_backward(
                    torch.bmm(d, self.weights_t[i]), acts[i], 0.0)  # ReLU's gate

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


ADAM_ALIGN = 64  # floats: a multiple of every CPU vector width torch uses (AVX-512: 16)


class Adam:
    """Adam (Kingma & Ba) on one flat parameter buffer: torch.optim.Adam's fused kernel
    (``fused=True``), called directly.

    The kernel updates every parameter of every network in one pass; through
    ``torch.optim.Adam`` its Python bookkeeping costs as much as the kernel saves at this
    size (measured: 69 us a step direct, 169 us through the optimiser, 166 us for the
    element-wise ops this class used to run).  A test checks that the bytes are those of
    ``torch.optim.Adam(fused=True)``.

    The kernel computes whole vectors, and a buffer's last elements that fill no whole
    vector by scalar code, whose rounding differs (its parallel chunks are whole 64-byte
    units, so only the buffer's end has such a tail).  So the buffers (BatchedMLP's
    ``flat_buf`` and ``grad_buf``) are padded with zeros to a multiple of
    :data:`ADAM_ALIGN` floats: every parameter then takes the vector path wherever it
    sits, and a network's numbers stay independent of which others share its buffer
    (the training groups).  The padding stays zero (zero gradient, zero step).  Training
    runs with the CPU flushing subnormal floats (:func:`train_batched`), so the second
    moments of rarely-updated weights (dead ReLU units) never decay into the subnormal
    range, which the CPU handles a hundred times slower.
    """

    def __init__(self, flat, grad, lr, betas=(0.9, 0.999), eps=1e-8):
        if flat.shape != grad.shape or flat.shape[0] % ADAM_ALIGN:
            raise ValueError(f"Adam: buffers of {flat.shape[0]} floats; pad them to a "
                             f"multiple of {ADAM_ALIGN}")  # a bug, not an input
        self.flat, self.grad = flat, grad
        self.lr, self.b1, self.b2, self.eps = lr, betas[0], betas[1], eps
        self.m = torch.zeros_like(flat)
        self.v = torch.zeros_like(flat)
        self._steps = torch.zeros(())  # the kernel's step count (a float tensor, as torch keeps it)

    def step(self, lr: float | None = None) -> None:
        self._steps += 1
        torch._fused_adam_([self.flat], [self.grad], [self.m], [self.v], [], [self._steps],
                           lr=self.lr if lr is None else lr, beta1=self.b1, beta2=self.b2,
                           weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False)


def train_batched(x_train, y_train, x_val, y_val, cfg: TrainConfig, assign_init=None, init_flat=None,
                  routes=None, val_routes=None, threads: int = 1):
    """Train K networks on (K, N, in) -> (K, N, out) arrays (already normalised).

    Returns (model, curves, info): curves holds per-epoch train and validation
    MSE per network; each network's returned weights are those of its epoch of
    lowest validation loss (the last epoch if there is no validation set), so
    the epoch count is chosen by validation loss, per network.

    The networks are trained in two groups (:func:`_groups`; one if they are few), each one
    batched model, which with ``threads`` >= 2 run side by side in two threads (torch
    releases the GIL in its kernels).  A group holds whole units of the training: every
    expert's own networks (with routes the experts are independent), or all experts
    together (where routes come with a coupling), and single shared networks, balanced
    by count; winner-takes-all without routes exchanges each epoch's winners across the
    groups (:class:`_Exchange`).  Where the experts cover only the
    top nodes, the shared deeper networks are a training of their own (seed + 2: they learn
    every pair's own route and never depend on the experts), so each network draws its
    initial weights and its mini-batch order from its own training's seed whichever group
    it is in.  Every network's arithmetic is its own (the batched products and Adam act per
    network), so the groups change the wall time, not the numbers.  The groups advance one
    epoch at a time in lockstep, and one rule, on all networks' validation losses, decides
    when to stop (:func:`_lockstep`).  The groups do not depend on ``threads``: with one
    thread they run one after the other, so the result never depends on it.
    """
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matrices: one thread is faster, and results never depend on it
    torch.set_flush_denormal(True)  # Adam's tiny second moments: denormals are slow
    try:
        with torch.no_grad():
            judged_alone = x_val is None or x_val.shape[1] == 0 or val_routes is not None
            groups = _groups(x_train, y_train, cfg, assign_init, init_flat, routes, judged_alone)
            t0 = time.perf_counter()
            done = _lockstep([_epochs(x_train, y_train, x_val, y_val, cfg, g, routes=routes,
                                      val_routes=val_routes) for g in groups], cfg, threads,
                             order=[g.nets for g in groups])
            fixed = _constant_losses(x_train, y_train, x_val, y_val, cfg)
            return _merge(groups, done, time.perf_counter() - t0, cfg, x_train.shape[0], fixed)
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


def _lockstep(gens, cfg, threads, order=None):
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

        def settled(out):
            """Answer the groups' exchanges (winner-takes-all) until each reports an epoch."""
            while any(not fin and isinstance(v, _Exchange) for fin, v in out):
                if not all(not fin and isinstance(v, _Exchange) for fin, v in out):
                    raise RuntimeError("training groups out of step")  # a bug, not an input
                out = step(torch.stack([v.errors for _, v in out]).min(dim=0).values)
            return out

        out = settled(step(None))  # set-up: each part's best validation losses before any epoch
        best = [v for _, (v, _) in out]
        best_mean = _mean(best, order) if best[0] is not None else math.inf
        since_best = 0
        stop = False
        while True:
            out = settled(step(stop))
            if all(fin for fin, _ in out):
                return [r for _, r in out]
            best = [r[0] for _, r in out]
            improved = any(r[1] for _, r in out)
            if best[0] is None:  # no validation set: nothing to be patient about
                continue
            if cfg.patience_on_mean:
                mean_val = _mean(best, order)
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


def _mean(values, order):
    """The mean of every part's per-network values, taken in network_layout's order
    (``order``: each part's networks) so that the sum's rounding is that of one model's."""
    if order is None or len(values) == 1:
        return float(torch.cat(values).mean())
    nets = np.concatenate(order)  # the trained networks (not the constant ones), in that order
    full = torch.empty(int(nets.max()) + 1)
    for v, part in zip(values, order):
        full[torch.as_tensor(part)] = v
    return float(full[torch.as_tensor(np.sort(nets))].mean())


SHARED_SEED_OFFSET = 2  # the shared networks' own seed: cfg.seed + 2 (the gate has cfg.seed + 1)
GROUPS = 2  # the networks train in this many batched models, one per thread where there are two
SPLIT_MIN_NETWORKS = 20  # ... where there are this many networks; fewer train as one model
# (measured, 20 epochs of 4 x 30 networks on 900 pairs, 2 threads, best of 2: 3 networks
# 0.22 s in one model against 0.51 s in two, 15: 0.48 / 0.55, 28: 0.76 / 0.62; small
# models are all Python overhead, and two threads then only contend for the GIL)


@dataclass
class _Group:
    """Some networks of a training, trained as one batched model (:func:`_groups`)."""
    nets: np.ndarray      # their places in network_layout's order, ascending
    node: np.ndarray      # each one's node (0-based, heap order)
    expert: np.ndarray    # each one's expert, or -1 where shared
    stream: np.ndarray    # each one's training (index into ``gens``): its mini-batch order
    gens: list            # each training's generator, as it stands after the initial weights
    init: torch.Tensor    # the group's flat parameters: initial weights, or the warm start's
    warm: bool
    exchange: bool        # winner-takes-all across groups: each epoch's winners are exchanged
    assign_init: object   # (N,) first expert of each pair, or None


def _groups(x_train, y_train, cfg, assign_init, init_flat, routes, judged_alone=True):
    """The networks of one training (network_layout's order) in :data:`GROUPS` groups of whole
    units, balanced by the number of networks (one group where there are fewer than
    :data:`SPLIT_MIN_NETWORKS`: the grouping depends on the training's shape, never on
    the threads).

    The random draws are those of the trainings themselves: where the experts cover only
    the top nodes, the experts' networks are one training (seed ``cfg.seed``) and the
    shared deeper ones another (seed + SHARED_SEED_OFFSET); otherwise all are one
    (``cfg.seed``).  Each training draws its networks' initial weights (one BatchedMLP)
    and then one permutation per epoch from its own generator; a group takes its
    networks' weights and a copy of the generator of every training it holds networks of.

    Units that must share one batched model: all experts where routes come with a coupling
    (``cover`` other than 1: each pair's weights depend on which expert fits it best; or
    no ``val_routes``, ``judged_alone`` False: each expert is judged on the validation
    pairs it wins); else each expert's own networks (its route is chosen on all of
    them); every shared network (and every network of a plain regression) is a unit of
    its own.  Winner-takes-all without routes couples the experts only through each
    pair's best expert, once per epoch and once per validation: there the groups
    exchange their experts' errors in lockstep (:class:`_Exchange`), so the experts can
    be split as well."""
    m, n, n_in = x_train.shape
    n_out = y_train.shape[2]
    k_exp = cfg.experts
    m_e = min(m, cfg.expert_nodes or m)
    node, expert = network_layout(m, k_exp, m_e)
    k = len(node)
    sizes = [n_in] + [cfg.hidden_units] * cfg.hidden_layers + [n_out]
    split = k_exp > 1 and m_e < m  # experts' and shared networks: two trainings
    trainings = ([(cfg.seed, np.flatnonzero(expert >= 0)),
                  (cfg.seed + SHARED_SEED_OFFSET, np.flatnonzero(expert < 0))] if split
                 else [(cfg.seed, np.arange(k))])
    constant = constant_networks(cfg, m)
    init = torch.empty(k, sum(math.prod(sh[1:]) for sh in _shapes(sizes)))
    stream = np.zeros(k, dtype=np.int64)
    gens = []
    for t, (seed, members) in enumerate(trainings):
        gen = torch.Generator().manual_seed(seed)
        first = BatchedMLP(len(members), n_in, n_out, cfg.hidden_layers, cfg.hidden_units,
                           generator=gen)
        init[torch.as_tensor(members)] = _per_net(first)
        stream[members] = t
        gens.append(gen)
    warm = init_flat is not None
    if warm:  # every parameter from an earlier model of this shape
        full = _from_flat(np.asarray(init_flat, dtype=np.float32).reshape(-1), sizes, k)
        cold, init = init, _per_net(full)
        # a network that was constant in that model (all zero: no gradient reaches its hidden
        # layers) and is not now starts from its own initial weights instead (its epoch 0,
        # reported as a warm start's is, is then those initial weights)
        revive = (init == 0).all(dim=1) & ~torch.as_tensor(constant)
        init[revive] = cold[revive]
        if assign_init is None and k_exp > 1:  # each pair to the warm expert that fits it best
            own = expert >= 0
            xt = torch.as_tensor(x_train[node], dtype=torch.float32)
            yt = torch.as_tensor(y_train[node], dtype=torch.float32)
            errs = _pair_errors(_subset(full, np.flatnonzero(own)), xt[own], yt[own],
                                torch.as_tensor(expert[own]), k_exp)
            assign_init = errs.argmin(dim=0)
    coupled = k_exp > 1 and routes is not None and (cfg.cover != 1.0 or not judged_alone)
    units = []
    if coupled:
        units.append(np.flatnonzero(expert >= 0))
    elif k_exp > 1:
        units += [np.flatnonzero(expert == j) for j in range(k_exp)]
    single = expert < 0 if k_exp > 1 else np.ones(k, dtype=bool)  # (a plain regression: all)
    units += [np.array([i]) for i in np.flatnonzero(single & ~constant)]
    trained = sum(map(len, units))  # the constant networks train in no group
    bins = [[] for _ in range(GROUPS if trained >= SPLIT_MIN_NETWORKS else 1)]
    for u in sorted(units, key=lambda u: (-len(u), u[0])):  # largest first, into the emptier bin
        min(bins, key=lambda b: sum(map(len, b))).append(u)
    holders = sum(1 for b in bins if any(bool((expert[u] >= 0).any()) for u in b))
    exchange = k_exp > 1 and routes is None and holders > 1  # winner-takes-all, split experts
    out = []
    for b in bins:
        if not b:
            continue
        nets = np.sort(np.concatenate(b))
        used = sorted(set(stream[nets].tolist()))
        local = {t: i for i, t in enumerate(used)}
        copies = []
        for t in used:
            g = torch.Generator()
            g.set_state(gens[t].get_state())
            copies.append(g)
        out.append(_Group(nets=nets, node=node[nets], expert=expert[nets],
                          stream=np.array([local[t] for t in stream[nets]], dtype=np.int64),
                          gens=copies, init=_to_flat(init[torch.as_tensor(nets)], sizes),
                          warm=warm, assign_init=assign_init, exchange=exchange))
    return out


def constant_networks(cfg: TrainConfig, m: int) -> np.ndarray:
    """(networks,) in network_layout's order: which networks are constant, not trained.

    A node whose target offset is 0 on every training pair (``cfg.constant``: the paths run
    straight through it, as they do near the ends of most paths at the deeper levels) needs
    no network: an all-zero one outputs exactly 0, the middle of its two inputs, which is
    what a trained one learns to within 1e-6 of the bounds.  Measured on 15 of the suite's
    layouts: 6 to 29 such networks on 8 of them (of 12 to 60 shared ones; none on the
    other 7); on rooms2d-s1 29 of 84, and each training group's time 25% less (6.1 and
    5.6 s -> 4.6 and 4.5 s).  Only networks the experts share (every network, with one
    expert): an expert's own networks learn other routes than the pair's own.  Where
    every network would be constant, all train as before.  Every other network keeps the
    bytes it would have had (its arithmetic is its own) where the training runs all its
    epochs (``patience`` 0, the default); with patience, as in a warm start, the
    constant networks take no part in the stopping rule, so it may stop sooner."""
    k_exp = cfg.experts
    node, expert = network_layout(m, k_exp, min(m, cfg.expert_nodes or m))
    out = np.isin(node, np.asarray(cfg.constant, dtype=np.int64)) & ((expert < 0) | (k_exp == 1))
    return out if not out.all() else np.zeros_like(out)


def _constant_losses(x_train, y_train, x_val, y_val, cfg):
    """{network: (train loss, validation loss or None)} of the constant networks' zero output,
    each the loss their curves hold at every epoch (as :func:`_epochs` reports a shared
    network's: the mean over pairs and coordinates of the squared error)."""
    m = x_train.shape[0]
    node, _ = network_layout(m, cfg.experts, min(m, cfg.expert_nodes or m))
    out = {}
    has_val = x_val is not None and x_val.shape[1] > 0
    for net in np.flatnonzero(constant_networks(cfg, m)).tolist():
        yt = torch.as_tensor(y_train[node[net]], dtype=torch.float32)
        yv = torch.as_tensor(y_val[node[net]], dtype=torch.float32) if has_val else None
        out[net] = (float((yt ** 2).mean(dim=1).mean()),
                    float((yv ** 2).mean(dim=1).mean()) if has_val else None)
    return out


def _shapes(sizes, k=1):
    """BatchedMLP's parameter shapes, layer by layer: weight (k, a, b), bias (k, 1, b)."""
    out = []
    for a, b in zip(sizes, sizes[1:]):
        out += [(k, a, b), (k, 1, b)]
    return out


def _per_net(model) -> torch.Tensor:
    """(k, params of one network): each network's parameters in one row."""
    return torch.cat([p.reshape(model.k, -1) for p in model.params], dim=1)


def _to_flat(rows: torch.Tensor, sizes) -> torch.Tensor:
    """The inverse of :func:`_per_net`: rows (k, params of one network) as BatchedMLP's flat
    vector (layer by layer, every network's weights of the layer together)."""
    out, o = [], 0
    for sh in _shapes(sizes):
        n = math.prod(sh[1:])
        out.append(rows[:, o:o + n].reshape(-1))
        o += n
    return torch.cat(out)


def _from_flat(flat, sizes, k) -> "BatchedMLP":
    model = BatchedMLP(k, sizes[0], sizes[-1], len(sizes) - 2, sizes[1],
                       generator=torch.Generator())  # every weight is overwritten
    model.flat.copy_(torch.as_tensor(flat))
    return model


def _subset(model, nets) -> "BatchedMLP":
    """The networks ``nets`` of ``model`` as a BatchedMLP of their own (a copy)."""
    s = model.sizes
    return _from_flat(_to_flat(_per_net(model)[torch.as_tensor(nets)], s), s, len(nets))


def _merge(groups, done, seconds, cfg, m, fixed=None):
    """One model, curves and info from the groups' results, the networks in
    :func:`network_layout`'s order; ``fixed`` ({network: (train loss, val loss)}): the
    constant networks, all zero, best epoch 0 (never trained), the same losses every epoch."""
    fixed = fixed or {}
    k = sum(len(g.nets) for g in groups) + len(fixed)
    first = done[0][0]
    sizes = first.sizes
    rows = torch.zeros(k, _per_net(first).shape[1])
    for g, (mdl, _, _) in zip(groups, done):
        rows[torch.as_tensor(g.nets)] = _per_net(mdl)
    model = _from_flat(_to_flat(rows, sizes), sizes, k)

    def scatter(values_of, constant=None):
        out = [None] * k
        for net, losses in fixed.items():
            out[net] = constant(losses) if constant is not None else None
        for g, res in zip(groups, done):
            for net, v in zip(g.nets.tolist(), values_of(res)):
                out[net] = v
        return out

    c0 = done[0][1]
    curves = {"epoch": c0["epoch"],
              "train": [scatter(lambda r, e=e: r[1]["train"][e], lambda f: f[0])
                        for e in range(len(c0["epoch"]))],
              "val": [scatter(lambda r, e=e: r[1]["val"][e], lambda f: f[1])
                      for e in range(len(c0["val"]))]}
    infos = [r[2] for r in done]
    best_epochs = scatter(lambda r: r[2]["best_epochs"], lambda f: 0)
    with_experts = [i for g, i in zip(groups, infos) if (g.expert >= 0).any()] or infos
    share = with_experts[0]["expert_pairs"]  # all groups agree where no re-pick happened
    route_best = [i["route_best"] for i in with_experts if i.get("route_best") is not None]
    if route_best:  # every expert's nearest valid route, from the group that holds it
        assign = torch.stack(route_best).min(dim=0).values.argmin(dim=0)
        share = torch.bincount(assign, minlength=cfg.experts).tolist()
    info = {"epochs_run": infos[0]["epochs_run"], "best_epoch": max(best_epochs),
            "best_epochs": best_epochs, "steps": infos[0]["steps"], "train_seconds": seconds,
            "experts": cfg.experts, "expert_nodes": min(m, cfg.expert_nodes or m),
            "expert_pairs": share, "constant_networks": sorted(fixed)}
    if "warm_start_val" in infos[0]:
        info["warm_start_val"] = scatter(lambda r: r[2]["warm_start_val"], lambda f: f[1])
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
    networks (inf for an expert with no network in ``model``: another group's)."""
    own = torch.nonzero(expert >= 0).flatten()
    if not len(own):
        return torch.full((k_exp, x.shape[1]), math.inf)
    err = ((_forward_nets(model, x[own], own) - y[own]) ** 2).mean(dim=2)  # (own nets, N)
    return _expert_sums(err, expert[own], k_exp)


def _expert_sums(err, expert, k_exp):
    """(K, N): each expert's rows of ``err`` (nets, N) summed, inf for an expert without any."""
    none = torch.full(err.shape[1:], math.inf)
    return torch.stack([err[expert == j].sum(dim=0) if bool((expert == j).any()) else none
                        for j in range(k_exp)])


@dataclass
class _Exchange:
    """What an :func:`_epochs` generator yields where winner-takes-all needs every group's
    experts: its (K, N) errors, inf for the experts of other groups; it is sent back the
    elementwise minimum over all groups (each expert's row from the group that holds it)."""
    errors: torch.Tensor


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


def _val_sums(sq, expert_t, k_exp):
    """(K, Nv): each expert's validation errors summed over its networks (inf: absent)."""
    own = expert_t >= 0
    return _expert_sums(sq[own], expert_t[own], k_exp)


def _val_won(sq, won, expert_t, expert, k_exp):
    """Per network, the validation MSE given each validation pair's winning expert: an
    expert's networks on the pairs it wins, a shared network on all pairs."""
    wv = _weights(won, expert, k_exp, 0.0)
    n_won = wv.sum(dim=1)
    # an expert that wins no validation pair is judged on all of them
    val = torch.where(n_won > 0, (sq * wv).sum(dim=1) / n_won.clamp(min=1.0), sq.mean(dim=1))
    return torch.where(expert_t < 0, sq.mean(dim=1), val)


class _RouteTable:
    """Every valid route of every pair, laid out once for the experts' own networks, so that
    the errors of all experts on all routes (:meth:`errors`, at every re-pick and every
    validation) cost one forward pass over the rows that differ, with no copies.

    xr, yr: (R, nets, N, .) tables of every network, valid (R, N).  Only valid (route, pair)
    rows run; a network whose inputs are the same on every valid route (N1's are the pair's
    start and goal) runs once per pair, its output compared with every route's target.
    Each row's arithmetic is that of a forward pass over all routes, so the errors are
    the same numbers, computed on fewer rows."""

    def __init__(self, xr, yr, valid, expert_t):
        r, _, n, _ = xr.shape
        self.r, self.n = r, n
        self.valid = valid
        own = torch.nonzero(expert_t >= 0).flatten()
        vx = valid[:, None, :, None].expand(-1, len(own), -1, xr.shape[3])
        same = ((xr[:, own] == xr[:1, own]) | ~vx).all(dim=3).all(dim=2).all(dim=0)
        self.own, self.ex = own, expert_t[own]
        self.once = own[same]     # inputs the same on every route: one row per pair
        self.each = own[~same]    # one row per valid (route, pair)
        self.pos_once = torch.nonzero(same).flatten()   # their places among ``own``
        self.pos_each = torch.nonzero(~same).flatten()
        self.rows = torch.nonzero(valid.reshape(-1)).flatten()  # valid rows of (R * N)

        def flat(t, nets):
            return t[:, nets].permute(1, 0, 2, 3).reshape(len(nets), r * n, t.shape[3])[:, self.rows]

        self.x_once = xr[0, self.once].contiguous()
        self.y_once = yr[:, self.once].permute(1, 0, 2, 3).contiguous()  # (nets, R, N, out)
        self.x_each = flat(xr, self.each).contiguous()
        self.y_each = flat(yr, self.each).contiguous()

    def squared(self, model):
        """(own nets, R, N, out) squared errors of the experts' networks on every route (only
        valid rows are meaningful)."""
        out = self.y_once.shape[3] if len(self.once) else self.y_each.shape[2]
        sq = torch.zeros(len(self.own), self.r * self.n, out)
        if len(self.once):
            pred = _forward_nets(model, self.x_once, self.once)  # (nets, N, out)
            sq[self.pos_once] = ((pred[:, None] - self.y_once) ** 2).reshape(len(self.once),
                                                                           self.r * self.n, out)
        if len(self.each):
            pred = _forward_nets(model, self.x_each, self.each)  # (nets, valid rows, out)
            sq[self.pos_each[:, None], self.rows[None, :]] = (pred - self.y_each) ** 2
        return sq.reshape(len(self.own), self.r, self.n, out)

    def errors(self, model, k_exp, sq=None):
        """(K, R, N) teacher-forced error of each expert on each route of each pair, summed over
        the expert's own networks (inf where the pair has no such route)."""
        err = (self.squared(model) if sq is None else sq).mean(dim=3)
        err = _expert_sums(err, self.ex, k_exp)  # (K, R, N); another group's expert: never nearest
        return torch.where(self.valid[None], err, torch.full_like(err, math.inf))


def _forward_nets(model, x, nets):
    """Forward pass of the networks ``nets`` of ``model`` only: x (len(nets), B, in)."""
    last = model.n_layers - 1
    for i in range(model.n_layers):
        x = torch.baddbmm(model.params[2 * i + 1][nets], x, model.params[2 * i][nets])
        if i < last:
            x = torch.relu(x)
    return x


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


def _val_loss_routes(model, table, expert_t, k_exp, xv, yv):
    """Per network, validation MSE on the valid route nearest each expert's recall (shared
    networks: the primary route), from one pass over the routes (:class:`_RouteTable`)."""
    sq = table.squared(model)  # (own, R, N, out)
    pick = table.errors(model, k_exp, sq).argmin(dim=1)  # (K, N)
    cols = torch.arange(sq.shape[2])
    val = torch.empty(len(expert_t))
    val[table.own] = sq[torch.arange(len(table.own))[:, None], pick[table.ex],
                        cols[None, :]].mean(dim=(1, 2))
    shared = torch.nonzero(expert_t < 0).flatten()
    if len(shared):
        val[shared] = ((_forward_nets(model, xv[shared], shared) - yv[shared]) ** 2
                       ).mean(dim=2).mean(dim=1)
    return val


def _epochs(x_train, y_train, x_val, y_val, cfg, group, routes=None, val_routes=None):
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
    node, expert = group.node, group.expert
    k = len(node)
    expert_t = torch.as_tensor(expert)
    own = expert >= 0
    has_experts = k_exp > 1 and bool(own.any())
    model = _from_flat(group.init, [n_in] + [cfg.hidden_units] * cfg.hidden_layers + [n_out], k)
    assign_init = group.assign_init
    xt = torch.as_tensor(x_train[node], dtype=torch.float32)
    yt = torch.as_tensor(y_train[node], dtype=torch.float32)
    has_val = x_val is not None and x_val.shape[1] > 0
    xv = torch.as_tensor(x_val[node], dtype=torch.float32) if has_val else None
    yv = torch.as_tensor(y_val[node], dtype=torch.float32) if has_val else None
    assign = (torch.as_tensor(assign_init, dtype=torch.int64) if assign_init is not None
              else torch.zeros(n, dtype=torch.int64))
    w = _weights(assign, expert, k_exp, cfg.relax)
    multi = routes is not None and has_experts
    if multi:  # every expert learns, on every pair, the valid route nearest its own recall
        xr = torch.as_tensor(routes[0][:, node], dtype=torch.float32)
        yr = torch.as_tensor(routes[1][:, node], dtype=torch.float32)
        valid = torch.as_tensor(routes[2])
        pick = torch.as_tensor(routes[3], dtype=torch.int64)  # (K, N) first choice per expert
        table = _RouteTable(xr, yr, valid, expert_t)
        if group.warm:  # a warm start: each expert's nearest route by its own weights
            pick = table.errors(model, k_exp).argmin(dim=1)
        xt0, yt0 = xt, yt
        xt, yt = _gather_routes(xr, pick, expert, xt0), _gather_routes(yr, pick, expert, yt0)
        w = _cover_weights(torch.as_tensor(assign_init if assign_init is not None
                                           else np.zeros(n), dtype=torch.int64), expert, cfg.cover)
        if has_val and val_routes is not None:
            xvr = torch.as_tensor(val_routes[0][:, node], dtype=torch.float32)
            yvr = torch.as_tensor(val_routes[1][:, node], dtype=torch.float32)
            vtable = _RouteTable(xvr, yvr, torch.as_tensor(val_routes[2]), expert_t)
    route_best = None

    def validation():  # a generator: winner-takes-all across groups exchanges the winners
        if multi and val_routes is not None:
            return _val_loss_routes(model, vtable, expert_t, k_exp, xv, yv)
        sq = ((model.forward(xv) - yv) ** 2).mean(dim=2)  # (nets, Nv)
        if k_exp == 1:
            return sq.mean(dim=1)
        sums = _val_sums(sq, expert_t, k_exp)
        if group.exchange:  # every group's experts
            sums = yield _Exchange(sums)
        return _val_won(sq, sums.argmin(dim=0), expert_t, expert, k_exp)

    single = len(group.gens) == 1
    stream = torch.as_tensor(group.stream)
    nets_col = torch.arange(k)[:, None]
    opt = Adam(model.flat_buf, model.grad_buf, cfg.lr)
    steps_per_epoch = max(1, math.ceil(n / cfg.batch_size))
    total_steps = steps_per_epoch * cfg.max_epochs
    curves = {"epoch": [], "train": [], "val": []}
    # each network keeps the weights of its own best validation epoch, so the
    # networks stay independent trainings (no shared choice of epoch)
    best_val = torch.full((k,), math.inf)
    best_params = [p.clone() for p in model.params]
    best_epoch = torch.zeros(k, dtype=torch.int64)
    if group.warm and has_val:  # the warm start itself is the first candidate (epoch 0),
        best_val = yield from validation()  # judged as every later epoch is
        warm_val = best_val.tolist()
    step = 0
    stop = yield (best_val if has_val else None), False
    t0 = time.perf_counter()
    for epoch in range(cfg.max_epochs):
        if stop:
            break
        perms = [torch.randperm(n, generator=g) for g in group.gens]  # each training's order
        train_sum = torch.zeros(k)
        if single:
            xp, yp, wp = xt[:, perms[0]], yt[:, perms[0]], w[:, perms[0], None]
        else:  # each network in its own training's order
            order = torch.stack(perms)[stream]
            xp, yp, wp = xt[nets_col, order], yt[nets_col, order], w[nets_col, order][..., None]
        for s in range(steps_per_epoch):
            rows = slice(s * cfg.batch_size, (s + 1) * cfg.batch_size)
            x, y, wb = xp[:, rows], yp[:, rows], wp[:, rows]
            pred, acts = model.forward(x, keep=True)
            err = pred - y
            g = err * wb  # the same bytes as wb * err: one product for the loss and its gradient
            train_sum += (g * err).sum(dim=(1, 2)) / n_out
            model.backward(acts, g * (2.0 / (x.shape[1] * n_out)))  # d(sum of per-net MSE)
            lr = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / total_steps)) if cfg.lr_decay else None
            opt.step(lr)
            step += 1
        if multi:
            if (epoch + 1) % max(1, cfg.repick_every) == 0 or epoch + 1 == cfg.max_epochs:
                route_best, pick = table.errors(model, k_exp).min(dim=1)
                best = route_best
                xt, yt = _gather_routes(xr, pick, expert, xt0), _gather_routes(yr, pick, expert, yt0)
                assign = best.argmin(dim=0)  # the expert nearest any valid route of the pair
                w = _cover_weights(assign, expert, cfg.cover)
        elif has_experts or group.exchange:  # winner takes all, on the expert's whole part
            errs = _pair_errors(model, xt, yt, expert_t, k_exp)
            if group.exchange:  # every group's experts
                errs = yield _Exchange(errs)
            assign = errs.argmin(dim=0)
            w = _weights(assign, expert, k_exp, cfg.relax)
        curves["epoch"].append(epoch + 1)
        curves["train"].append((train_sum / w.sum(dim=1)).tolist())
        if has_val:
            val = yield from validation()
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
            "experts": k_exp, "expert_pairs": share, "route_best": route_best}
    if group.warm and has_val:  # best epoch 0: the warm start's own weights were kept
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
