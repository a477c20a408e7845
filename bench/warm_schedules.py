"""Warm-start schedules after an obstacle edit, against the cold start on the same data.

    python bench/warm_schedules.py [--edit moved] [--pairs 10000] [--workdir DIR]
                                   [--schedules 30:0.002 75:0.004 ...] [--cold-seeds N]

The base run and the edits are bench/obstacle_edit.py's (``--workdir DIR`` shares its kept
base run: the same pairs and code reuse it).  A copy of the base gets the edit and runs
`pipeline run all` (incremental: its dataset is what a warm start trains on).  Then, in this
process, on that dataset with the train stage's own inputs (split, targets, experts' routes):
the cold start (the default schedule, from scratch) and each warm schedule EPOCHS:LR from
the base model's weights, as ``train.reuse: warm`` trains them (``warm_patience`` as in
params.yaml).  One row per schedule: epochs run, seconds, the validation loss at the start
and the end (the mean over networks of each one's best so far), and the first epoch at
which it reaches the cold start's final loss.  ``--cold-seeds N``: N more cold starts with
other seeds, the spread that a warm start's miss is to be read against.  The last line is
the rows as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import obstacle_edit as oe  # noqa: E402


COLD_SEED_STEP = 1000  # the networks' seeds are cfg.seed + 0, 1, 2: another cold start's are apart


def _schedule(text: str) -> tuple[int, float]:
    try:
        epochs, lr = text.split(":")
        return int(epochs), float(lr)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected EPOCHS:LR, e.g. 30:0.002") from None


def _inputs(ws: Path, base: Path):
    """The train stage's inputs in ``ws`` (as stages/train.py builds them) and the base
    model's flat weights."""
    from pipeline import artifacts as art
    from pipeline import paths
    from pipeline.env import load_env
    from pipeline.params import load_params
    from stages.train import previous_weights, train_inputs

    params = load_params(ws / "params.yaml")
    env = load_env(ws / params.env)
    table, meta = art.read_table(ws / paths.MIDPOINTS, "midpoints", env)
    inp = train_inputs(params, env, table, int(meta["extra"]["depth"]))
    cfg = inp.cfg
    here = Path.cwd()
    os.chdir(base)  # previous_weights reads the base run's cache through its dvc.lock
    try:
        warm = previous_weights(Path("."), cfg, inp.data.k, inp.xn.shape[2], inp.yo.shape[2])
    finally:
        os.chdir(here)
    if warm is None:
        raise SystemExit("the base model has another shape than the edited dataset's networks")
    return (inp.arrays, cfg, inp.init, inp.routes, inp.val_routes, warm[0], params.train,
            inp.route_pairs, warm[3])


def _curve(curves: dict, info: dict) -> np.ndarray:
    """Per epoch (0: the start), the mean over networks of each one's best validation loss."""
    val = np.asarray(curves["val"], dtype=float)
    start = info.get("warm_start_val")
    first = np.asarray(start, float)[None] if start is not None else np.full((1, val.shape[1]), np.inf)
    return np.minimum.accumulate(np.vstack([first, val]), axis=0).mean(axis=1)


def measure(ws: Path, base: Path, schedules, threads: int = 2, cold_seeds: int = 0) -> dict:
    from pipeline.nets import train_batched

    arrays, cfg, init, routes, val_routes, flat, tp, now, before = _inputs(ws, base)
    rows, target = {}, None

    def train(name, run_cfg, warm):
        nonlocal target
        kw = {"init_flat": flat} if warm else {"assign_init": init}
        _, curves, info = train_batched(*arrays, run_cfg, routes=routes, val_routes=val_routes,
                                        threads=threads, **kw)
        c = _curve(curves, info)
        target = c[-1] if target is None else target  # the first row: the default cold start
        rows[name] = {"epochs": info["epochs_run"], "lr": run_cfg.lr,
                      "seconds": round(info["train_seconds"], 2),
                      "start_val": round(float(c[0]), 6) if warm else None,
                      "final_val": round(float(c[-1]), 6),
                      "epoch_to_cold_final": oe._reach(c, target)}

    train("cold", cfg, False)
    for i in range(1, cold_seeds + 1):  # how far apart cold starts land: the noise floor
        train(f"cold, seed +{COLD_SEED_STEP * i}",
              dataclasses.replace(cfg, seed=cfg.seed + COLD_SEED_STEP * i), False)
    for epochs, lr in schedules:
        train(f"warm {epochs}:{lr:g}", dataclasses.replace(
            cfg, patience=tp.warm_patience, patience_on_mean=True, lr=lr, max_epochs=epochs), True)
    return {"route_pairs": {"base": before, "edited": now}, "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--edit", default="moved", choices=list(oe.EDITS))
    ap.add_argument("--pairs", type=int, default=10000)
    ap.add_argument("--workdir", default=None, help="bench/obstacle_edit.py's kept base run")
    ap.add_argument("--schedules", nargs="+", type=_schedule,
                    default=[(30, 0.002), (75, 0.002), (75, 0.004), (75, 0.006)])
    ap.add_argument("--cold-seeds", type=int, default=0,
                    help="this many more cold starts, each with other initial weights and batch "
                         "order: how far apart cold starts land (the noise a warm start is judged in)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.workdir).resolve() if args.workdir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        base = oe._base(work, args.pairs)
        ws = work / f"{args.edit}-schedules"
        shutil.rmtree(ws, ignore_errors=True)
        shutil.copytree(base, ws, symlinks=True)
        oe._edit(ws, args.edit)
        print(f"edit {args.edit}: incremental run ...", file=sys.stderr, flush=True)
        oe._cli(ws, "run", "all")
        result = measure(ws, base, args.schedules, cold_seeds=args.cold_seeds)
        shutil.rmtree(ws, ignore_errors=True)
    rp = result["route_pairs"]
    print(f"{args.edit}, {args.pairs:,} pairs: pairs with another valid route {rp['base']} in the "
          f"base dataset, {rp['edited']} after the edit")
    print("| schedule | epochs | seconds | start val | final val | epoch it reaches the cold start's final val |")
    print("|---|---|---|---|---|---|")
    for name, r in result["rows"].items():
        start = "-" if r["start_val"] is None else f"{r['start_val']:.6f}"
        reach = oe._fmt(r["epoch_to_cold_final"])
        print(f"| {name} | {r['epochs']} | {r['seconds']:.1f} | {start} | {r['final_val']:.6f} | {reach} |")
    print(json.dumps({"edit": args.edit, "pairs": args.pairs, **result}))


if __name__ == "__main__":
    main()
