"""`pipeline run` with and without the next stage's interpreter started ahead, side by side.

    python bench/stage_start.py [--target all] [--repeats 2]

Each stage is its own process, and its imports (numpy, pyarrow, numba, OMPL, torch)
take 0.3 to 3 s before it reads a byte.  The runner starts the next stage's
interpreter when a stage starts, so those imports overlap the stage before
(:class:`pipeline.runner.Ahead`); ``PIPELINE_AHEAD=0`` turns that off.  Needs an
up-to-date workspace (`make run` first).  Copies it to a temporary folder (the numba
kernels too: nothing recompiles), then times `pipeline run TARGET --force` alternately
without and with, and checks that both runs leave the same bytes in every output.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchlib import copy_run

ROOT = Path(__file__).resolve().parent.parent
COPY = ["pipeline", "stages", "data", "models", "reports", "metrics", "plots", ".pipeline",
        "dvc.yaml", "dvc.lock", "params.yaml"]
DONE = re.compile(r"Stage '(\w+)' done in ([0-9.]+) s")


def run(ws: Path, target: str, ahead: bool) -> tuple[float, dict]:
    env = dict(os.environ, PIPELINE_AHEAD="1" if ahead else "0")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", target, "--force"],
                          cwd=ws, env=env, capture_output=True, text=True)
    secs = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"pipeline run {target} --force failed (exit {proc.returncode}):\n{proc.stderr}")
    return secs, {m.group(1): float(m.group(2)) for m in DONE.finditer(proc.stdout)}


def digest(ws: Path) -> str:
    """md5 over the outputs that must not depend on how stages start (timings excluded)."""
    h = hashlib.md5()
    for rel in ("data", "models/lmln/weights.safetensors"):
        p = ws / rel
        for f in sorted(p.rglob("*.parquet")) if p.is_dir() else [p]:
            h.update(f.read_bytes())
    return h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", default="all")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    if not (ROOT / "dvc.lock").exists() or not (ROOT / "models" / "lmln").exists():
        sys.exit("no finished run here: run `make run` first")
    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp) / "ws"
        ws.mkdir()
        copy_run(ROOT, ws, COPY)
        rows = {False: [], True: []}
        digests = {False: set(), True: set()}
        for r in range(args.repeats):
            for ahead in (False, True) if r % 2 == 0 else (True, False):
                secs, stages = run(ws, args.target, ahead)
                rows[ahead].append((secs, stages))
                digests[ahead].add(digest(ws))
                print(f"  repeat {r + 1}, ahead {'on ' if ahead else 'off'}: {secs:6.1f} s  "
                      + " ".join(f"{k} {v:.1f}" for k, v in stages.items()), flush=True)
    names = list(rows[True][0][1])
    print(f"\n`pipeline run {args.target} --force`, median of {args.repeats} (seconds):\n")
    print("| stage | ahead off | ahead on |")
    print("|---|---|---|")
    for n in names:
        off = statistics.median(s[n] for _, s in rows[False])
        on = statistics.median(s[n] for _, s in rows[True])
        print(f"| {n} | {off:.1f} | {on:.1f} |")
    off = statistics.median(t for t, _ in rows[False])
    on = statistics.median(t for t, _ in rows[True])
    print(f"| **run (wall)** | **{off:.1f}** | **{on:.1f}** |")
    print(f"\nahead on / off: {on / off:.3f} ({off - on:+.1f} s saved)")
    same = len(digests[False] | digests[True]) == 1
    print(f"outputs byte-identical across all {2 * args.repeats} runs: {'yes' if same else 'NO'}")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
