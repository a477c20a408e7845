"""Our dvc.yaml and dvc.lock are DVC's: real DVC agrees with `pipeline status` and can run it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import yaml

DVC = [sys.executable, "-m", "dvc"]


def dvc(ws, *args, check=True):
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env["DVC_NO_ANALYTICS"] = "1"
    proc = subprocess.run([*DVC, *args], cwd=ws.path, capture_output=True, text=True, env=env,
                          timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"dvc {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc.stdout


def flagged(text: str) -> set[str]:
    """Stage names a status report lists (lines 'name:' at column 0)."""
    return {ln[:-1] for ln in text.splitlines() if ln and not ln[0].isspace() and ln.endswith(":")}


def test_dvc_agrees_with_pipeline_status_and_can_repro(ws3d):
    ws3d.cli("run", "all", check=True)
    dvc(ws3d, "init", "--no-scm", "-q")
    dvc(ws3d, "cache", "dir", ".pipeline/cache")  # DVC reads the cache this pipeline writes
    out = dvc(ws3d, "status")
    assert "Data and pipelines are up to date." in out, out
    assert ws3d.cli("status", check=True).stdout.strip() == "Data and pipelines are up to date."

    # a param edit: both flag exactly the stage that reads it
    params = yaml.safe_load(ws3d.file("params.yaml").read_text())
    params["train"]["max_epochs"] = 10
    ws3d.file("params.yaml").write_text(yaml.safe_dump(params))
    ours, theirs = ws3d.cli("status", check=True).stdout, dvc(ws3d, "status")
    assert flagged(ours) == flagged(theirs) == {"train"}, (ours, theirs)

    # an obstacle edit: every stage reads the environment
    env_path = ws3d.file("data/envs/tiny3d.yaml")
    env = yaml.safe_load(env_path.read_text())
    env["obstacles"][1]["sphere"]["radius"] = 2.5
    env_path.write_text(yaml.safe_dump(env))
    ours, theirs = ws3d.cli("status", check=True).stdout, dvc(ws3d, "status")
    assert flagged(ours) == flagged(theirs) == {"sample", "plan", "filter", "smooth", "midpoints",
                                                "train", "evaluate"}, (ours, theirs)

    # dvc repro runs the same stages and writes a lock file we read as up to date
    dvc(ws3d, "repro")
    assert "Data and pipelines are up to date." in dvc(ws3d, "status")
    assert ws3d.cli("status", check=True).stdout.strip() == "Data and pipelines are up to date."
