"""Where a batch of verified recall spends its time: the queries split by how they were answered.

    python bench/batch_split.py WORKSPACE [WORKSPACE ...] [--rounds 8] [--n 20000]

Each WORKSPACE ran the whole pipeline (``python bench/suite.py --keep DIR`` keeps them: pass
``DIR/*``; folders without ``models/lmln`` are passed over).  The queries are the
evaluation's own, tiled to ``--n`` as the evaluate stage batches them.  ``Model.plan``
answers each query one way, and the split follows it:

* first try: the first expert of ``Model.try_order`` (the gate's) gives a clear path;
* later try: another expert's candidate is the first clear one;
* mix or stitch: no candidate is clear, and a mix of the experts' top levels or a stitched
  answer is (``fastpath.MIXED``, ``fastpath.STITCHED``);
* unanswered: nothing is clear (the evaluate stage repairs these; not timed here).

Each class's queries are tiled to ``--n`` too and timed as a batch of their own, all
batches taken in turn for ``--rounds`` rounds, the best of each kept.  Per class: its share
of the queries, its time per query (wall clock, every core) and its share of the whole
batch's time (share x time per query, over the whole batch's time per query: the shares
add up to about 1, not exactly, as each class is timed apart).  Beside it, the share of
queries for which some expert's full hierarchy is exactly clear: the first-try share
that a perfect gate would reach (adaptive recall answers at least those).  Nothing is
trained: run it on kept models, on a quiet machine.  The last line is the rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchlib import best_plan_times, eval_queries, tiled  # noqa: E402

CLASSES = ("first try", "later try", "mix or stitch", "unanswered")


def classes(model, s, g) -> dict:
    """Per class of :data:`CLASSES`, a boolean mask over the queries (s, g)."""
    _, ok, chosen = model.plan(s, g)
    first = ok & (chosen == model.try_order(s, g)[:, 0])
    expert = ok & (chosen >= 0)
    return {"first try": first, "later try": expert & ~first, "mix or stitch": ok & (chosen < 0),
            "unanswered": ~ok}


def any_full_clear(model, s, g) -> float:
    """Share of queries for which some expert's full-hierarchy candidate is exactly clear."""
    cand = model.candidates(s, g)  # (n, K, 2^d + 1, dim)
    n, k = cand.shape[:2]
    free = model.obstacles.paths_free(cand.reshape(n * k, *cand.shape[2:])).reshape(n, k)
    return float(free.any(axis=1).mean())


def measure(workspaces, rounds: int = 8, n: int = 20_000) -> dict:
    from pipeline.recall import load_model

    cases, out = [], {}
    for ws in workspaces:
        if not (ws / "models" / "lmln").is_dir():
            continue
        model = load_model(ws / "models" / "lmln")
        s, g = eval_queries(ws, model.dim)
        if not len(s):
            out[ws.name] = {"error": "no evaluation queries"}
            continue
        masks = classes(model, s, g)
        sets = {"all": tiled(s, g, n)}
        for name in CLASSES[:3]:
            if masks[name].any():
                sets[name] = tiled(s[masks[name]], g[masks[name]], n)
        for bs, bg in sets.values():
            model.plan(bs[:1000], bg[:1000])  # warm-up
        cases.append((ws.name, model, sets, masks, any_full_clear(model, s, g)))
    best = best_plan_times([(name, model, sets) for name, model, sets, _, _ in cases], rounds)
    for name, model, sets, masks, clear in cases:
        whole = best[name]["all"]
        row = {"queries": int(len(next(iter(masks.values())))), "depth": model.depth,
               "paths_per_s": 1.0 / whole, "any_expert_clear": clear, "classes": {}}
        for k in CLASSES:
            share = float(masks[k].mean())
            us = best[name].get(k)
            row["classes"][k] = {
                "share": share,
                "us_per_query": None if us is None or not np.isfinite(us) else us * 1e6,
                "time_share": None if us is None or not np.isfinite(us) else share * us / whole}
        out[name] = row
    return out


def _cell(c: dict) -> str:
    if not c["share"]:
        return "-"
    if c["us_per_query"] is None:
        return f"{c['share']:.1%}"
    return f"{c['share']:.1%}, {c['us_per_query']:.2f} us, {c['time_share']:.0%}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workspaces", nargs="+", type=Path)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--n", type=int, default=20_000, help="queries per timed batch")
    args = ap.parse_args()
    if args.rounds < 1 or args.n < 1:
        ap.error("--rounds and --n must be at least 1")
    rows = measure(args.workspaces, args.rounds, args.n)
    if not rows:
        sys.exit("no workspace with a model (models/lmln) among those given")
    print("| layout | depth | queries | batch paths/s | some expert clear | first try: share, us per "
          "query, share of time | later try | mix or stitch | unanswered |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        if "error" in r:
            print(f"| {name} | {r['error']} |")
            continue
        c = r["classes"]
        print(f"| {name} | {r['depth']} | {r['queries']} | {r['paths_per_s']:,.0f} | "
              f"{r['any_expert_clear']:.1%} | " + " | ".join(_cell(c[k]) for k in CLASSES) + " |")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
