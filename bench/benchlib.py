"""What several benchmarks share (they run as ``python bench/NAME.py``, so this directory
is on their path)."""

from __future__ import annotations

import shutil
from pathlib import Path


def copy_run(root: Path, ws: Path, names) -> None:
    """Copy a finished run's ``names`` (files and folders under ``root``, links kept as
    links) into ``ws``; names that are not there are left out."""
    for name in names:
        src = root / name
        if src.is_dir():
            shutil.copytree(src, ws / name, symlinks=True)
        elif src.exists():
            shutil.copy2(src, ws / name)


def eval_queries(ws: Path, dim: int):
    """The evaluation's own queries of a finished workspace: the first and last points of
    every row of ``reports/evaluate.parquet`` (float32 starts and goals, (n, dim) each)."""
    import numpy as np
    import pyarrow.parquet as pq

    rec = pq.read_table(ws / "reports" / "evaluate.parquet", columns=["recalled"]).column(0)
    paths = [np.asarray(r, float).reshape(-1, dim) for r in rec.to_pylist()]
    return (np.array([p[0] for p in paths], np.float32).reshape(-1, dim),
            np.array([p[-1] for p in paths], np.float32).reshape(-1, dim))


def tiled(starts, goals, n: int = 20_000):
    """The queries repeated to about ``n`` as the evaluate stage batches them: the whole
    set after itself, in order (:func:`pipeline.evaluation.batch_of`; its own copy here,
    so that ``bench/recall_ab.py`` batches an older revision's recall the same way)."""
    import numpy as np

    reps = max(1, n // max(len(starts), 1))
    return np.tile(starts, (reps, 1)), np.tile(goals, (reps, 1))


def batch_rounds(workspaces, rounds: int = 8, n: int = 20_000) -> dict:
    """Batched verified recall (``Model.plan``) on finished workspaces, measured again side
    by side: each workspace's evaluation queries tiled to ``n``, one batch per workspace
    in turn, for ``rounds`` rounds spread over time, the best of each kept (a burst of
    the shared machine's neighbour spoils a round, not every round; the evaluate stage's
    own figure is the best of up to 10 batches back to back within about 2 s, at
    whatever moment the stage ran).

    Also the queries that the first try answers (the first expert in
    ``Model.try_order`` gives a clear path): their share and, measured the same way, the
    rate of a batch of them alone.  An optimistic bound on what a better gate could
    reach: those are also the easier queries (a query that needs a later try lies near
    obstacles, where its adaptive recall runs more networks and its check more
    segments, whichever expert answers it).  Per workspace name: {"batch_best_paths_per_s",
    "first_try_share", "first_try_paths_per_s" (None where no query is)}, or {"error":
    message} for a workspace that could not be measured."""
    from pipeline.recall import load_model

    cases, out = [], {}
    for ws in workspaces:
        try:
            model = load_model(ws / "models" / "lmln")
            s, g = eval_queries(ws, model.dim)
            if not len(s):
                raise ValueError("no evaluation queries")
            _, ok, chosen = model.plan(s, g)
            first = ok & (chosen == model.try_order(s, g)[:, 0])
            sets = [tiled(s, g, n)] + ([tiled(s[first], g[first], n)] if first.any() else [])
            for bs, bg in sets:
                model.plan(bs[:1000], bg[:1000])  # warm-up
        except Exception as exc:  # one broken workspace leaves the others' figures
            out[ws.name] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        cases.append((ws.name, model, sets, float(first.mean())))
    best = best_plan_times([(name, model, dict(enumerate(sets))) for name, model, sets, _ in cases],
                           rounds)
    for name, _, sets, share in cases:
        out[name] = {"batch_best_paths_per_s": 1.0 / best[name][0], "first_try_share": share,
                     "first_try_paths_per_s": 1.0 / best[name][1] if len(sets) > 1 else None}
    return out


def best_plan_times(cases, rounds: int) -> dict:
    """``cases``: [(name, model, {key: (starts, goals)})].  Each batch answered by
    ``model.plan`` in turn, every case's every batch once a round, for ``rounds`` rounds
    spread over time (0.2 s apart); the best (least) seconds per query of each:
    {name: {key: seconds}}."""
    import time

    best = {name: {k: float("inf") for k in sets} for name, _, sets in cases}
    for _ in range(rounds):
        for name, model, sets in cases:
            for k, (bs, bg) in sets.items():
                t0 = time.perf_counter()
                model.plan(bs, bg)
                best[name][k] = min(best[name][k], (time.perf_counter() - t0) / len(bs))
        time.sleep(0.2)
    return best
