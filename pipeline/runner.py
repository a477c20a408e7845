"""Execute the stages of dvc.yaml.

Planning (which stages, in which order) lives in :mod:`pipeline.dag`; this
module runs them: each stage's ``cmd`` in a shell at the project root, as DVC
does, with ``python`` resolving to this interpreter.  The first failure stops
the run and skips everything after it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .dag import Dag, plan_order
from .errors import StageFailed


@dataclass
class StageResult:
    name: str
    status: str  # ran | skipped | failed | dry
    seconds: float = 0.0
    detail: str = ""


def _stage_env() -> dict:
    env = dict(os.environ)
    bindir = str(Path(sys.executable).parent)
    env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    env["PYTHONPATH"] = str(Path.cwd()) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def run_stage_cmd(dag: Dag, name: str, verbose: bool = False) -> float:
    """Run one stage's command; raise StageFailed on a non-zero exit."""
    st = dag.stages[name]
    env = _stage_env()
    if verbose:
        env["PIPELINE_VERBOSE"] = "1"
    t0 = time.monotonic()
    proc = subprocess.Popen(st.cmd, shell=True, cwd=dag.root, env=env)
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        raise
    if rc != 0:
        how = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
        raise StageFailed(f"stage '{name}' failed ({how}); its outputs were not updated. "
                          f"Fix the problem above and rerun `pipeline run {name}`.")
    return time.monotonic() - t0


def run(dag: Dag, target: str | None = "all", *, downstream=False, single=False, dry=False,
        verbose=False, echo=print) -> list[StageResult]:
    names = plan_order(dag, target, downstream=downstream, single=single)
    results: list[StageResult] = []
    for i, name in enumerate(names):
        if dry:
            echo(f"would run stage '{name}': {dag.stages[name].cmd}")
            results.append(StageResult(name, "dry"))
            continue
        echo(f"Running stage '{name}': {dag.stages[name].cmd}")
        try:
            secs = run_stage_cmd(dag, name, verbose)
        except StageFailed as exc:
            results.append(StageResult(name, "failed", detail=str(exc)))
            for rest in names[i + 1:]:
                echo(f"Skipped stage '{rest}': an upstream stage failed")
                results.append(StageResult(rest, "skipped", detail="upstream failed"))
            raise
        echo(f"Stage '{name}' done in {secs:.1f} s")
        results.append(StageResult(name, "ran", secs))
    return results
