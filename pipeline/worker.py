"""The OMPL worker process: ``python -m pipeline.worker`` reads one pickled job
on stdin and writes its pickled result on stdout.

Every chunk of OMPL work runs in a fresh process of its own because OMPL has
one global RNG whose seed can be set only once per process.  A fresh process
per chunk, seeded from the chunk index, makes every chunk's result a pure
function of (seed, chunk), whichever worker, backend or machine runs it.  It
also isolates crashes: a segfault inside OMPL loses one chunk, which the
parent reports by pair id, never the whole stage.

Only plain values cross the process boundary (lists, tuples, floats,
strings); OMPL objects are built here.
"""

from __future__ import annotations

import pickle
import sys


def _planner(job, inflation=None):
    from .env import env_from_json
    from .planning import Planner

    env = env_from_json(job["env"])
    return Planner(env, inflation=inflation, **job["planner"])


def op_plan(job):
    planner = _planner(job)
    out = []
    for pair_id, start, goal in job["items"]:
        for restart in range(job["restarts"]):
            status, states, checks, seconds = planner.solve(start, goal)
            out.append((pair_id, restart, status, states, checks, seconds))
            if job.get("stop_on_success") and status == "exact":
                return out
    return out


def op_smooth(job):
    planner = _planner(job)
    return [(pair_id, restart, planner.smooth(states, job["steps"]))
            for pair_id, restart, states in job["items"]]


def op_query(job):
    """Plan and smooth once per pair, timed: the RRT baseline of the evaluation."""
    import time

    planner = _planner(job)
    out = []
    for pair_id, start, goal in job["items"]:
        status, states, _checks, solve_s = planner.solve(start, goal)
        t0 = time.perf_counter()
        smoothed = planner.smooth(states, job["steps"]) if status == "exact" else []
        out.append((pair_id, status, smoothed, solve_s, time.perf_counter() - t0))
    return out


def op_repair(job):
    """Repair recalled paths against the real obstacles by replanning failing segments.

    Vertices inside a real obstacle are dropped; each remaining segment that
    collides is replaced by an OMPL plan between its endpoints.  If a segment
    cannot be planned, the whole path falls back to the RRT path of the pair
    (``fallback``), which is collision-free by construction.
    """
    planner = _planner(job, inflation=0.0)
    out = []
    for pair_id, path, fallback in job["items"]:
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
            states = planner.smooth(states, job["steps"])
            repaired.extend(states[1:])
        if not ok:
            if fallback:
                repaired, method = [tuple(p) for p in fallback], "fallback"
            else:
                repaired, method = [], "failed"
        out.append((pair_id, repaired, method))
    return out


OPS = {"plan": op_plan, "smooth": op_smooth, "query": op_query, "repair": op_repair}


def run_job(job):
    from ompl import util as ou

    ou.RNG.setSeed(int(job["seed"]))  # first OMPL call of this process: before any planner
    return OPS[job["op"]](job)


def main() -> int:
    job = pickle.loads(sys.stdin.buffer.read())
    result = run_job(job)
    sys.stdout.buffer.write(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
