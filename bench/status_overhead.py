"""`pipeline status` against `dvc status` on the same up-to-date pipeline, side by side.

    python bench/status_overhead.py [--repeats 7]

Needs an up-to-date workspace (`make run` first).  Copies it to a temporary
folder, makes it a DVC workspace there (`dvc init --no-scm`: no git in the copy;
the first `pipeline status` links the cache over), checks both say "up to date", then times the two commands alternately.
Target: ours at most half of DVC's.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchlib import copy_run

ROOT = Path(__file__).resolve().parent.parent
COPY = ["pipeline", "stages", "data", "models", "reports", "metrics", "plots", ".pipeline", ".dvc",
        "dvc.yaml", "dvc.lock", "params.yaml"]


def timed(cmd, cwd, env) -> tuple[float, str]:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, check=True).stdout
    return time.perf_counter() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    env = dict(os.environ, DVC_NO_ANALYTICS="1")
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env["PATH"]
    bindir = Path(sys.executable).parent
    ours_cmd = [str(bindir / "pipeline"), "status"]
    dvc_cmd = [str(bindir / "dvc"), "status"]
    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp) / "ws"
        ws.mkdir()
        copy_run(ROOT, ws, COPY)
        if not (ws / ".dvc").is_dir():
            subprocess.run([str(bindir / "dvc"), "init", "--no-scm", "-q"], cwd=ws, env=env, check=True)
        _, o = timed(ours_cmd, ws, env)  # new inodes: the first status rehashes, links the cache
        _, d = timed(dvc_cmd, ws, env)
        assert "up to date" in o and "up to date" in d, (o, d)
        t_ours, t_dvc = [], []
        for _ in range(args.repeats):
            t_ours.append(timed(ours_cmd, ws, env)[0])
            t_dvc.append(timed(dvc_cmd, ws, env)[0])
    mo, md = statistics.median(t_ours), statistics.median(t_dvc)
    print(f"up-to-date pipeline of 7 stages, {args.repeats} runs each, alternating")
    print(f"pipeline status: median {mo:.3f} s  (min {min(t_ours):.3f})")
    print(f"dvc status:      median {md:.3f} s  (min {min(t_dvc):.3f})")
    print(f"ratio ours/dvc:  {mo / md:.2f}   (target <= 0.5)")


if __name__ == "__main__":
    main()
