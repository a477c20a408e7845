"""Stage `smooth`: PathSimplifier steps, then the shortest restart per pair
(`data/paths_smooth.parquet`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline import artifacts as art
from pipeline import paths
from pipeline.env import load_env
from pipeline.geometry import path_length
from pipeline.parallel import run_chunks
from pipeline.params import Params
from pipeline.planning import planner_kwargs
from pipeline.progress import say
from pipeline.seeds import derive_seed
from pipeline.smoothing import smooth_chunk
from pipeline.stage_main import stage_main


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
        yield {"op": smooth_chunk, "env": env.canonical_json(), "seed": derive_seed(params.seed, "smooth", c),
               "planner": planner_kwargs(params.plan), "steps": list(params.smooth.steps),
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
    env = load_env(root / params.env)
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


if __name__ == "__main__":
    stage_main("smooth", run_smooth)
