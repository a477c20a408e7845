"""OMPL planning: the RRT planners and the validity checks.  Runs inside worker processes only.

Facts this module relies on (see FINDINGS.md): OMPL objects are built inside
functions, never in module globals; ``ss.setup()`` is only called after the
start and goal are set; ``copyToReals`` is avoided; ``solve()`` holds the GIL.

Determinism: the only randomness is OMPL's global RNG, seeded once per worker
process with a seed derived from the chunk index (see :mod:`pipeline.worker`),
and every chunk is planned in a fresh process, sequentially, in pair order.
The per-solve limit is a count of motion checks, not seconds, so a loaded
machine does not change which pairs count as solved; the wall-clock limit is a
safety net only, and a solve that hits it is reported as ``wallclock``.

Motions are checked exactly (segment against inflated box / sphere) by a
custom :class:`ompl.base.MotionValidator`, not by sampling states along them.
"""

from __future__ import annotations

import time

from .env import Environment
from .geometry import make_point_checker, make_segment_checker

STATUS_EXACT = "exact"
STATUS_APPROX = "approximate"
STATUS_BUDGET = "budget"
STATUS_WALLCLOCK = "wallclock"
STATUS_INVALID = "invalid_endpoint"


def _ompl():
    from ompl import base as ob, geometric as og, util as ou

    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    return ob, og, ou


class Planner:
    """A reusable planning context for one environment (inflated obstacles)."""

    def __init__(self, env: Environment, planner: str = "RRT", max_checks: int = 20000,
                 time_limit: float = 10.0, rrt_range: float = 0.0, goal_bias: float = 0.05,
                 inflation: float | None = None):
        ob, og, _ = _ompl()
        self.ob, self.og = ob, og
        self.env = env
        self.dim = env.dimension
        self.planner_name = planner
        self.max_checks = max_checks
        self.time_limit = time_limit
        self.rrt_range = rrt_range
        self.goal_bias = goal_bias
        obstacles = env.inflated(inflation)
        self.point_free = make_point_checker(obstacles, self.dim)
        self.segment_free = make_segment_checker(obstacles, self.dim)
        self.low = env.bounds.low
        self.high = env.bounds.high
        self.space = ob.RealVectorStateSpace(self.dim)
        bounds = ob.RealVectorBounds(self.dim)
        for i in range(self.dim):
            bounds.setLow(i, self.low[i])
            bounds.setHigh(i, self.high[i])
        self.space.setBounds(bounds)
        self.checks = 0

    # -- validity ---------------------------------------------------------
    def _coords(self, s):
        return [s[i] for i in range(self.dim)]

    def state_valid(self, xs) -> bool:
        for i in range(self.dim):
            if not self.low[i] <= xs[i] <= self.high[i]:
                return False
        return self.point_free(xs)

    def _make_setup(self):
        ob, og = self.ob, self.og
        ss = og.SimpleSetup(self.space)
        si = ss.getSpaceInformation()
        outer = self
        dim = self.dim

        def valid(s):
            return outer.state_valid([s[i] for i in range(dim)])

        class ExactMotionValidator(ob.MotionValidator):
            def checkMotion(self, s1, s2, *rest):  # noqa: N802 - OMPL's name
                if rest:
                    raise NotImplementedError("checkMotion with lastValid is not supported")
                outer.checks += 1
                a = [s1[i] for i in range(dim)]
                b = [s2[i] for i in range(dim)]
                return outer.state_valid(b) and outer.segment_free(a, b)

        ss.setStateValidityChecker(valid)
        mv = ExactMotionValidator(si)
        si.setMotionValidator(mv)
        return ss, si, mv

    def _state(self, si, xs):
        s = si.allocState()
        for i, v in enumerate(xs):
            s[i] = float(v)
        return s

    def _planner(self, si):
        og = self.og
        p = {"RRT": og.RRT, "RRTConnect": og.RRTConnect, "RRTstar": og.RRTstar}[self.planner_name](si)
        if self.rrt_range > 0:
            p.setRange(self.rrt_range)
        if hasattr(p, "setGoalBias"):
            p.setGoalBias(self.goal_bias)
        return p

    # -- planning ---------------------------------------------------------
    def solve(self, start, goal):
        """Plan once.  Returns (status, states as list of tuples, motion checks, seconds)."""
        if not (self.state_valid(list(start)) and self.state_valid(list(goal))):
            return STATUS_INVALID, [], 0, 0.0
        ob = self.ob
        ss, si, _mv = self._make_setup()
        ss.setStartAndGoalStates(self._state(si, start), self._state(si, goal))
        ss.setPlanner(self._planner(si))
        ss.setup()  # only after start and goal: setup() before them crashes OMPL 2.0.1
        self.checks = 0
        t0 = time.perf_counter()
        deadline = t0 + self.time_limit
        hit_wall = [False]

        def stop():
            if self.checks >= self.max_checks:
                return True
            if time.perf_counter() > deadline:
                hit_wall[0] = True
                return True
            return False

        result = ss.solve(ob.PlannerTerminationCondition(stop))
        seconds = time.perf_counter() - t0
        checks = self.checks
        if ss.haveExactSolutionPath():
            path = ss.getSolutionPath()
            states = [tuple(path.getState(i)[j] for j in range(self.dim))
                      for i in range(path.getStateCount())]
            return STATUS_EXACT, states, checks, seconds
        status = STATUS_WALLCLOCK if hit_wall[0] else STATUS_BUDGET
        if str(result) == "Approximate solution" and not hit_wall[0]:
            status = STATUS_APPROX
        return status, [], checks, seconds

    def path_valid(self, states) -> bool:
        pts = [list(s) for s in states]
        if not all(self.state_valid(p) for p in pts):
            return False
        return all(self.segment_free(a, b) for a, b in zip(pts, pts[1:]))


def planner_kwargs(p) -> dict:
    """The Planner arguments of a ``plan`` params section (plain values: they cross to workers)."""
    return {"planner": p.planner, "max_checks": p.max_checks, "time_limit": p.time_limit,
            "rrt_range": p.range, "goal_bias": p.goal_bias}


def planner_from_job(job: dict, inflation: float | None = None) -> Planner:
    """The Planner of a worker job: its environment (canonical JSON) and planner arguments."""
    from .env import env_from_json

    return Planner(env_from_json(job["env"]), inflation=inflation, **job["planner"])


def plan_chunk(job: dict) -> list:
    """Worker op of the plan stage: ``restarts`` solves per pair of ``job["items"]``
    (an item may name its own restart indices as a fourth element: a replan)."""
    planner = planner_from_job(job)
    out = []
    for item in job["items"]:
        pair_id, start, goal = item[:3]
        for restart in (item[3] if len(item) > 3 else range(job["restarts"])):
            status, states, checks, seconds = planner.solve(start, goal)
            out.append((pair_id, restart, status, states, checks, seconds))
            if job.get("stop_on_success") and status == "exact":
                return out
    return out
