"""Recall with and without stitched answers, side by side on the same models and queries.

    python bench/stitch_ab.py WORKSPACE [WORKSPACE ...]

Each WORKSPACE ran the whole pipeline (``python bench/suite.py --keep DIR`` keeps them:
pass ``DIR/*``); folders without ``models/lmln`` are passed over.  The queries are the
evaluation's own (the first and last points of ``reports/evaluate.parquet``'s recalled
paths).  One row per workspace: the raw collision-free rate of ``Model.plan`` without and
with ``stitch``, the answers stitched, a check that every answer verified without stitching
is the same answer with it and that every verified path is exactly clear
(``Obstacles.paths_free``), and the cost: one query at a time, the mean time of the queries
that no candidate or mix answers (best of 3 passes, each mode warmed up first), and the
batch rate of the queries tiled to 20,000 (best of 5 batches of each mode, taken in turn).
Nothing is trained: run it on kept models to see what stitching adds.  Run it on a quiet
machine for the times; the rates do not depend on it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchlib import eval_queries, tiled  # noqa: E402
from pipeline.fastpath import STITCHED  # noqa: E402
from pipeline.recall import load_model  # noqa: E402


def per_query_us(model, s, g, ids, stitch: bool) -> float:
    if not len(ids):
        return float("nan")
    for i in ids[:2]:
        model.plan_one(s[i], g[i], stitch=stitch)  # warm-up: the kernels' first load
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        for i in ids:
            model.plan_one(s[i], g[i], stitch=stitch)
        best = min(best, (time.perf_counter() - t) / len(ids))
    return best * 1e6


def _us(v: float) -> str:
    return "-" if np.isnan(v) else f"{v:.0f}"


def batch_rates(model, s, g, rounds: int = 5) -> dict:
    bs, bg = tiled(s, g)
    best = {False: 0.0, True: 0.0}
    for st in best:
        model.plan(bs[:1000], bg[:1000], stitch=st)  # warm-up
    for _ in range(rounds):
        for st in best:
            t = time.perf_counter()
            model.plan(bs, bg, stitch=st)
            best[st] = max(best[st], len(bs) / (time.perf_counter() - t))
    return best


def main(argv) -> int:
    spaces = [Path(a) for a in argv if (Path(a) / "models" / "lmln" / "card.json").is_file()]
    if not spaces:
        print("usage: python bench/stitch_ab.py WORKSPACE [WORKSPACE ...] (folders that ran "
              "`pipeline run all`, e.g. python bench/suite.py --keep DIR, then DIR/*)",
              file=sys.stderr)
        return 2
    print("| layout | queries | raw without | raw with | stitched | same answers, all clear | "
          "unanswered before: us per query, without / with | batch paths/s, without / with |")
    print("|---|---|---|---|---|---|---|---|")
    for ws in spaces:
        model = load_model(ws / "models" / "lmln")
        s, g = eval_queries(ws, model.dim)
        p0, ok0, e0 = model.plan(s, g, stitch=False)
        p1, ok1, e1 = model.plan(s, g)
        same = bool((p0[ok0] == p1[ok0]).all() and (e0[ok0] == e1[ok0]).all())
        clear = bool(model.obstacles.paths_free(p1[ok1]).all())
        bad = np.flatnonzero(~ok0)
        rates = batch_rates(model, s, g)
        print(f"| {ws.name} | {len(s)} | {ok0.mean() * 100:.1f}% | {ok1.mean() * 100:.1f}% | "
              f"{int((e1 == STITCHED).sum())} | {'yes' if same and clear else 'NO'} | "
              f"{_us(per_query_us(model, s, g, bad, False))} / {_us(per_query_us(model, s, g, bad, True))} | "
              f"{rates[False]:,.0f} / {rates[True]:,.0f} |", flush=True)
        if not (same and clear):
            print(f"{ws.name}: stitching changed a verified answer or returned a colliding "
                  f"path; please report this", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
