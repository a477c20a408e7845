"""Planning throughput with 1 and 2 workers, and the cost of one validity check.

    python bench/plan_throughput.py [--env data/envs/paper2d.yaml] [--pairs 400] [--restarts 8]

Runs the real plan stage machinery (chunked worker processes, real OMPL) on the
same pairs with 1 and then 2 workers, side by side in one run, and times the
plain-Python state and motion checkers the planner calls.
"""

from __future__ import annotations

import argparse
import sys
import time
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline.env import load_env  # noqa: E402
from pipeline.parallel import run_chunks  # noqa: E402
from pipeline.seeds import derive_seed  # noqa: E402
from pipeline.params import PlanParams, Resources  # noqa: E402
from pipeline.planning import Planner, plan_chunk, planner_kwargs  # noqa: E402
from pipeline.sampling import sample_endpoints  # noqa: E402


def plan_rate(env, starts, goals, p: PlanParams, workers: int, resources=None) -> tuple[float, int]:
    jobs = []
    for c, lo in enumerate(range(0, len(starts), p.chunk_size)):
        items = [(lo + i, s.tolist(), g.tolist())
                 for i, (s, g) in enumerate(zip(starts[lo:lo + p.chunk_size], goals[lo:lo + p.chunk_size]))]
        jobs.append({"op": plan_chunk, "env": env.canonical_json(), "seed": derive_seed(1, "plan", c),
                     "planner": planner_kwargs(p), "restarts": p.restarts, "items": items, "chunk": c})
    t0 = time.perf_counter()
    checks = 0
    for rows in run_chunks(jobs, resources or Resources(n_jobs=workers), f"{workers} worker(s)"):
        checks += sum(r[4] for r in rows)
    return len(starts) / (time.perf_counter() - t0), checks


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="data/envs/paper2d.yaml")
    ap.add_argument("--pairs", type=int, default=400)
    ap.add_argument("--restarts", type=int, default=8)
    ap.add_argument("--no-dask", action="store_true", help="skip the dask.distributed run")
    args = ap.parse_args()
    env = load_env(args.env)
    starts, goals, _ = sample_endpoints(env, args.pairs, seed=1, max_redraws=100)
    p = PlanParams(restarts=args.restarts)
    print(f"environment {env.name} ({env.dimension}D, {len(env.obstacles)} obstacles), "
          f"{len(starts)} pairs x {p.restarts} restarts, planner {p.planner}")
    r1, checks = plan_rate(env, starts, goals, p, 1)
    r2, _ = plan_rate(env, starts, goals, p, 2)
    print(f"planning throughput: 1 worker {r1:8.1f} pairs/s")
    print(f"planning throughput: 2 workers {r2:7.1f} pairs/s   (x{r2 / r1:.2f})")
    print(f"motion checks per pair: {checks / len(starts):.0f}")
    if not args.no_dask:
        try:
            from distributed import LocalCluster
        except ImportError:
            print("dask: not installed (pip install -e '.[dask]')")
        else:
            with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                              dashboard_address=None) as cluster:
                rd, _ = plan_rate(env, starts, goals, p, 2,
                                  Resources(n_jobs=2, backend="dask", address=cluster.scheduler_address))
            print(f"planning throughput: dask, 2 workers on loopback {rd:7.1f} pairs/s   "
                  f"(x{rd / r2:.2f} of local 2 workers)")

    pl = Planner(env)
    rng = np.random.default_rng(0)
    low, high = np.asarray(env.bounds.low), np.asarray(env.bounds.high)
    pts = (low + (high - low) * rng.random((2000, env.dimension))).tolist()
    n = len(pts)
    t_state = timeit.timeit(lambda: [pl.state_valid(x) for x in pts], number=20) / (20 * n)
    t_seg = timeit.timeit(lambda: [pl.segment_free(a, b) for a, b in zip(pts, pts[1:])],
                          number=20) / (20 * (n - 1))
    print(f"one state validity check (plain Python): {t_state * 1e6:.2f} us")
    print(f"one exact motion check (segment vs every inflated obstacle): {t_seg * 1e6:.2f} us")
    t0 = time.perf_counter()
    solves = 0
    for i in range(min(100, len(starts))):
        pl.solve(starts[i], goals[i])
        solves += 1
    dt = time.perf_counter() - t0
    print(f"one RRT solve in this process: {dt / solves * 1e3:.2f} ms "
          f"({pl.checks} motion checks in the last one)")


if __name__ == "__main__":
    main()
