"""The evaluate stage: recall every test pair, check it exactly against the real
obstacles, repair what collides, and compare with OMPL RRT on the same pairs."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from . import artifacts as art
from . import paths
from .env import load_env
from .errors import ArtifactError
from .geometry import path_collisions, path_length
from .nets import forward_numpy
from .parallel import run_chunks
from .seeds import derive_seed
from .params import Params
from .progress import say
from .recall import load_model
from .training import MidpointData, normalise_inputs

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


def _query_jobs(env, ids, starts, goals, ep, steps, seed, chunk=16):
    jobs = []
    planner = {"planner": ep.planner, "max_checks": ep.max_checks, "time_limit": ep.time_limit}
    for c, lo in enumerate(range(0, len(ids), chunk)):
        items = [(int(i), s.tolist(), g.tolist())
                 for i, s, g in zip(ids[lo:lo + chunk], starts[lo:lo + chunk], goals[lo:lo + chunk])]
        jobs.append({"op": "query", "env": env.canonical_json(),
                     "seed": derive_seed(seed, "evaluate", c), "planner": planner, "steps": steps,
                     "items": items, "chunk": f"eval{c}"})
    return jobs


def run_evaluate(params: Params, root: Path = Path(".")) -> dict:
    env = load_env(root / params.env)
    model = load_model(root / paths.MODEL_DIR)
    if model.card.get("env_hash") != env.hash:
        raise ArtifactError(f"{paths.MODEL_DIR}: trained for environment "
                            f"'{model.card['environment']['name']}', not the active '{env.name}'; "
                            f"rerun `pipeline run all`")
    table, _ = art.read_table(root / paths.MIDPOINTS, "midpoints", env)
    data = MidpointData(table, env.dimension)
    test_ids = np.asarray(model.card["split"]["test_pair_ids"], dtype=np.int64)
    rows = data.rows(test_ids)
    dim = env.dimension
    starts = data.x[0, rows, :dim]
    goals = data.x[0, rows, dim:]
    ep = params.evaluate

    # 1. recall, and check exactly against the real obstacles
    recalled = model.recall(starts, goals).astype(float)
    hit = collides(recalled, env)
    timing = time_recall(model, starts, goals, ep.recall_repeats)

    # 2. RRT + smoothing on the same pairs, timed inside the workers
    steps = list(params.smooth.steps)
    rrt = {}
    for result in run_chunks(_query_jobs(env, test_ids, starts, goals, ep, steps, params.seed),
                             params.resources, "evaluate: RRT", None):
        for pid, status, smoothed, solve_s, smooth_s in result:
            rrt[pid] = (status, np.asarray(smoothed, float).reshape(-1, dim), solve_s + smooth_s)
    rrt_ok = np.array([rrt[int(i)][0] == "exact" for i in test_ids])
    rrt_ms = float(np.mean([rrt[int(i)][2] for i in test_ids]) * 1e3)

    # 3. repair the colliding recalls by replanning their failing segments
    repaired = {int(i): recalled[j] for j, i in enumerate(test_ids)}
    method = {int(i): "none" for i in test_ids}
    bad = [(int(test_ids[j]), recalled[j].tolist(), rrt[int(test_ids[j])][1].tolist())
           for j in np.flatnonzero(hit)]
    if bad:
        job = {"op": "repair", "env": env.canonical_json(), "seed": derive_seed(params.seed, "repair"),
               "planner": {"planner": ep.planner, "max_checks": ep.max_checks,
                           "time_limit": ep.time_limit},
               "steps": steps, "items": bad, "chunk": "repair"}
        for result in run_chunks([job], params.resources, "evaluate: repair"):
            for pid, path, how in result:
                repaired[pid] = np.asarray(path, float).reshape(-1, dim)
                method[pid] = how
    repaired_ok = np.array([path_ok(repaired[int(i)], env) for i in test_ids])

    # 4. metrics
    ratios = [path_length(recalled[j]) / path_length(rrt[int(i)][1])
              for j, i in enumerate(test_ids) if rrt_ok[j] and path_length(rrt[int(i)][1]) > 0]
    train_timing = art.read_json(root / paths.TRAIN_TIMING)
    recall_us = timing["single_us_median"]
    metrics = {
        "n_test": int(len(test_ids)),
        "collision_free_rate": float(1 - hit.mean()),
        "collision_free_rate_repaired": float(repaired_ok.mean()),
        "path_length_ratio_median": float(np.median(ratios)) if ratios else None,
        "recall_us_per_path": recall_us,
        "rrt_ms_per_path": rrt_ms,
        "speedup_vs_rrt": rrt_ms * 1e3 / recall_us,
        "train_seconds": float(train_timing["train_seconds"]),
        "recall_batch_paths_per_s": timing["batch_paths_per_s"],
        "rrt_solved_rate": float(rrt_ok.mean()),
        "repair_methods": {m: sum(1 for v in method.values() if v == m)
                           for m in sorted(set(method.values()))},
        "depth": model.depth,
        "environment": env.name,
    }
    art.write_json(root / paths.EVAL_METRICS, metrics)

    # 5. per-pair table, plots, MCAP
    out_rows = []
    for j, pid in enumerate(test_ids):
        pid = int(pid)
        out_rows.append({"pair_id": pid, "recalled": recalled[j], "collided": bool(hit[j]),
                         "repaired": repaired[pid], "repair": method[pid], "rrt": rrt[pid][1],
                         "rrt_status": rrt[pid][0]})
    _write_table(root / paths.EVAL_TABLE, out_rows, env, params)
    _write_plots(root, env, model, data, rows, recalled, hit, rrt, test_ids, ep)
    from .mcap_export import write_evaluation_mcap

    write_evaluation_mcap(root / paths.EVAL_MCAP, env, out_rows)
    say(f"evaluate: {metrics['collision_free_rate'] * 100:.1f}% of {len(test_ids)} recalled paths "
        f"collision-free ({metrics['collision_free_rate_repaired'] * 100:.1f}% after repair); "
        f"recall {recall_us:.1f} us/path vs RRT {rrt_ms:.2f} ms/path "
        f"(x{metrics['speedup_vs_rrt']:.0f}); length ratio {metrics['path_length_ratio_median']:.3f}")
    return metrics


def _write_table(target, rows, env, params):
    dim = env.dimension
    table = pa.table({
        "pair_id": pa.array([r["pair_id"] for r in rows], pa.int64()),
        "collided": pa.array([r["collided"] for r in rows], pa.bool_()),
        "repair": pa.array([r["repair"] for r in rows], pa.string()),
        "rrt_status": pa.array([r["rrt_status"] for r in rows], pa.string()),
        "recalled": art.paths_array([r["recalled"] for r in rows], dim),
        "repaired": art.paths_array([r["repaired"] for r in rows], dim),
        "rrt": art.paths_array([r["rrt"] for r in rows], dim),
    })
    meta = art.make_metadata("evaluation", "evaluate", params.section_dict("evaluate"), env, params.seed)
    art.write_table(target, table, meta)


def _write_plots(root, env, model, data, rows, recalled, hit, rrt, test_ids, ep):
    from . import plots

    plot_dir = root / paths.PLOTS
    n = min(ep.plot_paths, len(test_ids))
    plots.paths_plot(plot_dir / "paths.png", env, recalled[:n], [rrt[int(i)][1] for i in test_ids[:n]],
                     hit[:n], f"{env.name}: {n} test pairs, recalled ({len(recalled[0])} points, "
                              f"depth {model.depth}) vs RRT; {int((~hit).sum())}/{len(hit)} "
                              f"collision-free")
    xn = normalise_inputs(data.x[:, rows], env)
    pred = forward_numpy(model.layers, xn.astype(np.float32)) * model.half + model.center
    plots.midpoints_plot(plot_dir / "midpoints.png", env, data.y[:, rows], pred)
    curves_tbl, _ = art.read_table(root / paths.LEARNING_CURVES, "learning_curves")
    k = model.card["networks"]
    ep_col = curves_tbl.column("epoch").to_numpy().reshape(-1, k)[:, 0]
    tr = curves_tbl.column("train_loss").to_numpy().reshape(-1, k)
    va = curves_tbl.column("val_loss").to_numpy(zero_copy_only=False).reshape(-1, k)
    curves = {"epoch": ep_col.tolist(), "train": tr.tolist(),
              "val": va.tolist() if not np.isnan(va).all() else []}
    plots.learning_curves(plot_dir / "learning_curves.png", curves, k)
