"""Stage `plan`: OMPL RRT for every pair, `restarts` solves each, in parallel worker
processes; resumable chunk by chunk (`data/paths_raw.parquet`)."""

from __future__ import annotations

from pathlib import Path

import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import artifacts as art
from pipeline import feasibility, paths
from pipeline.env import Environment, load_env
from pipeline.errors import UnsolvableError
from pipeline.fingerprint import stage_fingerprint
from pipeline.geometry import path_length
from pipeline.hashing import md5_file
from pipeline.parallel import n_workers, run_chunks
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
    workers = n_workers(params.resources.n_jobs)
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


def partial_dir(root: Path, env: Environment, params: Params, endpoints_md5: str) -> Path:
    """Where finished chunks of one planning run wait, keyed by the stage's full fingerprint:
    its code, params and inputs (:mod:`pipeline.fingerprint`).  Chunks kept under any other
    key were planned by other code or params and are discarded."""
    extra = {"env": env.canonical_json(), "plan": params.section_dict("plan"),
             "seed": params.seed, "endpoints": endpoints_md5}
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


if __name__ == "__main__":
    stage_main("plan", run_plan)
