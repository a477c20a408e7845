"""Worker ops of the evaluate stage: the RRT baseline and the repair of recalled paths.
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
    """Repair recalled paths against the real obstacles by replanning failing segments.

    Vertices inside a real obstacle are dropped; each remaining segment that
    collides is replaced by an OMPL plan between its endpoints.  If a segment
    cannot be planned, the whole path falls back to the RRT path of the pair
    (``fallback``), which is collision-free by construction.  Each item is timed.
    """
    planner = planner_from_job(job, inflation=0.0)
    out = []
    for pair_id, path, fallback in job["items"]:
        t0 = time.perf_counter()
        pts = [list(p) for p in path]
        keep = [pts[0]] + [p for p in pts[1:-1] if planner.state_valid(p)] + [pts[-1]]
        repaired = [tuple(keep[0])]
        method = "none" if len(keep) == len(pts) else "segments"
        ok = True
        for a, b in zip(keep, keep[1:]):
            if planner.segment_free(a, b):
                repaired.append(tuple(b))
                continue
            method = "segments"
            status, states, _c, _s = planner.solve(a, b)
            if status != "exact":
                ok = False
                break
            states = smooth_path(planner, states, job["steps"])
            repaired.extend(states[1:])
        if not ok:
            if fallback:
                repaired, method = [tuple(p) for p in fallback], "fallback"
            else:
                repaired, method = [], "failed"
        out.append((pair_id, repaired, method, time.perf_counter() - t0))
    return out
