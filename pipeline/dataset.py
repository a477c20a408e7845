"""The dataset stages: sample, plan, filter, smooth, midpoints.

Each function reads its inputs and writes its outputs through
:mod:`pipeline.artifacts`, with paths relative to ``root``; no hidden state.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from . import artifacts as art
from . import feasibility, paths
from .env import Environment, load_env
from .errors import UnsolvableError
from .geometry import path_length, point_at_fraction
from .parallel import derive_seed, n_workers, run_chunks
from .params import Params


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _env(params: Params, root: Path) -> Environment:
    return load_env(root / params.env)


# ---------------------------------------------------------------------------
# sample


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


def run_sample(params: Params, root: Path = Path(".")) -> dict:
    env = _env(params, root)
    p = params.sample
    starts, goals, stats = sample_endpoints(env, p.n_pairs, derive_seed(params.seed, "sample"),
                                            p.max_redraws)
    table = pa.table({
        "pair_id": pa.array(np.arange(len(starts)), pa.int64()),
        "start": art.points_array(starts),
        "goal": art.points_array(goals),
    })
    meta = art.make_metadata("endpoints", "sample", params.section_dict("sample"), env,
                             params.seed, stats)
    art.write_table(root / paths.ENDPOINTS, table, meta)
    say(f"sample: {len(starts)} pairs in {env.name} ({stats['redrawn_endpoints']} endpoints "
        f"redrawn, {stats['dropped_pairs']} pairs dropped)")
    return stats


# ---------------------------------------------------------------------------
# plan

RAW_SCHEMA_FIELDS = ("pair_id", "restart", "status", "checks", "n_states", "length", "states")


def _raw_schema(dim: int) -> pa.Schema:
    return pa.schema([("pair_id", pa.int64()), ("restart", pa.int32()), ("status", pa.string()),
                      ("checks", pa.int64()), ("n_states", pa.int32()), ("length", pa.float64()),
                      ("states", art.path_type(dim))])


def _planner_kwargs(p) -> dict:
    return {"planner": p.planner, "max_checks": p.max_checks, "time_limit": p.time_limit,
            "rrt_range": p.range, "goal_bias": p.goal_bias}


def _raw_rows_table(rows, dim: int) -> pa.Table:
    pair_id, restart, status, states, checks, _sec = zip(*rows)
    arrays = [np.asarray(s, dtype=float).reshape(-1, dim) for s in states]
    return pa.table({
        "pair_id": pa.array(pair_id, pa.int64()),
        "restart": pa.array(restart, pa.int32()),
        "status": pa.array(status, pa.string()),
        "checks": pa.array(checks, pa.int64()),
        "n_states": pa.array([len(a) for a in arrays], pa.int32()),
        "length": pa.array([path_length(a) for a in arrays], pa.float64()),
        "states": art.paths_array(arrays, dim),
    }, schema=_raw_schema(dim))


def probe_solvable(env: Environment, params: Params, starts, goals) -> None:
    """Fail fast, with a diagnosis, when the layout cannot be planned."""
    verdict = feasibility.check(env)
    if verdict == feasibility.PROVEN_UNSOLVABLE:
        raise UnsolvableError(
            f"environment '{env.name}': no collision-free route joins start_region and goal_region "
            f"once the obstacles are inflated by {env.inflation}; the inflated obstacles close every "
            f"corridor. Reduce 'inflation' or move the obstacles.")
    p = params.plan
    k = min(p.probe_pairs, len(starts))
    workers = n_workers(params.resources.n_jobs)
    jobs = []
    for w in range(min(workers, k)):
        items = [(i, starts[i].tolist(), goals[i].tolist()) for i in range(w, k, workers)]
        jobs.append({"op": "plan", "env": env.canonical_json(), "seed": derive_seed(params.seed, "probe", w),
                     "planner": _planner_kwargs(p), "restarts": 1, "items": items,
                     "stop_on_success": True, "chunk": f"probe{w}"})
    solved = sum(1 for result in run_chunks(jobs, params.resources, "probe")
                 for row in result if row[2] == "exact")
    if not solved:
        raise UnsolvableError(
            f"environment '{env.name}': none of the first {k} pairs was solved by {p.planner} within "
            f"{p.max_checks} motion checks each. Likely causes: the inflated obstacles (inflation "
            f"{env.inflation}) leave only passages too narrow to find, or close them; or "
            f"plan.max_checks is too small. Reduce 'inflation', widen the gaps, or raise "
            f"plan.max_checks.")


def run_plan(params: Params, root: Path = Path(".")) -> dict:
    env = _env(params, root)
    table, _ = art.read_table(root / paths.ENDPOINTS, "endpoints", env)
    pair_ids = table.column("pair_id").to_numpy()
    starts = art.column_points(table, "start")
    goals = art.column_points(table, "goal")
    p = params.plan
    probe_solvable(env, params, starts, goals)
    jobs, counts = [], []
    for c, lo in enumerate(range(0, len(pair_ids), p.chunk_size)):
        sl = slice(lo, lo + p.chunk_size)
        items = [(int(i), s.tolist(), g.tolist()) for i, s, g in zip(pair_ids[sl], starts[sl], goals[sl])]
        jobs.append({"op": "plan", "env": env.canonical_json(),
                     "seed": derive_seed(params.seed, "plan", c), "planner": _planner_kwargs(p),
                     "restarts": p.restarts, "items": items, "chunk": c})
        counts.append(len(items))
    meta = art.make_metadata("raw_paths", "plan", params.section_dict("plan"), env, params.seed)
    timing = {"seconds": [], "status": {}}
    solved_pairs = set()
    all_pairs = set(int(i) for i in pair_ids)
    # a wall-clock timeout per chunk: the safety net of every solve, plus slack
    timeout = p.time_limit * p.restarts * p.chunk_size + 120
    with art.ParquetSink(root / paths.PATHS_RAW, _raw_schema(env.dimension), meta) as sink:
        for rows in run_chunks(jobs, params.resources, "plan", counts, timeout=timeout):
            sink.write(_raw_rows_table(rows, env.dimension))
            for pid, _r, status, _s, _c, sec in rows:
                timing["seconds"].append(sec)
                timing["status"][status] = timing["status"].get(status, 0) + 1
                if status == "exact":
                    solved_pairs.add(pid)
    secs = np.asarray(timing["seconds"])
    unsolved = sorted(all_pairs - solved_pairs)
    report = {
        "environment": env.name, "planner": p.planner, "restarts": p.restarts,
        "n_pairs": len(all_pairs), "solves": int(len(secs)), "status_counts": timing["status"],
        "solved_pairs": len(solved_pairs), "unsolved_pair_ids": unsolved,
        "solve_seconds_total": float(secs.sum()), "solve_ms_median": float(np.median(secs) * 1e3),
        "solve_ms_mean": float(secs.mean() * 1e3),
        "note": "wall-clock times vary run to run; they are kept out of the dataset artefact",
    }
    art.write_json(root / paths.PLAN_TIMING, report)
    say(f"plan: {len(solved_pairs)}/{len(all_pairs)} pairs solved ({len(secs)} solves, "
        f"median {report['solve_ms_median']:.1f} ms); unsolved: {len(unsolved)}")
    if timing["status"].get("wallclock"):
        say(f"plan: warning: {timing['status']['wallclock']} solves hit the wall-clock safety net "
            f"(plan.time_limit); those results depend on machine load. Raise plan.time_limit.")
    return report


# ---------------------------------------------------------------------------
# filter


def outlier_mask(lengths: np.ndarray, max_std: float) -> np.ndarray:
    """True where a length lies within ``max_std`` standard deviations of the mean."""
    if len(lengths) < 2:
        return np.ones(len(lengths), dtype=bool)
    mean, std = lengths.mean(), lengths.std()
    if std == 0:
        return np.ones(len(lengths), dtype=bool)
    return np.abs(lengths - mean) <= max_std * std


def run_filter(params: Params, root: Path = Path(".")) -> dict:
    env = _env(params, root)
    table, _ = art.read_table(root / paths.PATHS_RAW, "raw_paths", env)
    solved = pc.equal(table.column("status"), "exact").to_numpy(zero_copy_only=False)
    lengths = table.column("length").to_numpy()
    keep = np.zeros(len(table), dtype=bool)
    inlier = outlier_mask(lengths[solved], params.filter.max_std)
    keep[np.flatnonzero(solved)[inlier]] = True
    mean = float(lengths[solved].mean()) if solved.any() else float("nan")
    std = float(lengths[solved].std()) if solved.any() else float("nan")
    dropped = []
    pid = table.column("pair_id").to_numpy()
    rst = table.column("restart").to_numpy()
    status = table.column("status").to_pylist()
    for i in np.flatnonzero(~keep):
        reason = f"status {status[i]}" if not solved[i] else "length outlier"
        dropped.append({"pair_id": int(pid[i]), "restart": int(rst[i]), "reason": reason,
                        "length": float(lengths[i]),
                        "z": float((lengths[i] - mean) / std) if solved[i] and std > 0 else None})
    kept = table.filter(pa.array(keep))
    stats = {"rows_in": len(table), "rows_kept": int(keep.sum()), "length_mean": mean,
             "length_std": std, "max_std": params.filter.max_std,
             "pairs_in": int(len(np.unique(pid))), "pairs_kept": int(len(np.unique(pid[keep])))}
    meta = art.make_metadata("raw_paths", "filter", params.section_dict("filter"), env,
                             params.seed, stats)
    art.write_table(root / paths.PATHS_FILTERED, kept, meta)
    art.write_json(root / paths.FILTER_REPORT, {**stats, "dropped": dropped})
    n_out = sum(d["reason"] == "length outlier" for d in dropped)
    say(f"filter: kept {stats['rows_kept']}/{stats['rows_in']} paths ({n_out} length outliers, "
        f"{len(dropped) - n_out} unsolved); {stats['pairs_kept']}/{stats['pairs_in']} pairs remain")
    return stats


# ---------------------------------------------------------------------------
# smooth


def _smooth_schema(dim: int) -> pa.Schema:
    return pa.schema([("pair_id", pa.int64()), ("restart", pa.int32()), ("n_candidates", pa.int32()),
                      ("raw_length", pa.float64()), ("length", pa.float64()),
                      ("start", art.point_type(dim)), ("goal", art.point_type(dim)),
                      ("states", art.path_type(dim))])


def run_smooth(params: Params, root: Path = Path(".")) -> dict:
    env = _env(params, root)
    table, _ = art.read_table(root / paths.PATHS_FILTERED, "raw_paths", env)
    dim = env.dimension
    pid = table.column("pair_id").to_numpy()
    rst = table.column("restart").to_numpy()
    states = art.column_paths(table, "states")
    raw_len = table.column("length").to_numpy()
    order = np.lexsort((rst, pid))
    uniq = np.unique(pid)
    chunk = params.plan.chunk_size
    jobs, counts = [], []
    for c, lo in enumerate(range(0, len(uniq), chunk)):
        ids = set(uniq[lo:lo + chunk].tolist())
        items = [(int(pid[i]), int(rst[i]), states[i].tolist()) for i in order if pid[i] in ids]
        jobs.append({"op": "smooth", "env": env.canonical_json(),
                     "seed": derive_seed(params.seed, "smooth", c),
                     "planner": _planner_kwargs(params.plan), "steps": list(params.smooth.steps),
                     "items": items, "chunk": c})
        counts.append(len(ids))
    raw_by_key = {(int(pid[i]), int(rst[i])): float(raw_len[i]) for i in range(len(pid))}
    best: dict[int, tuple] = {}
    n_cand: dict[int, int] = {}
    for rows in run_chunks(jobs, params.resources, "smooth", counts):
        for p_id, r, sm in rows:
            arr = np.asarray(sm, dtype=float).reshape(-1, dim)
            length = path_length(arr)
            n_cand[p_id] = n_cand.get(p_id, 0) + 1
            cur = best.get(p_id)
            first = params.smooth.keep == "first"
            if cur is None or (not first and length < cur[1]):
                best[p_id] = (r, length, arr)
    ids = sorted(best)
    out = pa.table({
        "pair_id": pa.array(ids, pa.int64()),
        "restart": pa.array([best[i][0] for i in ids], pa.int32()),
        "n_candidates": pa.array([n_cand[i] for i in ids], pa.int32()),
        "raw_length": pa.array([raw_by_key[(i, best[i][0])] for i in ids], pa.float64()),
        "length": pa.array([best[i][1] for i in ids], pa.float64()),
        "start": art.points_array(np.array([best[i][2][0] for i in ids]).reshape(-1, dim)),
        "goal": art.points_array(np.array([best[i][2][-1] for i in ids]).reshape(-1, dim)),
        "states": art.paths_array([best[i][2] for i in ids], dim),
    }, schema=_smooth_schema(dim))
    raw_mean = float(np.mean([raw_by_key[(i, best[i][0])] for i in ids])) if ids else 0.0
    stats = {"pairs": len(ids), "mean_length": float(np.mean([best[i][1] for i in ids])) if ids else 0.0,
             "mean_raw_length_of_kept": raw_mean}
    meta = art.make_metadata("smooth_paths", "smooth",
                             {**params.section_dict("smooth"), "planner": params.section_dict("plan")},
                             env, params.seed, stats)
    art.write_table(root / paths.PATHS_SMOOTH, out, meta)
    say(f"smooth: {len(ids)} pairs, mean length {stats['mean_length']:.3f} "
        f"(raw {raw_mean:.3f}), shortest of up to {max(n_cand.values(), default=0)} restarts")
    return stats


# ---------------------------------------------------------------------------
# midpoints


def node_fractions(depth: int):
    """For each network k = 1 .. 2^d - 1 (heap order): (level, a, b, target) as arc-length fractions.

    Network 1 recalls the midpoint (1/2) from the start (0) and goal (1); the
    children of network k are 2k (left half) and 2k + 1 (right half).
    """
    out = []
    for k in range(1, 2**depth):
        level = k.bit_length()
        i = k - 2 ** (level - 1)
        width = 1.0 / 2 ** (level - 1)
        out.append((level, i * width, (i + 1) * width, (i + 0.5) * width))
    return out


def hierarchical_points(states: np.ndarray, depth: int) -> np.ndarray:
    """The 2^d + 1 points at fractions j / 2^d of arc length (start and goal included)."""
    return point_at_fraction(states, np.arange(2**depth + 1) / 2**depth)


def _mid_schema(dim: int) -> pa.Schema:
    return pa.schema([("network", pa.int32()), ("level", pa.int32()), ("pair_id", pa.int64()),
                      ("input_a", art.point_type(dim)), ("input_b", art.point_type(dim)),
                      ("target", art.point_type(dim))])


def midpoint_table(pair_ids, paths_list, depth: int, dim: int) -> pa.Table:
    """Long table: one row per (network, pair) with its two input points and its target."""
    m = 2**depth
    pts = np.stack([hierarchical_points(s, depth) for s in paths_list]) if paths_list else \
        np.zeros((0, m + 1, dim))
    cols = {k: [] for k in ("network", "level", "pair_id", "a", "b", "t")}
    for k, (level, fa, fb, ft) in enumerate(node_fractions(depth), start=1):
        ia, ib, it = round(fa * m), round(fb * m), round(ft * m)
        cols["network"].append(np.full(len(pts), k))
        cols["level"].append(np.full(len(pts), level))
        cols["pair_id"].append(np.asarray(pair_ids))
        cols["a"].append(pts[:, ia])
        cols["b"].append(pts[:, ib])
        cols["t"].append(pts[:, it])
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    return pa.table({
        "network": pa.array(cat["network"], pa.int32()),
        "level": pa.array(cat["level"], pa.int32()),
        "pair_id": pa.array(cat["pair_id"], pa.int64()),
        "input_a": art.points_array(cat["a"].reshape(-1, dim)),
        "input_b": art.points_array(cat["b"].reshape(-1, dim)),
        "target": art.points_array(cat["t"].reshape(-1, dim)),
    }, schema=_mid_schema(dim))


def run_midpoints(params: Params, root: Path = Path(".")) -> dict:
    env = _env(params, root)
    table, _ = art.read_table(root / paths.PATHS_SMOOTH, "smooth_paths", env)
    depth = params.midpoints.depth
    out = midpoint_table(table.column("pair_id").to_numpy(), art.column_paths(table, "states"),
                         depth, env.dimension)
    stats = {"depth": depth, "networks": 2**depth - 1, "pairs": len(table)}
    meta = art.make_metadata("midpoints", "midpoints", params.section_dict("midpoints"), env,
                             params.seed, stats)
    art.write_table(root / paths.MIDPOINTS, out, meta)
    say(f"midpoints: depth {depth}: {2**depth - 1} network tables of {len(table)} pairs")
    return stats
