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

CARD_VERSION = 1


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
    depth: int
    dim: int
    low: np.ndarray
    high: np.ndarray
    layers: list  # [(W (K, in, out), b (K, out))], K = 2^d - 1, heap order
    card: dict
    env_json: str | None = None

    def __post_init__(self):
        self.center = ((self.low + self.high) / 2).astype(np.float32)
        self.half = ((self.high - self.low) / 2).astype(np.float32)
        self._plan = level_plan(self.depth)
        self._levels = [(self._fold_norm(nets), ia, ib, it) for nets, ia, ib, it in self._plan]
        self._single = [self._fuse_level(ws, ia, ib, it) for ws, ia, ib, it in self._levels]
        self._stacked = [(self._stack_level(ws), ia, ib, it) for ws, ia, ib, it in self._levels]
        self._tls = threading.local()

    def _fold_norm(self, nets):
        """The level's stacked layers, in raw coordinates: normalisation folded into them.

        The networks see x_n = (x - c) / h and emit y_n with y = y_n h + c; so the
        first layer becomes W / h (rows), b - (c / h) W, and the last W h, b h + c.
        """
        c = np.tile(self.center.astype(np.float64), 2)
        h = np.tile(self.half.astype(np.float64), 2)
        ws = [(w[nets - 1].astype(np.float64), b[nets - 1][:, None, :].astype(np.float64))
              for w, b in self.layers]
        w0, b0 = ws[0]
        ws[0] = (w0 / h[None, :, None], b0 - np.matmul((c / h)[None, None, :], w0))
        wl, bl = ws[-1]
        ws[-1] = (wl * self.half[None, None, :], bl * self.half + self.center)
        return [(w.astype(np.float32), b.astype(np.float32)) for w, b in ws]

    # -- batched ----------------------------------------------------------
    def recall(self, starts, goals, chunk: int = 1024, threads: int | None = None) -> np.ndarray:
        """(n, dim) starts and goals -> (n, 2^d + 1, dim) paths.

        Chunks of ``chunk`` pairs keep the activations in cache; numpy's matmul
        releases the GIL, so ``threads`` chunks (default: one per core) run at
        once, with BLAS held to one thread each so the two kinds of threads do
        not fight over the cores (measured: 0.6 against 1.4 million paths/s).
        """
        threads = threads or os.cpu_count() or 1
        s = np.atleast_2d(np.asarray(starts, dtype=np.float32))
        g = np.atleast_2d(np.asarray(goals, dtype=np.float32))
        if s.shape != g.shape or s.shape[1] != self.dim:
            raise InputError(f"starts and goals must both have shape (n, {self.dim}); got "
                             f"{s.shape} and {g.shape}")
        n = len(s)
        out = np.empty((n, 2**self.depth + 1, self.dim), dtype=np.float32)
        spans = [(lo, min(n, lo + chunk)) for lo in range(0, n, chunk)]

        def work(span):
            lo, hi = span
            out[lo:hi] = self._recall_block(s[lo:hi], g[lo:hi])

        if threads > 1 and len(spans) > 1:
            from concurrent.futures import ThreadPoolExecutor

            from threadpoolctl import threadpool_limits

            with threadpool_limits(1, user_api="blas"), ThreadPoolExecutor(threads) as pool:
                list(pool.map(work, spans))
        else:
            for span in spans:
                work(span)
        return out

    def _recall_block(self, s, g):
        """Recall one chunk.  Bias rows are folded into the matrices (a constant-1
        column rides along), and two ping-pong buffers are reused by every layer:
        at this size the passes over memory cost more than the arithmetic."""
        n, dim = len(s), self.dim
        pts = np.empty((2**self.depth + 1, n, dim), dtype=np.float32)
        pts[0], pts[-1] = s, g
        k_max = max(len(ia) for _, ia, _, _ in self._levels)
        width = max(m.shape[2] for mats, *_ in self._stacked for m in mats)
        bufs = [np.empty(k_max * n * max(width, 2 * dim + 1), dtype=np.float32) for _ in range(2)]
        for (mats, ia, ib, it) in self._stacked:
            k = len(ia)
            x = bufs[0][:k * n * (2 * dim + 1)].reshape(k, n, 2 * dim + 1)
            x[:, :, :dim] = pts[ia]
            x[:, :, dim:2 * dim] = pts[ib]
            x[:, :, 2 * dim] = 1.0
            last = len(mats) - 1
            for i, m in enumerate(mats):
                y = bufs[(i + 1) % 2][:k * n * m.shape[2]].reshape(k, n, m.shape[2])
                np.matmul(x, m, out=y)
                if i < last:
                    np.maximum(y, 0, out=y)
                x = y
            pts[it] = x
        return pts.transpose(1, 0, 2)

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

    # -- one query --------------------------------------------------------
    def _fuse_level(self, ws, ia, ib, it):
        """One level as a chain of plain 2D matrices acting on the whole point vector.

        The state is v = [all 2^d + 1 points, flattened | 1].  The first matrix
        gathers each network's two input points itself; hidden layers are block
        diagonal with a constant-1 unit carrying the bias (relu(1) = 1); the last
        matrix scatters each network's output into its point's slots, so a level
        is ``v += relu(...relu(v @ A0)... ) @ A_last``: two numpy calls a layer.
        """
        dim, k = self.dim, len(ia)
        n_v = (2**self.depth + 1) * dim + 1
        mats = []
        last = len(ws) - 1
        for li, (w, b) in enumerate(ws):
            n_in, n_out = w.shape[1], w.shape[2]
            rows = n_v if li == 0 else k * n_in + 1
            cols = n_v if li == last else k * n_out + 1
            m = np.zeros((rows, cols), dtype=np.float32)
            for j in range(k):
                if li == 0:
                    src = np.r_[ia[j] * dim:(ia[j] + 1) * dim, ib[j] * dim:(ib[j] + 1) * dim]
                else:
                    src = np.arange(j * n_in, (j + 1) * n_in)
                dst = (np.arange(it[j] * dim, (it[j] + 1) * dim) if li == last
                       else np.arange(j * n_out, (j + 1) * n_out))
                m[np.ix_(src, dst)] = w[j]
                m[rows - 1, dst] = b[j, 0]
            if li != last:
                m[rows - 1, cols - 1] = 1.0  # keep the constant-1 unit alive
            mats.append(m)
        return mats

    def _buffers(self):
        """Per-thread scratch for :meth:`recall_one`, allocated once: fixed addresses keep
        its timing steady (fresh temporaries made it swing between 23 and 40 us)."""
        bufs = getattr(self._tls, "bufs", None)
        if bufs is None:
            n_v = (2**self.depth + 1) * self.dim + 1
            bufs = (np.zeros(n_v, dtype=np.float32),
                    [[np.empty(m.shape[1], dtype=np.float32) for m in mats] for mats in self._single])
            self._tls.bufs = bufs
        return bufs

    def recall_one(self, start, goal) -> np.ndarray:
        """One path, (2^d + 1, dim), with as few numpy calls as possible."""
        dim = self.dim
        v, outs = self._buffers()
        v[:] = 0.0
        v[:dim] = start
        v[-1 - dim:-1] = goal
        v[-1] = 1.0
        for mats, bufs in zip(self._single, outs):
            h = v
            last = len(mats) - 1
            for i, (m, out) in enumerate(zip(mats, bufs)):
                np.dot(h, m, out=out)
                if i < last:
                    np.maximum(out, 0, out=out)
                h = out
            v += h
        return v[:-1].reshape(-1, dim).copy()

    # -- checked entry point for users -----------------------------------
    def recall_checked(self, start, goal) -> np.ndarray:
        """Recall one path after checking the endpoints against bounds and obstacles."""
        s = np.asarray(start, dtype=float)
        g = np.asarray(goal, dtype=float)
        for name, p in (("start", s), ("goal", g)):
            if p.shape != (self.dim,):
                raise InputError(f"--{name}: expected {self.dim} coordinates, got {p.size}")
            if not np.all(np.isfinite(p)):
                raise InputError(f"--{name}: coordinates must be finite numbers")
            if np.any(p < self.low) or np.any(p > self.high):
                raise InputError(f"--{name} {p.tolist()} lies outside the bounds "
                                 f"{self.low.tolist()} .. {self.high.tolist()}")
        if self.env_json:
            from .env import env_from_json

            env = env_from_json(self.env_json)
            for name, p in (("start", s), ("goal", g)):
                if not env.free(p[None], inflated=False)[0]:
                    raise InputError(f"--{name} {p.tolist()} lies inside an obstacle of "
                                     f"environment '{env.name}'")
        return self.recall_one(s, g).astype(float)


def weights_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_model(model_dir: Path) -> Model:
    """Load a model directory written by the train stage (card.json + weights.pt)."""
    model_dir = Path(model_dir)
    card_path = model_dir / "card.json"
    weights_path = model_dir / "weights.safetensors"
    for p in (card_path, weights_path):
        if not p.is_file():
            raise ArtifactError(f"{p}: not found; train a model first (`pipeline run train`) or "
                                f"pass --model with a trained model directory")
    card = art.read_json(card_path)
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
    norm = card["normalisation"]
    return Model(depth=card["depth"], dim=card["dimension"], low=np.asarray(norm["low"], float),
                 high=np.asarray(norm["high"], float), layers=layers, card=card,
                 env_json=json.dumps(card["environment"]) if card.get("environment") else None)
