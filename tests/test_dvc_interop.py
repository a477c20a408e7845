"""One workspace with real DVC: the same cache, the same run-cache, the same dvc.lock bytes,
a git clone + `dvc pull` from a real local remote that both tools find up to date, and a
workspace lock that `dvc repro` respects."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import yaml

from conftest import ROOT, Workspace

DVC = [sys.executable, "-m", "dvc"]
UP_TO_DATE = "Data and pipelines are up to date."
STAGES = ["sample", "plan", "filter", "smooth", "midpoints", "train", "evaluate"]
GIT_ENV = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env["DVC_NO_ANALYTICS"] = "1"
    env.update(GIT_ENV)
    return env


def dvc(cwd, *args, check=True):
    proc = subprocess.run([*DVC, *args], cwd=cwd, capture_output=True, text=True, env=_env(),
                          timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"dvc {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


def git(cwd, *args):
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, env=_env(),
                          check=True).stdout


def flagged(text: str) -> set[str]:
    """Stage names a status report lists (lines 'name:' at column 0)."""
    return {ln[:-1] for ln in text.splitlines() if ln and not ln[0].isspace() and ln.endswith(":")}


def git_workspace(ws):
    """The workspace as a user's git clone: tracked code, the project's .gitignore."""
    shutil.copy(ROOT / ".gitignore", ws.path / ".gitignore")
    git(ws.path, "init", "-q")
    git(ws.path, "add", "-A")
    git(ws.path, "commit", "-qm", "code")
    return ws


def set_radius(ws, rel, r):
    """Move an obstacle: the first sphere's radius."""
    doc = yaml.safe_load(ws.file(rel).read_text())
    next(o for o in doc["obstacles"] if "sphere" in o)["sphere"]["radius"] = r
    ws.file(rel).write_text(yaml.safe_dump(doc, sort_keys=False))


def test_dvc_init_after_a_run_then_both_tools_agree(ws3d):
    git_workspace(ws3d)
    ws3d.cli("run", "all", check=True)          # before .dvc/ exists: .pipeline/cache
    dvc(ws3d.path, "init", "-q")                # in git: no --no-scm
    # the next pipeline command links what .pipeline/cache holds into DVC's cache
    st = ws3d.cli("status")
    assert st.returncode == 0 and st.stdout.strip() == UP_TO_DATE, st.stdout
    assert dvc(ws3d.path, "status").stdout.strip() == UP_TO_DATE
    assert any((ws3d.path / ".dvc" / "cache" / "files" / "md5").iterdir())

    # a param edit: both flag exactly the stage that reads it; `pipeline status` exits 1
    params = yaml.safe_load(ws3d.file("params.yaml").read_text())
    params["train"]["max_epochs"] = 10
    ws3d.file("params.yaml").write_text(yaml.safe_dump(params))
    ours, theirs = ws3d.cli("status"), dvc(ws3d.path, "status").stdout
    assert ours.returncode == 1
    assert flagged(ours.stdout) == flagged(theirs) == {"train"}, (ours.stdout, theirs)

    # an obstacle edit: every stage reads the environment
    set_radius(ws3d, "data/envs/tiny3d.yaml", 2.5)
    ours, theirs = ws3d.cli("status").stdout, dvc(ws3d.path, "status").stdout
    assert flagged(ours) == flagged(theirs) == set(STAGES), (ours, theirs)


def test_one_run_cache_either_tool_restores_what_the_other_computed(ws2d):
    env_rel = "data/envs/tiny2d.yaml"
    git_workspace(ws2d)
    dvc(ws2d.path, "init", "-q")
    ws2d.cli("run", "all", check=True)                       # A, computed by pipeline
    assert dvc(ws2d.path, "status").stdout.strip() == UP_TO_DATE  # straight after the run
    lock_a = ws2d.file("dvc.lock").read_bytes()
    original = ws2d.file(env_rel).read_bytes()

    set_radius(ws2d, env_rel, 0.15)
    edited = ws2d.file(env_rel).read_bytes()
    out = dvc(ws2d.path, "repro").stdout                     # B, computed by DVC
    assert all(f"Running stage '{s}'" in out for s in STAGES), out

    ws2d.file(env_rel).write_bytes(original)                 # revert: back to A
    out = dvc(ws2d.path, "repro").stdout
    assert "Running stage" not in out, out                   # DVC restores what pipeline computed
    assert out.count("is cached - skipping run, checking out outputs") == len(STAGES), out
    assert ws2d.file("dvc.lock").read_bytes() == lock_a      # and writes the lock we wrote
    assert ws2d.cli("status").stdout.strip() == UP_TO_DATE

    ws2d.file(env_rel).write_bytes(edited)                   # to B again
    out = ws2d.cli("run", "all", check=True).stdout
    assert "Running stage" not in out, out                   # pipeline restores what DVC computed
    assert out.count("restored from the run-cache") == len(STAGES), out
    assert dvc(ws2d.path, "status").stdout.strip() == UP_TO_DATE


def test_dvc_lock_bytes_are_dvcs_and_a_rerun_leaves_them_unchanged(ws2d):
    git_workspace(ws2d)
    dvc(ws2d.path, "init", "-q")
    ws2d.cli("run", "all", check=True)
    ours = ws2d.file("dvc.lock").read_bytes()
    assert b"&id" not in ours and b"*id" not in ours
    # retraining to the same weights changes no hash: timing reports are no output or dependency
    out = ws2d.cli("run", "train", "--downstream", "--force", check=True).stdout
    assert "Running stage 'train'" in out and "Running stage 'evaluate'" in out
    assert ws2d.file("dvc.lock").read_bytes() == ours
    assert ws2d.file("reports/train_timing.json").is_file()
    assert "reports/train_timing.json" not in ours.decode()
    # DVC writes the lock file from scratch: the same bytes
    ws2d.file("dvc.lock").unlink()
    dvc(ws2d.path, "commit", "-f", "-q")
    assert ws2d.file("dvc.lock").read_bytes() == ours


def test_git_clone_and_dvc_pull_from_a_local_remote_leave_both_up_to_date(ws2d, tmp_path):
    git_workspace(ws2d)
    dvc(ws2d.path, "init", "-q")
    remote = tmp_path / "remote"
    dvc(ws2d.path, "remote", "add", "-d", "local", str(remote))
    old = os.umask(0o027)
    try:
        ws2d.cli("run", "all", check=True)
    finally:
        os.umask(old)
    for rel in ("data/endpoints.parquet", "reports/filter.json", "metrics/evaluate.json",
                "models/lmln/weights.safetensors", "plots/paths.png", "dvc.lock"):
        assert stat.S_IMODE(ws2d.file(rel).stat().st_mode) == 0o640, rel  # the umask's mode
    dvc(ws2d.path, "push", "-q")
    git(ws2d.path, "add", "-A")
    status = git(ws2d.path, "status", "--porcelain")
    assert "metrics/evaluate.json" in status and "dvc.lock" in status  # committed
    assert "reports" not in status and ".parquet" not in status  # cached, or wall-clock
    git(ws2d.path, "commit", "-qm", "results")

    clone = tmp_path / "clone"
    git(tmp_path, "clone", "-q", str(ws2d.path), str(clone))
    dvc(clone, "pull", "-q")
    assert dvc(clone, "status").stdout.strip() == UP_TO_DATE
    cws = Workspace(clone)
    st = cws.cli("status")
    assert st.returncode == 0 and st.stdout.strip() == UP_TO_DATE, st.stdout
    out = cws.cli("run", "all", check=True).stdout
    assert all(f"Stage '{s}' is up to date" in out for s in STAGES), out


def test_the_workspace_lock_excludes_dvc_in_both_directions(ws2d):
    from dvc.lock import make_lock

    from pipeline.runner import workspace_lock

    git_workspace(ws2d)
    dvc(ws2d.path, "init", "-q")
    lock = make_lock(str(ws2d.path / ".dvc" / "tmp" / "lock"))  # what every dvc command takes
    lock.lock()
    try:
        proc = ws2d.cli("run", "all")
    finally:
        lock.unlock()
    assert proc.returncode == 9 and "dvc" in proc.stderr and ".dvc/tmp/lock" in proc.stderr, proc.stderr
    assert not ws2d.file("dvc.lock").exists()
    with workspace_lock(ws2d.path):
        proc = dvc(ws2d.path, "repro", check=False)
    assert proc.returncode != 0 and "Unable to acquire lock" in proc.stderr + proc.stdout
    assert not ws2d.file("dvc.lock").exists()
