"""Start/goal sampling from the environment's two regions."""

from __future__ import annotations

import numpy as np

from .env import Environment


def sample_endpoints(env: Environment, n: int, seed: int, max_redraws: int):
    """Draw n start/goal pairs; redraw endpoints inside inflated obstacles.

    Returns (starts, goals, stats) with pairs that stayed invalid after
    ``max_redraws`` rounds dropped (and counted in ``stats``).
    """
    rng = np.random.default_rng(seed)
    starts = env.start_region.sample(rng, n)
    goals = env.goal_region.sample(rng, n)
    redrawn = 0
    for _ in range(max_redraws):
        bad_s = ~env.free(starts)
        bad_g = ~env.free(goals)
        if not (bad_s.any() or bad_g.any()):
            break
        redrawn += int(bad_s.sum() + bad_g.sum())
        starts[bad_s] = env.start_region.sample(rng, int(bad_s.sum()))
        goals[bad_g] = env.goal_region.sample(rng, int(bad_g.sum()))
    ok = env.free(starts) & env.free(goals)
    stats = {"requested": n, "redrawn_endpoints": redrawn, "dropped_pairs": int((~ok).sum())}
    return starts[ok], goals[ok], stats
