"""The runner through the CLI: lock file, status, skipping, forcing, the run-cache,
diffs, imports, the workspace lock and killed stages.  Real files, real subprocesses."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import yaml

from conftest import PIPELINE, TINY_2D, procs_in, wait_for
from pipeline import paths
from pipeline.hashing import Hasher

DATASET = ["sample", "plan", "filter", "smooth", "midpoints"]


def lock(ws):
    return yaml.safe_load(ws.file("dvc.lock").read_text())


def test_lock_file_is_dvcs_format(ws2d):
    ws2d.cli("run", "midpoints", check=True)
    doc = lock(ws2d)
    assert doc["schema"] == "2.0" and list(doc["stages"]) == DATASET
    plan = doc["stages"]["plan"]
    assert list(plan) == ["cmd", "deps", "params", "outs"]
    assert plan["cmd"] == "python -m stages.plan"
    dep_paths = [d["path"] for d in plan["deps"]]
    assert dep_paths == sorted(dep_paths) and "data/endpoints.parquet" in dep_paths
    for d in plan["deps"] + plan["outs"]:
        assert set(d) == {"path", "hash", "md5", "size"} and d["hash"] == "md5"
    assert plan["params"]["params.yaml"]["plan"]["restarts"] == 2
    assert plan["params"]["params.yaml"]["seed"] == 11
    import hashlib
    raw = ws2d.file(paths.PATHS_RAW).read_bytes()
    out = {o["path"]: o for o in plan["outs"]}[paths.PATHS_RAW]
    assert out["md5"] == hashlib.md5(raw).hexdigest() and out["size"] == len(raw)


def test_directory_hash_as_dvc_computes_it(tmp_path):
    import hashlib
    (tmp_path / "d" / "sub").mkdir(parents=True)
    (tmp_path / "d" / "b.txt").write_text("bee")
    (tmp_path / "d" / "sub" / "a.txt").write_text("a")
    info = Hasher(tmp_path).path("d")
    entries = sorted([{"md5": hashlib.md5(b"bee").hexdigest(), "relpath": "b.txt"},
                      {"md5": hashlib.md5(b"a").hexdigest(), "relpath": "sub/a.txt"}],
                     key=lambda e: e["relpath"])
    assert info.md5 == hashlib.md5(json.dumps(entries, sort_keys=True).encode()).hexdigest() + ".dir"
    assert info.size == 4 and info.nfiles == 2


def test_up_to_date_stages_are_skipped_and_force_reruns(ws2d):
    ws2d.cli("run", "midpoints", check=True)
    assert ws2d.cli("status").stdout.splitlines()[0] == "train:"
    out = ws2d.cli("run", "midpoints", check=True).stdout
    assert all(f"Stage '{s}' is up to date, skipping" in out for s in DATASET)
    out = ws2d.cli("run", "filter", "--single", "--force", check=True).stdout
    assert "Running stage 'filter' (forced)" in out and "sample" not in out
    out = ws2d.cli("run", "midpoints", "--dry", check=True).stdout
    assert "would run" not in out


def test_status_says_why(ws2d):
    ws2d.cli("run", "midpoints", check=True)
    params = yaml.safe_load(ws2d.file("params.yaml").read_text())
    params["filter"]["max_std"] = 1.5
    ws2d.file("params.yaml").write_text(yaml.safe_dump(params))
    ws2d.file(paths.PATHS_SMOOTH).unlink()
    ws2d.file(paths.ENDPOINTS).write_bytes(ws2d.file(paths.ENDPOINTS).read_bytes() + b"x")
    out = ws2d.cli("status").stdout
    assert "filter:\n    param filter.max_std changed: 2.0 -> 1.5" in out
    assert "smooth:\n    output missing: data/paths_smooth.parquet" in out
    assert "sample:\n    output modified: data/endpoints.parquet" in out
    assert "plan:\n    dependency modified: data/endpoints.parquet" in out
    dvc = yaml.safe_load(ws2d.file("dvc.yaml").read_text())
    dvc["stages"]["midpoints"]["cmd"] = "python -m stages.midpoints  # v2"
    ws2d.file("dvc.yaml").write_text(yaml.safe_dump(dvc, sort_keys=False))
    out = ws2d.cli("status").stdout
    assert "command changed" in out
    out = ws2d.cli("run", "midpoints", "--dry", check=True).stdout
    assert "would run stage 'sample'" in out and "would run stage 'filter'" in out


def test_hash_cache_skips_unchanged_files(ws2d):
    ws2d.cli("run", "sample", check=True)
    from pipeline.dag import load_dag
    from pipeline.runner import status

    import time

    from pipeline.hashing import RACY_NS

    d = load_dag(ws2d.path)
    # a file changed within the racy window is rehashed on purpose; wait it out so that the
    # status below records the hash (a loaded machine can run it within 0.1 s of the write)
    time.sleep(RACY_NS / 1e9 + 0.05)
    status(d)
    h = Hasher(ws2d.path)
    h.path(paths.ENDPOINTS)
    assert h.computed == 0  # known inode, mtime and size: no rehash
    ws2d.file(paths.ENDPOINTS).write_bytes(ws2d.file(paths.ENDPOINTS).read_bytes())
    os.utime(ws2d.file(paths.ENDPOINTS), ns=(1, 1))
    h = Hasher(ws2d.path)
    h.path(paths.ENDPOINTS)
    assert h.computed == 1


def test_obstacle_edit_then_revert_restores_from_the_run_cache(ws2d):
    ws2d.cli("run", "midpoints", check=True)
    before = {p: ws2d.file(p).read_bytes() for p in (paths.PATHS_RAW, paths.MIDPOINTS)}
    env_file = ws2d.file("data/envs/tiny2d.yaml")
    original = env_file.read_text()
    moved = yaml.safe_load(original)
    moved["obstacles"][0]["box"]["high"] = [0.25, 0.2]
    env_file.write_text(yaml.safe_dump(moved))
    out = ws2d.cli("status").stdout
    assert all(f"{s}:\n    dependency modified: data/envs/tiny2d.yaml" in out for s in DATASET)
    out = ws2d.cli("run", "midpoints", check=True).stdout
    assert out.count("Running stage") == 5
    assert ws2d.file(paths.MIDPOINTS).read_bytes() != before[paths.MIDPOINTS]
    env_file.write_text(original)
    t0 = time.monotonic()
    out = ws2d.cli("run", "midpoints", check=True).stdout
    assert time.monotonic() - t0 < 10
    assert out.count("restored from the run-cache") == 5 and "Running stage" not in out
    assert {p: ws2d.file(p).read_bytes() for p in before} == before
    assert ws2d.cli("status").stdout.startswith("train:")
    diff = ws2d.cli("diff", "run:1", "run:2", check=True).stdout
    assert "modified  data/paths_raw.parquet" in diff and "path length: mean" in diff
    assert "N1 midpoints" in diff
    same = ws2d.cli("diff", "run:1", "workspace", check=True).stdout
    assert "artefacts: unchanged" in same


def test_diff_of_params_metrics_and_two_files(finished, tmp_path):
    ws2d = finished.copy_to(tmp_path / "copy")  # after one `run all`
    keep = tmp_path / "old.parquet"
    keep.write_bytes(ws2d.file(paths.PATHS_SMOOTH).read_bytes())
    params = yaml.safe_load(ws2d.file("params.yaml").read_text())
    params["plan"]["restarts"] = 3
    ws2d.file("params.yaml").write_text(yaml.safe_dump(params))
    ws2d.cli("run", "all", check=True)
    out = ws2d.cli("diff", check=True).stdout
    assert "plan.restarts: 2 -> 3" in out
    assert "modified  metrics/evaluate.json" in out and "collision_free_rate" in out
    out = ws2d.cli("diff", str(keep), paths.PATHS_SMOOTH, check=True).stdout
    assert "rows: 40 -> 40" in out and "path length: mean" in out
    for spec in ("run:99", "run:0", "nosuchrev"):  # bad command-line input: exit 2
        bad = ws2d.cli("diff", spec)
        assert bad.returncode == 2 and "Traceback" not in bad.stderr, (spec, bad.stderr)
        if spec == "run:99":
            assert "no recorded run 'run:99'" in bad.stderr
    # a run that fails after some stages ran is a version of its own: dvc.lock holds them
    hist = sorted(ws2d.file(".pipeline/history").glob("*.lock"))
    params["filter"]["max_std"] = 2.5
    params["train"]["batch_size"] = 10_000  # the train stage refuses it, after filter..midpoints
    ws2d.file("params.yaml").write_text(yaml.safe_dump(params))
    failed = ws2d.cli("run", "all")
    assert failed.returncode != 0 and "train.batch_size" in failed.stderr
    after = sorted(ws2d.file(".pipeline/history").glob("*.lock"))
    assert len(after) == len(hist) + 1
    head, body = after[-1].read_text().split("\n", 1)
    assert '"stopped": true' in head and body == ws2d.file("dvc.lock").read_text()
    out = ws2d.cli("diff", check=True).stdout  # the run before the latest against the workspace
    assert "filter.max_std: 2.0 -> 2.5" in out and "plan.restarts" not in out, out
    out = ws2d.cli("diff", "run:-1", "workspace", check=True).stdout
    assert "train.batch_size" in out and "filter.max_std" not in out, out


def test_import_shared_smoothed_paths(finished, tmp_path):
    """The smooth stage's dataset imports alone: its restart store is only its own."""
    shared = tmp_path / "smooth.parquet"
    shared.write_bytes(finished.file(paths.PATHS_SMOOTH).read_bytes())
    from conftest import make_workspace
    (tmp_path / "other").mkdir()
    other = make_workspace(tmp_path / "other")
    other.write_params(other.write_env(TINY_2D))
    assert "as the output of stage 'smooth'" in other.cli("import", str(shared), check=True).stdout
    out = other.cli("run", "midpoints", check=True).stdout
    assert "Running stage 'plan'" not in out and "Running stage 'midpoints'" in out
    assert other.file(paths.MIDPOINTS).read_bytes() == finished.file(paths.MIDPOINTS).read_bytes()


def test_import_a_shared_dataset(finished, tmp_path):
    shared = tmp_path / "shared.parquet"  # a dataset someone made with TINY_2D's params
    shared.write_bytes(finished.file(paths.MIDPOINTS).read_bytes())
    from conftest import make_workspace
    (tmp_path / "other").mkdir()
    other = make_workspace(tmp_path / "other")
    other.write_params(other.write_env(TINY_2D))
    out = other.cli("import", str(shared), check=True).stdout
    assert "as the output of stage 'midpoints'" in out
    out = other.cli("run", "all", check=True).stdout
    assert "Running stage 'plan'" not in out and "Running stage 'train'" in out
    assert "Stage 'midpoints' uses the imported" in out
    assert other.cli("status").stdout.strip() == "Data and pipelines are up to date."
    # the import is kept in the cache: deleted, it comes back, and nothing is planned
    other.file(paths.MIDPOINTS).unlink()
    st = other.cli("status")
    assert st.returncode == 1 and "the imported data/midpoints.parquet is missing; `pipeline run` " \
        "restores it from the cache" in st.stdout
    out = other.cli("run", "all", check=True).stdout
    assert "Running stage" not in out and "Stage 'midpoints' uses the imported" in out
    assert other.file(paths.MIDPOINTS).read_bytes() == shared.read_bytes()
    # an environment edit: status flags the imported stage, run refuses at once, one command out
    env_rel = "data/envs/tiny2d.yaml"
    doc = yaml.safe_load(other.file(env_rel).read_text())
    doc["obstacles"][2]["sphere"]["radius"] = 0.13
    other.file(env_rel).write_text(yaml.safe_dump(doc))
    st = other.cli("status")
    escape = "`pipeline run midpoints --force` drops the import"
    assert st.returncode == 1 and "midpoints:" in st.stdout and escape in st.stdout, st.stdout
    assert "made for environment 'tiny2d'" in st.stdout
    bad = other.cli("run", "all")
    assert bad.returncode == 6 and escape in bad.stderr and "Running stage" not in bad.stdout
    out = other.cli("run", "midpoints", "--force", check=True).stdout
    assert "Dropped the imported dataset of stage 'midpoints'" in out and "Running stage 'plan'" in out
    # a dataset of another environment is refused, naming both
    moved = dict(TINY_2D, name="elsewhere")
    other.write_params(other.write_env(moved))
    bad = other.cli("import", str(shared))
    assert bad.returncode == 6 and "made for environment 'tiny2d'" in bad.stderr
    assert "active one is 'elsewhere'" in bad.stderr


def test_second_run_refuses_while_the_first_holds_the_workspace(ws2d):
    ws2d.write_params("data/envs/tiny2d.yaml", sample={"n_pairs": 400}, plan={"restarts": 4})
    first = subprocess.Popen([*PIPELINE, "run", "plan"], cwd=ws2d.path, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    wait_for(lambda: ws2d.file(".pipeline/run.lock").exists(), timeout=30)
    time.sleep(0.5)
    second = ws2d.cli("run", "plan")
    first.communicate(timeout=300)
    assert first.returncode == 0
    assert second.returncode == 9 and "another `pipeline run`" in second.stderr
    assert "wait for it to finish" in second.stderr


def test_sigkill_mid_stage_leaves_it_stale_and_the_next_run_completes(ws2d):
    ws2d.write_params("data/envs/tiny2d.yaml", sample={"n_pairs": 600}, plan={"restarts": 4})
    ws2d.cli("run", "sample", check=True)
    proc = subprocess.Popen([*PIPELINE, "run", "midpoints"], cwd=ws2d.path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    assert wait_for(lambda: any(p.name.startswith(".paths_raw") for p in ws2d.file("data").iterdir()))
    os.killpg(proc.pid, signal.SIGKILL)  # the runner, the stage and its workers at once
    proc.wait()
    assert not ws2d.file(paths.PATHS_RAW).exists()  # no half-written file under the final name
    out = ws2d.cli("status").stdout
    assert "plan:\n    never run" in out and "sample" not in out
    done = ws2d.cli("run", "midpoints", check=True).stdout  # the dead run's lock does not block
    assert "Running stage 'plan'" in done
    assert ws2d.cli("status").stdout.startswith("train:")


def test_a_corrupted_output_is_restored_from_the_cache(ws2d):
    ws2d.cli("run", "plan", check=True)
    good = ws2d.file(paths.PATHS_RAW).read_bytes()
    ws2d.file(paths.PATHS_RAW).write_bytes(b"PAR1 truncated")
    assert "output modified: data/paths_raw.parquet" in ws2d.cli("status").stdout
    out = ws2d.cli("run", "plan", check=True).stdout
    assert "Stage 'plan' restored from the run-cache" in out
    assert ws2d.file(paths.PATHS_RAW).read_bytes() == good


def test_failed_stage_stops_the_run_and_skips_its_dependents(ws2d):
    ws2d.cli("run", "plan", check=True)
    dvc = yaml.safe_load(ws2d.file("dvc.yaml").read_text())
    dvc["stages"]["filter"]["cmd"] = "python -m stages.filter && exit 1"
    ws2d.file("dvc.yaml").write_text(yaml.safe_dump(dvc, sort_keys=False))
    out = ws2d.cli("run", "midpoints")
    assert out.returncode == 8
    assert "stage 'filter' failed (exit code 1)" in out.stderr
    assert "Skipped stage 'smooth': an upstream stage failed" in out.stdout
    stages = lock(ws2d)["stages"]
    assert "plan" in stages and "filter" not in stages  # finished stages keep their entries
    assert "filter:\n    never run" in ws2d.cli("status").stdout


def test_dag_command(ws2d):
    text = ws2d.cli("dag", check=True).stdout
    assert "evaluate  <- midpoints, train" in text
    mer = ws2d.cli("dag", "--mermaid", check=True).stdout
    assert mer.startswith("flowchart TD") and "    plan --> filter" in mer


TOY_STAGE = '''
import json, os, sys, time
from toy_slow_{name} import IMPORTED_AT  # a slow import (torch, for the train stage)


def main():
    started = time.time()
    if {fail}:
        sys.exit(1)
    time.sleep({work_s})
    doc = {{"imported_at": IMPORTED_AT, "started_at": started, "finished_at": time.time(),
           "launched": b"pipeline.launch" in open("/proc/self/cmdline", "rb").read(), "name": __name__, "argv0": sys.argv[0],
           "pid": os.getpid()}}
    with open("{out}", "w") as fh:
        json.dump(doc, fh)


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:  # as every stage does (pipeline.stage_main)
        sys.exit(130)
'''


def _toy_dag(ws, fail_a=False):
    """Four stages in a chain: toy_a (a quick import, 2 s of work), toy_b (importing a
    module that takes 1.5 s, as the train stage's torch does), toy_c, whose cmd is not a
    plain `python -m MODULE` (a comment follows it), and toy_d, a script with its work at
    its top level."""
    for name, import_s, work_s, fail in (("a", 0, 2.0, fail_a), ("b", 1.5, 0, False),
                                         ("c", 0, 0, False)):
        ws.file(f"toy_slow_{name}.py").write_text(
            f"import time\nIMPORTED_AT = time.time()\ntime.sleep({import_s})\n")
        ws.file(f"toy_{name}.py").write_text(TOY_STAGE.format(name=name, work_s=work_s,
                                                               fail=fail, out=f"{name}.json"))
    # toy_d does its work at its top level, as many scripts do: importing it early would
    # run it before c has finished
    ws.file("toy_d.py").write_text(
        "import json, sys, time\n"
        "started = time.time()\n"
        "c = json.load(open('c.json'))\n"
        "json.dump({'started_at': started, 'saw_c_finished_at': c['finished_at'],\n"
        "           'launched': b'pipeline.launch' in open('/proc/self/cmdline', 'rb').read()},\n"
        "          open('d.json', 'w'))\n")
    dvc = {"stages": {
        "a": {"cmd": "python -m toy_a", "outs": ["a.json"]},
        "b": {"cmd": "python -m toy_b", "deps": ["a.json"], "outs": ["b.json"]},
        "c": {"cmd": "python -m toy_c  # run by the shell", "deps": ["b.json"], "outs": ["c.json"]},
        "d": {"cmd": "python -m toy_d", "deps": ["c.json"], "outs": ["d.json"]}}}
    ws.file("dvc.yaml").write_text(yaml.safe_dump(dvc, sort_keys=False))


def _launchers_left(ws, stage: bytes = b"toy_") -> list[int]:
    """The interpreters started ahead (pipeline.launch) for this workspace's stages."""
    return procs_in(ws.path, b"pipeline.launch", stage)


def test_the_next_stage_imports_while_the_stage_before_it_runs(ws2d):
    _toy_dag(ws2d)
    out = ws2d.cli("run", "all", check=True).stdout
    a, b, c = (json.loads(ws2d.file(f"{n}.json").read_text()) for n in "abc")
    # b's interpreter was started when a started, and had imported its module (1.5 s)
    # before a finished its 2 s of work; it ran only after a finished, as __main__
    assert b["launched"] and b["name"] == "__main__" and b["argv0"].endswith("toy_b.py")
    assert b["imported_at"] < a["finished_at"] <= b["started_at"]
    assert b["started_at"] - b["imported_at"] > 0.3  # it waited for its turn
    assert not a["launched"] and a["name"] == "__main__"  # the first stage starts as always
    assert not c["launched"] and c["argv0"].endswith("toy_c.py")  # not `python -m M`: a shell
    assert c["started_at"] >= b["finished_at"]
    d = json.loads(ws2d.file("d.json").read_text())
    assert not d["launched"] and d["started_at"] >= c["finished_at"]  # a script: as written
    assert "Stage 'b' done in" in out and not _launchers_left(ws2d)
    # the same run without it: the same files, each stage started as its cmd says
    for n in "abcd":
        ws2d.file(f"{n}.json").unlink()
    ws2d.cli("run", "all", check=True, env={"PIPELINE_AHEAD": "0"})
    assert not json.loads(ws2d.file("b.json").read_text())["launched"]


def test_a_failed_stage_ends_the_next_stages_waiting_interpreter(ws2d):
    _toy_dag(ws2d, fail_a=True)
    out = ws2d.cli("run", "all")
    assert out.returncode == 8 and "stage 'a' failed (exit code 1)" in out.stderr
    assert "Skipped stage 'b': an upstream stage failed" in out.stdout
    assert "Traceback" not in out.stderr
    assert not ws2d.file("b.json").exists() and not _launchers_left(ws2d)


def test_ctrl_c_while_the_next_stage_waits_gives_one_line_and_no_traceback(ws2d):
    _toy_dag(ws2d)
    proc = subprocess.Popen([*PIPELINE, "run", "all"], cwd=ws2d.path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    # b's interpreter is waiting once its module is imported: a's 2 s of work leave time
    assert wait_for(lambda: _launchers_left(ws2d, b"toy_b"), timeout=30)
    time.sleep(1.6)
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (out, err)
    assert "Traceback" not in err and "interrupted" in err
    assert not ws2d.file("b.json").exists() and not _launchers_left(ws2d)


def test_the_waiting_interpreter_loads_the_kernels_an_earlier_run_compiled(ws2d, finished):
    """pipeline.launch loads, while it waits, the numba kernels that the session's finished
    run compiled (in the folder that every copy of this code shares, as a checkout finds
    them after a first run): from the cache, for this CPU, with nothing compiled; and it
    stops as soon as told to."""
    code = """
import json
import stages.midpoints  # noqa: F401  (imports pipeline.fastpath at module level)
from numba.core.dispatcher import Dispatcher
from pipeline import fastpath, launch
told = launch.load_kernels(lambda: True)
n = launch.load_kernels(lambda: False)
again = launch.load_kernels(lambda: False)
kernels = [d for d in vars(fastpath).values() if isinstance(d, Dispatcher)]
print(json.dumps({"told": told, "n": n, "again": again,
                  "overloads": sum(len(d.overloads) for d in kernels),
                  "hits": sum(sum(d._cache_hits.values()) for d in kernels),
                  "misses": sum(sum(d._cache_misses.values()) for d in kernels)}))
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=ws2d.path, capture_output=True,
                         text=True, check=True, timeout=300)
    doc = json.loads(out.stdout.splitlines()[-1])
    assert doc["told"] == 0 and doc["again"] == 0  # stopped at once; nothing loaded twice
    assert doc["n"] > 0 and doc["overloads"] == doc["n"] == doc["hits"]
    assert doc["misses"] == 0  # every one from the cache: nothing compiled while waiting


def test_only_a_module_whose_import_runs_definitions_is_started_early(tmp_path):
    from conftest import ROOT
    from pipeline.codedeps import defines_only, module_only, stage_module

    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    for name, body in dvc["stages"].items():  # every shipped stage qualifies
        assert module_only(body["cmd"]) is not None, name
        assert defines_only(ROOT / stage_module(body["cmd"])), name
    assert module_only("python -m stages.plan") == "stages.plan"
    for cmd in ("python -m stages.plan --fast", "python stages/plan.py", "python -m ../x",
                "python -m", "bash -m stages.plan"):  # run as written
        assert module_only(cmd) is None, cmd
    cases = {
        '"""doc"""\nimport os\nfrom x import y\nN = 8\nT: int = 2 * N\n'
        'def f():\n    os.remove("a")\nclass C:\n    pass\n'
        'if __name__ == "__main__":\n    f()\n': True,
        'import os\nos.remove("a")\n': False,  # work at the top level
        'DATA = open("a").read()\n': False,  # an assignment that calls
        'for i in range(3):\n    pass\n': False,
        'if True:\n    main()\n': False,
        'if __name__ != "__main__":\n    main()\n': False,
        'with open("a") as fh:\n    pass\n': False,
        'if __name__ == "__main__":\n    main()\nelse:\n    work()\n': False,  # runs on import
        'def broken(:\n': False,  # a syntax error: run as written, which reports it
    }
    for i, (src, early) in enumerate(cases.items()):
        (tmp_path / f"m{i}.py").write_text(src)
        assert defines_only(tmp_path / f"m{i}.py") is early, src
    assert not defines_only(tmp_path / "nosuch.py")


def test_a_run_started_with_ctrl_c_ignored_keeps_ignoring_it_in_every_stage(ws2d):
    """`pipeline run all &` from a script ignores SIGINT: so does every stage, as the shell
    that runs a cmd leaves it ignored, the interpreters started ahead included."""
    _toy_dag(ws2d)
    proc = subprocess.Popen([*PIPELINE, "run", "all"], cwd=ws2d.path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert wait_for(lambda: _launchers_left(ws2d, b"toy_b"), timeout=30)
    time.sleep(1.6)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, (out, err)
    assert json.loads(ws2d.file("b.json").read_text())["launched"]
    assert ws2d.file("d.json").exists() and not _launchers_left(ws2d)


def test_a_stage_that_succeeded_ends_as_a_normal_exit_would_less_the_teardown(tmp_path):
    """pipeline.stage_main.finish: the threads that are not daemons finish (a thread pool
    left without shutdown is shut down by threading's own exit hook, not waited on for
    ever), the atexit handlers run after them, tempfile's clean-up and the fork server's
    (multiprocessing's folder for it) too, output not yet flushed comes out, and the exit
    code is the one given."""
    from conftest import ROOT

    marks, tmp = tmp_path / "marks", tmp_path / "tmp"
    script = f'''
import atexit, multiprocessing, sys, tempfile, threading, time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
sys.path.insert(0, {str(ROOT)!r})
from pipeline.stage_main import finish
marks = Path({str(marks)!r})

def late():
    time.sleep(0.5)
    with open(marks, "a") as fh:
        fh.write("thread\\n")

def handler():
    with open(marks, "a") as fh:
        fh.write("atexit\\n")

def child():
    pass

if __name__ == "__main__":
    if sys.argv[2:] != ["no-child"]:  # (under cProfile, __main__ is not this file)
        ctx = multiprocessing.get_context("forkserver")
        proc = ctx.Process(target=child)
        proc.start()
        proc.join()
    threading.Thread(target=late).start()
    pool = ThreadPoolExecutor(2)
    pool.submit(lambda: None).result()  # its idle threads wait on their queue
    atexit.register(handler)
    kept = tempfile.TemporaryDirectory()
    assert list(Path(tempfile.gettempdir()).iterdir())  # kept, and the server's folder
    if sys.stdout is not None:  # None where descriptor 1 was closed at start
        sys.stdout.write("no newline yet")
    finish(int(sys.argv[1]))
    print("never")
'''
    (tmp_path / "s.py").write_text(script)
    tmp.mkdir()

    def run(*python_args, **kw):
        """The script run anew; then both marks are there: threads joined, then atexit."""
        marks.unlink(missing_ok=True)
        out = subprocess.run([sys.executable, *python_args], capture_output=True, text=True,
                             timeout=60, env=dict(os.environ, TMPDIR=str(tmp)), **kw)
        assert marks.read_text() == "thread\natexit\n", out
        return out

    for code in (0, 3):
        out = run(str(tmp_path / "s.py"), str(code))
        assert out.returncode == code, out
        assert out.stdout == "no newline yet", out.stdout
        assert list(tmp.iterdir()) == []  # tempfile's and the fork server's folders removed
    # stdout closed at start (`>&-`): skipped, as CPython skips it, not an AttributeError
    out = run(str(tmp_path / "s.py"), "0", preexec_fn=lambda: os.close(1))
    assert out.returncode == 0 and "Traceback" not in out.stderr, out
    # under a profiler the normal exit runs, so that it writes its results
    prof = tmp_path / "s.prof"
    out = run("-m", "cProfile", "-o", str(prof), str(tmp_path / "s.py"), "0", "no-child")
    assert out.returncode == 0 and prof.stat().st_size > 0, out


def test_reported_lengths_keep_three_significant_digits_at_any_scale():
    """`pipeline diff` and the smooth stage's line print lengths with 4 (3) decimals, more
    where that would leave fewer than 3 significant digits (an environment in micrometres)."""
    import numpy as np

    from pipeline.diff import _point
    from pipeline.progress import fixed

    assert fixed(2.3244, 4) == "2.3244" and fixed(2324.3871, 4) == "2324.3871"
    assert fixed(0.0269, 4) == "0.0269" and fixed(-0.0269, 4) == "-0.0269"
    assert fixed(0.002328, 4) == "0.00233" and fixed(0.002328, 3) == "0.00233"
    assert fixed(0.0, 3) == "0.000" and fixed(float("nan"), 4) == "nan"
    assert _point(np.array([0.2821, 0.2814])) == "[0.2821, 0.2814]"
    assert _point(np.array([0.00028, 0.0003])) == "[0.000280, 0.000300]"
    assert _point(np.array([np.nan, 0.5])) == "[nan, 0.5000]"  # no crash on a damaged table
