"""The evaluate stage's repair against replanning only the colliding segments, side by
side on the queries that the networks left unanswered.

    python bench/repair_ab.py WORKSPACE [WORKSPACE ...]

Each WORKSPACE ran the whole pipeline (``python bench/suite.py --keep DIR`` keeps them:
pass ``DIR/*``); folders without ``reports/evaluate.parquet`` are passed over.  The
queries are the rows of that table whose recalled path collides.  Both ways repair the
same recalled paths in this process, in turn, one query after the other:

* **query** (``pipeline.repair.repair_chunk``, what the stage and ``pipeline recall
  --repair`` run): one RRT solve of the whole query on the inflated obstacles, smoothed;
* **segments** (the repair it replaced, kept here only for this comparison): the
  vertices inside a real obstacle dropped, then one RRT solve on the real obstacles for
  each remaining segment that collides, each smoothed.

One row per workspace: the queries, the repairs that gave a clear path, the time per
query (median and p90) and the median length over the query's own RRT + smoothing path
(the table's ``rrt`` column).  Both use the stage's planner settings (RRT, 20,000 motion
checks); OMPL's RNG is seeded once.  Run it on a quiet machine for the times.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline.env import load_env  # noqa: E402
from pipeline.evaluation import path_ok  # noqa: E402
from pipeline.planning import planner_from_job  # noqa: E402
from pipeline.repair import repair_chunk  # noqa: E402
from pipeline.smoothing import smooth_path  # noqa: E402


def repair_segments(job: dict) -> list:
    """The repair that ``repair_chunk`` replaced: (pair id, path, method, seconds) per item."""
    planner = planner_from_job(job, inflation=0.0)
    out = []
    for pair_id, path, fallback in job["items"]:
        t0 = time.perf_counter()
        pts = [list(p) for p in path]
        keep = [pts[0]] + [p for p in pts[1:-1] if planner.state_valid(p)] + [pts[-1]]
        repaired, method = [tuple(keep[0])], "none" if len(keep) == len(pts) else "segments"
        for a, b in zip(keep, keep[1:]):
            if planner.segment_free(a, b):
                repaired.append(tuple(b))
                continue
            method = "segments"
            status, states, _c, _s = planner.solve(a, b)
            if status != "exact":
                repaired, method = [tuple(p) for p in fallback], "fallback"
                break
            repaired.extend(smooth_path(planner, states, job["steps"])[1:])
        out.append((pair_id, repaired, method, time.perf_counter() - t0))
    return out


def _length(path) -> float:
    p = np.asarray(path, float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else np.nan


def main(argv) -> int:
    import polars as pl
    import yaml
    from ompl import util as ou

    spaces = [Path(a) for a in argv if (Path(a) / "reports" / "evaluate.parquet").is_file()]
    if not spaces:
        print("usage: python bench/repair_ab.py WORKSPACE [WORKSPACE ...] (folders that ran "
              "`pipeline run all`, e.g. python bench/suite.py --keep DIR, then DIR/*)",
              file=sys.stderr)
        return 2
    ou.RNG.setSeed(1)
    print("| layout | unanswered queries | clear: query / segments | ms per query, median (p90): "
          "query / segments | length over RRT's, median: query / segments |")
    print("|---|---|---|---|---|")
    for ws in spaces:
        params = yaml.safe_load((ws / "params.yaml").read_text())
        env = load_env(ws / params["env"])
        table = pl.read_parquet(ws / "reports" / "evaluate.parquet").filter(pl.col("collided"))
        items = [(int(i), np.asarray(r).tolist(), np.asarray(f).tolist())
                 for i, r, f in zip(table["pair_id"], table["recalled"], table["rrt"])]
        if not items:
            print(f"| {ws.name} | 0 | - | - | - |", flush=True)
            continue
        job = {"env": env.canonical_json(), "steps": list(params["smooth"]["steps"]),
               "planner": {"planner": "RRT", "max_checks": 20000, "time_limit": 10.0},
               "items": items}
        rrt = {i: _length(f) for i, _, f in items}
        cells = []
        for repair in (repair_chunk, repair_segments):
            repair({**job, "items": items[:1]})  # warm-up: the first solve sets OMPL up
            res = repair(job)
            ok = [r for r in res if path_ok(np.asarray(r[1], float), env)]
            ms = np.array([r[3] for r in res]) * 1e3
            cells.append((len(ok), f"{np.median(ms):.2f} ({np.percentile(ms, 90):.2f})",
                          f"{np.nanmedian([_length(r[1]) / rrt[r[0]] for r in ok]):.3f}"))
        (q_ok, q_ms, q_len), (s_ok, s_ms, s_len) = cells
        print(f"| {ws.name} | {len(items)} | {q_ok} / {s_ok} | {q_ms} / {s_ms} | "
              f"{q_len} / {s_len} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
