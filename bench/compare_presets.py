"""The README's results table: the paper's preset against the defaults, on both
shipped environments, each a full `pipeline run all` in a fresh workspace.

    python bench/compare_presets.py [--out reports/presets.md]

Each run copies the project's code, dvc.yaml, presets and environments into a
temporary folder, applies the preset with `pipeline preset`, points `env:` at
the environment and runs the whole pipeline there, exactly as a user would.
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
CASES = [("paper2d", "paper"), ("paper2d", "default"), ("paper3d", "paper"), ("paper3d", "default"),
         ("ambiguous2d", "paper"), ("ambiguous2d", "default")]


def run_case(env: str, preset: str, base: Path) -> dict:
    ws = base / f"{env}-{preset}"
    ws.mkdir()
    for name in ("pipeline", "stages", "presets"):
        shutil.copytree(ROOT / name, ws / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "dvc.yaml", ws)
    shutil.copytree(ROOT / "data" / "envs", ws / "data" / "envs")
    text = (ROOT / "presets" / f"{preset}.yaml").read_text()
    (ws / "params.yaml").write_text(re.sub(r"^env:.*$", f"env: data/envs/{env}.yaml", text,
                                           count=1, flags=re.MULTILINE))
    cli = [sys.executable, "-m", "pipeline.cli"]
    subprocess.run(cli + ["preset", preset], cwd=ws, check=True, capture_output=True)
    proc = subprocess.run(cli + ["run", "all"], cwd=ws, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{env}/{preset} failed:\n{proc.stderr[-2000:]}")
    return {**json.loads((ws / "metrics" / "evaluate.json").read_text()),  # the results
            **json.loads((ws / "reports" / "evaluate_timing.json").read_text())}  # wall-clock


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="reports/presets.md")
    ap.add_argument("--envs", nargs="*", help="only these environments")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for env, preset in CASES:
            if args.envs and env not in args.envs:
                continue
            print(f"running {env} with preset {preset} ...", file=sys.stderr, flush=True)
            rows.append((env, preset, run_case(env, preset, Path(tmp))))
    lines = ["| environment | preset | depth | collision-free (raw) | collision-free (repaired) | "
             "length ratio (median) | recall us/path | RRT ms/path | speed-up | train s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for env, preset, m in rows:
        lines.append(f"| {env} | {preset} | {m['depth']} | {m['collision_free_rate'] * 100:.0f}% | "
                     f"{m['collision_free_rate_repaired'] * 100:.0f}% | "
                     f"{m['path_length_ratio_median']:.3f} | {m['recall_us_per_path']:.1f} | "
                     f"{m['rrt_ms_per_path']:.2f} | x{m['speedup_vs_rrt']:.0f} | "
                     f"{m['train_seconds']:.2f} |")
    table = "\n".join(lines)
    print(table)
    out = ROOT / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(table + "\n")


if __name__ == "__main__":
    main()
