"""Recall code A/B: another revision's verified recall against the working tree's, side by side.

    python bench/recall_ab.py --against REV DIR [DIR ...] [--rounds 3]

Each DIR is a finished workspace (for instance one kept by ``python bench/suite.py
--keep``).  Its model and its evaluation's queries (the ends of every row of
``reports/evaluate.parquet``, the whole set after itself to 20,000) are answered by ``Model.plan`` with the
code of REV (``git archive``) and with the working tree's, each in a process of its own,
the two alternating for ``--rounds`` rounds so that a neighbour's burst on the shared
machine spoils both alike.  One row per workspace: the best batch rate of each at 2
threads and at 1 thread, and of the evaluation's queries as one batch at 2 threads (a
user's batch size: a few hard queries land in one thread's share or not), their
ratios, and whether the answers agree: the same verdicts and the same experts, and the
largest difference of a point (float32 rounding of reordered sums is expected; a
change meant only to be faster must keep the verdicts).
The last line is the rows as JSON.  Run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BATCH = 20_000


def export(rev: str, target: Path) -> None:
    """The code of revision ``rev`` (pipeline/) into ``target``."""
    proc = subprocess.run(["git", "archive", rev, "pipeline"], cwd=ROOT, capture_output=True)
    if proc.returncode:  # an unknown revision: git's own words, not a traceback
        sys.exit(f"recall_ab: --against {rev}: {proc.stderr.decode(errors='replace').strip()}")
    blob = proc.stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(target, filter="data")


def child(code: Path, ws: Path, out: Path) -> None:
    """In a fresh process: ``code``'s recall on ``ws``'s model and queries; rates and answers
    into ``out`` (.npz)."""
    sys.path.insert(0, str(code))
    import time

    import numba
    import numpy as np
    from benchlib import eval_queries, tiled

    from pipeline.recall import load_model

    model = load_model(ws / "models" / "lmln")
    starts, goals = eval_queries(ws, model.dim)
    paths, verified, expert = model.plan(starts, goals)

    def best_rate(s, g, times):
        best = 0.0
        for _ in range(times):
            t0 = time.perf_counter()
            model.plan(s, g)
            best = max(best, len(s) / (time.perf_counter() - t0))
        return best

    big_s, big_g = tiled(starts, goals, BATCH)
    rates = []
    for threads in (2, 1):
        numba.set_num_threads(threads)
        model.plan(big_s[:1000], big_g[:1000])
        rates.append(best_rate(big_s, big_g, 10))
    # the evaluation's queries once, as one batch: a user's size, where a few hard queries
    # are spread over the threads or not
    numba.set_num_threads(2)
    rates.append(best_rate(starts, goals, 60))
    np.savez(out, paths=paths, verified=verified, expert=expert, rates=np.array(rates))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", help="the git revision to compare with")
    ap.add_argument("--rounds", type=int, default=3, help="A/B alternations per workspace")
    ap.add_argument("--child", nargs=3, metavar=("CODE", "WS", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("dirs", nargs="*", type=Path, help="finished workspaces")
    args = ap.parse_args()
    if args.child:
        child(*(Path(a) for a in args.child))
        return
    if not args.against or not args.dirs:
        ap.error("give --against REV and at least one workspace")
    import numpy as np

    rows = []
    with tempfile.TemporaryDirectory(prefix="lmln-recall-ab-") as tmp:
        tmp = Path(tmp)
        export(args.against, tmp / "code-a")
        code = {"a": tmp / "code-a", "b": ROOT}
        print(f"| workspace | {args.against} paths/s (2 threads / 1 / the set once) | working tree "
              f"| ratio 2 / 1 / once "
              f"| same verdicts | same experts | largest point difference |")
        print("|---|---|---|---|---|---|---|")
        for ws in args.dirs:
            ws = ws.resolve()
            if not (ws / "reports" / "evaluate.parquet").is_file():
                print(f"| {ws.name} | no reports/evaluate.parquet: not a finished workspace |",
                      flush=True)
                continue
            best = {"a": np.zeros(3), "b": np.zeros(3)}
            answers = {}
            failed = None
            for _ in range(args.rounds):
                for k, c in code.items():
                    out = tmp / f"{k}.npz"
                    proc = subprocess.run([sys.executable, __file__, "--child", str(c), str(ws),
                                           str(out)], capture_output=True, text=True)
                    if proc.returncode != 0:
                        failed = (proc.stderr.strip().splitlines() or ["no output"])[-1]
                        break
                    with np.load(out) as z:
                        best[k] = np.maximum(best[k], z["rates"])
                        answers[k] = {n: z[n] for n in ("paths", "verified", "expert")}
                if failed:
                    break
            if failed:
                print(f"| {ws.name} | failed: {failed} |", flush=True)
                rows.append({"workspace": ws.name, "error": failed})
                continue
            a, b = answers["a"], answers["b"]
            row = {"workspace": ws.name, "a_paths_per_s": best["a"].tolist(),
                   "b_paths_per_s": best["b"].tolist(),
                   "ratio": (best["b"] / best["a"]).tolist(),
                   "same_verdicts": bool(np.array_equal(a["verified"], b["verified"])),
                   "same_experts": bool(np.array_equal(a["expert"], b["expert"])),
                   "max_point_diff": float(np.abs(a["paths"].astype(float) - b["paths"]).max())}
            rows.append(row)
            print(f"| {ws.name} | {' / '.join(f'{r:,.0f}' for r in best['a'])} | "
                  f"{' / '.join(f'{r:,.0f}' for r in best['b'])} | "
                  f"{' / '.join(f'{r:.2f}' for r in row['ratio'])} | {row['same_verdicts']} | "
                  f"{row['same_experts']} | {row['max_point_diff']:.1e} |", flush=True)
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
