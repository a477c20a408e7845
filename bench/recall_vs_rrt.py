"""Verified recall (one query and batched) against OMPL RRT + smoothing on the same queries.

    python bench/recall_vs_rrt.py [--model models/lmln] [--queries 200]

Needs a trained model (`make run` first).  The queries are fresh start/goal
pairs from the model's environment; everything is measured side by side in one
run, in this process, one core.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline.sampling import sample_endpoints  # noqa: E402
from pipeline.env import parse_env  # noqa: E402
from pipeline.evaluation import collides  # noqa: E402
from pipeline.params import load_params  # noqa: E402
from pipeline.recall import load_model  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="models/lmln")
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--batch", type=int, default=200_000)
    args = ap.parse_args()
    model = load_model(Path(args.model))
    env = parse_env(model.card["environment"])
    starts, goals, _ = sample_endpoints(env, args.queries, seed=12345, max_redraws=100)
    print(f"{env.name}: depth {model.depth} ({model.card['networks']} networks, "
          f"{2**model.depth + 1}-point paths), {len(starts)} fresh queries")

    singles = []
    for _ in range(20):
        for s, g in zip(starts, goals):
            t0 = time.perf_counter()
            model.plan_one(s, g)
            singles.append(time.perf_counter() - t0)
    single_us = float(np.median(singles) * 1e6)
    reps = np.resize(np.arange(len(starts)), args.batch)
    big_s, big_g = starts[reps], goals[reps]
    model.plan(big_s[:10_000], big_g[:10_000])
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        model.plan(big_s, big_g)
        best = max(best, len(big_s) / (time.perf_counter() - t0))
    recalled, verified, _expert = model.plan(starts, goals)
    assert np.array_equal(verified, ~collides(recalled.astype(float), env))  # the two checks agree
    free = float(verified.mean())

    from ompl import util as ou

    ou.RNG.setSeed(7)
    from pipeline.planning import Planner
    from pipeline.smoothing import smooth_path

    p = load_params().plan
    planner = Planner(env, planner=p.planner, max_checks=p.max_checks, time_limit=p.time_limit)
    steps = list(load_params().smooth.steps)
    times, solved = [], 0
    for s, g in zip(starts, goals):
        t0 = time.perf_counter()
        status, states, _c, _t = planner.solve(s, g)
        if status == "exact":
            smooth_path(planner, states, steps)
            solved += 1
        times.append(time.perf_counter() - t0)
    rrt_us = float(np.mean(times) * 1e6)
    print(f"recall, one query:   median {single_us:8.1f} us/path   (target <= 50 us; paper 4000 us)")
    print(f"recall, batched:     {best:,.0f} paths/s over {len(big_s):,} queries (target >= 500,000)")
    print(f"RRT + smoothing:     mean {rrt_us:8.1f} us/path   ({solved}/{len(starts)} solved, "
          f"planner {p.planner}, steps {steps})")
    print(f"ratio RRT / recall:  x{rrt_us / single_us:.0f} (one query), "
          f"x{rrt_us * best / 1e6:.0f} (batched)")
    print(f"recalled paths collision-free on these queries: {free * 100:.1f}%")
    print(json.dumps({"single_us": single_us, "batch_paths_per_s": best, "rrt_us": rrt_us}))


if __name__ == "__main__":
    main()
