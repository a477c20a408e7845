"""An obstacle edit, incremental against fresh: `pipeline run all` after the edit with
`plan.reuse: valid` and `train.reuse: warm`, side by side with the fresh rerun
(`pipeline run all --force`) of the same edit, both starting from the same finished run.

    python bench/obstacle_edit.py [--pairs 10000] [--out reports/obstacle_edit.md]
                                  [--edits added moved removed] [--workdir DIR]
                                  [--no-cold-same-data]

The base environment is paper2d with one small extra disc X; the edits are
(a) added: a second small disc, (b) moved: X moved, (c) removed: X removed.
The base run is computed once; each edit copies the finished base workspace
twice (its cache and dvc.lock included) and runs both there, one after the
other, so load on the machine touches both alike, then deletes the copies.
Warm against cold training: after the incremental run, its dataset is also
trained from scratch (`pipeline run train --single --force`), so both start-ups
are judged on the same data and validation pairs; the fresh run's own training
is a cold start too, but on the fresh dataset, whose validation loss differs.

An edit that fails is recorded with its error and the others still run.
After every edit the results so far are written to ``--out`` (the table) and
beside it as ``.json``, so a run cut short keeps what it finished.  With
``--workdir DIR`` the base run is kept in DIR/base and reused by a later call
with the same ``--pairs`` and the same code (e.g. to redo one edit); a change of
the code makes a new base.  Prints a table and, as its last line, one JSON
object with keys added, moved and removed.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

X = {"sphere": {"center": [0.6, 0.75], "radius": 0.05}}
EDITS = {
    "added": lambda obs: obs + [{"sphere": {"center": [0.3, -0.75], "radius": 0.05}}],
    "moved": lambda obs: obs[:-1] + [{"sphere": {"center": [0.75, 0.75], "radius": 0.05}}],
    "removed": lambda obs: obs[:-1],
}


class RunFailed(RuntimeError):
    pass


def _cli(ws: Path, *args, log: str = "run.log") -> float:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ws,
                          capture_output=True, text=True)
    secs = time.monotonic() - t0
    (ws / log).write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        why = next((ln for ln in proc.stderr.splitlines() if ln.startswith("error:")), "")
        raise RunFailed(f"pipeline {' '.join(args)} failed ({proc.returncode}) {why}\nin {ws}:\n"
                        f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return secs


def _env_doc() -> dict:
    doc = yaml.safe_load((ROOT / "data" / "envs" / "paper2d.yaml").read_text())
    doc["name"] = "edit2d"
    doc["obstacles"] = doc["obstacles"] + [X]
    return doc


def make_base(base: Path, pairs: int) -> float:
    base.mkdir(parents=True)
    _current_code(base)
    (base / "data" / "envs").mkdir(parents=True)
    (base / "data" / "envs" / "edit2d.yaml").write_text(yaml.safe_dump(_env_doc(), sort_keys=False))
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["env"] = "data/envs/edit2d.yaml"
    params["sample"]["n_pairs"] = pairs
    params["plan"]["reuse"] = "valid"
    params["train"]["reuse"] = "warm"
    params["evaluate"]["recall_repeats"] = 20  # a timing figure's rounds: a fixed cost, not quality
    params["run"] = {"max_pairs": 0, "max_hidden_units": 0}  # one run per edit: no growth
    (base / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return _cli(base, "run", "all")


def _current_code(ws: Path) -> None:
    """The project's current code in ``ws``."""
    for name in ("pipeline", "stages"):
        shutil.rmtree(ws / name, ignore_errors=True)
        shutil.copytree(ROOT / name, ws / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "dvc.yaml", ws)


def _code_digest() -> str:
    """md5 of the project's code (pipeline/, stages/, dvc.yaml): a kept base run is reused
    only if it ran this code, so that both runs of an edit measure the code as it is and
    find its compiled kernels in the copied numba caches (a first call compiles for
    seconds, which a user's workspace pays once, not per edit)."""
    import hashlib

    h = hashlib.md5()
    for f in sorted([*(ROOT / "pipeline").rglob("*.py"), *(ROOT / "stages").rglob("*.py"),
                     ROOT / "dvc.yaml"]):
        h.update(str(f.relative_to(ROOT)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _edit(ws: Path, name: str) -> None:
    p = ws / "data" / "envs" / "edit2d.yaml"
    doc = yaml.safe_load(p.read_text())
    doc["obstacles"] = EDITS[name](doc["obstacles"])
    p.write_text(yaml.safe_dump(doc, sort_keys=False))


def _json(ws: Path, rel: str) -> dict:
    return json.loads((ws / rel).read_text())


def _smooth_lengths(ws: Path) -> dict:
    import pyarrow.parquet as pq

    t = pq.read_table(ws / "data" / "paths_smooth.parquet", columns=["pair_id", "length"])
    return dict(zip(t.column("pair_id").to_pylist(), t.column("length").to_pylist()))


def _val_curve(ws: Path):
    """Per epoch, the mean over networks of each network's best validation loss so far."""
    import pyarrow.parquet as pq

    from pipeline.artifacts import decode_metadata

    t = pq.read_table(ws / "models" / "lmln" / "learning_curves.parquet")
    warm0 = decode_metadata(t.schema.metadata).get("extra", {}).get("warm_start_val")
    ep = np.asarray(t.column("epoch").to_pylist())
    net = np.asarray(t.column("network").to_pylist())
    val = np.asarray(t.column("val_loss").to_pylist(), dtype=float)
    n_ep, n_net = ep.max(), net.max()
    grid = np.full((n_ep, n_net), np.nan)
    grid[ep - 1, net - 1] = val
    if warm0 is not None:  # epoch 0: the warm start's own weights
        grid = np.vstack([np.asarray(warm0)[None, :], grid])
    else:
        grid = np.vstack([np.full((1, n_net), np.inf), grid])
    return np.minimum.accumulate(grid, axis=0).mean(axis=1)


def _stage_seconds(ws: Path) -> dict:
    """Per stage, the runner's "Stage 'x' done in N s" of the last run."""
    import re

    text = (ws / "run.log").read_text()
    return {m[1]: float(m[2]) for m in re.finditer(r"Stage '(\w+)' done in ([0-9.]+) s", text)}


def run_edit(base: Path, tmp: Path, name: str, cold_same_data: bool = True) -> dict:
    inc, fresh = tmp / f"{name}-incremental", tmp / f"{name}-fresh"
    for ws in (inc, fresh):
        shutil.rmtree(ws, ignore_errors=True)
        shutil.copytree(base, ws, symlinks=True)  # its numba caches too: nothing recompiles
        _edit(ws, name)
    inc_s = _cli(inc, "run", "all")
    fresh_s = _cli(fresh, "run", "all", "--force")
    plan = _json(inc, "reports/plan_timing.json")
    m_inc, m_fresh = _json(inc, "metrics/evaluate.json"), _json(fresh, "metrics/evaluate.json")
    t_inc, t_fresh = _json(inc, "reports/train_timing.json"), _json(fresh, "reports/train_timing.json")
    li, lf = _smooth_lengths(inc), _smooth_lengths(fresh)
    common = sorted(set(li) & set(lf))
    per_pair = np.array([li[k] / lf[k] for k in common]) if common else np.zeros(0)
    ratio = float(np.median(per_pair)) if common else float("nan")
    warm, fresh_curve = _val_curve(inc), _val_curve(fresh)
    out = {
        "incremental_s": round(inc_s, 1), "fresh_s": round(fresh_s, 1),
        "time_ratio": round(inc_s / fresh_s, 3),
        "replanned_fraction": round(plan["reuse"]["replanned_fraction"], 4) if "reuse" in plan else 1.0,
        "reuse": plan.get("reuse"),
        "raw_incremental": m_inc["collision_free_rate"], "raw_fresh": m_fresh["collision_free_rate"],
        "length_ratio_incremental": round(m_inc["path_length_ratio_median"], 4),
        "length_ratio_fresh": round(m_fresh["path_length_ratio_median"], 4),
        "dataset_length_ratio_median": round(ratio, 5),
        # what the freed-space rule may miss: pairs whose fresh path is > 1% shorter
        "pairs_fresh_shorter_1pct": round(float(np.mean(per_pair > 1.01)), 4) if common else None,
        "pairs_incremental_shorter_1pct": round(float(np.mean(per_pair < 1 / 1.01)), 4) if common else None,
        "stage_s_incremental": _stage_seconds(inc), "stage_s_fresh": _stage_seconds(fresh),
        "train_warm": {"epochs": t_inc["epochs_run"], "seconds": round(t_inc["train_seconds"], 2),
                       "warm_start": bool(t_inc.get("warm_start")),
                       "start_val": round(float(warm[0]), 6), "final_val": round(float(warm[-1]), 6)},
        # the fresh run's training: a cold start, but on the fresh run's own dataset
        "train_fresh": {"epochs": t_fresh["epochs_run"], "seconds": round(t_fresh["train_seconds"], 2),
                        "final_val": round(float(fresh_curve[-1]), 6),
                        "warm_epochs_to_it": _reach(warm, fresh_curve[-1])},
    }
    if cold_same_data:  # the like-for-like cold start: the incremental dataset, trained afresh
        _cli(inc, "run", "train", "--single", "--force", log="cold_train.log")
        t_cold, cold = _json(inc, "reports/train_timing.json"), _val_curve(inc)
        out["train_cold"] = {"epochs": t_cold["epochs_run"], "seconds": round(t_cold["train_seconds"], 2),
                             "final_val": round(float(cold[-1]), 6),
                             "epochs_to_own_final_val": _reach(cold, cold[-1]),
                             "warm_epochs_to_it": _reach(warm, cold[-1])}
    return out


def _reach(curve, target) -> int | None:
    """The first epoch (0: the warm start itself) at which ``curve`` is at or below ``target``."""
    hit = np.flatnonzero(curve <= float(target) * (1 + 1e-9))
    return int(hit[0]) if len(hit) else None


def table(results: dict, pairs: int) -> str:
    lines = [f"| edit ({pairs:,} pairs) | incremental s | fresh s | ratio | solves replanned | "
             "raw collision-free inc / fresh | length ratio inc / fresh | dataset length inc / fresh "
             "(median per pair) | train warm / cold, same data: epochs (s) | warm epochs to cold's "
             "final val loss, of cold's |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        if "error" in r:
            lines.append(f"| {name} | failed: {r['error'].splitlines()[0][:120]} |" + " |" * 8)
            continue
        w, c = r["train_warm"], r.get("train_cold")
        train = (f"{w['epochs']} ({w['seconds']:.0f} s) / {c['epochs']} ({c['seconds']:.0f} s)" if c
                 else f"{w['epochs']} ({w['seconds']:.0f} s) / not run")
        reach = (f"{_fmt(c['warm_epochs_to_it'])} of {_fmt(c['epochs_to_own_final_val'])}" if c
                 else "")
        lines.append(
            f"| {name} | {r['incremental_s']:.0f} | {r['fresh_s']:.0f} | {100 * r['time_ratio']:.0f}% | "
            f"{100 * r['replanned_fraction']:.1f}% | {100 * r['raw_incremental']:.1f}% / "
            f"{100 * r['raw_fresh']:.1f}% | {r['length_ratio_incremental']:.3f} / "
            f"{r['length_ratio_fresh']:.3f} | {r['dataset_length_ratio_median']:.4f} | {train} | {reach} |")
    return "\n".join(lines)


def _fmt(v) -> str:
    return "not reached" if v is None else str(v)


KEYS = ("incremental_s", "fresh_s", "replanned_fraction", "raw_incremental", "raw_fresh")


def summary(results: dict) -> dict:
    """The last line: per edit the five keys scripts read (None for an edit that failed),
    plus everything measured under ``details``."""
    return {k: {key: v.get(key) for key in KEYS} | {"details": v} for k, v in results.items()}


def _save(results: dict, pairs: int, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(table(results, pairs) + "\n")
    out.with_suffix(".json").write_text(json.dumps(summary(results), indent=1) + "\n")


def _base(work: Path, pairs: int) -> Path:
    """The finished base run, computed once (kept in ``work`` for a later call)."""
    base, done = work / "base", work / "base" / ".bench_done"
    code = _code_digest()
    kept = json.loads(done.read_text()) if done.is_file() else {}
    if kept.get("pairs") == pairs and kept.get("code") == code:
        print(f"base run: reusing {base}", file=sys.stderr, flush=True)
        return base
    shutil.rmtree(base, ignore_errors=True)
    print(f"base run, {pairs} pairs ...", file=sys.stderr, flush=True)
    secs = make_base(base, pairs)
    done.write_text(json.dumps({"pairs": pairs, "code": code, "seconds": round(secs, 1)}))
    print(f"base run: {secs:.1f} s", file=sys.stderr, flush=True)
    return base


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=10000)
    ap.add_argument("--out", default="reports/obstacle_edit.md")
    ap.add_argument("--edits", nargs="*", default=list(EDITS), choices=list(EDITS))
    ap.add_argument("--workdir", default=None, help="keep the base run here and reuse it")
    ap.add_argument("--no-cold-same-data", action="store_true",
                    help="skip the cold retraining on the incremental dataset (one training per edit)")
    args = ap.parse_args()
    out = ROOT / args.out
    keep = out.parent / "obstacle_edit_logs"
    keep.mkdir(parents=True, exist_ok=True)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.workdir).resolve() if args.workdir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        try:
            base = _base(work, args.pairs)
        except RunFailed as exc:
            raise SystemExit(f"the base run failed, no edit was measured:\n{exc}") from None
        for name in args.edits:
            print(f"edit {name} ...", file=sys.stderr, flush=True)
            try:
                results[name] = run_edit(base, work, name, not args.no_cold_same_data)
            except Exception as exc:  # one edit's failure must not lose the others' results
                results[name] = {key: None for key in KEYS} | {"error": f"{type(exc).__name__}: {exc}"}
            for kind, logname in (("incremental", "run.log"), ("fresh", "run.log"),
                                  ("incremental", "cold_train.log")):
                log = work / f"{name}-{kind}" / logname
                if log.is_file():
                    suffix = "-cold-train" if logname == "cold_train.log" else ""
                    shutil.copy(log, keep / f"{name}-{kind}{suffix}.log")
            for kind in ("incremental", "fresh"):
                shutil.rmtree(work / f"{name}-{kind}", ignore_errors=True)  # 10,000 pairs: disk
            print(json.dumps({name: results[name]}), file=sys.stderr, flush=True)
            _save(results, args.pairs, out)
    text = table(results, args.pairs)
    print(text)
    print(json.dumps(summary(results)))
    if any("error" in r for r in results.values()):
        sys.exit(1)


if __name__ == "__main__":
    main()
