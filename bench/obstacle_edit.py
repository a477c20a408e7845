"""An obstacle edit, incremental against fresh: `pipeline run all` after the edit with
`plan.reuse: valid` and `train.reuse: warm`, side by side with the fresh rerun
(`pipeline run all --force`) of the same edit, both starting from the same finished run.

    python bench/obstacle_edit.py [--pairs 10000] [--out reports/obstacle_edit.md]

The base environment is paper2d with one small extra disc X; the edits are
(a) added: a second small disc, (b) moved: X moved, (c) removed: X removed.
Each edit copies the finished base workspace twice (its cache and dvc.lock
included) and runs both there, one after the other, so load on the machine
touches both alike.  Prints a table and, as its last line, one JSON object
with keys added, moved and removed.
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


def _cli(ws: Path, *args) -> float:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ws,
                          capture_output=True, text=True)
    secs = time.monotonic() - t0
    if proc.returncode != 0:
        raise SystemExit(f"pipeline {' '.join(args)} failed in {ws}:\n{proc.stdout[-3000:]}\n"
                         f"{proc.stderr[-3000:]}")
    (ws / "run.log").write_text(proc.stdout + proc.stderr)
    return secs


def _env_doc() -> dict:
    doc = yaml.safe_load((ROOT / "data" / "envs" / "paper2d.yaml").read_text())
    doc["name"] = "edit2d"
    doc["obstacles"] = doc["obstacles"] + [X]
    return doc


def make_base(base: Path, pairs: int) -> float:
    base.mkdir(parents=True)
    for name in ("pipeline", "stages"):
        shutil.copytree(ROOT / name, base / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "dvc.yaml", base)
    (base / "data" / "envs").mkdir(parents=True)
    (base / "data" / "envs" / "edit2d.yaml").write_text(yaml.safe_dump(_env_doc(), sort_keys=False))
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["env"] = "data/envs/edit2d.yaml"
    params["sample"]["n_pairs"] = pairs
    params["plan"]["reuse"] = "valid"
    params["train"]["reuse"] = "warm"
    params["evaluate"]["recall_repeats"] = 20  # a timing figure's rounds: a fixed cost, not quality
    (base / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return _cli(base, "run", "all")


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


def run_edit(base: Path, tmp: Path, name: str) -> dict:
    inc, fresh = tmp / f"{name}-incremental", tmp / f"{name}-fresh"
    for ws in (inc, fresh):
        shutil.copytree(base, ws, symlinks=True)
        _edit(ws, name)
    inc_s = _cli(inc, "run", "all")
    fresh_s = _cli(fresh, "run", "all", "--force")
    plan = _json(inc, "reports/plan_timing.json")
    m_inc, m_fresh = _json(inc, "metrics/evaluate.json"), _json(fresh, "metrics/evaluate.json")
    t_inc, t_fresh = _json(inc, "reports/train_timing.json"), _json(fresh, "reports/train_timing.json")
    li, lf = _smooth_lengths(inc), _smooth_lengths(fresh)
    common = sorted(set(li) & set(lf))
    ratio = float(np.median([li[k] / lf[k] for k in common])) if common else float("nan")
    cold, warm = _val_curve(fresh), _val_curve(inc)
    target = float(cold[-1])
    reach = np.flatnonzero(warm <= target * (1 + 1e-9))
    cold_reach = int(np.flatnonzero(cold <= target * (1 + 1e-9))[0])
    return {
        "incremental_s": round(inc_s, 1), "fresh_s": round(fresh_s, 1),
        "time_ratio": round(inc_s / fresh_s, 3),
        "replanned_fraction": round(plan["reuse"]["replanned_fraction"], 4) if "reuse" in plan else 1.0,
        "reuse": plan.get("reuse"),
        "raw_incremental": m_inc["collision_free_rate"], "raw_fresh": m_fresh["collision_free_rate"],
        "length_ratio_incremental": round(m_inc["path_length_ratio_median"], 4),
        "length_ratio_fresh": round(m_fresh["path_length_ratio_median"], 4),
        "dataset_length_ratio_median": round(ratio, 5),
        "train_warm": {"epochs": t_inc["epochs_run"], "seconds": round(t_inc["train_seconds"], 2),
                       "warm_start": bool(t_inc.get("warm_start")),
                       "epochs_to_cold_val": int(reach[0]) if len(reach) else None,
                       "final_val": round(float(warm[-1]), 6)},
        "train_cold": {"epochs": t_fresh["epochs_run"], "seconds": round(t_fresh["train_seconds"], 2),
                       "epochs_to_own_final_val": cold_reach, "final_val": round(target, 6)},
    }


def table(results: dict, pairs: int) -> str:
    lines = [f"| edit ({pairs} pairs) | incremental s | fresh s | ratio | solves replanned | "
             "raw collision-free inc / fresh | length ratio inc / fresh | dataset length inc/fresh "
             "(median) | train epochs warm / cold | warm epochs to cold's val loss |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(
            f"| {name} | {r['incremental_s']:.1f} | {r['fresh_s']:.1f} | {r['time_ratio']:.2f} | "
            f"{100 * r['replanned_fraction']:.1f}% | {100 * r['raw_incremental']:.0f}% / "
            f"{100 * r['raw_fresh']:.0f}% | {r['length_ratio_incremental']:.3f} / "
            f"{r['length_ratio_fresh']:.3f} | {r['dataset_length_ratio_median']:.4f} | "
            f"{r['train_warm']['epochs']} / {r['train_cold']['epochs']} | "
            f"{r['train_warm']['epochs_to_cold_val']} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=10000)
    ap.add_argument("--out", default="reports/obstacle_edit.md")
    ap.add_argument("--edits", nargs="*", default=list(EDITS))
    args = ap.parse_args()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        print(f"base run, {args.pairs} pairs ...", file=sys.stderr, flush=True)
        base_s = make_base(base, args.pairs)
        print(f"base run: {base_s:.1f} s", file=sys.stderr, flush=True)
        for name in args.edits:
            print(f"edit {name} ...", file=sys.stderr, flush=True)
            results[name] = run_edit(base, Path(tmp), name)
            print(json.dumps({name: results[name]}), file=sys.stderr, flush=True)
            keep = ROOT / "reports" / "obstacle_edit_logs"
            keep.mkdir(parents=True, exist_ok=True)
            for kind in ("incremental", "fresh"):
                shutil.copy(Path(tmp) / f"{name}-{kind}" / "run.log", keep / f"{name}-{kind}.log")
    text = table(results, args.pairs)
    out = ROOT / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
    print(text)
    print(json.dumps({k: {key: v[key] for key in ("incremental_s", "fresh_s", "replanned_fraction",
                                                   "raw_incremental", "raw_fresh")}
                      | {"details": v} for k, v in results.items()}))


if __name__ == "__main__":
    main()
