"""Quick, exact-when-it-answers checks that a layout can be solved at all.

A grid over the bounds gives two approximations of the free space:

* *maybe-free* cells are those not entirely inside one inflated obstacle.  Any
  collision-free path visits a chain of maybe-free cells that touch at least at
  a corner, so if no such chain joins the start and goal regions, the layout is
  proven unsolvable, whatever the planner.
* *surely-free* cells touch no inflated obstacle at all; a face-connected chain
  of them is a valid path, proving the layout solvable.

Between the two the answer is unknown and the planner's probe decides.
Grids are built for dimension <= 3 only (cells grow as res^dim).
"""

from __future__ import annotations

import itertools

import numpy as np

from .env import Environment
from .geometry import Box, Sphere

PROVEN_UNSOLVABLE = "unsolvable"
PROVEN_SOLVABLE = "solvable"
UNKNOWN = "unknown"


def _cell_boxes(env: Environment, res: int):
    low = np.asarray(env.bounds.low)
    high = np.asarray(env.bounds.high)
    size = (high - low) / res
    idx = np.stack(np.meshgrid(*[np.arange(res)] * env.dimension, indexing="ij"), -1)
    clo = low + idx * size
    return clo, clo + size


def _classify(env: Environment, clo, chi):
    fully_blocked = np.zeros(clo.shape[:-1], dtype=bool)
    touched = np.zeros(clo.shape[:-1], dtype=bool)
    for o in env.inflated():
        if isinstance(o, Box):
            lo, hi = np.asarray(o.low), np.asarray(o.high)
            fully_blocked |= np.all((clo >= lo) & (chi <= hi), axis=-1)
            touched |= np.all((chi >= lo) & (clo <= hi), axis=-1)
        elif isinstance(o, Sphere):
            c = np.asarray(o.center)
            far = np.maximum(np.abs(clo - c), np.abs(chi - c))
            near = np.clip(c, clo, chi) - c
            fully_blocked |= np.sum(far * far, axis=-1) <= o.radius * o.radius
            touched |= np.sum(near * near, axis=-1) <= o.radius * o.radius
    return fully_blocked, touched


def _region_cells(clo, chi, region):
    lo, hi = np.asarray(region.low), np.asarray(region.high)
    return np.all((chi >= lo) & (clo <= hi), axis=-1)


def _connected(open_cells, seeds, targets, diagonal: bool) -> bool:
    dim = open_cells.ndim
    if diagonal:
        offsets = [o for o in itertools.product((-1, 0, 1), repeat=dim) if any(o)]
    else:
        offsets = [tuple(s if j == i else 0 for j in range(dim)) for i in range(dim) for s in (-1, 1)]
    reached = seeds & open_cells
    frontier = reached.copy()
    while frontier.any():
        grown = np.zeros_like(frontier)
        for off in offsets:
            grown |= _shift(frontier, off)
        frontier = grown & open_cells & ~reached
        reached |= frontier
        if (reached & targets).any():
            return True
    return bool((reached & targets).any())


def _shift(a, off):
    out = np.zeros_like(a)
    src = tuple(slice(max(0, -o), a.shape[i] - max(0, o)) for i, o in enumerate(off))
    dst = tuple(slice(max(0, o), a.shape[i] - max(0, -o)) for i, o in enumerate(off))
    out[dst] = a[src]
    return out


def check(env: Environment, res: int | None = None) -> str:
    """Return PROVEN_UNSOLVABLE, PROVEN_SOLVABLE or UNKNOWN for start region -> goal region."""
    if env.dimension > 3:
        return UNKNOWN
    res = res or (256 if env.dimension == 2 else 48)
    clo, chi = _cell_boxes(env, res)
    fully_blocked, touched = _classify(env, clo, chi)
    start = _region_cells(clo, chi, env.start_region)
    goal = _region_cells(clo, chi, env.goal_region)
    if not _connected(~fully_blocked, start, goal, diagonal=True):
        return PROVEN_UNSOLVABLE
    # surely-free cells must also lie inside the regions to prove a start->goal path exists
    inner_start = start & ~touched
    inner_goal = goal & ~touched
    if inner_start.any() and inner_goal.any() and _connected(~touched, inner_start, inner_goal,
                                                             diagonal=False):
        return PROVEN_SOLVABLE
    return UNKNOWN
