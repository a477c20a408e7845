"""Evaluation library of the evaluate stage (:mod:`stages.evaluate`): exact collision checks
against the real obstacles and the recall timing."""

from __future__ import annotations

import time

import numpy as np

from .geometry import path_collisions

# metrics/evaluate.json: a function of the model, the data and the params, nothing else
METRIC_KEYS = ("n_test", "collision_free_rate", "collision_free_rate_repaired",
               "path_length_ratio_median", "oracle_collision_free_rate", "n_queries", "depth")
# reports/evaluate_timing.json: wall-clock figures of this run on this machine, which no
# stage depends on (they would make dvc.lock change on every rerun)
TIMING_KEYS = ("recall_us_per_path", "rrt_ms_per_path", "rrt_ms_per_path_median", "speedup_vs_rrt",
               "train_seconds", "verified_us_per_path", "verified_us_p95", "speedup_verified_vs_rrt",
               "recall_batch_paths_per_s")


def collides(paths_arr: np.ndarray, env) -> np.ndarray:
    """Per path: does any segment meet a real obstacle, or any vertex lie in one / out of bounds?"""
    seg, vert = path_collisions(paths_arr, env.obstacles, env.bounds.low, env.bounds.high)
    return seg.any(axis=1) | vert.any(axis=1)


def path_ok(path: np.ndarray, env) -> bool:
    return len(path) >= 2 and not collides(path[None], env)[0]


def batch_of(starts, goals, n: int = 20_000):
    """The queries repeated to about ``n`` for a batch rate: the whole set after itself
    (np.tile), so that each block of ``Model.plan`` holds as many different queries as a
    user's batch would.  Each query repeated in place (np.repeat) would fill a block with
    copies of one query, which all go through the same networks: measured at 3cb062c,
    that read 6-20% above the rate on distinct queries on 14 of 15 layouts (rooms2d
    520,663 against 488,169 paths/s), and below it on one (pillars2d: its few
    expensive queries all in one thread's half)."""
    reps = max(1, n // max(len(starts), 1))
    return np.tile(starts, (reps, 1)), np.tile(goals, (reps, 1))


def time_recall(model, starts, goals, repeats: int) -> dict:
    """Per-query time of a verified recall (:meth:`Model.plan_one`) and batched throughput
    (:meth:`Model.plan`), measured here, now.

    Each query's time is its best over rounds spread in time (robust to another
    process taking the core for a while: the machines are shared); the median and
    p95 are taken over the queries.
    """
    n = len(starts)
    best = np.full(n, np.inf)
    for i in range(min(n, 20)):
        model.plan_one(starts[i], goals[i])  # warm-up (and the kernels' first load)
    for _ in range(max(3, repeats // 10)):
        time.sleep(0.02)  # spread the rounds: a neighbour's burst spoils a few, not all
        for i in range(n):
            t0 = time.perf_counter()
            model.plan_one(starts[i], goals[i])
            best[i] = min(best[i], time.perf_counter() - t0)
    reps = max(1, repeats // 20)
    big_s, big_g = batch_of(starts, goals)
    model.plan(big_s[:1000], big_g[:1000])  # warm-up
    rate = 0.0
    t_end = time.perf_counter() + 2.0  # the best of up to ``reps`` batches within about 2 s
    for _ in range(reps):
        t0 = time.perf_counter()
        model.plan(big_s, big_g)
        rate = max(rate, len(big_s) / (time.perf_counter() - t0))
        if time.perf_counter() > t_end:
            break
    return {"per_query_s": best, "single_us_median": float(np.median(best)) * 1e6,
            "batch_paths_per_s": rate, "batch_size": int(len(big_s))}


def failure_reasons(verified, oracle_ok, deviation, tolerance) -> list:
    """Why each query the network could not answer failed.

    * ``corner_cut``: the query's own reference path, at the model's 2^d + 1 points,
      collides too: too few points, deepen the hierarchy (``midpoints.max_depth``);
    * ``route``: the reference passes, but the recalled path strays from it by more
      than ``tolerance`` (the inflation): a wrong or averaged route, a model problem;
    * ``imprecise``: near the reference, yet colliding: the network's error is larger
      than the clearance;
    * ``no_reference``: RRT found no path for this query, so there is nothing to compare.
    """
    out = []
    for ok, o_ok, dev in zip(verified, oracle_ok, deviation):
        if ok:
            out.append("")
        elif o_ok is None:
            out.append("no_reference")
        elif not o_ok:
            out.append("corner_cut")
        elif dev > tolerance:
            out.append("route")
        else:
            out.append("imprecise")
    return out
