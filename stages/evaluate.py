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
from pipeline.dataset import hierarchical_points, node_fractions
from pipeline.evaluation import collides, failure_reasons, path_ok, time_recall
from pipeline.fastpath import MIXED, STITCHED
from pipeline.geometry import path_length
from pipeline.mcap_export import write_evaluation_mcap
from pipeline.parallel import run_chunks
from pipeline.params import Params
from pipeline.progress import say
from pipeline.recall import load_model
from pipeline.repair import query_chunk, repair_chunk
from pipeline.sampling import sample_endpoints
from pipeline.seeds import derive_seed
from pipeline.stage_main import stage_main
from pipeline.training import MidpointData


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


def _oracle_points(data, rows, depth):
    """The test pairs' own dataset paths at the model's 2^d + 1 points (the midpoint table)."""
    m = 2**depth
    dim = data.y.shape[2]
    pts = np.empty((len(rows), m + 1, dim))
    pts[:, 0] = data.x[0, rows, :dim]
    pts[:, m] = data.x[0, rows, dim:]
    for k, (_level, _a, _b, ft) in enumerate(node_fractions(depth)):
        pts[:, round(ft * m)] = data.y[k, rows]
    return pts


def _queries(env, data, rows, test_ids, ep, seed):
    """The test pairs, then ``extra_queries`` fresh pairs from the regions (ids -1, -2, ...)."""
    dim = env.dimension
    starts, goals = data.x[0, rows, :dim], data.x[0, rows, dim:]
    ids = np.asarray(test_ids, dtype=np.int64)
    if ep.extra_queries:
        fs, fg, _ = sample_endpoints(env, ep.extra_queries, derive_seed(seed, "queries"), 100)
        starts, goals = np.vstack([starts, fs]), np.vstack([goals, fg])
        ids = np.concatenate([ids, -1 - np.arange(len(fs), dtype=np.int64)])
    return ids, starts, goals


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
    ep = params.evaluate
    ids, starts, goals = _queries(env, data, rows, test_ids, ep, params.seed)
    n_q, n_test = len(ids), len(test_ids)
    say(f"evaluate: {n_q} queries ({n_test} test pairs, {n_q - n_test} fresh)")

    # 1. the network's answers: the first clear expert candidate, else a clear mix, else a
    #    stitched path (Model.plan); the unanswered get the shortest candidate
    recalled, verified, expert = model.plan(starts, goals)
    recalled = recalled.astype(float)
    hit = collides(recalled, env)  # the reference check, independent of the compiled one
    if bool(np.any(hit == verified)):
        bad = int(np.flatnonzero(hit == verified)[0])
        raise ArtifactError(f"evaluate: the compiled check and the reference check disagree on "
                            f"query {int(ids[bad])}; please report this")
    timing = time_recall(model, starts, goals, ep.recall_repeats)

    # 2. RRT + smoothing on the same queries, timed inside the workers
    steps = list(params.smooth.steps)
    rrt = {}
    jobs = _query_jobs(env, ids, starts, goals, ep, steps, params.seed)
    for result in run_chunks(jobs, params.resources, "evaluate: RRT", [len(j["items"]) for j in jobs]):
        for pid, status, smoothed, solve_s, smooth_s in result:
            rrt[pid] = (status, np.asarray(smoothed, float).reshape(-1, dim), solve_s + smooth_s)
    rrt_ok = np.array([rrt[int(i)][0] == "exact" for i in ids])
    rrt_s = np.array([rrt[int(i)][2] for i in ids])

    # 3. the ceiling: each query's reference path at the model's points (the dataset's
    #    path for test pairs, the RRT path for fresh queries)
    oracle = np.zeros_like(recalled)
    oracle[:n_test] = _oracle_points(data, rows, model.depth)
    for j in range(n_test, n_q):
        ref = rrt[int(ids[j])][1]
        oracle[j] = hierarchical_points(ref, model.depth) if len(ref) >= 2 else recalled[j]
    has_ref = np.r_[np.ones(n_test, bool), rrt_ok[n_test:]]
    oracle_ok = ~collides(oracle, env)
    deviation = np.linalg.norm(recalled - oracle, axis=2).max(axis=1)
    reasons = failure_reasons(verified, [bool(o) if h else None for o, h in zip(oracle_ok, has_ref)],
                              deviation, env.inflation)

    # 4. repair what the network could not answer: RRT + smoothing on the query again
    repaired = {int(i): recalled[j] for j, i in enumerate(ids)}
    method = {int(i): "none" for i in ids}
    repair_s = np.zeros(n_q)
    bad = [(int(ids[j]), recalled[j].tolist(), rrt[int(ids[j])][1].tolist())
           for j in np.flatnonzero(~verified)]
    if bad:
        job = {"op": repair_chunk, "env": env.canonical_json(), "seed": derive_seed(params.seed, "repair"),
               "planner": {"planner": ep.planner, "max_checks": ep.max_checks,
                           "time_limit": ep.time_limit},
               "steps": steps, "items": bad, "chunk": "repair"}
        where = {int(i): j for j, i in enumerate(ids)}
        for result in run_chunks([job], params.resources, "evaluate: repair"):
            for pid, path, how, seconds in result:
                repaired[pid] = np.asarray(path, float).reshape(-1, dim)
                method[pid] = how
                repair_s[where[pid]] = seconds
    repaired_ok = np.array([path_ok(repaired[int(i)], env) for i in ids])
    verified_s = timing["per_query_s"] + repair_s

    # 5. metrics
    ratios = [path_length(repaired[int(i)]) / path_length(rrt[int(i)][1])
              for j, i in enumerate(ids) if rrt_ok[j] and repaired_ok[j]
              and path_length(rrt[int(i)][1]) > 0]
    recall_us = timing["single_us_median"]
    rrt_ms = float(np.mean(rrt_s) * 1e3)
    verified_us = float(np.median(verified_s) * 1e6)
    counts = {r: reasons.count(r) for r in ("corner_cut", "route", "imprecise", "no_reference")}
    metrics = {  # deterministic: a rerun on the same model and data gives the same bytes
        "n_test": int(n_test),
        "collision_free_rate": float(verified.mean()),
        "collision_free_rate_repaired": float(repaired_ok.mean()),
        "path_length_ratio_median": float(np.median(ratios)) if ratios else None,
        "oracle_collision_free_rate": float(oracle_ok[has_ref].mean()) if has_ref.any() else None,
        "n_queries": int(n_q),
        "depth": model.depth,
        "experts": model.experts,
        "failure_reasons": counts,
        # how the verified answers came: an expert's candidate, a mix of the experts' top
        # levels, or two halves answered as queries of their own (Model.plan)
        "answered_by": {"expert": int((verified & (expert >= 0)).sum()),
                        "mix": int((verified & (expert == MIXED)).sum()),
                        "stitched": int((verified & (expert == STITCHED)).sum())},
        "rrt_solved_rate": float(rrt_ok.mean()),
        "repair_methods": {m: sum(1 for v in method.values() if v == m)
                           for m in sorted(set(method.values()))},
        "environment": env.name,
    }
    art.write_json(root / paths.EVAL_METRICS, metrics)
    # wall-clock figures: a report beside the outputs that nothing depends on; the train
    # stage's time is copied when its report is here (not after a restore from the cache)
    try:
        train_seconds = float(art.read_json(root / paths.TRAIN_TIMING)["train_seconds"])
    except (ArtifactError, KeyError, TypeError, ValueError):
        train_seconds = None
    timings = {
        "recall_us_per_path": recall_us,
        "rrt_ms_per_path": rrt_ms,
        "speedup_vs_rrt": rrt_ms * 1e3 / recall_us,
        "train_seconds": train_seconds,
        "verified_us_per_path": verified_us,
        "verified_us_p95": float(np.percentile(verified_s, 95) * 1e6),
        "speedup_verified_vs_rrt": float(np.median(rrt_s) * 1e6) / verified_us,
        "recall_batch_paths_per_s": timing["batch_paths_per_s"],
        "rrt_ms_per_path_median": float(np.median(rrt_s) * 1e3),
        "per_query": {"pair_id": [int(i) for i in ids],
                      "verified_us": [float(v * 1e6) for v in verified_s],
                      "rrt_us": [float(v * 1e6) for v in rrt_s]},
        "note": "wall-clock times vary run to run; they are kept out of metrics/evaluate.json "
                "and reports/evaluate.parquet",
    }
    art.write_json(root / paths.EVAL_TIMING, timings)

    # 6. per-query table, plots, MCAP
    out_rows = []
    for j, pid in enumerate(ids):
        pid = int(pid)
        out_rows.append({"pair_id": pid, "recalled": recalled[j], "collided": bool(hit[j]),
                         "repaired": repaired[pid], "repair": method[pid], "rrt": rrt[pid][1],
                         "rrt_status": rrt[pid][0], "fresh": pid < 0, "expert": int(expert[j]),
                         "oracle_collided": bool(not oracle_ok[j]) if has_ref[j] else None,
                         "failure": reasons[j]})
    _write_table(root / paths.EVAL_TABLE, out_rows, env, params)
    _write_plots(root, env, model, oracle[:n_test], recalled, hit, rrt, ids, ep)
    write_evaluation_mcap(root / paths.EVAL_MCAP, env, out_rows)
    why = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
    say(f"evaluate: {metrics['collision_free_rate'] * 100:.1f}% of {n_q} recalled paths "
        f"collision-free (ceiling at depth {model.depth}: "
        f"{(metrics['oracle_collision_free_rate'] or 0) * 100:.1f}%; "
        f"{metrics['collision_free_rate_repaired'] * 100:.1f}% after repair"
        f"{'; failures: ' + why if why else ''}); verified path {verified_us:.1f} us median "
        f"(p95 {timings['verified_us_p95']:.0f} us) vs RRT {timings['rrt_ms_per_path_median']:.2f} ms "
        f"(x{timings['speedup_verified_vs_rrt']:.0f}); length ratio "
        f"{metrics['path_length_ratio_median'] or float('nan'):.3f}")
    return {**metrics, **timings}


def _write_table(target, rows, env, params):
    dim = env.dimension
    table = pa.table({
        "pair_id": pa.array([r["pair_id"] for r in rows], pa.int64()),
        "collided": pa.array([r["collided"] for r in rows], pa.bool_()),
        "repair": pa.array([r["repair"] for r in rows], pa.string()),
        "rrt_status": pa.array([r["rrt_status"] for r in rows], pa.string()),
        "fresh": pa.array([r["fresh"] for r in rows], pa.bool_()),
        "expert": pa.array([r["expert"] for r in rows], pa.int32()),
        "oracle_collided": pa.array([r["oracle_collided"] for r in rows], pa.bool_()),
        "failure": pa.array([r["failure"] for r in rows], pa.string()),
        "recalled": art.paths_array([r["recalled"] for r in rows], dim),
        "repaired": art.paths_array([r["repaired"] for r in rows], dim),
        "rrt": art.paths_array([r["rrt"] for r in rows], dim),
    })
    meta = art.make_metadata("evaluation", "evaluate", params.section_dict("evaluate"), env, params.seed)
    art.write_table(target, table, meta)


def _write_plots(root, env, model, oracle_test, recalled, hit, rrt, ids, ep):
    plot_dir = root / paths.PLOTS
    n = min(ep.plot_paths, len(ids))
    plots.paths_plot(plot_dir / "paths.png", env, recalled[:n], [rrt[int(i)][1] for i in ids[:n]],
                     hit[:n], f"{env.name}: {n} test pairs, recalled ({len(recalled[0])} points, "
                              f"depth {model.depth}, {model.experts} expert(s)) vs RRT; "
                              f"{int((~hit).sum())}/{len(hit)} queries collision-free")
    # recalled points at every node against the dataset's own, for the test pairs
    nt = len(oracle_test)
    targets = [round(ft * 2**model.depth) for *_x, ft in node_fractions(model.depth)]
    plots.midpoints_plot(plot_dir / "midpoints.png", env, oracle_test[:, targets].transpose(1, 0, 2),
                         recalled[:nt][:, targets].transpose(1, 0, 2))
    drawn = root / paths.MODEL_DIR / "learning_curves.png"  # the train stage's, from the same curves
    if drawn.is_file():  # the same bytes as drawing it again, in no time (0.6 s saved)
        art.write_bytes(plot_dir / "learning_curves.png", drawn.read_bytes())
        return
    curves_tbl, _ = art.read_table(root / paths.LEARNING_CURVES, "learning_curves")
    k = model.card["networks"]
    ep_col = curves_tbl.column("epoch").to_numpy().reshape(-1, k)[:, 0]
    tr = curves_tbl.column("train_loss").to_numpy().reshape(-1, k)
    va = curves_tbl.column("val_loss").to_numpy(zero_copy_only=False).reshape(-1, k)
    curves = {"epoch": ep_col.tolist(), "train": tr.tolist(),
              "val": va.tolist() if not np.isnan(va).all() else []}
    plots.learning_curves(plot_dir / "learning_curves.png", curves, k,
                          model.card.get("training", {}).get("constant_networks", ()))


if __name__ == "__main__":
    stage_main("evaluate", run_evaluate)
