"""The CLI that scripts rely on: --json on status, diff, inspect and dag; --version; -q;
`pipeline status` exits 1 when anything is stale; the README's dag example is the real output."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import yaml
from conftest import PIPELINE, ROOT

STAGES = ["sample", "plan", "filter", "smooth", "midpoints", "train", "evaluate"]


def test_version():
    proc = subprocess.run([*PIPELINE, "--version"], capture_output=True, text=True, check=True)
    from importlib.metadata import version

    assert proc.stdout.strip() == f"pipeline {version('lmln-pipeline')}"


def test_json_outputs_quiet_runs_and_the_status_exit_code(ws2d):
    proc = ws2d.cli("-q", "run", "sample")
    assert proc.returncode == 0 and proc.stdout == "" and proc.stderr == "", proc
    st = ws2d.cli("status")
    assert st.returncode == 1 and st.stdout.startswith("plan:")
    q = ws2d.cli("status", "-q")
    assert q.returncode == 1 and q.stdout == ""
    doc = json.loads(ws2d.cli("status", "--json").stdout)
    assert doc["up_to_date"] is False and "sample" not in doc["stale"]
    assert doc["stale"]["plan"] == ["never run (no entry in dvc.lock)"]

    ws2d.write_params("data/envs/tiny2d.yaml", sample={"n_pairs": 30})
    ws2d.cli("run", "sample", check=True)
    d = json.loads(ws2d.cli("diff", "--json", check=True).stdout)
    assert d["a"] == "run:-2" and d["b"] == "workspace"
    assert d["params"]["sample.n_pairs"] == {"old": 40, "new": 30}
    ep = d["artefacts"]["data/endpoints.parquet"]
    assert ep["change"] == "modified" and "rows: 40 -> 30 (-10)" in ep["details"]

    info = json.loads(ws2d.cli("inspect", "--json", "data/endpoints.parquet", check=True).stdout)
    assert info["rows"] == 30 and info["metadata"]["kind"] == "endpoints"
    assert info["metadata"]["params"]["n_pairs"] == 30
    assert [c["name"] for c in info["columns"]] == ["pair_id", "start", "goal"]

    g = json.loads(ws2d.cli("dag", "--json", check=True).stdout)
    assert g["order"] == STAGES and ["sample", "plan"] in g["edges"]
    assert g["stages"]["evaluate"]["upstream"] == ["midpoints", "train"]


def test_the_readme_dag_example_is_the_real_output():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"`pipeline dag` prints.*?```\n(.*?)```", readme, re.S).group(1)
    real = subprocess.run([sys.executable, "-m", "pipeline.cli", "dag"], cwd=ROOT, capture_output=True,
                          text=True, check=True).stdout
    assert block == real


def test_status_refuses_a_value_that_run_would_refuse(ws2d):
    """`pipeline status` as a CI gate: a params.yaml that `pipeline run` refuses (exit 4) is not
    "up to date", also where no stage lists the key (run:), and the error names the key."""
    ws2d.cli("run", "sample", check=True)
    good = ws2d.file("params.yaml").read_text()
    for section, key, bad in (("run", "max_pairs", -1), ("sample", "n_pairs", "many")):
        doc = yaml.safe_load(good)
        doc.setdefault(section, {})[key] = bad
        ws2d.file("params.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
        for args in (("status",), ("status", "--json"), ("status", "-q")):
            st = ws2d.cli(*args)
            assert st.returncode == 4, (args, st)
            assert f"key '{section}.{key}'" in st.stderr and "Traceback" not in st.stderr
            assert "up to date" not in st.stdout
        ran = ws2d.cli("run", "sample")
        assert ran.returncode == 4 and f"key '{section}.{key}'" in ran.stderr
    ws2d.file("params.yaml").write_text(good)
    st = ws2d.cli("status")  # valid again: only what is stale (sample ran, plan never did)
    assert st.returncode == 1 and st.stdout.startswith("plan:"), st


def test_status_refuses_an_environment_that_run_would_refuse(ws2d):
    """An environment file that does not load (malformed YAML, a box without its high
    corner: exit 3) or is missing (exit 3 too, naming params.yaml's `env:`, not dvc.yaml,
    whose dependency it is: a typo in the path is the user's to fix there) makes `pipeline status`
    exit as `pipeline run` does, with its message, before any list of stale stages, in every
    output mode."""
    ws2d.cli("run", "sample", check=True)
    env = ws2d.file(yaml.safe_load(ws2d.file("params.yaml").read_text())["env"])
    good = env.read_text()
    doc = yaml.safe_load(good)
    kind, shape = next(iter(doc["obstacles"][0].items()))
    no_size = {kind: dict(list(shape.items())[:1])}  # e.g. a box with its low corner only
    for bad, code, says in ((good + "obstacles: [[[\n", 3, "malformed YAML"),
                            (yaml.safe_dump({**doc, "obstacles": [no_size] + doc["obstacles"][1:]}),
                             3, env.name),
                            (None, 3, "file not found; 'env:' in params.yaml")):
        if bad is None:
            env.unlink()
        else:
            env.write_text(bad)
        ran = ws2d.cli("run", "plan")
        assert ran.returncode == code and says in ran.stderr, ran
        for args in (("status",), ("status", "--json"), ("status", "-q")):
            st = ws2d.cli(*args)
            assert st.returncode == code, (args, st)
            assert st.stderr == ran.stderr and "Traceback" not in st.stderr, (st.stderr, ran.stderr)
            assert st.stdout == "", st.stdout
        env.write_text(good)
    st = ws2d.cli("status")
    assert st.returncode == 1 and st.stdout.startswith("plan:"), st


def test_contradicting_options_are_refused(ws2d):
    """Options that cannot both hold are refused (exit 2), not one of them silently dropped."""
    out = ws2d.cli("run", "train", "--single", "--downstream")
    assert out.returncode == 2 and "contradict" in out.stderr and "Traceback" not in out.stderr
    assert not ws2d.file("dvc.lock").exists()  # nothing ran
    out = ws2d.cli("dag", "--mermaid", "--json")
    assert out.returncode == 2 and "choose one format" in out.stderr and out.stdout == ""
