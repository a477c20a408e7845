"""One route per region of endpoints, and enough points to follow it.

Two dataset-side steps of the midpoints stage, both measured on layouts nobody
here drew (bench/suite.py):

* :func:`consistent_routes`: RRT picks a route per pair at random, even the
  shortest of 8 restarts, so close pairs often pass an obstacle on different
  sides, and a regressor averages the sides into the obstacle.  Each pair here
  takes the shortest of its own path and its nearest neighbours' routes moved
  onto its endpoints (checked exactly against the inflated obstacles, then
  shortcut), round after round until nothing shortens: a route found by one pair
  spreads to every pair it serves, and the path becomes a consistent function of
  the endpoints except where routes truly tie.  On a forest of discs this took the
  network's collision-free rate from 73% to 94% (depth 4, same network).
* :func:`choose_depth`: the smallest depth whose 2^d + 1 arc-length points, joined
  by chords, stay clear of the obstacles (grown by a safety clearance, since a
  network never recalls them exactly) for a target share of the dataset's paths.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from .dataset import hierarchical_points
from .fastpath import Obstacles, consensus_round, knn

MIN_GAIN = 1e-3  # a route is adopted only if it shortens the path by more than 0.1%


def _obstacles(env, grow: float) -> Obstacles:
    return Obstacles(SimpleNamespace(dimension=env.dimension, obstacles=env.inflated(grow),
                                     bounds=env.bounds))


def _ragged(paths, dim):
    counts = np.array([len(p) for p in paths], dtype=np.int64)
    verts = np.zeros((len(paths), int(counts.max()) if len(paths) else 1, dim))
    for i, p in enumerate(paths):
        verts[i, :len(p)] = p
    return verts, counts


def consistent_routes(env, paths: list, rounds: int, neighbours: int):
    """Paths (list of (n_i, dim) arrays) -> (new paths, stats); see the module docstring.

    Deterministic: a function of the paths, the environment and the two params.
    Checked against the planning obstacles (inflated), like the paths themselves.
    """
    n = len(paths)
    stats = {"rounds_run": 0, "pairs_rerouted": 0, "changes_per_round": []}
    if rounds == 0 or n < 2:
        return list(paths), stats
    dim = env.dimension
    verts, counts = _ragged(paths, dim)
    low, high = np.asarray(env.bounds.low), np.asarray(env.bounds.high)
    ends = verts[np.arange(n), counts - 1]
    feats = np.hstack([(verts[:, 0] - low) / (high - low), (ends - low) / (high - low)])
    nn = knn(np.ascontiguousarray(feats), neighbours)
    obs = _obstacles(env, env.inflation)
    before = np.array([_length(verts[i, :counts[i]]) for i in range(n)])
    for _ in range(rounds):
        out = np.zeros_like(verts)
        out_counts = np.zeros_like(counts)
        source = np.empty(n, dtype=np.int64)
        consensus_round(verts, counts, nn, *obs.args(), out, out_counts, source, MIN_GAIN)
        verts, counts = out, out_counts
        changed = int((source >= 0).sum())
        stats["rounds_run"] += 1
        stats["changes_per_round"].append(changed)
        if changed == 0:
            break
    new = [verts[i, :counts[i]].copy() for i in range(n)]
    after = np.array([_length(p) for p in new])
    stats["pairs_rerouted"] = int((after < before * (1 - MIN_GAIN)).sum())
    stats["mean_length_before"] = float(before.mean())
    stats["mean_length_after"] = float(after.mean())
    return new, stats


def _length(p) -> float:
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def oracle_rates(env, paths: list, depths, grow: float = 0.0) -> dict:
    """Share of paths whose 2^d + 1 arc-length points are collision-free, per depth d,
    against the real obstacles grown by ``grow`` (0: the real ones)."""
    obs = _obstacles(env, grow)
    out = {}
    for d in depths:
        pts = np.stack([hierarchical_points(p, d) for p in paths]) if paths else np.zeros((0, 2, 2))
        out[int(d)] = float(obs.paths_free(pts).mean()) if len(pts) else 0.0
    return out


def choose_depth(env, paths: list, target: float, max_depth: int, clearance: float):
    """(depth, rates): the smallest depth <= max_depth whose oracle rate against the real
    obstacles grown by ``clearance * inflation`` reaches ``target``; else max_depth."""
    rates = {}
    for d in range(1, max_depth + 1):
        rates.update(oracle_rates(env, paths, [d], clearance * env.inflation))
        if rates[d] >= target:
            return d, rates
    return max_depth, rates
