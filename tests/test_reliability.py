"""Reliability: every bad input gets a clear error and changes nothing; every fault loses
nothing.  Driven through the CLI as a user would, with real files and processes."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from conftest import PIPELINE, TINY_2D, make_workspace, wait_for
from pipeline import artifacts as art, paths
from pipeline.errors import ArtifactError

VOLATILE = {".pipeline/hashes.json", ".pipeline/run.lock"}


def snapshot(ws) -> dict:
    out = {}
    for p in sorted(ws.path.rglob("*")):
        rel = p.relative_to(ws.path).as_posix()
        if p.is_file() and rel not in VOLATILE and "__pycache__" not in rel:
            out[rel] = hashlib.md5(p.read_bytes()).hexdigest()
    return out


@pytest.fixture
def done(finished):
    """A tiny workspace after a complete `pipeline run all` (the session's), copied per test."""
    return finished.path


@pytest.fixture
def ws(done, tmp_path):
    dst = tmp_path / "ws"
    shutil.copytree(done, dst, symlinks=True)
    from conftest import Workspace
    return Workspace(dst)


def assert_clean_failure(proc, code, *needles):
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    err = proc.stderr.strip().splitlines()
    assert 1 <= len(err) <= 2, proc.stderr
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in proc.stderr, (n, proc.stderr)


# -- bad environment files ---------------------------------------------------------------

ENV_CASES = {
    "malformed yaml": ("name: [tiny2d\n", None, "malformed YAML"),
    "not yaml at all": (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", None, "not a text file"),
    "huge file": ("# " + "x" * (2 << 20) + "\n", None, "bytes"),
    "unknown key": (lambda d: d.update(speed=3), "speed", "unknown key"),
    "missing key": (lambda d: d.pop("bounds"), "bounds", "missing required key"),
    "wrong dimension": (lambda d: d["goal_region"].update(high=[1.0]), "goal_region.high",
                        "expected 2 numbers"),
    "low > high": (lambda d: d["bounds"].update(low=[2.0, -1.0]), "bounds", "greater than"),
    "region outside bounds": (lambda d: d["start_region"].update(low=[-1.5, 0.5]), "start_region",
                              "outside the bounds"),
    "start inside inflated obstacles": (
        lambda d: d["obstacles"].append({"box": {"low": [-1.0, 0.45], "high": [-0.45, 1.0]}}),
        "start_region", "inside inflated obstacles"),
    "goal inside inflated obstacles": (
        lambda d: d["obstacles"].append({"sphere": {"center": [0.75, -0.75], "radius": 0.5}}),
        "goal_region", "inside inflated obstacles"),
    "negative radius": (lambda d: d["obstacles"][2]["sphere"].update(radius=-1),
                        "obstacles[2].sphere.radius", ">= 0"),
    "negative inflation": (lambda d: d.update(inflation=-0.5), "inflation", ">= 0"),
    "nan": (lambda d: d.update(inflation=float("nan")), "inflation", "finite"),
    "infinity": (lambda d: d["obstacles"][0]["box"].update(low=[-float("inf"), 0]),
                 "obstacles[0].box.low[0]", "finite"),
}


@pytest.mark.parametrize("case", sorted(ENV_CASES))
def test_bad_environment_fails_cleanly_and_changes_nothing(ws, case):
    body, key, text = ENV_CASES[case]
    env_file = ws.file("data/envs/tiny2d.yaml")
    if callable(body):
        doc = copy.deepcopy(TINY_2D)
        body(doc)
        env_file.write_text(yaml.safe_dump(doc))
    elif isinstance(body, bytes):
        env_file.write_bytes(body)
    else:
        env_file.write_text(body)
    before = snapshot(ws)
    proc = ws.cli("run", "all")
    assert_clean_failure(proc, 3, "data/envs/tiny2d.yaml", text, *([f"key '{key}"] if key else []))
    assert snapshot(ws) == before


def test_empty_obstacle_list_is_accepted(ws):
    doc = copy.deepcopy(TINY_2D)
    doc["obstacles"] = []
    ws.file("data/envs/tiny2d.yaml").write_text(yaml.safe_dump(doc))
    proc = ws.cli("run", "sample", "--single", check=True)
    assert "error" not in proc.stderr.lower()


# -- bad params.yaml -----------------------------------------------------------------------

PARAM_CASES = {
    "wrong type": ({"sample": {"n_pairs": "many"}}, "sample.n_pairs", "expected an integer"),
    "n_pairs 0": ({"sample": {"n_pairs": 0}}, "sample.n_pairs", "must be >= 1"),
    "depth 0": ({"midpoints": {"depth": 0}}, "midpoints.depth", "must be >= 1"),
    "unknown planner": ({"plan": {"planner": "PRM"}}, "plan.planner", "choose from"),
    "unknown backend": ({"resources": {"backend": "slurm"}}, "resources.backend", "choose from"),
    "unknown key": ({"train": {"epochs": 5}}, "train.epochs", "unknown parameter"),
}


@pytest.mark.parametrize("case", sorted(PARAM_CASES))
def test_bad_params_fail_cleanly_and_change_nothing(ws, case):
    over, key, text = PARAM_CASES[case]
    ws.write_params("data/envs/tiny2d.yaml", **over)
    before = snapshot(ws)
    proc = ws.cli("run", "all")
    assert_clean_failure(proc, 4, "params.yaml", f"key '{key}'", text)
    assert snapshot(ws) == before


def test_batch_larger_than_the_data_fails_in_train_and_changes_nothing(ws):
    ws.write_params("data/envs/tiny2d.yaml", train={"batch_size": 5000})
    before = snapshot(ws)
    proc = ws.cli("run", "all")
    assert proc.returncode == 4 and "key 'train.batch_size'" in proc.stderr
    assert "larger than the" in proc.stderr and "Traceback" not in proc.stderr
    after = snapshot(ws)
    assert {k: v for k, v in after.items() if k != "params.yaml"} == \
        {k: v for k, v in before.items() if k != "params.yaml"}


# -- bad dvc.yaml ----------------------------------------------------------------------------

def _edit_dvc(ws, fn):
    doc = yaml.safe_load(ws.file("dvc.yaml").read_text())
    fn(doc["stages"])
    ws.file("dvc.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


DVC_CASES = {
    "cycle": (lambda s: s["sample"]["deps"].append("data/midpoints.parquet"),
              "cycle: sample -> midpoints"),
    "duplicate output": (lambda s: s["filter"]["outs"].append("data/paths_smooth.parquet"),
                         "stage 'smooth': output 'data/paths_smooth.parquet' is also an output of "
                         "stage 'filter'"),
    "missing dep": (lambda s: s["train"]["deps"].append("data/nowhere.parquet"),
                    "stage 'train': dependency 'data/nowhere.parquet' does not exist"),
    "unknown key": (lambda s: s["plan"].update(command="x"), "stage 'plan': unknown key 'command'"),
}


@pytest.mark.parametrize("case", sorted(DVC_CASES))
def test_bad_dvc_yaml_fails_cleanly_and_changes_nothing(ws, case):
    fn, text = DVC_CASES[case]
    _edit_dvc(ws, fn)
    before = snapshot(ws)
    for cmd in (("run", "all"), ("status",)):
        assert_clean_failure(ws.cli(*cmd), 5, "dvc.yaml", text)
    assert snapshot(ws) == before


def test_unknown_stage_and_option(ws):
    before = snapshot(ws)
    assert_clean_failure(ws.cli("run", "train2"), 2, "unknown stage 'train2'", "stages are:")
    proc = ws.cli("run", "all", "--fast")
    assert proc.returncode == 2 and "No such option" in proc.stderr
    assert snapshot(ws) == before


# -- bad artefacts ---------------------------------------------------------------------------

def test_inspect_reads_every_kind_of_artefact_and_names_what_it_does_not(ws, tmp_path):
    """The MCAP file and the weights are artefacts too: inspect summarises them (it used to
    call them corrupt Parquet files); a file of another kind gets exit 2 and what it reads."""
    mcap = json.loads(ws.cli("inspect", "--json", paths.EVAL_MCAP, check=True).stdout)
    topics = {c["topic"]: c["messages"] for c in mcap["channels"]}
    card = json.loads(ws.file(paths.MODEL_CARD).read_text())
    assert mcap["format"] == "mcap" and topics == {"/environment": 1,
                                                   "/paths": card["split"]["n_test"]}
    assert mcap["messages"] == sum(topics.values())
    st = json.loads(ws.cli("inspect", "--json", paths.MODEL_WEIGHTS, check=True).stdout)
    shapes = {t["name"]: t["shape"] for t in st["tensors"]}
    assert st["format"] == "safetensors" and shapes["layers.0.weight"][0] == card["networks"]
    assert "safetensors" in ws.cli("inspect", paths.MODEL_WEIGHTS, check=True).stdout
    assert_clean_failure(ws.cli("inspect", "params.yaml"), 2, "not a file that inspect reads")
    trunc = tmp_path / "trunc.mcap"
    trunc.write_bytes(ws.file(paths.EVAL_MCAP).read_bytes()[:200])
    assert_clean_failure(ws.cli("inspect", str(trunc)), 6, "trunc.mcap", "truncated or corrupted")


def test_truncated_and_foreign_parquet_files(ws, tmp_path):
    good = ws.file(paths.MIDPOINTS).read_bytes()
    trunc = tmp_path / "trunc.parquet"
    trunc.write_bytes(good[: len(good) // 2])
    before = snapshot(ws)
    assert_clean_failure(ws.cli("inspect", str(trunc)), 6, "trunc.parquet", "truncated or corrupted")
    assert_clean_failure(ws.cli("import", str(trunc)), 6, "trunc.parquet")
    # another schema version
    import pyarrow.parquet as pq
    t = pq.read_table(ws.file(paths.MIDPOINTS))
    meta = dict(t.schema.metadata)
    meta[b"lmln.schema_version"] = b"0"
    old = tmp_path / "old.parquet"
    pq.write_table(t.replace_schema_metadata(meta), old)
    assert_clean_failure(ws.cli("import", str(old)), 6, "schema version 0", "regenerate")
    # no lmln metadata at all
    plain = tmp_path / "plain.parquet"
    pq.write_table(t.replace_schema_metadata({}), plain)
    assert_clean_failure(ws.cli("import", str(plain)), 6, "not written by this pipeline")
    assert snapshot(ws) == before


def test_missing_model_and_mismatched_card(ws):
    card = json.loads(ws.file(paths.MODEL_CARD).read_text())
    card["weights_sha256"] = "0" * 64
    ws.file(paths.MODEL_CARD).write_text(json.dumps(card))
    assert_clean_failure(ws.cli("recall", "--start", "-0.8,0.8", "--goal", "0.8,-0.8"), 6,
                         "does not match", "weights.safetensors")
    ws.file(paths.MODEL_WEIGHTS).unlink()
    assert_clean_failure(ws.cli("recall", "--start", "-0.8,0.8", "--goal", "0.8,-0.8"), 6,
                         "weights.safetensors: not found", "pipeline run train")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_fuzzed_parquet_files_raise_artifact_error_and_write_nothing(done, tmp_path, data):
    good = (done / paths.PATHS_SMOOTH).read_bytes()
    blob = bytearray(good)
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(blob) - 1))
        blob[i] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        blob = blob[: data.draw(st.integers(0, len(blob)))]
    target = tmp_path / f"f{data.draw(st.integers(0, 10**9))}.parquet"
    target.write_bytes(bytes(blob))
    listing = sorted(p.name for p in tmp_path.iterdir())
    try:
        table, _ = art.read_table(target, "smooth_paths")
    except ArtifactError as exc:
        assert str(target) in str(exc)
    else:  # a mutation that changed nothing the reader checks: the data must be the original
        import pyarrow.parquet as pq
        import io
        assert table.equals(pq.read_table(io.BytesIO(good)))
    assert sorted(p.name for p in tmp_path.iterdir()) == listing


def test_a_damaged_footer_key_that_hides_the_arrow_schema_is_refused(done, tmp_path):
    """Parquet checksums pages, not the footer: with the ARROW:schema key's name damaged
    the columns read back as plain lists.  Found by the fuzz test above (one byte set to 0)."""
    blob = bytearray((done / paths.PATHS_SMOOTH).read_bytes())
    blob[blob.index(b"ARROW:schema")] = 0
    target = tmp_path / "damaged.parquet"
    target.write_bytes(bytes(blob))
    with pytest.raises(ArtifactError, match="footer is damaged"):
        art.read_table(target, "smooth_paths")


@pytest.mark.parametrize("fault", [KeyboardInterrupt, ValueError])
def test_a_fault_while_a_sink_commits_propagates_and_writes_nothing(tmp_path, fault):
    """A Ctrl-C (or any error that is no OSError) while the sink flushes its last rows was
    swallowed: the `with` went on as if the file were written, and a later read found it
    missing (seen as a plan chunk 'unreadable' after Ctrl-C).  The fault is injected at
    that one point; the writer is the real one."""
    import pyarrow as pa

    table = pa.table({"x": pa.array([1, 2, 3], pa.int64())})
    sink = art.ParquetSink(tmp_path / "out.parquet", table.schema, {})

    def fail(*_a, **_k):
        raise fault()

    sink._flush = fail
    with pytest.raises(fault):
        with sink:
            sink.write(table)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no file, no temporary


# -- faults ----------------------------------------------------------------------------------

DETERMINISTIC = [paths.ENDPOINTS, paths.PATHS_RAW, paths.PATHS_FILTERED, paths.PATHS_SMOOTH,
                 paths.MIDPOINTS, paths.MODEL_WEIGHTS, paths.MODEL_CARD, paths.EVAL_TABLE]


def test_sigkill_at_any_point_then_run_all_gives_the_same_results(done, tmp_path):
    reference = {p: hashlib.md5((done / p).read_bytes()).hexdigest() for p in DETERMINISTIC}
    ws = make_workspace(tmp_path)
    ws.write_params(ws.write_env(TINY_2D))
    for delay in (0.8, 3.0, 6.0, 11.0, 16.0):
        proc = subprocess.Popen([*PIPELINE, "run", "all", "--force"], cwd=ws.path,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                start_new_session=True)
        time.sleep(delay)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        status = ws.cli("status")
        assert status.returncode in (0, 1) and "Traceback" not in status.stderr  # 1: stale
        # truthful: a stage reported up to date has exactly the outputs its lock entry records
        lock = yaml.safe_load(ws.file("dvc.lock").read_text()) if ws.file("dvc.lock").exists() else None
        stale = {ln[:-1] for ln in status.stdout.splitlines() if ln.endswith(":") and not ln[0].isspace()}
        for name, entry in ((lock or {}).get("stages") or {}).items():
            if name not in stale:
                for out in entry["outs"]:
                    assert ws.file(out["path"]).exists(), (delay, name, out["path"])
    ws.cli("run", "all", check=True)
    assert ws.cli("status").stdout.strip() == "Data and pipelines are up to date."
    got = {p: hashlib.md5(ws.file(p).read_bytes()).hexdigest() for p in DETERMINISTIC}
    assert got == reference


def _forkserver_children(root_pid: int) -> list[int]:
    """Worker processes: children of the fork server under the process tree of root_pid."""
    procs = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            state, ppid = stat.rsplit(")", 1)[1].split()[:2]
            if state == "Z":  # exited, not yet reaped: a kill would do nothing
                continue
            procs[int(d.name)] = (int(ppid), cmd)
    tree, frontier = set(), [root_pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, (pp, _) in procs.items() if pp == p]
        tree.update(kids)
        frontier.extend(kids)
    servers = {p for p in tree if b"forkserver" in procs[p][1]}
    return [p for p in tree if procs[p][0] in servers]


def _killer(root_pid, stop, limit, planning):
    killed = []
    planning.wait(120)  # the probe's workers come and go first: wait for the planning
    while not stop.is_set() and len(killed) < limit:
        for pid in _forkserver_children(root_pid):
            if pid not in killed:
                try:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                except ProcessLookupError:
                    pass
                break
        time.sleep(0.01)
    return killed


def _sample_200(ws, **plan):
    ws.write_params("data/envs/tiny2d.yaml", sample={"n_pairs": 200}, plan={"restarts": 4, **plan})
    ws.cli("run", "sample", check=True)


def _plan_while_killing(ws, limit: int):
    """Run the plan stage while killing up to ``limit`` of its worker processes, from the
    moment the planning (not the probe before it) reports its start: a probe worker killed
    after its tiny job holds no chunk, and the stage rightly reports nothing."""
    proc = subprocess.Popen([*PIPELINE, "run", "plan"], cwd=ws.path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, bufsize=1)
    stop, planning = threading.Event(), threading.Event()
    lines, killed = [], []

    def read():
        for line in proc.stderr:
            lines.append(line)
            if line.lstrip().startswith("plan: 0/"):
                planning.set()
        planning.set()  # (the stage ended without planning: let the killer go)

    reader = threading.Thread(target=read)
    t = threading.Thread(target=lambda: killed.extend(_killer(proc.pid, stop, limit, planning)))
    reader.start()
    t.start()
    proc.stdout.read()
    proc.wait(timeout=300)
    reader.join()
    stop.set()
    t.join()
    return proc.returncode, "".join(lines), killed


def test_a_killed_worker_is_retried_and_nothing_is_lost(ws):
    # chunks of 400 solves (about 0.2 s of work): the kill, 0-30 ms after the fork, lands
    # while the worker plans, not after it has sent its result (chunks of 32 solves took
    # less time than a worker's exit)
    _sample_200(ws, chunk_size=50, restarts=8)
    rc, err, killed = _plan_while_killing(ws, 1)
    assert killed, "no worker was seen to kill"
    assert rc == 0, err
    assert "died (killed by signal 9)" in err and "retrying the chunk" in err
    table, _ = art.read_table(ws.file(paths.PATHS_RAW), "raw_paths")
    assert sorted(set(table.column("pair_id").to_pylist())) == list(range(200))
    assert table.num_rows == 200 * 8


def test_workers_that_keep_dying_fail_the_stage_naming_the_pairs(ws):
    _sample_200(ws)
    before = ws.file(paths.PATHS_RAW).read_bytes()
    lock_before = ws.file("dvc.lock").read_text()
    rc, err, _ = _plan_while_killing(ws, 10_000)
    assert rc == 10, err
    assert "were lost" in err and "pairs " in err and "Traceback" not in err
    assert ws.file(paths.PATHS_RAW).read_bytes() == before  # nothing reported as solved
    assert ws.file("dvc.lock").read_text() == lock_before


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.fixture
def small_disk(ws):
    """The workspace's data/ folder on a tmpfs we can fill and make read-only."""
    keep = ws.path / "data_keep"
    shutil.move(ws.path / "data", keep)
    if not _mount_tmpfs(ws.path / "data", "4m"):
        shutil.move(keep, ws.path / "data")
        pytest.skip("mounting a tmpfs needs root and mount permission on this machine")
    for p in keep.iterdir():
        (shutil.copytree if p.is_dir() else shutil.copy2)(p, ws.path / "data" / p.name)
    yield ws
    subprocess.run(["umount", "-l", str(ws.path / "data")], check=False)


def _used_kb(path: Path) -> int:
    st = os.statvfs(path)
    return (st.f_blocks - st.f_bfree) * st.f_frsize // 1024


def test_full_disk_keeps_the_previous_artefact(small_disk):
    ws = small_disk
    before = ws.file(paths.PATHS_RAW).read_bytes()
    size_kb = _used_kb(ws.path / "data") + 8
    subprocess.run(["mount", "-o", f"remount,size={size_kb}k", str(ws.path / "data")], check=True)
    ws.write_params("data/envs/tiny2d.yaml", plan={"restarts": 8})
    proc = ws.cli("run", "plan")
    assert proc.returncode == 6, proc.stderr
    assert "No space left on device" in proc.stderr and "previous version" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert ws.file(paths.PATHS_RAW).read_bytes() == before
    assert not [p for p in (ws.path / "data").iterdir() if p.name.endswith(".tmp")]
    assert "plan:" in ws.cli("status").stdout  # still stale, truthfully


def test_read_only_output_folder_keeps_the_previous_artefact(small_disk):
    ws = small_disk
    before = ws.file(paths.PATHS_RAW).read_bytes()
    subprocess.run(["mount", "-o", "remount,ro", str(ws.path / "data")], check=True)
    ws.write_params("data/envs/tiny2d.yaml", plan={"restarts": 3})
    proc = ws.cli("run", "plan")
    assert proc.returncode == 6, proc.stderr
    assert "Read-only file system" in proc.stderr and "Traceback" not in proc.stderr
    assert ws.file(paths.PATHS_RAW).read_bytes() == before


def test_ctrl_c_prints_one_line_and_exits_130(ws):
    ws.write_params("data/envs/tiny2d.yaml", sample={"n_pairs": 400}, plan={"restarts": 4})
    proc = subprocess.Popen([*PIPELINE, "run", "all"], cwd=ws.path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    # mid-plan, whatever the load: a finished chunk, not a fixed sleep (a sleep could land
    # before the runner had installed its handlers, or after the stage had finished)
    chunks = ws.file(".pipeline/partial/plan")
    assert wait_for(lambda: chunks.is_dir() and any(chunks.glob("*/chunk-*.parquet")), timeout=120)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1].startswith("interrupted:"), err
    assert sum(ln.startswith("interrupted") for ln in err.splitlines()) == 1, err  # one message
    for noise in ("Traceback", "warning", "error"):
        assert noise not in err, err
