"""Stage `evaluate`: recall the test pairs, check them exactly against the real obstacles,
repair what collides, and compare with OMPL RRT on the same pairs; plots and MCAP."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline import artifacts as art
from pipeline import paths, plots
from pipeline.env import load_env
from pipeline.errors import ArtifactError
from pipeline.evaluation import collides, path_ok, time_recall
from pipeline.geometry import path_length
from pipeline.mcap_export import write_evaluation_mcap
from pipeline.nets import forward_numpy
from pipeline.parallel import run_chunks
from pipeline.params import Params
from pipeline.progress import say
from pipeline.recall import load_model
from pipeline.repair import query_chunk, repair_chunk
from pipeline.seeds import derive_seed
from pipeline.stage_main import stage_main
from pipeline.training import MidpointData, normalise_inputs


def _query_jobs(env, ids, starts, goals, ep, steps, seed, chunk=16):
    jobs = []
    planner = {"planner": ep.planner, "max_checks": ep.max_checks, "time_limit": ep.time_limit}
    for c, lo in enumerate(range(0, len(ids), chunk)):
        items = [(int(i), s.tolist(), g.tolist())
                 for i, s, g in zip(ids[lo:lo + chunk], starts[lo:lo + chunk], goals[lo:lo + chunk])]
        jobs.append({"op": query_chunk, "env": env.canonical_json(),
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
        job = {"op": repair_chunk, "env": env.canonical_json(), "seed": derive_seed(params.seed, "repair"),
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


if __name__ == "__main__":
    stage_main("evaluate", run_evaluate)
