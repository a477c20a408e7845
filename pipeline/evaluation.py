"""Evaluation library of the evaluate stage (:mod:`stages.evaluate`): exact collision checks
against the real obstacles and the recall timing."""

from __future__ import annotations

import time

import numpy as np

from .geometry import path_collisions

METRIC_KEYS = ("n_test", "collision_free_rate", "collision_free_rate_repaired",
               "path_length_ratio_median", "recall_us_per_path", "rrt_ms_per_path",
               "speedup_vs_rrt", "train_seconds")


def collides(paths_arr: np.ndarray, env) -> np.ndarray:
    """Per path: does any segment meet a real obstacle, or any vertex lie in one / out of bounds?"""
    seg, vert = path_collisions(paths_arr, env.obstacles, env.bounds.low, env.bounds.high)
    return seg.any(axis=1) | vert.any(axis=1)


def path_ok(path: np.ndarray, env) -> bool:
    return len(path) >= 2 and not collides(path[None], env)[0]


def time_recall(model, starts, goals, repeats: int) -> dict:
    """Single-query time and batched throughput, measured here, now.

    The single-query figure is the best, over rounds spread in time, of the
    median over the test queries of one round: robust to another process taking
    the core for a while (the machines are shared), honest about the typical
    query.
    """
    n = len(starts)
    rounds = []
    for _ in range(max(3, repeats // 10)):
        time.sleep(0.05)  # spread the rounds over a second: a neighbour's burst spoils a few, not all
        times = []
        for i in range(n):
            t0 = time.perf_counter()
            model.recall_one(starts[i], goals[i])
            times.append(time.perf_counter() - t0)
        rounds.append(float(np.median(times)))
    reps = max(1, repeats // 10)
    big_s = np.repeat(starts, max(1, 100_000 // n), axis=0)
    big_g = np.repeat(goals, max(1, 100_000 // n), axis=0)
    model.recall(big_s[:1000], big_g[:1000])  # warm-up
    best = 0.0
    for _ in range(reps):
        t0 = time.perf_counter()
        model.recall(big_s, big_g)
        best = max(best, len(big_s) / (time.perf_counter() - t0))
    return {"single_us_median": min(rounds) * 1e6, "batch_paths_per_s": best,
            "batch_size": int(len(big_s))}
