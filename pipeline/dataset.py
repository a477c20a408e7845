"""The dataset stages: sample, plan, filter, smooth, midpoints.

Each function reads its inputs and writes its outputs through
:mod:`pipeline.artifacts`, with paths relative to ``root``; no hidden state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from . import artifacts as art
from . import feasibility, paths
from .env import Environment, load_env
from .errors import UnsolvableError
from .geometry import path_length, point_at_fraction
from .parallel import n_workers, run_chunks
from .seeds import derive_seed
from .params import Params
from .progress import say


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


def _plan_jobs(env, params: Params, pair_ids, starts, goals, skip: set):
    p = params.plan
    for c, lo in enumerate(range(0, len(pair_ids), p.chunk_size)):
        if c in skip:
            continue
        sl = slice(lo, lo + p.chunk_size)
        items = [(int(i), s.tolist(), g.tolist()) for i, s, g in zip(pair_ids[sl], starts[sl], goals[sl])]
        yield {"op": "plan", "env": env.canonical_json(), "seed": derive_seed(params.seed, "plan", c),
               "planner": _planner_kwargs(p), "restarts": p.restarts, "items": items, "chunk": c,
               "units": len(items)}


def partial_dir(root: Path, env: Environment, params: Params, endpoints_md5: str) -> Path:
    """Where finished chunks of one planning run wait, keyed by everything that shapes them."""
    import hashlib
    import json

    key = json.dumps({"env": env.canonical_json(), "plan": params.section_dict("plan"),
                      "seed": params.seed, "endpoints": endpoints_md5}, sort_keys=True)
    return root / ".pipeline" / "partial" / "plan" / hashlib.sha256(key.encode()).hexdigest()[:16]


def run_plan(params: Params, root: Path = Path(".")) -> dict:
    """Plan every pair, chunk by chunk; resumable.

    Each finished chunk is written at once to ``.pipeline/partial/plan/<key>/``
    (with its wall-clock times, which stay out of the dataset).  A run that is
    interrupted (Ctrl-C, SIGKILL, a lost worker) resumes from the finished
    chunks; the artefact is then assembled from the chunk files in order, so it
    is identical to an uninterrupted run, and memory does not grow with the
    number of pairs.
    """
    import shutil

    import pyarrow.parquet as pq

    from .hashing import md5_file

    env = _env(params, root)
    table, _ = art.read_table(root / paths.ENDPOINTS, "endpoints", env)
    pair_ids = table.column("pair_id").to_numpy()
    starts = art.column_points(table, "start")
    goals = art.column_points(table, "goal")
    del table
    p = params.plan
    n_chunks = -(-len(pair_ids) // p.chunk_size)
    part = partial_dir(root, env, params, md5_file(root / paths.ENDPOINTS))
    done = {int(f.stem.split("-")[1]) for f in part.glob("chunk-*.parquet")} if part.is_dir() else set()
    if done:
        say(f"plan: resuming: {len(done)} of {n_chunks} chunks were planned by an earlier run")
    else:
        probe_solvable(env, params, starts, goals)
    part.mkdir(parents=True, exist_ok=True)
    schema = _raw_schema(env.dimension).append(pa.field("seconds", pa.float64()))
    todo = sum(min(p.chunk_size, len(pair_ids) - c * p.chunk_size) for c in range(n_chunks)
               if c not in done)
    timeout = p.time_limit * p.restarts * p.chunk_size + 120  # the safety net of every solve, plus slack
    jobs = _plan_jobs(env, params, pair_ids, starts, goals, done)
    todo_chunks = [c for c in range(n_chunks) if c not in done]
    results = run_chunks(jobs, params.resources, "plan", timeout=timeout, total=todo)
    for chunk, rows in zip(todo_chunks, results):  # results come in job order
        t = _raw_rows_table(rows, env.dimension)
        t = t.append_column("seconds", pa.array([r[5] for r in rows], pa.float64()))
        art.write_table(part / f"chunk-{chunk:06d}.parquet", t.cast(schema), {})
    # assemble the artefact from the chunks, in order (the sink makes the row groups)
    meta = art.make_metadata("raw_paths", "plan", params.section_dict("plan"), env, params.seed)
    secs, status_counts, solved = [], {}, set()
    with art.ParquetSink(root / paths.PATHS_RAW, _raw_schema(env.dimension), meta) as sink:
        for c in range(n_chunks):
            chunk_file = part / f"chunk-{c:06d}.parquet"
            try:
                t = pq.read_table(chunk_file, page_checksum_verification=True)
            except (pa.ArrowException, OSError) as exc:
                chunk_file.unlink(missing_ok=True)  # the next run plans this chunk again
                raise art.ArtifactError(f"{chunk_file}: a finished chunk is unreadable ({exc}); it "
                                        f"was removed, rerun `pipeline run plan` to redo it") from None
            secs.append(t.column("seconds").to_numpy())
            sink.write(t.drop_columns(["seconds"]))
            for pid, status in zip(t.column("pair_id").to_pylist(), t.column("status").to_pylist()):
                status_counts[status] = status_counts.get(status, 0) + 1
                if status == "exact":
                    solved.add(pid)
    secs = np.concatenate(secs) if secs else np.zeros(0)
    unsolved = sorted(set(pair_ids.tolist()) - solved)
    report = {
        "environment": env.name, "planner": p.planner, "restarts": p.restarts,
        "n_pairs": int(len(pair_ids)), "solves": int(len(secs)), "status_counts": status_counts,
        "solved_pairs": len(solved), "unsolved_pair_ids": unsolved,
        "resumed_chunks": len(done), "chunks": n_chunks,
        "solve_seconds_total": float(secs.sum()), "solve_ms_median": float(np.median(secs) * 1e3),
        "solve_ms_mean": float(secs.mean() * 1e3),
        "note": "wall-clock times vary run to run; they are kept out of the dataset artefact",
    }
    art.write_json(root / paths.PLAN_TIMING, report)
    shutil.rmtree(part, ignore_errors=True)
    say(f"plan: {len(solved)}/{len(pair_ids)} pairs solved ({len(secs)} solves, "
        f"median {report['solve_ms_median']:.1f} ms); unsolved: {len(unsolved)}")
    if status_counts.get("wallclock"):
        say(f"plan: warning: {status_counts['wallclock']} solves hit the wall-clock safety net "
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
    """Two passes: the length statistics from two columns, then row group by row group."""
    env = _env(params, root)
    pf = art.StreamedParquet(root / paths.PATHS_RAW, "raw_paths", env)
    cols = pf.columns(["status", "length"])
    solved_all = pc.equal(cols.column("status"), "exact").to_numpy(zero_copy_only=False)
    lengths_all = cols.column("length").to_numpy()
    ok = lengths_all[solved_all]
    mean = float(ok.mean()) if len(ok) else float("nan")
    std = float(ok.std()) if len(ok) else float("nan")
    max_std = params.filter.max_std
    dropped, rows_in, rows_kept, pairs_in, pairs_kept = [], 0, 0, set(), set()
    stats_meta = {"length_mean": mean, "length_std": std, "max_std": max_std}
    meta = art.make_metadata("raw_paths", "filter", params.section_dict("filter"), env, params.seed,
                             stats_meta)
    with art.ParquetSink(root / paths.PATHS_FILTERED, pf.schema.remove_metadata(), meta) as sink:
        for g in range(pf.num_row_groups):
            t = pf.row_group(g)
            solved = pc.equal(t.column("status"), "exact").to_numpy(zero_copy_only=False)
            lengths = t.column("length").to_numpy()
            keep = solved & (np.abs(lengths - mean) <= max_std * std) if std > 0 else solved.copy()
            pid = t.column("pair_id").to_numpy()
            rst = t.column("restart").to_numpy()
            status = t.column("status").to_pylist()
            for i in np.flatnonzero(~keep):
                reason = f"status {status[i]}" if not solved[i] else "length outlier"
                dropped.append({"pair_id": int(pid[i]), "restart": int(rst[i]), "reason": reason,
                                "length": float(lengths[i]),
                                "z": float((lengths[i] - mean) / std) if solved[i] and std > 0 else None})
            sink.write(t.filter(pa.array(keep)))
            rows_in += len(t)
            rows_kept += int(keep.sum())
            pairs_in.update(pid.tolist())
            pairs_kept.update(pid[keep].tolist())
    stats = {"rows_in": rows_in, "rows_kept": rows_kept, **stats_meta,
             "pairs_in": len(pairs_in), "pairs_kept": len(pairs_kept)}
    art.write_json(root / paths.FILTER_REPORT, {**stats, "dropped": dropped})
    n_out = sum(d["reason"] == "length outlier" for d in dropped)
    say(f"filter: kept {rows_kept}/{rows_in} paths ({n_out} length outliers, "
        f"{len(dropped) - n_out} unsolved); {len(pairs_kept)}/{len(pairs_in)} pairs remain")
    return stats


# ---------------------------------------------------------------------------
# smooth


def _smooth_schema(dim: int) -> pa.Schema:
    return pa.schema([("pair_id", pa.int64()), ("restart", pa.int32()), ("n_candidates", pa.int32()),
                      ("raw_length", pa.float64()), ("length", pa.float64()),
                      ("start", art.point_type(dim)), ("goal", art.point_type(dim)),
                      ("states", art.path_type(dim))])


def iter_pair_groups(pf: "art.StreamedParquet", max_pairs: int):
    """Yield tables of whole pairs (all their rows), at most ``max_pairs`` pairs each,
    reading one row group at a time; rows of a pair must be contiguous, as every
    stage writes them."""
    carry = None
    for g in range(pf.num_row_groups):
        t = pf.row_group(g)
        if carry is not None:
            t = pa.concat_tables([carry, t])
            carry = None
        pid = t.column("pair_id").to_numpy()
        if not len(pid):
            continue
        starts = np.flatnonzero(np.r_[True, pid[1:] != pid[:-1]])
        last = starts[-1]
        if g < pf.num_row_groups - 1:  # the last pair may continue in the next row group
            carry, t, starts = t.slice(last), t.slice(0, last), starts[:-1]
        for k in range(0, len(starts), max_pairs):
            lo = starts[k]
            hi = starts[k + max_pairs] if k + max_pairs < len(starts) else len(t)
            yield t.slice(lo, hi - lo)
    if carry is not None and len(carry):
        yield carry


def _smooth_jobs(env, params: Params, src: "art.StreamedParquet"):
    for c, t in enumerate(iter_pair_groups(src, params.plan.chunk_size)):
        items = [(int(i), int(r), s.tolist()) for i, r, s in
                 zip(t.column("pair_id").to_numpy(), t.column("restart").to_numpy(),
                     art.column_paths(t, "states"))]
        yield {"op": "smooth", "env": env.canonical_json(), "seed": derive_seed(params.seed, "smooth", c),
               "planner": _planner_kwargs(params.plan), "steps": list(params.smooth.steps),
               "items": items, "chunk": c, "units": len(set(i for i, _, _ in items)),
               "raw_length": dict(zip(zip(t.column("pair_id").to_pylist(), t.column("restart").to_pylist()),
                                      t.column("length").to_pylist()))}


def _best_table(rows, raw_length: dict, dim: int, keep: str) -> pa.Table:
    best, n_cand = {}, {}
    for p_id, r, sm in rows:
        arr = np.asarray(sm, dtype=float).reshape(-1, dim)
        length = path_length(arr)
        n_cand[p_id] = n_cand.get(p_id, 0) + 1
        cur = best.get(p_id)
        if cur is None or (keep == "shortest" and length < cur[1]):
            best[p_id] = (r, length, arr)
    ids = sorted(best)
    return pa.table({
        "pair_id": pa.array(ids, pa.int64()),
        "restart": pa.array([best[i][0] for i in ids], pa.int32()),
        "n_candidates": pa.array([n_cand[i] for i in ids], pa.int32()),
        "raw_length": pa.array([raw_length[(i, best[i][0])] for i in ids], pa.float64()),
        "length": pa.array([best[i][1] for i in ids], pa.float64()),
        "start": art.points_array(np.array([best[i][2][0] for i in ids]).reshape(-1, dim)),
        "goal": art.points_array(np.array([best[i][2][-1] for i in ids]).reshape(-1, dim)),
        "states": art.paths_array([best[i][2] for i in ids], dim),
    }, schema=_smooth_schema(dim))


def run_smooth(params: Params, root: Path = Path(".")) -> dict:
    """Smooth chunk by chunk of pairs (streamed in and out), keeping one path per pair."""
    env = _env(params, root)
    src = art.StreamedParquet(root / paths.PATHS_FILTERED, "raw_paths", env)
    dim = env.dimension
    n_pairs = len(pc.unique(src.columns(["pair_id"]).column("pair_id")))
    raw_lengths: dict = {}
    n_out, len_sum, raw_sum, most = 0, 0.0, 0.0, 0
    jobs = _smooth_jobs(env, params, src)

    def tracked():
        for job in jobs:
            raw_lengths[job["chunk"]] = job.pop("raw_length")
            yield job

    meta_stats: dict = {}
    meta = art.make_metadata("smooth_paths", "smooth",
                             {**params.section_dict("smooth"), "planner": params.section_dict("plan")},
                             env, params.seed, meta_stats)
    with art.ParquetSink(root / paths.PATHS_SMOOTH, _smooth_schema(dim), meta) as sink:
        for c, rows in enumerate(run_chunks(tracked(), params.resources, "smooth", total=n_pairs)):
            t = _best_table(rows, raw_lengths.pop(c), dim, params.smooth.keep)
            sink.write(t)
            n_out += len(t)
            len_sum += float(pc.sum(t.column("length")).as_py() or 0)
            raw_sum += float(pc.sum(t.column("raw_length")).as_py() or 0)
            most = max(most, int(pc.max(t.column("n_candidates")).as_py() or 0))
    stats = {"pairs": n_out, "mean_length": len_sum / max(n_out, 1),
             "mean_raw_length_of_kept": raw_sum / max(n_out, 1)}
    say(f"smooth: {n_out} pairs, mean length {stats['mean_length']:.3f} "
        f"(raw {stats['mean_raw_length_of_kept']:.3f}), shortest of up to {most} restarts")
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
    """Streamed: one row group of midpoint rows per row group of smoothed paths."""
    env = _env(params, root)
    pf = art.StreamedParquet(root / paths.PATHS_SMOOTH, "smooth_paths", env)
    depth = params.midpoints.depth
    n = 0
    meta = art.make_metadata("midpoints", "midpoints", params.section_dict("midpoints"), env,
                             params.seed, {"depth": depth, "networks": 2**depth - 1})
    with art.ParquetSink(root / paths.MIDPOINTS, _mid_schema(env.dimension), meta) as sink:
        for g in range(pf.num_row_groups):
            t = pf.row_group(g, columns=["pair_id", "states"])
            sink.write(midpoint_table(t.column("pair_id").to_numpy(), art.column_paths(t, "states"),
                                      depth, env.dimension))
            n += len(t)
    say(f"midpoints: depth {depth}: {2**depth - 1} network tables of {n} pairs")
    return {"depth": depth, "networks": 2**depth - 1, "pairs": n}
