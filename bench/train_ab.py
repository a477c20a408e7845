"""Training code A/B: another revision's train stage against the working tree's, side by side.

    python bench/train_ab.py --against REV DIR [DIR ...]

Each DIR is a finished workspace (for instance one kept by ``python bench/suite.py
--keep``).  For each, two copies get the code of REV (``git archive``) and of the working
tree, and run ``pipeline run train --single --force`` one after the other on the same
dataset and params.  One row per workspace: the networks' training seconds of both
(``reports/train_timing.json``), their ratio, and whether the two models are the same
bytes (``weights.safetensors``, the gate included, and ``learning_curves.parquet``): a
change meant only to be faster must say True.  The last line is the rows as JSON.
Run it on a quiet machine: the two trainings of a row share it with nothing else.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CODE = ("pipeline", "stages", "dvc.yaml")


def export(rev: str, target: Path) -> None:
    """The code of revision ``rev`` (pipeline/, stages/, dvc.yaml) into ``target``."""
    blob = subprocess.run(["git", "archive", rev, *CODE], cwd=ROOT, capture_output=True, check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(target, filter="data")


def _md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


def train_once(ws: Path, code: Path, scratch: Path) -> dict:
    """Copy workspace ``ws`` with ``code``'s code into ``scratch`` and train there."""
    shutil.rmtree(scratch, ignore_errors=True)
    shutil.copytree(ws, scratch, symlinks=True,
                    ignore=shutil.ignore_patterns("pipeline", "stages", "__pycache__", "models"))
    for name in CODE:
        src = code / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, scratch / name)
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", "train", "--single", "--force"],
                          cwd=scratch, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["no output"])[-1]}
    timing = json.loads((scratch / "reports" / "train_timing.json").read_text())
    model = scratch / "models" / "lmln"
    return {"train_s": timing["train_seconds"], "nodes": timing["networks"],
            "weights_md5": _md5(model / "weights.safetensors"),
            "curves_md5": _md5(model / "learning_curves.parquet")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", required=True, help="the git revision to compare with")
    ap.add_argument("dirs", nargs="+", type=Path, help="finished workspaces")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="lmln-train-ab-") as tmp:
        tmp = Path(tmp)
        export(args.against, tmp / "code-a")
        code = {"a": tmp / "code-a", "b": ROOT}
        print(f"| workspace | nodes | {args.against} s | working tree s | ratio | same bytes |")
        print("|---|---|---|---|---|---|")
        for ws in args.dirs:
            if not (ws / "data" / "midpoints.parquet").is_file():
                print(f"| {ws.name} | no data/midpoints.parquet: not a finished workspace |", flush=True)
                continue
            res = {k: train_once(ws.resolve(), c, tmp / f"ws-{k}") for k, c in code.items()}
            row = {"workspace": ws.name, "a": res["a"], "b": res["b"]}
            if "error" in res["a"] or "error" in res["b"]:
                print(f"| {ws.name} | failed: {res['a'].get('error')} / {res['b'].get('error')} |",
                      flush=True)
            else:
                row["ratio"] = res["a"]["train_s"] / res["b"]["train_s"]
                row["same_bytes"] = all(res["a"][k] == res["b"][k] for k in ("weights_md5", "curves_md5"))
                print(f"| {ws.name} | {res['b']['nodes']} | {res['a']['train_s']:.2f} | "
                      f"{res['b']['train_s']:.2f} | x{row['ratio']:.2f} | {row['same_bytes']} |", flush=True)
            rows.append(row)
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
