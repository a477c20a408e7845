"""Recall whole paths from the trained networks, in plain numpy.

The paper's hierarchical procedure (sec. 3.2): N1 recalls the midpoint from
the start and goal; then each half's midpoint is recalled from that half's
own endpoints, level by level, until depth d gives 2^d + 1 points.  The
networks of one level are evaluated together as one stacked matmul.

Inference needs no training state and no torch: :func:`load_model` reads the
weights with torch once and keeps numpy arrays.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import artifacts as art
from .errors import ArtifactError, InputError

CARD_VERSION = 2


def level_plan(depth: int):
    """Per level: (networks, index of input a, of input b, of target) into the 2^d+1 points."""
    m = 2**depth
    plan = []
    for level in range(1, depth + 1):
        n = 2 ** (level - 1)
        step = m // n
        ia = np.arange(n) * step
        plan.append((np.arange(n) + n, ia, ia + step, ia + step // 2))
    return plan


@dataclass
class Model:
    """K experts, each a hierarchy of 2^d - 1 networks (K = 1: the paper's model).

    ``layers``: [(W (K*M, in, out), b (K*M, out))]; network ``j * M + k - 1`` is node
    k (heap order) of expert j.  Every answer is *verified*: each expert recalls a
    candidate path, and the first candidate (in the gate's order) that is exactly
    collision-free against the environment's real obstacles is returned, else a clear mix
    or a stitched answer (:meth:`plan`).  Without an
    environment (a bare model) the check covers the bounds only.
    """

    depth: int
    dim: int
    low: np.ndarray
    high: np.ndarray
    layers: list
    card: dict
    env_json: str | None = None
    experts: int = 1
    expert_nodes: int = 0  # E: top nodes with a copy per expert (0: all, with one expert)
    out_scale: np.ndarray | None = None  # per network: its offset's scale (normalised)
    gate: list | None = None  # [(W (1, in, out), b (1, out))]: scores of the K experts

    def __post_init__(self):
        self.center = ((self.low + self.high) / 2).astype(np.float32)
        self.half = ((self.high - self.low) / 2).astype(np.float32)
        self.m = 2**self.depth - 1
        self.m_e = self.m if self.experts == 1 else min(self.m, self.expert_nodes or self.m)
        n_nets = self.layers[0][0].shape[0]
        need = self.experts * self.m_e + self.m - self.m_e
        if n_nets != need:
            raise ArtifactError(f"the weights hold {n_nets} networks, but {self.experts} experts of "
                                f"depth {self.depth} need {need}; retrain")
        folded = self._fold_norm()
        from .fastpath import _plan_one, pack_layers

        self._kernel_one = _plan_one
        self._nets = pack_layers(folded)
        self._use_gate = self.gate is not None and self.experts > 1
        no_gate = [(np.zeros((1, 1, 1), np.float32), np.zeros((1, 1), np.float32))] * 2
        self._gate = pack_layers(self._fold_gate() if self._use_gate else no_gate)
        self._plan = level_plan(self.depth)
        # per level: the stacked matrices of all experts' networks, for BLAS (candidates)
        self._stacked = [(self._stack_level([(w[nets], b[nets][:, None, :]) for w, b in folded]),
                          ia, ib, it) for nets, ia, ib, it in self._expert_plan()]
        self._tls = threading.local()
        from .env import env_from_json
        from .fastpath import Obstacles

        self.env = env_from_json(self.env_json) if self.env_json else None
        self.obstacles = Obstacles(self.env) if self.env is not None else _bounds_only(self)
        # the clearance a straightened span keeps (adaptive recall): the training paths'
        self.margin = float(self.env.inflation) if self.env is not None else 0.0

    def _fold_norm(self):
        """All layers in raw coordinates: the normalisation folded into the first and last.

        The networks see x_n = (x - c) / h and emit an offset o from the middle of
        their two inputs, in units of their scale s: the point is mid_n + s o, so
        y = mid + h s o in raw coordinates.  The first layer becomes W / h (rows),
        b - (c / h) W, and the last W h s, b h s; recall adds the middle.
        """
        c = np.tile(self.center.astype(np.float64), 2)
        h = np.tile(self.half.astype(np.float64), 2)
        ws = [(w.astype(np.float64), b.astype(np.float64)) for w, b in self.layers]
        n_nets = ws[0][0].shape[0]
        scale = (np.ones(n_nets) if self.out_scale is None
                 else np.asarray(self.out_scale, dtype=np.float64).reshape(n_nets))
        w0, b0 = ws[0]
        ws[0] = (w0 / h[None, :, None], b0 - np.einsum("i,kio->ko", c / h, w0))
        wl, bl = ws[-1]
        hs = self.half.astype(np.float64)[None, :] * scale[:, None]  # (N, dim)
        ws[-1] = (wl * hs[:, None, :], bl * hs)
        return [(w.astype(np.float32), b.astype(np.float32)) for w, b in ws]

    def _fold_gate(self):
        """The gate's layers with the input normalisation folded into the first (raw scores out)."""
        c = np.tile(self.center.astype(np.float64), 2)
        h = np.tile(self.half.astype(np.float64), 2)
        ws = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in self.gate]
        w0, b0 = ws[0]
        ws[0] = (w0 / h[None, :, None], b0 - np.einsum("i,kio->ko", c / h, w0))
        return [(w.astype(np.float32), b.astype(np.float32)) for w, b in ws]

    def _expert_plan(self):
        """Per level: the networks of every expert (0-based), their input and target indices."""
        out = []
        k, e = self.experts, self.m_e
        for nets, ia, ib, it in self._plan:
            idx = np.concatenate([np.where(nets <= e, j * e + nets - 1, k * e + nets - 1 - e)
                                  for j in range(k)])
            out.append((idx, ia, ib, it))
        return out

    # -- candidates: every expert's path, batched with BLAS ------------------
    def candidates(self, starts, goals, chunk: int = 1024, threads: int | None = None) -> np.ndarray:
        """(n, dim) starts and goals -> (n, K, 2^d + 1, dim): each expert's recalled path.

        Chunks of ``chunk`` pairs keep the activations in cache; numpy's matmul
        releases the GIL, so ``threads`` chunks (default: one per core) run at
        once, with BLAS held to one thread each so the two kinds of threads do
        not fight over the cores (measured: 0.6 against 1.4 million paths/s).
        """
        s, g = self._check_batch(starts, goals)
        return self._blas_paths(s, g, self._stacked, self.experts, chunk, threads)

    def try_order(self, starts, goals) -> np.ndarray:
        """(n, K): the order in which :meth:`plan` tries the experts' candidates for each
        query: by the gate's scores, highest first, or without a gate by the lengths of
        the experts' top levels, shortest first (a NaN last, ties by index).  Computed
        here with numpy, so two near-equal keys may order apart from the compiled
        kernel's by float rounding.  What it is for: telling the queries the first try
        answers from those that cost more tries (bench/suite.py)."""
        s, g = self._check_batch(starts, goals)
        n, k = len(s), self.experts
        if k == 1:
            return np.zeros((n, 1), dtype=np.int64)
        if self._use_gate:
            h = np.hstack([s, g])
            layers = self._fold_gate()
            for i, (w, b) in enumerate(layers):
                h = h @ w[0] + b[0]
                if i < len(layers) - 1:
                    h = np.where(h > 0, h, 0)  # as the kernel's ReLU: a NaN becomes 0
            keys = -h.astype(np.float64)
        else:
            top = 0
            while 2 ** (top + 1) - 1 <= self.m_e and top < self.depth:
                top += 1
            # only the top levels, as the kernel recalls them to order the experts (the
            # points between the strided ones stay unset)
            paths = self._blas_paths(s, g, self._stacked[:top], k)
            coarse = paths[:, :, ::2 ** (self.depth - top)].astype(np.float64)
            keys = np.linalg.norm(np.diff(coarse, axis=2), axis=3).sum(axis=2)
        keys = np.where(np.isnan(keys), np.inf, keys)
        return np.argsort(keys, axis=1, kind="stable")

    def _blas_paths(self, s, g, stacked, e, chunk=1024, threads=None):
        threads = threads or os.cpu_count() or 1
        n = len(s)
        out = np.empty((n, e, 2**self.depth + 1, self.dim), dtype=np.float32)
        spans = [(lo, min(n, lo + chunk)) for lo in range(0, n, chunk)]

        def work(span):
            lo, hi = span
            out[lo:hi] = self._recall_block(s[lo:hi], g[lo:hi], stacked, e)

        if threads > 1 and len(spans) > 1:
            from concurrent.futures import ThreadPoolExecutor

            from threadpoolctl import threadpool_limits

            with threadpool_limits(1, user_api="blas"), ThreadPoolExecutor(threads) as pool:
                list(pool.map(work, spans))
        else:
            for span in spans:
                work(span)
        return out

    def _check_batch(self, starts, goals):
        s = np.atleast_2d(np.asarray(starts, dtype=np.float32))
        g = np.atleast_2d(np.asarray(goals, dtype=np.float32))
        if s.shape != g.shape or s.ndim != 2 or s.shape[1] != self.dim:
            raise InputError(f"starts and goals must both have shape (n, {self.dim}); got "
                             f"{s.shape} and {g.shape}")
        return np.ascontiguousarray(s), np.ascontiguousarray(g)

    def _recall_block(self, s, g, stacked, e):
        """Recall one chunk for the ``e`` experts whose levels ``stacked`` holds.  Bias rows
        are folded into the matrices (a constant-1 column rides along), and two ping-pong
        buffers are reused by every layer: at this size the passes over memory cost more
        than the arithmetic."""
        n, dim = len(s), self.dim
        pts = np.empty((2**self.depth + 1, e, n, dim), dtype=np.float32)
        pts[0], pts[-1] = s, g
        k_max = max(len(ia) for _, ia, _, _ in self._plan) * e
        width = max(m.shape[2] for mats, *_ in stacked for m in mats)
        bufs = [np.empty(k_max * n * max(width, 2 * dim + 1), dtype=np.float32) for _ in range(2)]
        for (mats, ia, ib, it) in stacked:
            k = len(ia)
            x = bufs[0][:e * k * n * (2 * dim + 1)].reshape(e, k, n, 2 * dim + 1)
            x[:, :, :, :dim] = pts[ia].transpose(1, 0, 2, 3)
            x[:, :, :, dim:2 * dim] = pts[ib].transpose(1, 0, 2, 3)
            x[:, :, :, 2 * dim] = 1.0
            x = x.reshape(e * k, n, 2 * dim + 1)
            last = len(mats) - 1
            for i, m in enumerate(mats):
                y = bufs[(i + 1) % 2][:e * k * n * m.shape[2]].reshape(e * k, n, m.shape[2])
                np.matmul(x, m, out=y)
                if i < last:
                    np.maximum(y, 0, out=y)
                x = y
            pts[it] = x.reshape(e, k, n, dim).transpose(1, 0, 2, 3) + 0.5 * (pts[ia] + pts[ib])
        return pts.transpose(2, 1, 0, 3)

    def _stack_level(self, ws):
        """Per layer, (k, in + 1, out [+ 1]) matrices: the bias as the last input row."""
        mats = []
        last = len(ws) - 1
        for li, (w, b) in enumerate(ws):
            k, n_in, n_out = w.shape
            extra = 0 if li == last else 1
            m = np.zeros((k, n_in + 1, n_out + extra), dtype=np.float32)
            m[:, :n_in, :n_out] = w
            m[:, n_in, :n_out] = b[:, 0, :]
            if extra:
                m[:, n_in, n_out] = 1.0
            mats.append(m)
        return mats

    # -- verified answers: compiled, one query or many ---------------------
    def plan(self, starts, goals, adaptive: bool = True, stitch: bool = True):
        """Verified recall of many queries: (paths (n, 2^d + 1, dim), verified (n,), expert (n,)).

        Each path is the first of the experts' candidates (in the gate's order) that is
        exactly collision-free against the real obstacles (``verified`` True), or a clear
        mix of the experts' top levels (expert ``fastpath.MIXED``).  Where there is
        neither and ``stitch`` is set (the default), the query is split at an expert's
        midpoint and each half answered the same way, as a query of its own one level
        shallower (expert ``fastpath.STITCHED``, :func:`fastpath._stitch`): networks and
        the exact check only, no planner.  Where that fails too, the shortest candidate,
        with ``verified`` False (repair it).

        ``adaptive`` (the default) recalls each candidate coarse to fine and runs a
        node's network only where its span's straight chord comes nearer an obstacle
        than the environment's inflation: a span whose chord keeps that clearance is
        straightened (its points evenly on the chord).  Every point it recalls is the
        full hierarchy's, so it answers every query the full hierarchy answers, with a
        path no longer than the same expert's full one.  Where the inflation is 0 (or
        below 1e-5 of the bounds' scale) there is no clearance to keep and every network
        runs.  ``adaptive=False``: the paper's full hierarchy, all 2^d - 1 networks of
        each candidate.

        Blocks of 64 queries in parallel (numba threads).  Each block makes its tries
        together (:func:`fastpath._grouped_tries`): in round r every query not yet
        answered tries the r-th expert of its order, level by level, and four queries that
        need the same network at a level go through it at once, its weights read once for
        the four.  Each query's sums run in the same order as in :meth:`plan_one`, so the
        answers are the same bits.  What follows the tries (mixes, stitches) runs one
        query at a time, those queries dealt to the threads in turn.  Measured side by
        side on the suite's 15 kept models (``python bench/recall_ab.py``, batches of
        distinct queries): 1.17-1.75 times the batch rate of one query at a time.
        """
        import numba

        from .fastpath import _plan_many

        s, g = self._check_batch(starts, goals)
        n = len(s)
        out = np.empty((n, 2**self.depth + 1, self.dim), dtype=np.float32)
        chosen = np.empty(n, dtype=np.int64)
        verified = np.empty(n, dtype=np.bool_)
        if n:
            _plan_many(*self._nets, *self._gate, self._use_gate, self.experts,
                       self.m_e, self.depth, s, g, *self.obstacles.args(), self.margin,
                       bool(adaptive), bool(stitch), numba.get_num_threads(), out, chosen,
                       verified)
        return out, verified, chosen

    def _one_args(self, adaptive: bool, stitch: bool):
        """Per thread, :func:`fastpath._plan_one`'s whole argument tuple with its scratch
        arrays, built once: the call then costs the compiled kernel and its dispatch, not
        the Python around it (measured: the wrapper took 10 of a 40 us recall)."""
        cache = getattr(self._tls, "args", None)
        if cache is None:
            cache = self._tls.args = {}
        args = cache.get((adaptive, stitch))
        if args is None:
            args = (*self._nets, *self._gate, self._use_gate, self.experts, self.m_e, self.depth,
                    np.empty((2, self.dim), dtype=np.float32), *self.obstacles.args(),
                    self.margin, adaptive, stitch,
                    np.empty((2**self.depth + 1, self.dim), dtype=np.float32))
            cache[(adaptive, stitch)] = args
        return args

    def plan_one(self, start, goal, adaptive: bool = True, stitch: bool = True):
        """One verified query: (path (2^d + 1, dim), verified), in one compiled call
        (``adaptive``, ``stitch``: as in :meth:`plan`)."""
        args = self._one_args(bool(adaptive), bool(stitch))
        ends = args[8]
        try:  # two len() calls and numpy's own checks: nothing slower in the way of a fast call
            if len(start) != self.dim or len(goal) != self.dim:  # (numpy would broadcast one)
                raise ValueError
            ends[0] = start
            ends[1] = goal
        except (ValueError, TypeError):
            raise InputError(f"start and goal must each have {self.dim} coordinates, got "
                             f"{_count(start)} and {_count(goal)}") from None
        ok = self._kernel_one(*args)[1]
        return args[-1].copy(), ok

    def recall(self, starts, goals, chunk: int = 1024, threads: int | None = None) -> np.ndarray:
        """(n, dim) -> (n, 2^d + 1, dim): the networks' answer, every point recalled, no
        planner involved (with K = 1 the one hierarchy's path; otherwise the choice of
        :meth:`plan` with ``adaptive=False`` and ``stitch=False``: the hierarchy's own
        answer)."""
        if self.experts == 1:
            return self.candidates(starts, goals, chunk, threads)[:, 0]
        return self.plan(starts, goals, adaptive=False, stitch=False)[0]

    def recall_one(self, start, goal) -> np.ndarray:
        """One path, (2^d + 1, dim): :meth:`recall` for one query."""
        return self.plan_one(start, goal, adaptive=False, stitch=False)[0]

    # -- checked entry point for users -----------------------------------
    def recall_checked(self, start, goal, adaptive: bool = True, stitch: bool = True,
                       env=None, where: str | None = None):
        """(path, verified) for one query, after checking the endpoints against bounds and
        obstacles (:meth:`plan_one`; ``adaptive``, ``stitch`` as in :meth:`plan`).

        ``env``: the world the path must be clear in where it is not the model's own (its
        environment file edited since the training; the model's dimension), named
        ``where`` in messages: the endpoints are checked against it, and so is the path,
        which the networks recall as ever."""
        world = self.env if env is None else env
        low, high = ((self.low, self.high) if world is None else
                     (np.asarray(world.bounds.low, float), np.asarray(world.bounds.high, float)))
        s = np.asarray(start, dtype=float)
        g = np.asarray(goal, dtype=float)
        for name, p in (("start", s), ("goal", g)):
            if p.shape != (self.dim,):
                raise InputError(f"--{name}: expected {self.dim} coordinates, got {p.size}")
            if not np.all(np.isfinite(p)):
                raise InputError(f"--{name}: coordinates must be finite numbers")
            if np.any(p < low) or np.any(p > high):
                raise InputError(f"--{name} {p.tolist()} lies outside the bounds "
                                 f"{low.tolist()} .. {high.tolist()}"
                                 + (f" of {where}" if env is not None and where else ""))
        if world is not None:
            name_it = where if env is not None and where else f"environment '{world.name}'"
            for name, p in (("start", s), ("goal", g)):
                if not world.free(p[None], inflated=False)[0]:
                    raise InputError(f"--{name} {p.tolist()} lies inside an obstacle of {name_it}")
        path, ok = self.plan_one(s, g, adaptive, stitch)
        if env is not None:
            from .fastpath import Obstacles

            ok = bool(Obstacles(env).paths_free(path.astype(np.float64)[None])[0])
        return path.astype(float), ok


def _count(x) -> str:
    """How many coordinates ``x`` has, for a message (any object: a ragged list too)."""
    return str(len(x)) if hasattr(x, "__len__") else "1"


def _bounds_only(model):
    """Obstacles of a model without an environment: none; the check covers the bounds."""
    from types import SimpleNamespace

    from .env import Region
    from .fastpath import Obstacles

    bounds = Region(tuple(map(float, model.low)), tuple(map(float, model.high)))
    return Obstacles(SimpleNamespace(dimension=model.dim, obstacles=(), bounds=bounds))


def weights_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_model(model_dir: Path) -> Model:
    """Load a model directory written by the train stage (card.json + weights.pt)."""
    from .modelcard import check_weights, read_card

    model_dir = Path(model_dir)
    card_path = model_dir / "card.json"
    weights_path = model_dir / "weights.safetensors"
    for p in (card_path, weights_path):
        if not p.is_file():
            raise ArtifactError(f"{p}: not found; train a model first (`pipeline run train`) or "
                                f"pass --model with a trained model directory")
    card = read_card(card_path)
    if card.get("card_version") != CARD_VERSION:
        raise ArtifactError(f"{card_path}: card version {card.get('card_version')}, expected "
                            f"{CARD_VERSION}; retrain with this version (`pipeline run train`)")
    if card.get("weights_sha256") != weights_digest(weights_path):
        raise ArtifactError(f"{card_path}: does not match {weights_path} (sha256 differs); the "
                            f"two files come from different trainings: retrain or restore both")
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    try:
        state = load_file(weights_path)  # no torch needed at inference
    except (SafetensorError, OSError, ValueError) as exc:
        raise ArtifactError(f"{weights_path}: cannot be read ({exc}); retrain") from None
    arch = card["architecture"]
    n_layers = arch["hidden_layers"] + 1
    try:
        layers = [(state[f"layers.{i}.weight"], state[f"layers.{i}.bias"]) for i in range(n_layers)]
    except KeyError as exc:
        raise ArtifactError(f"{weights_path}: missing tensor {exc}; the weights do not match the "
                            f"card's architecture") from None
    check_weights(card, layers, weights_path)
    norm = card["normalisation"]
    return Model(depth=card["depth"], dim=card["dimension"], low=np.asarray(norm["low"], float),
                 high=np.asarray(norm["high"], float), layers=layers, card=card,
                 env_json=json.dumps(card["environment"]) if card.get("environment") else None,
                 experts=int(card.get("experts", 1)),
                 expert_nodes=int(card.get("expert_nodes", 0)),
                 out_scale=state.get("out_scale"),
                 gate=[(state[f"gate.{i}.weight"], state[f"gate.{i}.bias"])
                       for i in range(len([k for k in state if k.startswith("gate.") and
                                           k.endswith(".weight")]))] or None)
