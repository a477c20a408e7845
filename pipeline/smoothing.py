"""OMPL PathSimplifier smoothing, checked against the inflated obstacles.  Runs inside
worker processes only (see :mod:`pipeline.worker`)."""

from __future__ import annotations

from .planning import Planner, planner_from_job


def smooth_path(planner: Planner, states, steps):
    """Apply PathSimplifier ``steps`` to ``states``; the input comes back if the result is invalid."""
    og = planner.og
    ss, si, _mv = planner._make_setup()
    si.setup()  # the simplifier needs a set-up SpaceInformation, or OMPL segfaults
    path = og.PathGeometric(si)
    for xs in states:
        path.append(planner._state(si, xs))  # append() copies the state
    ps = og.PathSimplifier(si)
    for step in steps:
        if step == "reduce_vertices":
            ps.reduceVertices(path)
        elif step == "partial_shortcut":
            ps.partialShortcutPath(path)
        elif step == "rope_shortcut":
            ps.ropeShortcutPath(path)
        elif step == "collapse_close_vertices":
            ps.collapseCloseVertices(path)
        elif step == "bspline":
            ps.smoothBSpline(path)
        elif step == "simplify_max":
            ps.simplifyMax(path)
        else:  # params validation makes this unreachable
            raise ValueError(f"unknown smoothing step {step!r}")
    dim = planner.dim
    out = [tuple(path.getState(i)[j] for j in range(dim)) for i in range(path.getStateCount())]
    if planner.path_valid(out):
        return out
    return [tuple(x) for x in states]


def smooth_chunk(job: dict) -> list:
    """Worker op of the smooth stage: every (pair, restart, states) of ``job["items"]``, smoothed."""
    planner = planner_from_job(job)
    return [(pair_id, restart, smooth_path(planner, states, job["steps"]))
            for pair_id, restart, states in job["items"]]
