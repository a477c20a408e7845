"""Shared fixtures: tiny problems and throw-away workspaces that look like a fresh clone."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
PIPELINE = [sys.executable, "-m", "pipeline.cli"]

TINY_2D = {
    "name": "tiny2d", "dimension": 2,
    "bounds": {"low": [-1.0, -1.0], "high": [1.0, 1.0]},
    "start_region": {"low": [-1.0, 0.5], "high": [-0.5, 1.0]},
    "goal_region": {"low": [0.5, -1.0], "high": [1.0, -0.5]},
    "inflation": 0.1,
    "obstacles": [
        {"box": {"low": [-0.6, -0.6], "high": [0.2, 0.2]}},
        {"box": {"low": [-0.05, 0.55], "high": [0.15, 1.0]}},
        {"sphere": {"center": [0.33, -0.3], "radius": 0.12}},
    ],
}
TINY_3D = {
    "name": "tiny3d", "dimension": 3,
    "bounds": {"low": [0.0, 0.0, 0.0], "high": [20.0, 20.0, 20.0]},
    "start_region": {"low": [0.0, 15.0, 15.0], "high": [5.0, 20.0, 20.0]},
    "goal_region": {"low": [15.0, 0.0, 0.0], "high": [20.0, 5.0, 5.0]},
    "inflation": 1.0,
    "obstacles": [
        {"box": {"low": [8.0, 6.0, 6.0], "high": [12.0, 14.0, 14.0]}},
        {"sphere": {"center": [4.0, 8.0, 8.0], "radius": 2.0}},
    ],
}

# small sizes: every stage runs in seconds
TINY_PARAMS = {
    "seed": 11,
    "sample": {"n_pairs": 40},
    "plan": {"restarts": 2, "chunk_size": 8, "max_checks": 5000},
    "midpoints": {"depth": 2},
    "train": {"n_test": 8, "max_epochs": 15, "batch_size": 8, "fit_rounds": 0},
    "run": {"max_pairs": 0, "max_hidden_units": 0},
    "evaluate": {"recall_repeats": 10, "plot_paths": 5},
    "resources": {"n_jobs": 2},
}


def deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


class Workspace:
    """A copy of the project's code, dvc.yaml and envs in a temp dir, with its own params."""

    def __init__(self, path: Path):
        self.path = path

    def write_env(self, doc: dict, name: str | None = None) -> str:
        rel = f"data/envs/{name or doc['name']}.yaml"
        (self.path / rel).parent.mkdir(parents=True, exist_ok=True)
        (self.path / rel).write_text(yaml.safe_dump(doc, sort_keys=False))
        return rel

    def write_params(self, env_rel: str, **over) -> dict:
        base = yaml.safe_load((ROOT / "params.yaml").read_text())
        doc = deep_merge(deep_merge(base, {"env": env_rel, **TINY_PARAMS}), over)
        (self.path / "params.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
        return doc

    def params(self):
        from pipeline.params import load_params

        return load_params(self.path / "params.yaml")

    def cli(self, *args, check=False, timeout=600, env=None):
        e = dict(os.environ)
        e.pop("PIPELINE_VERBOSE", None)
        e.update(env or {})
        proc = subprocess.run([*PIPELINE, *args], cwd=self.path, capture_output=True, text=True,
                              timeout=timeout, env=e)
        if check and proc.returncode != 0:
            raise AssertionError(f"pipeline {' '.join(args)} failed ({proc.returncode}):\n"
                                 f"{proc.stdout}\n{proc.stderr}")
        return proc

    def file(self, rel: str) -> Path:
        return self.path / rel


def wait_for(pred, timeout: float = 120, step: float = 0.02) -> bool:
    """Poll ``pred`` until it holds or ``timeout`` seconds pass."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return False


def procs_in(path: Path, *needles: bytes) -> list[int]:
    """Processes (other than us, not exited) whose working directory is inside ``path`` and
    whose command line holds every one of ``needles``: this workspace's runner, stages,
    workers and launchers, never another test's (the suite runs in two processes)."""
    found, me = [], os.getpid()
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != me:
            try:
                cwd = os.readlink(d / "cwd")
                state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if (state != "Z" and (cwd == str(path) or cwd.startswith(str(path) + "/"))
                    and all(n in cmd for n in needles)):
                found.append(int(d.name))
    return found


def make_workspace(tmp_path: Path) -> Workspace:
    """A fresh copy of the project in ``tmp_path/ws``.  Its numba kernels are the ones any
    copy of the same code compiled on this machine (pipeline.kernel_cache: a folder per
    version of pipeline/fastpath.py), as a user's second checkout finds them."""
    ws = tmp_path / "ws"
    ws.mkdir()
    for name in ("pipeline", "stages"):
        shutil.copytree(ROOT / name, ws / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "dvc.yaml", ws / "dvc.yaml")
    shutil.copytree(ROOT / "data" / "envs", ws / "data" / "envs")
    return Workspace(ws)


# -- one finished run per session ---------------------------------------------------------

_SESSION: dict = {}


@pytest.fixture(scope="session", autouse=True)
def _session_tmp(tmp_path_factory):
    _SESSION["factory"] = tmp_path_factory
    yield


class FinishedRun(Workspace):
    """A workspace after one complete `pipeline run all`; ``proc`` is that run.
    Shared: read it, or copy it with :meth:`copy_to` before changing anything."""

    proc: subprocess.CompletedProcess

    def copy_to(self, dst: Path) -> Workspace:
        shutil.copytree(self.path, dst, symlinks=True)
        return Workspace(dst)


def finished_run() -> FinishedRun:
    """The session's one `pipeline run all` on TINY_2D with TINY_PARAMS, made on first use
    (numba compiling the kernels where no run of this code on the machine has)."""
    if "finished" not in _SESSION:
        factory = _SESSION.get("factory")
        base = factory.mktemp("finished") if factory else Path(__import__("tempfile").mkdtemp())
        ws = make_workspace(base)
        ws.write_params(ws.write_env(TINY_2D))
        run = FinishedRun(ws.path)
        run.proc = ws.cli("run", "all", check=True)
        _SESSION["finished"] = run
    return _SESSION["finished"]


@pytest.fixture
def finished() -> FinishedRun:
    """The session's finished TINY_2D run (read-only: copy it before writing)."""
    return finished_run()


@pytest.fixture
def workspace(tmp_path) -> Workspace:
    return make_workspace(tmp_path)


@pytest.fixture
def ws2d(workspace) -> Workspace:
    rel = workspace.write_env(TINY_2D)
    workspace.write_params(rel)
    return workspace


@pytest.fixture
def ws3d(workspace) -> Workspace:
    rel = workspace.write_env(TINY_3D)
    workspace.write_params(rel)
    return workspace
