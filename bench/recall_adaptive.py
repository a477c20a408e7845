"""Adaptive recall against the full hierarchy, side by side on the same models and queries.

    python bench/recall_adaptive.py DIR [NAME ...]

DIR holds workspaces that ran the whole pipeline (``python bench/suite.py --keep DIR``):
each with ``models/lmln`` and ``reports/evaluate.parquet``, whose recalled paths give the
queries (their first and last points: the evaluation's own queries).  One row per
workspace: collision-free rates of both recalls (and the queries only one answers), the
hierarchy networks the returned candidate ran (median over the answers of one expert; the
gate and the candidates tried before it are not counted), the median length ratio of the two
answers where both chose the same expert, one-query time (median of per-query best of 5)
and batched throughput (best of 5 batches of 40 x the queries), each measured for both
recalls in the same run.  Run it on a quiet machine.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchlib import eval_queries, tiled  # noqa: E402
from pipeline.fastpath import STITCHED, _segments_hit  # noqa: E402
from pipeline.recall import load_model  # noqa: E402


def networks_run(model, path) -> int:
    """The nodes whose span's chord meets an obstacle grown by the margin, below spans
    that did too: the hierarchy networks the adaptive recall ran for this answer's
    candidate (an answer of the full-hierarchy fallback is counted as if adaptive)."""
    ob, m = model.obstacles, 2**model.depth
    p = path.astype(np.float64)
    n, open_ = 0, [0]
    for level in range(1, model.depth + 1):
        step, nxt = m >> (level - 1), []
        for ia in open_:
            if _segments_hit(p, ia, ia + step, step, ob.box_lo, ob.box_hi, ob.sph_c, ob.sph_r2,
                             model.margin):
                n += 1
                nxt += [ia, ia + step // 2]
        open_ = nxt
    return n


def single_us(model, s, g, adaptive):
    for i in range(min(20, len(s))):
        model.plan_one(s[i], g[i], adaptive=adaptive)
    best = np.full(len(s), np.inf)
    for _ in range(5):
        for i in range(len(s)):
            t0 = time.perf_counter()
            model.plan_one(s[i], g[i], adaptive=adaptive)
            best[i] = min(best[i], time.perf_counter() - t0)
    return float(np.median(best) * 1e6)


def batch_rate(model, s, g, adaptive):
    big_s, big_g = tiled(s, g, 40 * len(s))
    model.plan(big_s[:1000], big_g[:1000], adaptive=adaptive)
    best = 0.0
    for _ in range(5):
        t0 = time.perf_counter()
        model.plan(big_s, big_g, adaptive=adaptive)
        best = max(best, len(big_s) / (time.perf_counter() - t0))
    return best


def length(paths):
    return np.linalg.norm(np.diff(paths.astype(np.float64), axis=1), axis=2).sum(axis=1)


def main(argv):
    if not argv:
        sys.exit(__doc__)
    root = Path(argv[0])
    names = argv[1:] or sorted(p.name for p in root.iterdir()
                               if (p / "models/lmln/card.json").is_file()
                               and (p / "reports/evaluate.parquet").is_file())
    print("| layout | depth | queries | full: collision-free | adaptive | only full / only adaptive "
          "| networks of the answer (median) | length adaptive / full | one query us, full / adaptive "
          "| batch paths/s, full / adaptive |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        model = load_model(root / name / "models/lmln")
        s, g = eval_queries(root / name, model.dim)
        full, full_ok, full_e = model.plan(s, g, adaptive=False)
        ad, ad_ok, ad_e = model.plan(s, g)
        same = full_ok & ad_ok & (full_e == ad_e) & (ad_e != STITCHED)  # two stitches: maybe apart
        ratio = float(np.median(length(ad[same]) / length(full[same]))) if same.any() else float("nan")
        runs = [networks_run(model, ad[i]) for i in np.flatnonzero(ad_ok & (ad_e >= 0))]
        print(f"| {name} | {model.depth} | {len(s)} | {full_ok.mean() * 100:.1f}% | "
              f"{ad_ok.mean() * 100:.1f}% | {int((full_ok & ~ad_ok).sum())} / "
              f"{int((ad_ok & ~full_ok).sum())} | {np.median(runs):.0f} of {2**model.depth - 1} | "
              f"{ratio:.4f} | {single_us(model, s, g, False):.1f} / {single_us(model, s, g, True):.1f} | "
              f"{batch_rate(model, s, g, False):,.0f} / {batch_rate(model, s, g, True):,.0f} |",
              flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
