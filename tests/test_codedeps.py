"""Precise code dependencies: each stage lists exactly the project files it imports, an edit
of one stage's code leaves its upstream up to date, and the versioning engine imports no
planning or learning code."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from pipeline.codedeps import code_closure, imports_of, stage_module

ROOT = Path(__file__).resolve().parent.parent

# the versioning engine: DAG, lock, cache, hashing, runner, imports, diff, code deps
ENGINE = ["pipeline/dag.py", "pipeline/lockfile.py", "pipeline/cache.py", "pipeline/hashing.py",
          "pipeline/runner.py", "pipeline/imports.py", "pipeline/diff.py", "pipeline/codedeps.py"]
# the motion-planning and the learning domains
DOMAIN = {"pipeline/planning.py", "pipeline/smoothing.py", "pipeline/repair.py", "pipeline/worker.py",
          "pipeline/worker_preload.py", "pipeline/parallel.py", "pipeline/feasibility.py",
          "pipeline/sampling.py", "pipeline/filtering.py", "pipeline/dataset.py", "pipeline/nets.py",
          "pipeline/training.py", "pipeline/recall.py", "pipeline/evaluation.py", "pipeline/plots.py",
          "pipeline/mcap_export.py"}


def test_dvc_yaml_lists_exactly_the_code_each_stage_imports():
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    for name, body in stages.items():
        mod = stage_module(body["cmd"])
        assert mod == f"stages/{name}.py", f"stage {name}: cmd {body['cmd']!r} is not its module"
        listed = sorted(d for d in body["deps"] if d.endswith(".py"))
        real = code_closure(ROOT, mod)
        assert listed == real, (f"stage {name}: dvc.yaml lists {listed}, its module imports {real}; "
                                f"`python -m pipeline.codedeps` prints the list to paste")


def test_the_closure_follows_lazy_imports_and_module_names_in_strings(tmp_path):
    pkg = tmp_path / "pipeline"
    (tmp_path / "stages").mkdir()
    pkg.mkdir()
    (pkg / "a.py").write_text("def f():\n    from . import b\n")
    (pkg / "b.py").write_text("RUN = ['-m', 'pipeline.c']\n")
    (pkg / "c.py").write_text("from pipeline.d import x\n")
    (pkg / "d.py").write_text("x = 1\n")
    (pkg / "e.py").write_text("import numpy\n")
    (tmp_path / "stages" / "s.py").write_text("from pipeline import a\nimport os\n")
    assert code_closure(tmp_path, "stages/s.py") == [
        "pipeline/a.py", "pipeline/b.py", "pipeline/c.py", "pipeline/d.py", "stages/s.py"]
    assert imports_of(tmp_path, pkg / "e.py") == set()


def test_sample_and_plan_do_not_run_the_smoothing_code():
    for stage in ("sample", "plan", "filter"):
        code = set(code_closure(ROOT, f"stages/{stage}.py"))
        assert not code & {"pipeline/smoothing.py", "stages/smooth.py"}, stage


def test_the_versioning_engine_imports_no_planning_or_learning_code():
    for mod in ENGINE:
        reached = set(code_closure(ROOT, mod)) & DOMAIN
        assert not reached, f"{mod} imports {sorted(reached)}"
    # and at run time: importing the whole engine loads neither OMPL nor torch nor matplotlib
    names = ", ".join(m[:-3].replace("/", ".") for m in ENGINE)
    probe = (f"import sys, {names}\n"
             f"print(sorted(m for m in ('ompl', 'torch', 'matplotlib', 'pipeline.planning',"
             f" 'pipeline.nets') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT,
                         check=True).stdout.strip()
    assert out == "[]", out


def _stale(ws) -> dict:
    proc = ws.cli("status")
    stale, current = {}, None
    for line in proc.stdout.splitlines():
        if line and not line.startswith(" ") and line.endswith(":"):
            current = line[:-1]
            stale[current] = []
        elif current and line.strip():
            stale[current].append(line.strip())
    return stale


def test_editing_the_smoothing_code_leaves_sample_and_plan_up_to_date(ws2d):
    ws2d.cli("run", "smooth", check=True)
    assert set(_stale(ws2d)) == {"midpoints", "train", "evaluate"}  # never run
    for rel in ("stages/smooth.py", "pipeline/smoothing.py"):
        with open(ws2d.file(rel), "a") as fh:
            fh.write("\n# an edit\n")
    stale = _stale(ws2d)
    assert "sample" not in stale and "plan" not in stale and "filter" not in stale
    assert stale["smooth"] == ["dependency modified: pipeline/smoothing.py",
                               "dependency modified: stages/smooth.py"]
    out = ws2d.cli("run", "smooth", check=True).stdout
    assert "Stage 'sample' is up to date" in out and "Stage 'plan' is up to date" in out
    assert "Running stage 'smooth'" in out
