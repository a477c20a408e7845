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
* :func:`alternative_routes`: where routes tie (a block passed on any of its sides,
  a grid of pillars), one route per pair is still a discontinuous function of the
  endpoints, and a network that must follow it cuts through the obstacle at every
  switch.  Each pair also gets its *other* valid routes, the routes of its nearest
  neighbours and of one typical pair per route cluster moved onto its endpoints
  (checked exactly, at most ``ratio`` times its own length); the experts of the
  train stage each learn, on every pair, the valid route nearest their own recall,
  so each one follows one route wherever it stays valid and switches only where it
  must, and the experts' switches fall in different places.  On the 3D block this
  took the network from 74% to 100% collision-free (bench/suite.py).
* :func:`choose_depth`: the smallest depth whose 2^d + 1 arc-length points, joined
  by chords, stay clear of the obstacles (grown by a safety clearance, since a
  network never recalls them exactly) for a target share of the dataset's paths.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from .dataset import hierarchical_points_many, hierarchical_points_padded, node_fractions, ragged
from .fastpath import Obstacles, consensus_round, distinct_routes, knn, route_alternatives

MIN_GAIN = 1e-3  # a route is adopted only if it shortens the path by more than 0.1%
SAME_ROUTE = 0.1  # routes whose points all lie within this many half-widths are one route


def _obstacles(env, grow: float) -> Obstacles:
    return Obstacles(SimpleNamespace(dimension=env.dimension, obstacles=env.inflated(grow),
                                     bounds=env.bounds))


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
    verts, counts = ragged(paths, dim)
    low, high = np.asarray(env.bounds.low), np.asarray(env.bounds.high)
    ends = verts[np.arange(n), counts - 1]
    feats = np.hstack([(verts[:, 0] - low) / (high - low), (ends - low) / (high - low)])
    nn = knn(np.ascontiguousarray(feats), neighbours)
    obs = _obstacles(env, env.inflation)
    before = _lengths(verts, counts)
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
    after = _lengths(verts, counts)
    stats["pairs_rerouted"] = int((after < before * (1 - MIN_GAIN)).sum())
    stats["mean_length_before"] = float(before.mean())
    stats["mean_length_after"] = float(after.mean())
    return new, stats


def _lengths(verts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Lengths of the padded paths ``verts[i, :counts[i]]``, in one pass (a numpy call chain
    per path cost 0.7 s at 10,000 pairs)."""
    if verts.shape[1] < 2:
        return np.zeros(len(verts))
    seg = np.linalg.norm(np.diff(verts, axis=1), axis=2)
    seg[np.arange(seg.shape[1])[None, :] >= (counts - 1)[:, None]] = 0.0
    return seg.sum(axis=1)


def oracle_rates(env, paths: list, depths, grow: float = 0.0) -> dict:
    """Share of paths whose 2^d + 1 arc-length points are collision-free, per depth d,
    against the real obstacles grown by ``grow`` (0: the real ones)."""
    obs = _obstacles(env, grow)
    out = {}
    for d in depths:
        pts = hierarchical_points_many(paths, d, env.dimension)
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


def kmeans(feats: np.ndarray, k: int, seed: int, iters: int = 30) -> np.ndarray:
    """Labels (n,) of a seeded k-means (k-means++ seeding) of the rows of ``feats``."""
    n = len(feats)
    if k <= 1 or n == 0:
        return np.zeros(n, dtype=np.int64)
    rng = np.random.default_rng(seed)
    centres = [feats[rng.integers(n)]]
    for _ in range(1, k):
        d2 = np.min([((feats - c) ** 2).sum(1) for c in centres], axis=0)
        total = d2.sum()
        centres.append(feats[rng.choice(n, p=d2 / total)] if total > 0 else feats[rng.integers(n)])
    centres = np.array(centres)
    label = np.zeros(n, dtype=np.int64)
    for _ in range(iters):
        label = ((feats[:, None, :] - centres[None]) ** 2).sum(2).argmin(1)
        for j in range(k):
            if (label == j).any():
                centres[j] = feats[label == j].mean(0)
    return label.astype(np.int64)


def bend_features(points: np.ndarray, depth: int) -> np.ndarray:
    """(n, 2^d + 1, dim) points -> (n, (2^d - 1) dim): how far each node's point lies from
    the middle of its two inputs, i.e. which way the path bends where."""
    m = 2**depth
    out = []
    for _level, fa, fb, ft in node_fractions(depth):
        out.append(points[:, round(ft * m)] - (points[:, round(fa * m)] + points[:, round(fb * m)]) / 2)
    return np.concatenate(out, axis=1) if out else np.zeros((len(points), 0))


def alternative_routes(env, routes: list, depth: int, neighbours: int, donors: int, ratio: float,
                       max_alternatives: int, seed: int, chunk: int = 4096):
    """Each pair's other valid routes at the model's 2^d + 1 points: (list of (R_i, 2^d + 1,
    dim) arrays, stats); see the module docstring.  Donors: the ``neighbours`` nearest
    pairs and the most typical pair of each of ``donors`` route clusters.  Routes whose
    points lie within 10% of the half-width of one already kept are the same route.
    Deterministic: a function of the routes, the environment, the params and the seed."""
    n = len(routes)
    dim = env.dimension
    m = 2**depth + 1
    empty = [np.zeros((0, m, dim)) for _ in range(n)]
    stats = {"pairs_with_alternatives": 0, "mean_alternatives": 0.0, "max_alternatives": 0}
    if n < 2 or max_alternatives == 0:
        return empty, stats
    verts, counts = ragged(routes, dim)
    low, high = np.asarray(env.bounds.low), np.asarray(env.bounds.high)
    half = (high - low) / 2
    ends = verts[np.arange(n), counts - 1]
    feats = np.hstack([(verts[:, 0] - low) / (high - low), (ends - low) / (high - low)])
    nn = knn(np.ascontiguousarray(feats), neighbours)
    primary = hierarchical_points_padded(verts, counts, depth)
    bends = bend_features(primary / half, depth)
    label = kmeans(bends, min(donors, n), seed)
    typical = []
    for c in range(int(label.max()) + 1):
        idx = np.flatnonzero(label == c)
        if len(idx):
            typical.append(idx[((bends[idx] - bends[idx].mean(0)) ** 2).sum(1).argmin()])
    obs = _obstacles(env, env.inflation)
    out = []
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        rows = np.arange(lo, hi)
        donor = np.ascontiguousarray(np.hstack([nn[lo:hi], np.tile(typical, (hi - lo, 1))]))
        cand = np.zeros((hi - lo, donor.shape[1], verts.shape[1], dim))
        cc = np.zeros((hi - lo, donor.shape[1]), dtype=np.int64)
        route_alternatives(verts, counts, rows, donor, *obs.args(), ratio, cand, cc)
        hps = hierarchical_points_padded(cand.reshape(-1, *cand.shape[2:]), cc.reshape(-1),
                                         depth).reshape(hi - lo, donor.shape[1], m, dim)
        keep = np.zeros((hi - lo, max(1, min(max_alternatives, donor.shape[1]))), dtype=np.int64)
        n_kept = distinct_routes(np.ascontiguousarray(primary[lo:hi]), hps, cc, half,
                                 max_alternatives, SAME_ROUTE, keep)
        for a, i in enumerate(rows):
            out.append(hps[a, keep[a, :n_kept[a]]] if n_kept[a] else empty[i])
    counts_alt = np.array([len(a) for a in out])
    stats = {"pairs_with_alternatives": int((counts_alt > 0).sum()),
             "mean_alternatives": float(counts_alt.mean()), "max_alternatives": int(counts_alt.max()),
             "donor_clusters": len(typical), "neighbours": int(nn.shape[1]), "ratio": ratio}
    return out, stats

