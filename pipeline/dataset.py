"""The training dataset of the networks: hierarchical arc-length midpoints.

For each network N_k of the hierarchy (heap order), its two input points and its
target, per pair, computed from the smoothed paths (the midpoints stage).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from . import artifacts as art
from .geometry import point_at_fraction


def node_fractions(depth: int):
    """For each network k = 1 .. 2^d - 1 (heap order): (level, a, b, target) as arc-length fractions.

    Network 1 recalls the midpoint (1/2) from the start (0) and goal (1); the
    children of network k are 2k (left half) and 2k + 1 (right half).
    """
    out = []
    for k in range(1, 2**depth):
        level = k.bit_length()
        i = k - 2 ** (level - 1)
        width = 1.0 / 2 ** (level - 1)
        out.append((level, i * width, (i + 1) * width, (i + 0.5) * width))
    return out


def hierarchical_points(states: np.ndarray, depth: int) -> np.ndarray:
    """The 2^d + 1 points at fractions j / 2^d of arc length (start and goal included)."""
    return point_at_fraction(states, np.arange(2**depth + 1) / 2**depth)


def ragged(paths, dim: int):
    """A list of (L_i, dim) arrays as (verts (n, max L, dim) zero-padded, counts (n,))."""
    counts = np.array([len(p) for p in paths], dtype=np.int64)
    verts = np.zeros((len(paths), int(counts.max()) if len(paths) else 1, dim))
    for i, p in enumerate(paths):
        verts[i, :len(p)] = p
    return verts, counts


def hierarchical_points_many(paths, depth: int, dim: int) -> np.ndarray:
    """:func:`hierarchical_points` of a list of (L_i, dim) paths at once, (n, 2^d + 1, dim),
    the same to the bit (:func:`hierarchical_points_padded`)."""
    return hierarchical_points_padded(*ragged(paths, dim), depth)


def hierarchical_points_padded(verts: np.ndarray, counts: np.ndarray, depth: int) -> np.ndarray:
    """:func:`hierarchical_points` of padded paths ``verts[i, :counts[i]]`` (count 0: zeros),
    (n, 2^d + 1, dim), the same to the bit.  One compiled pass instead of a numpy call
    chain per path (at 10,000 pairs the midpoints stage made 250,000 such calls: 80 of
    its 98 s)."""
    from .fastpath import _points_at_fractions

    verts = np.ascontiguousarray(verts, dtype=np.float64)
    counts = np.ascontiguousarray(counts, dtype=np.int64)
    out = np.zeros((len(verts), 2**depth + 1, verts.shape[2]))
    if len(verts):
        # the segment lengths with numpy's own reduction, row by row as point_at_fraction
        seg = np.ascontiguousarray(np.linalg.norm(np.diff(verts, axis=1), axis=2)) \
            if verts.shape[1] > 1 else np.zeros((len(verts), 1))
        _points_at_fractions(verts, counts, seg, np.arange(2**depth + 1) / 2**depth, out)
    return out


ALT_COLUMNS = ("alt_input_a", "alt_input_b", "alt_target")


def midpoint_schema(dim: int) -> pa.Schema:
    """One row per (network, pair): its inputs and target along the pair's route, and the
    same along each of the pair's other valid routes (``alt_*``, one point per route, in
    the same order in every column and every network; empty where there are none)."""
    return pa.schema([("network", pa.int32()), ("level", pa.int32()), ("pair_id", pa.int64()),
                      ("input_a", art.point_type(dim)), ("input_b", art.point_type(dim)),
                      ("target", art.point_type(dim))]
                     + [(c, art.path_type(dim)) for c in ALT_COLUMNS])


def midpoint_table(pair_ids, paths_list, depth: int, dim: int, alternatives=None) -> pa.Table:
    """Long table: one row per (network, pair) with its two input points and its target;
    ``alternatives`` (per pair, (R_i, 2^d + 1, dim) points of its other routes) fill the
    ``alt_*`` columns."""
    m = 2**depth
    pts = hierarchical_points_many(paths_list, depth, dim)
    if alternatives is None:
        alternatives = [np.zeros((0, m + 1, dim))] * len(pts)
    alt = {c: [] for c in ALT_COLUMNS}
    cols = {k: [] for k in ("network", "level", "pair_id", "a", "b", "t")}
    for k, (level, fa, fb, ft) in enumerate(node_fractions(depth), start=1):
        ia, ib, it = round(fa * m), round(fb * m), round(ft * m)
        cols["network"].append(np.full(len(pts), k))
        cols["level"].append(np.full(len(pts), level))
        cols["pair_id"].append(np.asarray(pair_ids))
        cols["a"].append(pts[:, ia])
        cols["b"].append(pts[:, ib])
        cols["t"].append(pts[:, it])
        for c, idx in zip(ALT_COLUMNS, (ia, ib, it)):
            alt[c].extend(a[:, idx] for a in alternatives)
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    return pa.table({
        "network": pa.array(cat["network"], pa.int32()),
        "level": pa.array(cat["level"], pa.int32()),
        "pair_id": pa.array(cat["pair_id"], pa.int64()),
        "input_a": art.points_array(cat["a"].reshape(-1, dim)),
        "input_b": art.points_array(cat["b"].reshape(-1, dim)),
        "target": art.points_array(cat["t"].reshape(-1, dim)),
        **{c: art.paths_array(alt[c], dim) for c in ALT_COLUMNS},
    }, schema=midpoint_schema(dim))
