"""Stage `plan`: OMPL RRT for every pair, `restarts` solves each, in parallel worker
processes; resumable chunk by chunk (`data/paths_raw.parquet`)."""

from __future__ import annotations

from pathlib import Path

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import artifacts as art
from pipeline import feasibility, paths, reuse
from pipeline.env import Environment, env_from_json, load_env
from pipeline.errors import UnsolvableError
from pipeline.fingerprint import stage_fingerprint
from pipeline.geometry import path_length
from pipeline.hashing import md5_file
from pipeline.parallel import run_chunks
from pipeline.params import Params
from pipeline.planning import plan_chunk, planner_kwargs
from pipeline.progress import say
from pipeline.seeds import derive_seed
from pipeline.stage_main import stage_main


def _raw_schema(dim: int) -> pa.Schema:
    return pa.schema([("pair_id", pa.int64()), ("restart", pa.int32()), ("status", pa.string()),
                      ("checks", pa.int64()), ("n_states", pa.int32()), ("length", pa.float64()),
                      ("states", art.path_type(dim))])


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
    workers = params.resources.workers
    jobs = []
    for w in range(min(workers, k)):
        items = [(i, starts[i].tolist(), goals[i].tolist()) for i in range(w, k, workers)]
        jobs.append({"op": plan_chunk, "env": env.canonical_json(), "seed": derive_seed(params.seed, "probe", w),
                     "planner": planner_kwargs(p), "restarts": 1, "items": items,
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
        yield {"op": plan_chunk, "env": env.canonical_json(), "seed": derive_seed(params.seed, "plan", c),
               "planner": planner_kwargs(p), "restarts": p.restarts, "items": items, "chunk": c,
               "units": len(items)}


def partial_dir(root: Path, env: Environment, params: Params, endpoints_md5: str,
                base_md5: str | None = None) -> Path:
    """Where finished chunks of one planning run wait, keyed by the stage's full fingerprint:
    its code, params and inputs (:mod:`pipeline.fingerprint`), and for an incremental run the
    version it derives from.  Chunks kept under any other key were planned by other code or
    params and are discarded."""
    extra = {"env": env.canonical_json(), "plan": params.section_dict("plan"),
             "seed": params.seed, "endpoints": endpoints_md5}
    if base_md5 is not None:
        extra["derived_from"] = base_md5
    return root / ".pipeline" / "partial" / "plan" / stage_fingerprint(extra)[:16]


def _discard_other_partials(part: Path) -> None:
    if part.parent.is_dir():
        for other in part.parent.iterdir():
            if other != part:
                shutil.rmtree(other, ignore_errors=True)


def run_plan(params: Params, root: Path = Path(".")) -> dict:
    """Plan every pair, chunk by chunk; resumable.

    Each finished chunk is written at once to ``.pipeline/partial/plan/<key>/``
    (with its wall-clock times, which stay out of the dataset).  A run that is
    interrupted (Ctrl-C, SIGKILL, a lost worker) resumes from the finished
    chunks; the artefact is then assembled from the chunk files in order, so it
    is identical to an uninterrupted run, and memory does not grow with the
    number of pairs.
    """
    env = load_env(root / params.env)
    table, _ = art.read_table(root / paths.ENDPOINTS, "endpoints", env)
    pair_ids = table.column("pair_id").to_numpy()
    starts = art.column_points(table, "start")
    goals = art.column_points(table, "goal")
    del table
    p = params.plan
    if p.reuse == "valid" and not reuse.forced():
        base = _previous(root, env, params)
        if base is not None:
            return run_plan_incremental(params, root, env, pair_ids, starts, goals, *base)
    n_chunks = -(-len(pair_ids) // p.chunk_size)
    part = partial_dir(root, env, params, md5_file(root / paths.ENDPOINTS))
    _discard_other_partials(part)
    done = {int(f.stem.split("-")[1]) for f in part.glob("chunk-*.parquet")} if part.is_dir() else set()
    if done:
        say(f"plan: resuming: {len(done)} of {n_chunks} chunks were planned by an earlier run")
    else:
        probe_solvable(env, params, starts, goals)
    part.mkdir(parents=True, exist_ok=True)
    schema = _raw_schema(env.dimension).append(pa.field("seconds", pa.float64()))
    todo = sum(min(p.chunk_size, len(pair_ids) - c * p.chunk_size) for c in range(n_chunks)
               if c not in done)
    # the safety net of every solve, plus slack (capped: a timeout must stay a finite, small float)
    timeout = min(p.time_limit * p.restarts * p.chunk_size + 120, 7 * 86400)
    jobs = _plan_jobs(env, params, pair_ids, starts, goals, done)
    todo_chunks = [c for c in range(n_chunks) if c not in done]
    results = run_chunks(jobs, params.resources, "plan", timeout=timeout, total=todo)
    for chunk, rows in zip(todo_chunks, results, strict=True):  # results come in job order
        # (strict: the generator is run to its end, so its progress bar is closed before the
        # summary line; a plain zip would stop one step early and leave the bar on screen)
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
# plan.reuse: valid


def _previous(root: Path, env: Environment, params: Params):
    """The previous version of this stage's output and its endpoints, or None (then: fresh)."""
    prev = reuse.previous_version(root, "plan", paths.PATHS_RAW)
    prev_ends = reuse.previous_version(root, "plan", paths.ENDPOINTS, section="deps")
    if prev is None or prev_ends is None:
        say("plan: reuse: no previous version in the cache; planning every pair")
        return None
    meta = art.read_metadata(prev[0])
    art.check_metadata(prev[0], meta, "raw_paths", None)
    if not reuse.made_with(meta, params.section_dict("plan"), params.seed):
        say("plan: reuse: the previous version was planned with other plan params or another "
            "seed; planning every pair")
        return None
    raw = meta["env"]  # the canonical JSON, parsed or not by decode_metadata
    old_env = env_from_json(raw if isinstance(raw, str) else json.dumps(raw))
    if old_env.dimension != env.dimension or old_env.bounds != env.bounds:
        say("plan: reuse: the previous version has other bounds or dimension; planning every pair")
        return None
    return prev, prev_ends, old_env


def _key(start, goal) -> bytes:
    return np.asarray(start, dtype=np.float64).tobytes() + np.asarray(goal, dtype=np.float64).tobytes()


def _near_freed(env, prev, order, first, last, index, exact, starts, goals, pts, slack):
    """Per pair, whether its shortest previous solve passes within the inflation of the
    freed space: a path the removed obstacle bent hugs its inflated boundary."""
    near = np.zeros(len(starts), dtype=bool)
    if not len(pts):
        return near
    lengths = prev.column("length").to_numpy()
    who, rows = [], []
    for i, (s, g) in enumerate(zip(starts, goals)):
        j = index.get(_key(s, g))
        if j is None:
            continue
        r = order[first[j]:last[j]]
        r = r[exact[r]]
        if len(r):
            who.append(i)
            rows.append(int(r[np.argmin(lengths[r])]))
    if rows:
        best = art.column_paths(prev.take(pa.array(rows, pa.int64())), "states")
        near[np.asarray(who)] = reuse.near_points(best, pts, env.inflation + 2 * slack, env.dimension)
    return near


def reuse_decision(env: Environment, old_env: Environment, gain: float, restarts: int,
                   starts, goals, prev: pa.Table, prev_starts, prev_goals):
    """Which previous solves each pair keeps and which restarts it replans.

    A pair keeps a previous solve when its endpoints are unchanged, the solve was
    exact and its path is collision-free against the new inflated obstacles
    (exact check); it replans everything when the space the edit freed could
    make its path shorter by more than ``gain`` (any path through freed space is
    at least min_x |s - x| + |x - g| long, so the others cannot gain).
    Returns (kept row indices of ``prev`` per pair, restarts to replan per pair, counts).
    """
    dim = env.dimension
    index = {_key(s, g): j for j, (s, g) in enumerate(zip(prev_starts, prev_goals))}
    prev_pid = prev.column("pair_id").to_numpy()
    order = np.argsort(prev_pid, kind="stable")
    first = np.searchsorted(prev_pid[order], np.arange(len(prev_starts)))
    last = np.searchsorted(prev_pid[order], np.arange(len(prev_starts)), side="right")
    status = prev.column("status").to_numpy(zero_copy_only=False)
    exact = status == "exact"
    free = np.zeros(len(prev), dtype=bool)
    cand = np.flatnonzero(exact)
    states = art.column_paths(prev.take(pa.array(cand)), "states")
    free[cand] = reuse.paths_free(reuse.inflated_obstacles(env), states, dim)
    lengths = prev.column("length").to_numpy()
    restart_col = prev.column("restart").to_numpy()
    pts, slack = reuse.freed_points(old_env, env)
    bound = reuse.detour_bound(np.asarray(starts, float), np.asarray(goals, float), pts, slack)
    near = _near_freed(env, prev, order, first, last, index, exact, starts, goals, pts, slack)
    kept, replan = [], []
    counts = {"pairs": len(starts), "new_pairs": 0, "invalid_solves": 0, "unsolved_solves": 0,
              "freed_space_pairs": 0, "freed_space_samples": int(len(pts))}
    for i, (s, g) in enumerate(zip(starts, goals)):
        j = index.get(_key(s, g))
        if j is None:
            counts["new_pairs"] += 1
            kept.append(np.zeros(0, dtype=np.int64))
            replan.append(list(range(restarts)))
            continue
        rows = order[first[j]:last[j]]
        rows = rows[restart_col[rows] < restarts]
        ok = rows[free[rows]]
        best = lengths[rows[exact[rows]]].min() if exact[rows].any() else np.inf
        if np.isfinite(best) and near[i] and bound[i] < best * (1.0 - gain):
            counts["freed_space_pairs"] += 1
            ok = ok[:0]
        else:
            counts["invalid_solves"] += int((exact[rows] & ~free[rows]).sum())
            counts["unsolved_solves"] += int((~exact[rows]).sum())
        have = set(restart_col[ok].tolist())
        kept.append(ok)
        replan.append([r for r in range(restarts) if r not in have])
    counts["solves_kept"] = int(sum(len(k) for k in kept))
    counts["solves_replanned"] = int(sum(len(r) for r in replan))
    counts["pairs_touched"] = int(sum(1 for r in replan if r))
    return kept, replan, counts


def replan_chunks(items: list, chunk_size: int, restarts: int) -> list:
    """Pack the pairs to replan into chunks of about ``chunk_size * restarts`` solves (a
    replan is often one or two restarts of a pair: chunks of 32 pairs would be tiny)."""
    chunks, cur, n = [], [], 0
    for it in items:
        cur.append(it)
        n += len(it[3])
        if n >= chunk_size * restarts:
            chunks.append(cur)
            cur, n = [], 0
    if cur:
        chunks.append(cur)
    return chunks


def _replan_jobs(env, params: Params, chunks: list, base_md5: str, skip: set):
    p = params.plan
    for c, chunk in enumerate(chunks):
        if c in skip:
            continue
        yield {"op": plan_chunk, "env": env.canonical_json(),
               "seed": derive_seed(params.seed, "replan", base_md5, c),
               "planner": planner_kwargs(p), "restarts": p.restarts, "items": chunk, "chunk": c,
               "units": len(chunk)}


def run_plan_incremental(params: Params, root: Path, env: Environment, pair_ids, starts, goals,
                         prev, prev_ends, old_env) -> dict:
    """Keep what the previous version planned that is still valid; replan the rest.

    The result is a function of (previous version, new environment, params): the
    replanned chunks are seeded from the previous version's md5 and the chunk
    index, and resumable like a fresh run's.
    """
    p = params.plan
    dim = env.dimension
    (prev_path, base_md5), (ends_path, _) = prev, prev_ends
    prev_t, _ = art.read_table(prev_path, "raw_paths", None)
    ends_t, _ = art.read_table(ends_path, "endpoints", None)
    kept, replan, counts = reuse_decision(
        env, old_env, p.reuse_gain, p.restarts, starts, goals, prev_t,
        art.column_points(ends_t, "start"), art.column_points(ends_t, "goal"))
    items = [(int(pair_ids[i]), starts[i].tolist(), goals[i].tolist(), r)
             for i, r in enumerate(replan) if r]
    chunks = replan_chunks(items, p.chunk_size, p.restarts)
    n_chunks = len(chunks)
    part = partial_dir(root, env, params, md5_file(root / paths.ENDPOINTS), base_md5)
    _discard_other_partials(part)
    done = {int(f.stem.split("-")[1]) for f in part.glob("chunk-*.parquet")} if part.is_dir() else set()
    if done:
        say(f"plan: resuming: {len(done)} of {n_chunks} replan chunks were planned by an earlier run")
    elif items:  # an edit can close every corridor: say so before replanning churns
        probe_solvable(env, params, np.asarray([it[1] for it in items]), np.asarray([it[2] for it in items]))
    part.mkdir(parents=True, exist_ok=True)
    schema = _raw_schema(dim).append(pa.field("seconds", pa.float64()))
    todo = sum(len(chunks[c]) for c in range(n_chunks) if c not in done)
    timeout = p.time_limit * p.restarts * p.chunk_size + 120
    todo_chunks = [c for c in range(n_chunks) if c not in done]
    if todo:
        results = run_chunks(_replan_jobs(env, params, chunks, base_md5, done), params.resources,
                             "plan", timeout=timeout, total=todo)
        for chunk, rows in zip(todo_chunks, results):
            t = _raw_rows_table(rows, dim)
            t = t.append_column("seconds", pa.array([r[5] for r in rows], pa.float64()))
            art.write_table(part / f"chunk-{chunk:06d}.parquet", t.cast(schema), {})
    fresh = [pq.read_table(part / f"chunk-{c:06d}.parquet", page_checksum_verification=True)
             for c in range(n_chunks)]
    secs = np.concatenate([t.column("seconds").to_numpy() for t in fresh]) if fresh else np.zeros(0)
    new_id = np.concatenate([np.full(len(k), pair_ids[i], dtype=np.int64) for i, k in enumerate(kept)])
    take = np.concatenate(kept) if kept else np.zeros(0, dtype=np.int64)
    old_rows = prev_t.take(pa.array(take, pa.int64())).select(_raw_schema(dim).names)
    old_rows = old_rows.set_column(0, "pair_id", pa.array(new_id, pa.int64()))
    tables = [old_rows.cast(_raw_schema(dim))] + [t.drop_columns(["seconds"]).cast(_raw_schema(dim)) for t in fresh]
    whole = pa.concat_tables(tables).sort_by([("pair_id", "ascending"), ("restart", "ascending")])
    total = counts["solves_kept"] + counts["solves_replanned"]
    counts["replanned_fraction"] = counts["solves_replanned"] / max(total, 1)
    derived = {"derived_from": {"path": paths.PATHS_RAW, "md5": base_md5, "env_hash": old_env.hash,
                                "env_name": old_env.name}, "reuse": counts}
    meta = art.make_metadata("raw_paths", "plan", params.section_dict("plan"), env, params.seed, derived)
    with art.ParquetSink(root / paths.PATHS_RAW, _raw_schema(dim), meta) as sink:
        for lo in range(0, len(whole), 8192):
            sink.write(whole.slice(lo, 8192))
    status = whole.column("status").to_numpy(zero_copy_only=False)
    pid = whole.column("pair_id").to_numpy()
    solved = set(pid[status == "exact"].tolist())
    status_counts = {k: int(v) for k, v in zip(*np.unique(status, return_counts=True))}
    unsolved = sorted(set(pair_ids.tolist()) - solved)
    report = {
        "environment": env.name, "planner": p.planner, "restarts": p.restarts,
        "n_pairs": int(len(pair_ids)), "solves": int(len(whole)), "status_counts": status_counts,
        "solved_pairs": len(solved), "unsolved_pair_ids": unsolved,
        "resumed_chunks": len(done), "chunks": n_chunks, **derived,
        "solve_seconds_total": float(secs.sum()),
        "solve_ms_median": float(np.median(secs) * 1e3) if len(secs) else 0.0,
        "solve_ms_mean": float(secs.mean() * 1e3) if len(secs) else 0.0,
        "note": "wall-clock times (of the replanned solves) vary run to run; they are kept out "
                "of the dataset artefact",
    }
    art.write_json(root / paths.PLAN_TIMING, report)
    shutil.rmtree(part, ignore_errors=True)
    say(f"plan: reused {base_md5[:8]} ({old_env.name} {old_env.hash[:8]}): kept "
        f"{counts['solves_kept']} solves, replanned {counts['solves_replanned']} "
        f"({100 * counts['replanned_fraction']:.1f}%) of {counts['pairs_touched']} pairs: "
        f"{counts['invalid_solves']} now collide, {counts['freed_space_pairs']} pairs near freed "
        f"space, {counts['new_pairs']} new pairs, {counts['unsolved_solves']} unsolved before")
    say(f"plan: {len(solved)}/{len(pair_ids)} pairs solved; unsolved: {len(unsolved)}")
    return report


if __name__ == "__main__":
    stage_main("plan", run_plan)
