"""An interrupted planning stage resumes from its finished chunks, and the result is
identical to an uninterrupted run."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess

from conftest import PIPELINE, wait_for
from pipeline import paths


def md5(p):
    return hashlib.md5(p.read_bytes()).hexdigest()


def _partial_chunks(ws):
    base = ws.file(".pipeline/partial/plan")
    return list(base.glob("*/chunk-*.parquet")) if base.is_dir() else []


def test_killed_plan_resumes_and_matches_an_uninterrupted_run(ws2d):
    ws2d.write_params("data/envs/tiny2d.yaml", sample={"n_pairs": 480}, plan={"restarts": 4})
    ws2d.cli("run", "plan", check=True)
    reference = md5(ws2d.file(paths.PATHS_RAW))
    assert not _partial_chunks(ws2d)  # cleaned up after a complete run
    ws2d.file(paths.PATHS_RAW).unlink()
    ws2d.cli("run", "sample", "--force", check=True)
    proc = subprocess.Popen([*PIPELINE, "run", "plan", "--single", "--force"], cwd=ws2d.path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    wait_for(lambda: len(_partial_chunks(ws2d)) >= 5)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = len(_partial_chunks(ws2d))
    assert 5 <= finished < 60, finished  # killed halfway: some chunks done, not all
    assert not ws2d.file(paths.PATHS_RAW).exists()
    out = ws2d.cli("run", "plan", "--force", check=True)  # --force: no run-cache shortcut
    assert f"resuming: {finished} of 60 chunks" in out.stderr
    assert md5(ws2d.file(paths.PATHS_RAW)) == reference
    assert not _partial_chunks(ws2d)


def test_ctrl_c_exits_130_keeps_chunks_and_resumes(ws2d):
    ws2d.write_params("data/envs/tiny2d.yaml", sample={"n_pairs": 480}, plan={"restarts": 4})
    ws2d.cli("run", "sample", check=True)
    proc = subprocess.Popen([*PIPELINE, "run", "plan"], cwd=ws2d.path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    wait_for(lambda: len(_partial_chunks(ws2d)) >= 3)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal sends to the whole foreground group
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert _partial_chunks(ws2d)
    out = ws2d.cli("run", "plan", check=True)
    assert "resuming" in out.stderr
