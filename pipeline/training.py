"""Training library of the train stage (:mod:`stages.train`): split pairs, train the 2^d - 1 networks, save model, card and curves."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from . import artifacts as art
from . import paths
from .errors import PipelineError
from .env import Environment
from .seeds import derive_seed
from .params import Params
from .recall import CARD_VERSION

GATE_LAYERS, GATE_UNITS = 2, 32  # the experts' gate: start and goal -> a score per expert


def split_pairs(pair_ids: np.ndarray, n_test: int, val_fraction: float, seed: int):
    """Deterministic pair-level split: (train, val, test) pair ids, each sorted.

    Decided by a seeded permutation of the sorted unique ids, so the split is a
    function of the ids and the seed alone, never of file order.
    """
    ids = np.unique(pair_ids)
    perm = np.random.default_rng(derive_seed(seed, "split")).permutation(ids)
    test = np.sort(perm[:n_test])
    rest = perm[n_test:]
    n_val = int(round(val_fraction * len(rest)))
    return np.sort(rest[n_val:]), np.sort(rest[:n_val]), test


class MidpointData:
    """The midpoint tables as dense arrays: X (K, n_pairs, 2 dim), Y (K, n_pairs, dim).

    Rows of every network are aligned by pair id, so one index selects the same
    pairs in all K tables without copying per network.
    """

    def __init__(self, table: pa.Table, dim: int):
        net = table.column("network").to_numpy()
        pid = table.column("pair_id").to_numpy()
        self.k = int(net.max()) if len(net) else 0
        order = np.lexsort((pid, net))
        self.pair_ids = np.unique(pid)
        n = len(self.pair_ids)
        if len(table) != self.k * n:
            raise ValueError("midpoint table is not complete: every network needs every pair")
        a = art.column_points(table, "input_a")[order].reshape(self.k, n, dim)
        b = art.column_points(table, "input_b")[order].reshape(self.k, n, dim)
        self.x = np.concatenate([a, b], axis=2)
        self.y = art.column_points(table, "target")[order].reshape(self.k, n, dim)
        # the pairs' other valid routes: alt_x (R, K, n, 2 dim), alt_y (R, K, n, dim), alt_valid (R, n)
        self.alt_x = np.zeros((0, self.k, n, 2 * dim))
        self.alt_y = np.zeros((0, self.k, n, dim))
        self.alt_valid = np.zeros((0, n), dtype=bool)
        if "alt_target" in table.column_names and len(table):
            self._read_alternatives(table, order, n, dim)

    def _read_alternatives(self, table, order, n, dim):
        from .dataset import ALT_COLUMNS

        cols = [table.column(c).combine_chunks().take(pa.array(order)) for c in ALT_COLUMNS]
        counts = pc.list_value_length(cols[0]).to_numpy(zero_copy_only=False).reshape(self.k, n)
        r = int(counts.max()) if counts.size else 0
        if r == 0:
            return
        if (counts != counts[:1]).any():
            raise ValueError("midpoint table: a pair has different numbers of other routes in "
                             "different networks")
        valid = np.arange(r)[:, None] < counts[0][None, :]  # (R, n)
        flat = [c.flatten().flatten().to_numpy(zero_copy_only=False).reshape(-1, dim) for c in cols]
        out = []
        for f in flat:
            full = np.zeros((self.k, n, r, dim))
            full[np.broadcast_to(valid.T[None], (self.k, n, r))] = f
            out.append(full.transpose(2, 0, 1, 3))
        self.alt_x = np.concatenate([out[0], out[1]], axis=3)
        self.alt_y = out[2]
        self.alt_valid = valid

    def rows(self, ids: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.pair_ids, ids)


def route_clusters(x: np.ndarray, y: np.ndarray, k: int, seed: int, iters: int = 30) -> np.ndarray:
    """A first route label per pair, for the experts' winner-takes-all training to start from.

    Each pair is described by how far every node's target lies from the middle of its
    two inputs (normalised: (M, N, 2 dim) inputs, (M, N, dim) targets), i.e. by which
    way the path bends where; k-means (k-means++ seeding, seeded) groups the pairs.
    """
    from .routes import kmeans

    n = x.shape[1]
    dim = y.shape[2]
    feats = (y - (x[..., :dim] + x[..., dim:]) / 2).transpose(1, 0, 2).reshape(n, -1)
    return kmeans(feats, k, seed, iters)


def route_tables(data: "MidpointData", env: Environment, scale: np.ndarray):
    """Every route of every pair as training tables, route 0 the pair's own:
    (x (R, M, n, 2 dim) normalised inputs, y (R, M, n, dim) offset targets in units of
    ``scale``, valid (R, n))."""
    dim = env.dimension
    xr = normalise_inputs(np.concatenate([data.x[None], data.alt_x]), env)
    yr = normalise(np.concatenate([data.y[None], data.alt_y]), env)
    yr = (yr - (xr[..., :dim] + xr[..., dim:]) / 2) / scale[None, :, None, None]
    valid = np.concatenate([np.ones((1, data.x.shape[1]), dtype=bool), data.alt_valid])
    return xr, yr, valid


def first_routes(yr: np.ndarray, valid: np.ndarray, label: np.ndarray, rows: np.ndarray,
                 k: int) -> np.ndarray:
    """(K, n): the route each expert starts from, per pair: the valid route nearest the mean
    bend of the training pairs whose own route fell in that expert's cluster (``label``,
    per training row ``rows``), so that the experts start on different routes."""
    r, _m, n, _d = yr.shape
    feats = yr.transpose(0, 2, 1, 3).reshape(r, n, -1)
    own = feats[0, rows]
    centres = np.stack([own[label == j].mean(0) if (label == j).any() else own[0] for j in range(k)])
    d = ((feats[:, None] - centres[None, :, None]) ** 2).sum(-1)  # (R, K, n)
    d = np.where(valid[:, None, :], d, np.inf)
    return d.argmin(0)


def offset_targets(xn: np.ndarray, yn: np.ndarray, rows: np.ndarray):
    """Each network's target as an offset from the middle of its two inputs, in units of
    the offset's RMS over the training rows: (targets (M, N, dim), scale (M,)).

    Deep levels then learn small corrections at the same loss scale as N1, instead of
    re-deriving points that lie almost on their chord (measured: better precision at
    every level)."""
    dim = yn.shape[2]
    off = yn - (xn[..., :dim] + xn[..., dim:]) / 2
    scale = np.sqrt((off[:, rows] ** 2).mean(axis=(1, 2))) if len(rows) else np.ones(len(yn))
    scale = np.maximum(scale, SCALE_FLOOR)
    return off / scale[:, None, None], scale


SCALE_FLOOR = 1e-6  # the offsets' scale is at least this (normalised): no division by ~0
CONSTANT_RMS = 1e-9  # an offset RMS at or below this is rounding, not an offset (measured on
# rooms2d-s1's 63 nodes: 29 at 1e-16 to 2.5e-16, the next at 6.2e-4)


def constant_nodes(xn: np.ndarray, yn: np.ndarray, rows: np.ndarray) -> tuple:
    """The nodes (0-based) whose target is the middle of their two inputs on every training
    row (normalised inputs (M, N, 2 dim), targets (M, N, dim)): an offset RMS of at most
    :data:`CONSTANT_RMS`, for :func:`pipeline.nets.constant_networks`."""
    if not len(rows):
        return ()
    dim = yn.shape[2]
    off = yn[:, rows] - (xn[:, rows, :dim] + xn[:, rows, dim:]) / 2
    return tuple(np.flatnonzero(np.sqrt((off ** 2).mean(axis=(1, 2))) <= CONSTANT_RMS).tolist())


def depth_limit(root: Path, share: float, target: float) -> str | None:
    """Why more pairs or wider networks would not help, or None: the midpoints stage's depth
    is the limit where the dataset's own 2^d + 1 points keep fewer than ``target`` of its
    paths clear of the real obstacles (its ``oracle_real_obstacles``: the ceiling) and the
    networks already answer as many training pairs as that (``share``).  Then the points
    are too few (``midpoints.max_depth``, or a fixed ``midpoints.depth``), not the data."""
    try:
        meta = art.read_metadata(root / paths.MIDPOINTS)
        depth = int(meta["extra"]["depth"])
        choice = meta["extra"]["depth_choice"]
        ceiling = float(choice["oracle_real_obstacles"])
    except (PipelineError, KeyError, TypeError, ValueError):
        return None  # no dataset, or one from before the choice was recorded
    if ceiling >= target or share < ceiling:
        return None
    if choice.get("rule") != "auto":
        raise_it = "raise midpoints.depth (or set it to auto)"
    elif depth >= int(meta.get("params", {}).get("max_depth", depth)):
        raise_it = "raise midpoints.max_depth for more points per path"
    else:  # auto stopped below its cap: its own target was met at the inflated clearance
        raise_it = ("raise midpoints.oracle_target (the share of paths the depth must keep "
                    "clear), or lower train.fit_target")
    return (f"the depth is the limit, not the data: at depth {depth} the dataset's own points "
            f"keep only {ceiling * 100:.1f}% of its paths clear of the obstacles, and recall "
            f"already answers {share * 100:.1f}%; {raise_it}")


def val_at_best(curves: dict, info: dict, net: int, best_epoch: int):
    """Network ``net``'s validation loss at its best epoch; epoch 0 is the weights before any
    training: a constant network's (all zero, never trained: its loss is the same every
    epoch) or a warm start's (``warm_start_val``)."""
    if best_epoch > 0:
        return curves["val"][best_epoch - 1][net]
    if net in info.get("constant_networks", ()) or "warm_start_val" not in info:
        return curves["val"][0][net] if curves["val"] else None
    return info["warm_start_val"][net]


def train_at_best(curves: dict, info: dict, net: int, best_epoch: int):
    """Network ``net``'s training loss at its best epoch, as :func:`val_at_best`; None for a
    warm start's own weights kept (no epoch trained them on these pairs)."""
    if best_epoch > 0:
        return curves["train"][best_epoch - 1][net]
    if net in info.get("constant_networks", ()):
        return curves["train"][0][net]
    return None


def normalise(points: np.ndarray, env: Environment) -> np.ndarray:
    low = np.asarray(env.bounds.low)
    high = np.asarray(env.bounds.high)
    return (points - (low + high) / 2) / ((high - low) / 2)


def normalise_inputs(x: np.ndarray, env: Environment) -> np.ndarray:
    """Normalise network inputs (..., 2 dim): both endpoints by the bounds."""
    dim = env.dimension
    return np.concatenate([normalise(x[..., :dim], env), normalise(x[..., dim:], env)], axis=-1)


def save_model(model_dir: Path, model, curves, info, env, depth, params: Params, scale,
               dataset_md5: str, split: dict, gate=None, curves_png: "CurvesPlot | None" = None) -> None:
    from safetensors.numpy import save as st_save

    weights = {k: v.numpy() for k, v in model.state_dict().items()}
    # each network's offset scale, by the network layout of the experts
    from .nets import network_layout

    node, _ = network_layout(len(scale), info["experts"], info["expert_nodes"])
    weights["out_scale"] = np.asarray(scale, dtype=np.float32)[node]
    if gate is not None:  # the experts' gate: start and goal -> a score per expert
        for i, (w, b) in enumerate(gate.numpy_layers()):
            weights[f"gate.{i}.weight"], weights[f"gate.{i}.bias"] = w, b
    blob = st_save(weights)
    art.write_bytes(model_dir / "weights.safetensors", blob)
    k = model.k
    epochs = curves["epoch"]
    rows = {"epoch": [], "network": [], "train_loss": [], "val_loss": []}
    for e_i, e in enumerate(epochs):
        for net in range(k):
            rows["epoch"].append(e)
            rows["network"].append(net + 1)
            rows["train_loss"].append(curves["train"][e_i][net])
            rows["val_loss"].append(curves["val"][e_i][net] if curves["val"] else None)
    table = pa.table({"epoch": pa.array(rows["epoch"], pa.int32()),
                      "network": pa.array(rows["network"], pa.int32()),
                      "train_loss": pa.array(rows["train_loss"], pa.float64()),
                      "val_loss": pa.array(rows["val_loss"], pa.float64())})
    meta = art.make_metadata("learning_curves", "train", params.section_dict("train"), env,
                             params.seed, {k_: v for k_, v in info.items() if k_ != "train_seconds"})
    art.write_table(model_dir / "learning_curves.parquet", table, meta)
    card = {
        "card_version": CARD_VERSION,
        "depth": depth,
        "dimension": env.dimension,
        "networks": k,
        "experts": info["experts"],
        "expert_nodes": info["expert_nodes"],
        "gate": ({"hidden_layers": GATE_LAYERS, "hidden_units": GATE_UNITS,
                  "accuracy": info.get("gate_accuracy")}
                 if gate is not None else None),
        "target": "offset from the middle of the two inputs, times out_scale (normalised)",
        "architecture": {"inputs": 2 * env.dimension, "outputs": env.dimension,
                         "hidden_layers": params.train.hidden_layers,
                         "hidden_units": params.train.hidden_units, "activation": "relu",
                         "layout": "layers.i.weight (K, in, out), layers.i.bias (K, out); "
                                   "network k = 1..K in heap order"},
        "normalisation": {"low": list(env.bounds.low), "high": list(env.bounds.high),
                          "rule": "x_n = (x - (low + high) / 2) / ((high - low) / 2)"},
        "environment": env.to_json(),
        "env_hash": env.hash,
        "dataset": {"path": paths.MIDPOINTS, "md5": dataset_md5},
        "split": split,
        "training": {
            "params": params.section_dict("train"), "seed": params.seed,
            "epochs_run": info["epochs_run"], "best_epoch": info["best_epoch"], "steps": info["steps"],
            "best_epochs": info["best_epochs"],
            # the share of the training and validation pairs that recall answers with a
            # collision-free path from the networks alone: below the oracle's, they underfit
            "clear_share": info.get("clear_share"),
            "fit_rounds": info.get("fit_rounds"),  # more schedules where they underfit
            # pairs with another valid route (0: the experts trained winner-takes-all)
            "route_pairs": info.get("route_pairs"),
            # networks not trained (0-based positions in best_epochs and the weights' first
            # axis; learning_curves.parquet's network is this + 1): their node's target
            # offset is 0 on every training pair, so they are all zero and recall puts the
            # point at the middle of its two inputs
            "constant_networks": info.get("constant_networks", []),
            "train_loss_at_best": [train_at_best(curves, info, j, e)
                                   for j, e in enumerate(info["best_epochs"])],
            "val_loss_at_best": ([val_at_best(curves, info, j, e)
                                  for j, e in enumerate(info["best_epochs"])]
                                 if curves["val"] else None),
        },
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
    }
    art.write_json(model_dir / "card.json", card)
    png = curves_png.result() if curves_png is not None else None
    if png is None:  # no child, or it failed: draw here (the same bytes)
        from .plots import learning_curves_png

        png = learning_curves_png(curves, k, info.get("constant_networks", ()))
    art.write_bytes(model_dir / "learning_curves.png", png)


class CurvesPlot:
    """The learning-curves PNG drawn by a child process (:func:`pipeline.plots._curves_child`)
    while this one goes on, e.g. with the gate's training: starting matplotlib and drawing
    took 1.3 s of the train stage's critical path.  :meth:`result` waits for the bytes;
    None where the child failed (the caller then draws them itself).  The child dies with
    this process."""

    TIMEOUT_S = 120  # a child that takes longer is killed, and the plot drawn here

    def __init__(self, curves: dict, k: int, constant=()):
        import json
        import os
        import subprocess
        import sys
        import tempfile

        self.proc = self.out = self.data = None
        # the curves go through a file: a pipe holds 64 KiB, the default training's curves
        # 150 KB, and writing them would wait for the child to start
        try:
            fd, self.data = tempfile.mkstemp(prefix="lmln-curves-", suffix=".json")
            with os.fdopen(fd, "w") as fh:
                json.dump({"curves": curves, "k": k, "constant": list(constant)}, fh)
            root = str(Path(__file__).resolve().parent.parent)  # this very package, whatever the cwd
            code = ("import sys; sys.path.insert(0, sys.argv[1]); from pipeline.plots import "
                    "_curves_child; sys.exit(_curves_child(sys.argv[1:]))")
            self.out = tempfile.TemporaryFile()
            self.proc = subprocess.Popen([sys.executable, "-c", code, root, str(os.getpid()), self.data],
                                         stdin=subprocess.DEVNULL, stdout=self.out,
                                         stderr=subprocess.DEVNULL)
        except (OSError, ValueError):
            self.close()

    def result(self) -> bytes | None:
        if self.proc is None:
            return None
        import subprocess

        png, ok = b"", False
        try:
            ok = self.proc.wait(timeout=self.TIMEOUT_S) == 0
            self.out.seek(0)
            png = self.out.read()
            ok = ok and png.startswith(b"\x89PNG")
        except (OSError, ValueError, subprocess.TimeoutExpired):
            ok = False
        self.close()
        return png if ok else None

    def close(self) -> None:
        import os

        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.proc = None
        if self.out is not None:
            self.out.close()
            self.out = None
        if self.data is not None:
            try:
                os.unlink(self.data)
            except OSError:
                pass
            self.data = None
