"""Stage `smooth`: PathSimplifier steps, then the shortest restart per pair
(`data/paths_smooth.parquet`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

import hashlib

from pipeline import artifacts as art
from pipeline import paths, reuse
from pipeline.env import load_env
from pipeline.errors import ArtifactError
from pipeline.geometry import path_length
from pipeline.parallel import run_chunks
from pipeline.params import Params
from pipeline.planning import planner_kwargs
from pipeline.progress import fixed, say
from pipeline.seeds import derive_seed
from pipeline.smoothing import smooth_chunk
from pipeline.stage_main import stage_main


def _smooth_schema(dim: int) -> pa.Schema:
    return pa.schema([("pair_id", pa.int64()), ("restart", pa.int32()), ("n_candidates", pa.int32()),
                      ("raw_length", pa.float64()), ("length", pa.float64()),
                      ("start", art.point_type(dim)), ("goal", art.point_type(dim)),
                      ("states", art.path_type(dim))])


def _restart_schema(dim: int) -> pa.Schema:
    """Every smoothed restart: the key of its raw path (restart, md5 of its states' float64
    bytes) and its smoothed path; an incremental run takes from it what it needs again."""
    return pa.schema([("pair_id", pa.int64()), ("restart", pa.int32()),
                      ("raw_md5", pa.binary(16)), ("length", pa.float64()),
                      ("states", art.path_type(dim))])


def _raw_md5(states) -> bytes:
    return hashlib.md5(np.ascontiguousarray(states, dtype=np.float64).tobytes()).digest()


def _restart_key(restart) -> bytes:
    """A restart index as the first 4 bytes of a fingerprint (:func:`_fingerprints`)."""
    return int(restart).to_bytes(4, "little", signed=True)


def _restart_table(rows, dim: int) -> pa.Table:
    """rows: (pair_id, restart, raw md5, length, (m, dim) path), in the order written."""
    return pa.table({
        "pair_id": pa.array([r[0] for r in rows], pa.int64()),
        "restart": pa.array([r[1] for r in rows], pa.int32()),
        "raw_md5": pa.array([r[2] for r in rows], pa.binary(16)),
        "length": pa.array([r[3] for r in rows], pa.float64()),
        "states": art.paths_array([r[4] for r in rows], dim),
    }, schema=_restart_schema(dim))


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


def _smooth_jobs(env, params: Params, src: "art.StreamedParquet", tag=("smooth",), max_pairs=None):
    for c, t in enumerate(iter_pair_groups(src, max_pairs or params.plan.chunk_size)):
        items = [(int(i), int(r), s.tolist()) for i, r, s in
                 zip(t.column("pair_id").to_numpy(), t.column("restart").to_numpy(),
                     art.column_paths(t, "states"))]
        keys = list(zip(t.column("pair_id").to_pylist(), t.column("restart").to_pylist()))
        yield {"op": smooth_chunk, "env": env.canonical_json(), "seed": derive_seed(params.seed, *tag, c),
               "planner": planner_kwargs(params.plan), "steps": list(params.smooth.steps),
               "items": items, "chunk": c, "units": len(set(i for i, _, _ in items)),
               "raw_length": dict(zip(keys, t.column("length").to_pylist())),
               "raw_md5": {k: _raw_md5(st) for k, st in zip(keys, art.column_paths(t, "states"))}}


def _best_table(rows, raw_length: dict, dim: int, keep: str) -> pa.Table:
    """rows: (pair_id, restart, length, (m, dim) smoothed path) of whole pairs."""
    best, n_cand = {}, {}
    for p_id, r, length, arr in rows:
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
    if params.plan.reuse == "valid" and params.smooth.keep == "shortest" and not reuse.forced():
        prev = reuse.previous_version(root, "smooth", paths.PATHS_SMOOTH)
        prev_in = reuse.previous_version(root, "smooth", paths.PATHS_FILTERED, section="deps")
        if prev is not None and prev_in is not None:
            if _made_with(prev[0], params):
                prev_every = reuse.previous_version(root, "smooth", paths.SMOOTH_RESTARTS)
                return run_smooth_incremental(params, root, env, prev, prev_in, prev_every)
            say("smooth: reuse: the previous version was made with other smooth or plan params "
                "(reuse settings aside) or another seed; smoothing every pair")
        else:
            say("smooth: reuse: no previous version in the cache; smoothing every pair")
    src = art.StreamedParquet(root / paths.PATHS_FILTERED, "raw_paths", env)
    dim = env.dimension
    n_pairs = len(pc.unique(src.columns(["pair_id"]).column("pair_id")))
    raw_lengths: dict = {}
    n_out, len_sum, raw_sum, most = 0, 0.0, 0.0, 0
    jobs = _smooth_jobs(env, params, src)

    raw_md5s: dict = {}

    def tracked():
        for job in jobs:
            raw_lengths[job["chunk"]] = job.pop("raw_length")
            raw_md5s[job["chunk"]] = job.pop("raw_md5")
            yield job

    meta_stats: dict = {}
    section = _section(params)
    meta = art.make_metadata("smooth_paths", "smooth", section, env, params.seed, meta_stats)
    meta_r = art.make_metadata("smooth_restarts", "smooth", section, env, params.seed)
    with art.ParquetSink(root / paths.PATHS_SMOOTH, _smooth_schema(dim), meta) as sink, \
            art.ParquetSink(root / paths.SMOOTH_RESTARTS, _restart_schema(dim), meta_r) as every:
        for c, rows in enumerate(run_chunks(tracked(), params.resources, "smooth", total=n_pairs)):
            md5s = raw_md5s.pop(c)
            done = []
            for p_id, r, sm in rows:
                arr = np.asarray(sm, dtype=float).reshape(-1, dim)
                done.append((p_id, r, path_length(arr), arr))
            every.write(_restart_table([(p, r, md5s[(p, r)], ln, a) for p, r, ln, a in done], dim))
            t = _best_table(done, raw_lengths.pop(c), dim, params.smooth.keep)
            sink.write(t)
            n_out += len(t)
            len_sum += float(pc.sum(t.column("length")).as_py() or 0)
            raw_sum += float(pc.sum(t.column("raw_length")).as_py() or 0)
            most = max(most, int(pc.max(t.column("n_candidates")).as_py() or 0))
    stats = {"pairs": n_out, "mean_length": len_sum / max(n_out, 1),
             "mean_raw_length_of_kept": raw_sum / max(n_out, 1)}
    say(f"smooth: {n_out} pairs, mean length {fixed(stats['mean_length'], 3)} "
        f"(raw {fixed(stats['mean_raw_length_of_kept'], 3)}), shortest of up to {most} restarts")
    return stats


# ---------------------------------------------------------------------------
# plan.reuse: valid


class _OneTable:
    """A table posing as a one-row-group StreamedParquet, for :func:`iter_pair_groups`."""

    num_row_groups = 1

    def __init__(self, table: pa.Table):
        self.table = table

    def row_group(self, _i):
        return self.table


def _fingerprints(table: pa.Table) -> list[bytes]:
    return [_restart_key(r) + _raw_md5(st)
            for r, st in zip(table.column("restart").to_pylist(), art.column_paths(table, "states"))]


def _ends_key(start, goal) -> bytes:
    return np.asarray(start, dtype=np.float64).tobytes() + np.asarray(goal, dtype=np.float64).tobytes()


def _section(params: Params) -> dict:
    return {**params.section_dict("smooth"), "planner": params.section_dict("plan")}


def _made_with(prev_path: Path, params: Params) -> bool:
    """Whether the previous version was smoothed with these params and seed: a path smoothed
    with other steps, planner settings or seed is not what this run would make from it."""
    try:
        meta = art.read_metadata(prev_path)
    except ArtifactError:
        return False
    return reuse.made_with(meta, _section(params), params.seed)


def run_smooth_incremental(params: Params, root: Path, env, prev, prev_in, prev_every=None) -> dict:
    """Smooth only the restarts the previous version has not smoothed.

    A pair's previous smoothed path stands when the restart it came from is
    still among the pair's inputs, unchanged, and the path is collision-free
    against the new inflated obstacles; then only the pair's new restarts are
    smoothed and the shortest wins.  Otherwise each of its restarts is taken from
    the previous run's every smoothed restart (``prev_every``, ``data/smooth_restarts.parquet``)
    where the same raw path was smoothed there and the result is still collision-free,
    and smoothed again where not; the shortest wins.  A function of (previous versions,
    the previous input, the new input, env, params).
    """
    dim = env.dimension
    cur, _ = art.read_table(root / paths.PATHS_FILTERED, "raw_paths", env)
    prev_s, _ = art.read_table(prev[0], "smooth_paths", None)
    prev_f, _ = art.read_table(prev_in[0], "raw_paths", None)
    base_md5 = prev[1]
    # the previous input's rows, per pair (by endpoints), and the previous result's
    pf_pid = prev_f.column("pair_id").to_numpy()
    pf_fp = _fingerprints(prev_f)
    prev_rows: dict = {}
    for pid, fp in zip(pf_pid.tolist(), pf_fp):
        prev_rows.setdefault(pid, set()).add(fp)
    ps_paths = art.column_paths(prev_s, "states")
    ps_ok = reuse.paths_free(reuse.inflated_obstacles(env), ps_paths, dim)
    ps_pid = prev_s.column("pair_id").to_numpy()
    ps_restart = prev_s.column("restart").to_numpy()
    ps_best_fp = {}
    for pid, fp in zip(pf_pid.tolist(), pf_fp):
        ps_best_fp.setdefault(pid, {})[fp[:4]] = fp
    by_ends = {_ends_key(p[0], p[-1]): j for j, p in enumerate(ps_paths)}
    # the previous run's every smoothed restart, by its raw path's key, where still clear
    known: dict = {}
    pe = None
    if prev_every is not None:
        try:
            pe, _ = art.read_table(prev_every[0], "smooth_restarts", None)
        except ArtifactError as exc:
            say(f"smooth: reuse: the previous restart store is not readable ({exc}); the pairs "
                f"that choose again smooth all their restarts")
    else:
        say("smooth: reuse: the previous version has no restart store (an older run); the pairs "
            "that choose again smooth all their restarts")
    if pe is not None:
        if len(pe):
            pe_paths = art.column_paths(pe, "states")
            pe_ok = reuse.paths_free(reuse.inflated_obstacles(env), pe_paths, dim)
            pe_len = pe.column("length").to_numpy()
            for r, md5, ln, st, ok in zip(pe.column("restart").to_pylist(), pe.column("raw_md5").to_pylist(),
                                          pe_len.tolist(), pe_paths, pe_ok):
                if ok:
                    known[_restart_key(r) + md5] = (ln, st)
    # the current input, pair by pair
    pid = cur.column("pair_id").to_numpy()
    fps = _fingerprints(cur)
    states = art.column_paths(cur, "states")
    starts_at = np.flatnonzero(np.r_[True, pid[1:] != pid[:-1]]) if len(pid) else np.zeros(0, int)
    bounds = list(zip(starts_at, np.r_[starts_at[1:], len(pid)]))
    todo = np.zeros(len(pid), dtype=bool)
    keep = {}  # current pair id -> previous smooth row it starts from
    counts = {"pairs": len(bounds), "pairs_kept": 0, "pairs_partly": 0, "pairs_redone": 0}
    for lo, hi in bounds:
        p = int(pid[lo])
        j = by_ends.get(_ends_key(states[lo][0], states[lo][-1]))
        if j is not None and ps_ok[j]:
            old_pid = int(ps_pid[j])
            best_fp = ps_best_fp.get(old_pid, {}).get(_restart_key(ps_restart[j]))
            if best_fp is not None and best_fp in fps[lo:hi]:
                seen = prev_rows.get(old_pid, set())
                new = [k for k in range(lo, hi) if fps[k] not in seen]
                todo[new] = True
                keep[p] = j
                counts["pairs_partly" if new else "pairs_kept"] += 1
                continue
        for k in range(lo, hi):  # every restart, from the previous run where it was smoothed there
            if fps[k] not in known:
                todo[k] = True
        counts["pairs_redone"] += 1
    counts["restarts_smoothed"] = int(todo.sum())
    counts["restarts_reused"] = 0
    counts["restarts"] = int(len(pid))
    sub = cur.filter(pa.array(todo))
    raw_len = dict(zip(zip(pid.tolist(), cur.column("restart").to_pylist()), cur.column("length").to_pylist()))
    n_cand = {int(pid[lo]): int(hi - lo) for lo, hi in bounds}
    best = {}
    restarts_col = cur.column("restart").to_pylist()
    every: dict = {}  # row of the input -> (length, smoothed path): the new smooth_restarts

    def offer(p_id, r, length, arr):
        cur_best = best.get(p_id)
        if (cur_best is None or (params.smooth.keep == "shortest" and length < cur_best[1])
                or (length == cur_best[1] and r < cur_best[0])):
            best[p_id] = (int(r), length, arr, raw_len[(p_id, r)])

    for p, j in keep.items():
        best[p] = (int(ps_restart[j]), float(prev_s.column("length")[j].as_py()), ps_paths[j],
                   float(prev_s.column("raw_length")[j].as_py()))
    row_of = {}
    for lo, hi in bounds:
        p = int(pid[lo])
        for k in range(lo, hi):
            row_of[(p, restarts_col[k])] = k
            hit = known.get(fps[k])
            if hit is not None:
                every[k] = hit
                if p not in keep:  # a redone pair's restart, smoothed before
                    offer(p, restarts_col[k], hit[0], hit[1])
                    counts["restarts_reused"] += 1
        if p in keep:  # its previous best, whose restart is among the inputs, unchanged
            r_best = best[p][0]
            every.setdefault(row_of[(p, r_best)], (best[p][1], best[p][2]))
    if len(sub):
        total = len(set(sub.column("pair_id").to_pylist()))
        # chunks of about chunk_size * restarts restarts, as a fresh run's (often one or two
        # restarts of a pair are new: chunks of chunk_size pairs would be tiny)
        per_pair = len(sub) / max(total, 1)
        max_pairs = max(1, int(params.plan.chunk_size * params.plan.restarts / per_pair))
        jobs = _smooth_jobs(env, params, _OneTable(sub), ("resmooth", base_md5), max_pairs)

        def stripped():
            for job in jobs:
                job.pop("raw_length")
                job.pop("raw_md5")
                yield job

        for rows in run_chunks(stripped(), params.resources, "smooth", total=total):
            for p_id, r, sm in rows:
                arr = np.asarray(sm, dtype=float).reshape(-1, dim)
                length = path_length(arr)
                every[row_of[(p_id, r)]] = (length, arr)
                offer(p_id, r, length, arr)
    ids = sorted(best)
    table = pa.table({
        "pair_id": pa.array(ids, pa.int64()),
        "restart": pa.array([best[i][0] for i in ids], pa.int32()),
        "n_candidates": pa.array([n_cand[i] for i in ids], pa.int32()),
        "raw_length": pa.array([best[i][3] for i in ids], pa.float64()),
        "length": pa.array([best[i][1] for i in ids], pa.float64()),
        "start": art.points_array(np.array([best[i][2][0] for i in ids]).reshape(-1, dim)),
        "goal": art.points_array(np.array([best[i][2][-1] for i in ids]).reshape(-1, dim)),
        "states": art.paths_array([best[i][2] for i in ids], dim),
    }, schema=_smooth_schema(dim))
    derived = {"derived_from": {"path": paths.PATHS_SMOOTH, "md5": base_md5}, "reuse": counts,
               "restarts_from": ({"path": paths.SMOOTH_RESTARTS, "md5": prev_every[1]}
                                 if pe is not None else None)}
    meta = art.make_metadata("smooth_paths", "smooth",
                             _section(params),
                             env, params.seed, derived)
    meta_r = art.make_metadata("smooth_restarts", "smooth", _section(params), env, params.seed,
                               {"derived_from": derived["restarts_from"]
                                or {"path": paths.PATHS_SMOOTH, "md5": base_md5}})
    rows_known = sorted(every)
    with art.ParquetSink(root / paths.PATHS_SMOOTH, _smooth_schema(dim), meta) as sink, \
            art.ParquetSink(root / paths.SMOOTH_RESTARTS, _restart_schema(dim), meta_r) as sink_r:
        for lo in range(0, len(table), 8192):
            sink.write(table.slice(lo, 8192))
        for lo in range(0, len(rows_known), 8192):
            sink_r.write(_restart_table([(int(pid[k]), restarts_col[k], fps[k][4:], every[k][0], every[k][1])
                                         for k in rows_known[lo:lo + 8192]], dim))
    mean = float(np.mean(table.column("length").to_numpy())) if len(table) else 0.0
    say(f"smooth: reused {base_md5[:8]}: {counts['pairs_kept']} pairs kept as they were, "
        f"{counts['pairs_partly']} with new restarts, {counts['pairs_redone']} chosen again "
        f"({counts['restarts_reused']} of their restarts smoothed before); "
        f"{counts['restarts_smoothed']} of {counts['restarts']} restarts smoothed")
    say(f"smooth: {len(table)} pairs, mean length {fixed(mean, 3)}")
    return {"pairs": len(table), "mean_length": mean, **derived}


if __name__ == "__main__":
    stage_main("smooth", run_smooth)
