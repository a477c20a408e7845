"""Quality on layouts nobody drew: the whole pipeline on a generated suite.

    python bench/suite.py [--only NAME ...] [--extra 400] [--out reports/suite.md] [--keep DIR]
    python bench/suite.py --retime DIR    # rerun only evaluate in kept workspaces
    python bench/suite.py --retrain DIR   # rerun train and evaluate in kept workspaces
    python bench/suite.py --seed 2        # held-out layouts: same families, another seed
    python bench/suite.py --env FILE ...  # your own environment files instead of the suite


For each layout of ``pipeline.layouts.SUITE`` (seeded: rooms, walls, forests,
pillars, symmetric blocks in 2D, 3D and 4D) and the three shipped ones, a fresh
workspace gets the project's code, dvc.yaml and the default params.yaml, with
``env:`` pointed at the layout and ``evaluate.extra_queries`` fresh queries
(default 400, so 500 queries with the 100 test pairs), and runs `pipeline run
all` as a user would.  One row per layout: dimension, the depth chosen, the
ceiling (oracle), raw and repaired collision-free rates, median length ratio,
the median time to a verified path against RRT + smoothing on the same queries,
the training time (the last training's, where the run grew the pairs or the width), the
pairs and hidden units the run ended with (more than sample.n_pairs and train.hidden_units
where it grew them: run.max_pairs, run.max_hidden_units) and the whole run's seconds.  The last line is the rows as JSON.

The batch rate comes twice: the evaluate stage's own (the best of up to 10 batches of 20,000
back to back, within about 2 s, at whatever moment the stage ran: on this shared 2-core
machine one stage's figure can be half the next's), then, after every layout has run, the
best of ``--batch-rounds`` (8) rounds with all layouts side by side.  Beside it, the share
of queries that the first expert recall tries answers, and the batch rate of those queries
alone: an optimistic bound on what a better gate could reach, since those are also the
easier queries (bench/benchlib.py: batch_rounds).

``--keep DIR`` keeps the workspaces; ``--retime DIR`` reruns only the evaluate
stage in each kept workspace (`pipeline run evaluate --single --force`) with the
current code copied in: on the kept data and models, the wall-clock figures are
measured again, for when the first run shared the machine or the recall code
changed (the rates change only if recall does).  Training seconds stay those of
the first run.  ``--retrain DIR`` reruns train and then evaluate (each `--single --force`)
in each kept workspace with the current code, on the kept datasets: for a change of the
training or recall code that leaves the dataset stages' outputs as they were (check that
`pipeline run all --dry` would rerun nothing else for a reason other than code).

``--seed N`` draws the suite's families and dimensions with generator seed N instead of
the suite's own (1): layouts that no one has looked at while the defaults were chosen,
to check that the figures are not the suite's alone.  The shipped layouts are fixed
files, so they run only with the suite's own seed.

``--env FILE ...`` runs the same measurement on environment files of your own (the
schema of data/envs/*.yaml) instead of the generated suite: a row per file, named
by the file's stem.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.layouts import SUITE, write_layout  # noqa: E402

SHIPPED = ("paper2d", "paper3d", "ambiguous2d")


def snapshot(base: Path) -> Path:
    """The project's code, dvc.yaml and params.yaml as they are when the benchmark starts,
    copied once: every layout runs this code, even if the working tree changes during the
    run (a full run takes the better part of an hour)."""
    code = base / ".code"
    shutil.rmtree(code, ignore_errors=True)
    code.mkdir(parents=True)
    for d in ("pipeline", "stages"):
        shutil.copytree(ROOT / d, code / d, ignore=shutil.ignore_patterns("__pycache__"))
    for f in ("dvc.yaml", "params.yaml"):
        shutil.copy(ROOT / f, code / f)
    (code / "bench").mkdir()
    shutil.copy(ROOT / "bench" / "benchlib.py", code / "bench")  # for the batch pass
    return code


def run_case(name: str, env_file: Path, base: Path, extra: int, retime: bool = False,
             retrain: bool = False, code: Path = ROOT) -> dict:
    ws = base / name
    if not (retime or retrain):
        ws.mkdir()
    for d in ("pipeline", "stages"):  # the current code, also when retiming kept data
        shutil.rmtree(ws / d, ignore_errors=True)
        shutil.copytree(code / d, ws / d, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(code / "dvc.yaml", ws)
    if retrain:
        proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", "train", "--single",
                               "--force"], cwd=ws, capture_output=True, text=True)
        if proc.returncode != 0:
            return {"layout": name, "error": proc.stderr.strip().splitlines()[-1:]}
    if retime or retrain:
        return _finish(name, ws, env_file, ["run", "evaluate", "--single", "--force"])
    (ws / "data" / "envs").mkdir(parents=True)
    shutil.copy(env_file, ws / "data" / "envs" / f"{name}.yaml")
    text = (code / "params.yaml").read_text()
    text = re.sub(r"^env:.*$", f"env: data/envs/{name}.yaml", text, count=1, flags=re.MULTILINE)
    text = re.sub(r"^(  extra_queries:) *\d+", rf"\g<1> {extra}", text, count=1, flags=re.MULTILINE)
    (ws / "params.yaml").write_text(text)
    return _finish(name, ws, env_file, ["run", "all"])


def _finish(name: str, ws: Path, env_file: Path, args: list) -> dict:
    t0 = time.perf_counter()
    train_s = None
    if (ws / "reports" / "train_timing.json").is_file():
        train_s = json.loads((ws / "reports" / "train_timing.json").read_text())["train_seconds"]
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ws,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    (ws / "run.log").write_text(proc.stdout + proc.stderr)  # what the run said (--keep keeps it)
    if proc.returncode != 0:
        return {"layout": name, "error": proc.stderr.strip().splitlines()[-1:]}
    m = {**json.loads((ws / "metrics" / "evaluate.json").read_text()),  # the results
         **json.loads((ws / "reports" / "evaluate_timing.json").read_text())}  # wall-clock
    import yaml

    dim = yaml.safe_load(env_file.read_text())["dimension"]
    params = yaml.safe_load((ws / "params.yaml").read_text())  # as the run left them (grown or not)
    return {"layout": name, "dim": dim, "depth": m["depth"], "queries": m["n_queries"],
            "oracle": m["oracle_collision_free_rate"], "raw": m["collision_free_rate"],
            "repaired": m["collision_free_rate_repaired"], "length_ratio": m["path_length_ratio_median"],
            "verified_us": m["verified_us_per_path"], "verified_p95_us": m["verified_us_p95"],
            "rrt_us": m["rrt_ms_per_path_median"] * 1e3, "speedup": m["speedup_verified_vs_rrt"],
            "batch_paths_per_s": m["recall_batch_paths_per_s"],
            "train_s": train_s if args[1] == "evaluate" and train_s is not None else m["train_seconds"],
            "failures": m["failure_reasons"], "pipeline_s": wall,
            "pairs": params["sample"]["n_pairs"], "hidden_units": params["train"]["hidden_units"]}


# measured in a process of its own, with the snapshot's code (the workspaces' own)
_BATCH_CHILD = """
import json, sys
from pathlib import Path
sys.path[:0] = [sys.argv[1], sys.argv[2]]
from benchlib import batch_rounds
print(json.dumps(batch_rounds([Path(p) for p in sys.argv[4:]], int(sys.argv[3]))))
"""


def batch_pass(code: Path, workspaces, rounds: int, timeout: float = 1800) -> dict:
    """The batch rates measured again, all layouts side by side (:func:`benchlib.batch_rounds`,
    in a process of its own with the snapshot's code).  A failure is reported on stderr
    and leaves the table with the evaluate stage's figures ({} back)."""
    if rounds <= 0 or not workspaces:
        return {}
    try:
        proc = subprocess.run([sys.executable, "-c", _BATCH_CHILD, str(code), str(code / "bench"),
                               str(rounds), *map(str, workspaces)], capture_output=True,
                              text=True, timeout=timeout)
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr.strip()[-2000:] or f"exit {proc.returncode}")
        again = json.loads(proc.stdout.strip().splitlines()[-1])
    except (subprocess.TimeoutExpired, RuntimeError, IndexError, ValueError) as exc:
        print(f"batch pass: no figures ({type(exc).__name__}: {exc})", file=sys.stderr)
        return {}
    for name, r in again.items():
        if "error" in r:
            print(f"batch pass: {name}: {r['error']}", file=sys.stderr)
    return {name: r for name, r in again.items() if "error" not in r}


def _pct(v):
    return "-" if v is None else f"{v * 100:.1f}%"


def _batch(r) -> str:
    best = r.get("batch_best_paths_per_s")
    return f"{r['batch_paths_per_s']:,.0f}" + ("" if best is None else f"; {best:,.0f}")


def _first(r) -> str:
    if r.get("first_try_share") is None:
        return "-"
    rate = r.get("first_try_paths_per_s")
    return f"{r['first_try_share'] * 100:.1f}%, " + ("-" if rate is None else f"{rate:,.0f}")


def table(rows) -> str:
    head = ("| layout | dim | depth | queries | oracle | raw | repaired | length ratio | verified us "
            "(p95) | RRT us | speed-up | batch paths/s (run; best of rounds) | first try: share, "
            "paths/s | train s | failures | pairs, units (run s) |")
    out = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        if "error" in r:
            out.append(f"| {r['layout']} | failed: {r['error']} |")
            continue
        why = ", ".join(f"{v} {k}" for k, v in r["failures"].items() if v) or "-"
        out.append(f"| {r['layout']} | {r['dim']} | {r['depth']} | {r['queries']} | {_pct(r['oracle'])} | "
                   f"{_pct(r['raw'])} | {_pct(r['repaired'])} | {r['length_ratio']:.3f} | "
                   f"{r['verified_us']:.1f} ({r['verified_p95_us']:.0f}) | {r['rrt_us']:.0f} | "
                   f"x{r['speedup']:.0f} | {_batch(r)} | {_first(r)} | {r['train_s']:.1f} | {why} | "
                   f"{r.get('pairs', 0):,}, {r.get('hidden_units', '?')} ({r['pipeline_s']:.0f}) |")
    return "\n".join(out)


def _rounds(text: str) -> int:
    n = int(text)
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, not {n}")
    return n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", nargs="*", help="only these layouts (names as in the table)")
    ap.add_argument("--extra", type=int, default=400, help="fresh queries beside the 100 test pairs")
    ap.add_argument("--out", default="reports/suite.md")
    ap.add_argument("--keep", help="keep the workspaces in this folder (new or empty)")
    ap.add_argument("--retime", help="rerun only evaluate in the workspaces kept in this folder")
    ap.add_argument("--retrain", help="rerun train and evaluate in the workspaces kept in this folder")
    ap.add_argument("--seed", type=int, default=None,
                    help="generate the suite's layouts with this seed (held-out layouts; the "
                         "shipped ones then do not run)")
    ap.add_argument("--batch-rounds", type=_rounds, default=8,
                    help="rounds of the batch rates measured again at the end, all layouts side "
                         "by side (0: only the evaluate stage's own figure)")
    ap.add_argument("--env", nargs="+", metavar="FILE",
                    help="measure on these environment files instead of the suite")
    args = ap.parse_args()
    if args.env:
        missing = [f for f in args.env if not Path(f).is_file()]
        if missing:
            ap.error(f"--env: no such file: {', '.join(missing)}")
    rows = []
    keep = args.retrain or args.retime or args.keep
    with (contextlib.nullcontext(keep) if keep else
          tempfile.TemporaryDirectory(prefix="lmln-suite-")) as tmp:
        base = Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        code = snapshot(base)
        cases = [(Path(f).stem, Path(f).resolve()) for f in args.env or ()]
        for family, dim, seed in () if args.env else SUITE:
            seed = seed if args.seed is None else args.seed
            name = f"{family}{dim}d-s{seed}"
            cases.append((name, write_layout(family, dim, seed, base / "envs" / f"{name}.yaml",
                                             force=True)))  # the bench's own folder
        if not args.env and (args.seed is None or args.seed == 1):
            cases += [(n, ROOT / "data" / "envs" / f"{n}.yaml") for n in SHIPPED]
        for name, env_file in cases:
            if args.only and name not in args.only:
                continue
            t0 = time.perf_counter()
            if (args.retime or args.retrain) and not (base / name).is_dir():
                continue
            rows.append(run_case(name, env_file, base, args.extra, retime=bool(args.retime),
                                 retrain=bool(args.retrain), code=code))
            print(f"{name}: done in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        if (args.retime or args.retrain) and not rows:  # e.g. a held-out suite's DIR without --seed
            kept = sorted(p.name for p in base.iterdir()
                          if not p.name.startswith(".") and (p / "dvc.yaml").is_file())
            ap.error(f"no kept workspace in {base} is one of the layouts asked for "
                     f"({', '.join(n for n, _ in cases if not args.only or n in args.only)}); "
                     f"it holds {', '.join(kept) or 'none'}: pass the --seed, --env or --only "
                     f"of the run that kept them")
        again = batch_pass(code, [base / r["layout"] for r in rows if "error" not in r],
                           args.batch_rounds)
        for r in rows:
            r.update(again.get(r["layout"], {}))
    text = table(rows)
    print(text)
    out = ROOT / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
