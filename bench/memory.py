"""Peak memory of the dataset stages at 10,000 and 100,000 pairs (2D, one restart).

    python bench/memory.py [--sizes 10000 100000]

Each stage runs in a process of its own in a fresh workspace; the figure is
that process's peak RSS (ru_maxrss).  Worker processes are forked per chunk
and hold one chunk each, so they do not grow with the pair count either.
Target: the larger run within 1.5 times the smaller.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGES = ["sample", "plan", "filter", "smooth", "midpoints"]
PROBE = """
import resource, sys, time
from pathlib import Path
from pipeline.params import load_params
import importlib
t0 = time.perf_counter()
getattr(importlib.import_module("stages." + sys.argv[1]), "run_" + sys.argv[1])(load_params(), Path("."))
print("RESULT", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, time.perf_counter() - t0)
"""


def run_size(n: int, base: Path) -> dict:
    ws = base / f"n{n}"
    ws.mkdir()
    for name in ("pipeline", "stages"):
        shutil.copytree(ROOT / name, ws / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "data" / "envs", ws / "data" / "envs")
    text = (ROOT / "params.yaml").read_text()
    text = re.sub(r"n_pairs: \d+", f"n_pairs: {n}", text)
    text = re.sub(r"restarts: \d+", "restarts: 1", text)
    (ws / "params.yaml").write_text(text)
    out = {}
    for stage in STAGES:
        proc = subprocess.run([sys.executable, "-c", PROBE, stage], cwd=ws, capture_output=True,
                              text=True)
        if proc.returncode != 0:
            raise SystemExit(f"{stage} failed at n={n}:\n{proc.stderr[-2000:]}")
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")][-1]
        _, kb, secs = line.split()
        out[stage] = {"peak_rss_mb": int(kb) / 1024, "seconds": float(secs)}
        print(f"  n={n:>7} {stage:9s} peak RSS {int(kb) / 1024:7.1f} MB  {float(secs):7.1f} s",
              file=sys.stderr, flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs=2, default=[10_000, 100_000])
    args = ap.parse_args()
    small, large = args.sizes
    with tempfile.TemporaryDirectory() as tmp:
        a = run_size(small, Path(tmp))
        b = run_size(large, Path(tmp))
    print(f"{'stage':10s} {small:>10,} pairs {large:>10,} pairs   ratio")
    for s in STAGES:
        ra, rb = a[s]["peak_rss_mb"], b[s]["peak_rss_mb"]
        print(f"{s:10s} {ra:10.1f} MB   {rb:10.1f} MB   x{rb / ra:.2f}")
    pa_ = max(v["peak_rss_mb"] for v in a.values())
    pb = max(v["peak_rss_mb"] for v in b.values())
    print(f"{'peak':10s} {pa_:10.1f} MB   {pb:10.1f} MB   x{pb / pa_:.2f}   (target <= 1.5)")
    print(json.dumps({"small": a, "large": b}))


if __name__ == "__main__":
    main()
