"""Worker ops of the evaluate stage: the RRT baseline and the repair of recalled paths
(both RRT + smoothing).
Run inside worker processes only (see :mod:`pipeline.worker`)."""

from __future__ import annotations

import time

from .planning import planner_from_job
from .smoothing import smooth_path


def query_chunk(job: dict) -> list:
    """Plan and smooth once per pair, timed: the RRT baseline of the evaluation."""
    planner = planner_from_job(job)
    out = []
    for pair_id, start, goal in job["items"]:
        status, states, _checks, solve_s = planner.solve(start, goal)
        t0 = time.perf_counter()
        smoothed = smooth_path(planner, states, job["steps"]) if status == "exact" else []
        out.append((pair_id, status, smoothed, solve_s, time.perf_counter() - t0))
    return out


def repair_chunk(job: dict) -> list:
    """Repair recalled paths that meet a real obstacle: plan the query again, one RRT solve
    from its start to its goal, smoothed as the dataset's paths are.

    The solve keeps the inflated obstacles' clearance, as the training paths do; where it
    fails (a start or goal within that clearance, as a user's query can be, or a passage
    narrower than it), the query is solved on the real obstacles.  If that fails too, the
    path falls back to the pair's RRT path (``fallback``), collision-free by construction,
    or to none.  Each item is timed.  A path already clear of the real obstacles is
    returned as it is ("none").

    Replanning only the colliding segments, which this replaced, cost more and gave
    longer paths (``python bench/repair_ab.py``, on the failing queries of three kept
    layouts: 2D one box, the two 3D lattices): 1.3-5.6 ms per query at the median (p90
    1.6-30 ms) against 1.1-3.5 ms (p90 1.1-5.3 ms), the median length over the query's
    own RRT path 1.005-1.099 against 0.990-1.012.  A segment's ends hug the obstacle it
    crosses, where most of RRT's extensions collide: 148 motion checks per segment solve
    against 45 for the whole query (medians, the 3D lattice with start and goal anywhere).
    """
    real = planner_from_job(job, inflation=0.0)
    planners = (planner_from_job(job), real)
    out = []
    for pair_id, path, fallback in job["items"]:
        t0 = time.perf_counter()
        if real.path_valid(path):
            out.append((pair_id, [tuple(p) for p in path], "none", time.perf_counter() - t0))
            continue
        repaired, method = [], "failed"
        for planner in planners:
            status, states, _c, _s = planner.solve(path[0], path[-1])
            if status == "exact":
                repaired, method = smooth_path(planner, states, job["steps"]), "replanned"
                break
        if method == "failed" and fallback:
            repaired, method = [tuple(p) for p in fallback], "fallback"
        out.append((pair_id, repaired, method, time.perf_counter() - t0))
    return out
