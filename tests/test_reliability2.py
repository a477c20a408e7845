"""Reliability, second pass (issue 12): every input file read through one mechanism, stage
processes that die with their runner, a cache that verifies what it restores, and nothing that
grows as 2^dimension.  Driven through the CLI with real files and processes where it matters."""

from __future__ import annotations

import copy
import fcntl
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import PIPELINE, TINY_2D, Workspace, make_workspace, procs_in, wait_for
from pipeline import paths
from pipeline.env import parse_env


def _box_env(dim: int):
    return parse_env({
        "name": f"boxes{dim}d", "dimension": dim,
        "bounds": {"low": [0.0] * dim, "high": [1.0] * dim},
        "start_region": {"low": [0.0] * dim, "high": [0.1] * dim},
        "goal_region": {"low": [0.9] * dim, "high": [1.0] * dim},
        "inflation": 0.01,
        "obstacles": [{"box": {"low": [0.4] * dim, "high": [0.6] * dim}},
                      {"sphere": {"center": [0.3] * dim, "radius": 0.05}}],
    })


# -- (11) nothing allocates by 2^d -------------------------------------------------------------

@pytest.mark.parametrize("dim", [4, 50])
def test_path_plot_of_a_high_dimensional_box_does_not_enumerate_its_corners(tmp_path, dim):
    from pipeline import plots

    env = _box_env(dim)
    rng = np.random.default_rng(0)
    recalled = rng.random((3, 5, dim))
    rrt = [rng.random((4, dim)) for _ in range(3)]
    tracemalloc.start()
    plots.paths_plot(tmp_path / "paths.png", env, recalled, rrt, np.array([False, True, False]), "t")
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert (tmp_path / "paths.png").read_bytes()[:4] == b"\x89PNG"
    assert peak < 200 * 2**20, peak  # 2^50 corners would be petabytes


@pytest.mark.parametrize("width, height, drawn", [(20.0, 1.0, "wide"), (1.0, 20.0, "tall"),
                                                   (2.0, 1.5, "square")])
def test_plots_of_bounds_far_from_square_stay_readable(tmp_path, width, height, drawn):
    """A 20:1 corridor drawn to scale is a line with the legend over it: beyond 4:1 the short
    axis is stretched to 4:1 (the title says by how much) and the legend goes below."""
    import struct

    from pipeline import plots
    from pipeline.env import parse_env

    env = parse_env({"name": "strip", "dimension": 2,
                     "bounds": {"low": [0.0, 0.0], "high": [width, height]},
                     "start_region": {"low": [0.0, 0.0], "high": [0.1 * width, height]},
                     "goal_region": {"low": [0.9 * width, 0.0], "high": [width, height]},
                     "inflation": 0.01,
                     "obstacles": [{"box": {"low": [0.4 * width, 0.0],
                                            "high": [0.5 * width, 0.5 * height]}}]}, "strip")
    rng = np.random.default_rng(0)
    recalled = rng.random((3, 5, 2)) * [width, height]
    rrt = [rng.random((4, 2)) * [width, height] for _ in range(3)]
    plots.paths_plot(tmp_path / "paths.png", env, recalled, rrt, np.array([False, True, False]), "t")
    w, h = struct.unpack(">II", (tmp_path / "paths.png").read_bytes()[16:24])  # the PNG's IHDR
    if drawn == "square":
        assert plots._stretch(env) == 1 and 0.6 < h / w < 1.4, (w, h)
    elif drawn == "wide":  # 4:1 as drawn, with the title, ticks and the legend around it
        assert plots._stretch(env) == 5 and 0.15 < h / w < 0.6, (w, h)
    else:
        assert plots._stretch(env) == 0.2 and 1.5 < h / w < 6, (w, h)
    # the midpoints plot draws too (its panels' shape is not asserted: its title and legend
    # set the image's size)
    plots.midpoints_plot(tmp_path / "midpoints.png", env, recalled[:1], recalled[:1] + 0.01)
    assert (tmp_path / "midpoints.png").read_bytes()[:4] == b"\x89PNG"
    assert plots._stretch_note(env) == {"wide": " (y stretched x5)", "tall": " (x stretched x5)",
                                        "square": ""}[drawn]


# ---------------------------------------------------------------------------------------------
# shared helpers

VOLATILE = {".pipeline/hashes.json", ".pipeline/run.lock"}
DOCUMENTED = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10}  # README "Exit codes", interrupts aside


def md5(p: Path) -> str:
    return hashlib.md5(p.read_bytes()).hexdigest()


def snapshot(ws) -> dict:
    out = {}
    for p in sorted(ws.path.rglob("*")):
        rel = p.relative_to(ws.path).as_posix()
        if p.is_file() and not p.is_symlink() and rel not in VOLATILE and "__pycache__" not in rel:
            out[rel] = md5(p)
    return out


def assert_clean_failure(proc, code, *needles):
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    err = proc.stderr.strip().splitlines()
    assert 1 <= len(err) <= 2, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    for n in needles:
        assert n in proc.stderr, (n, proc.stderr)


@pytest.fixture
def done(finished):
    """A tiny workspace after a complete `pipeline run all` (the session's), copied per test."""
    return finished.path


@pytest.fixture
def ws(done, tmp_path):
    dst = tmp_path / "ws"
    shutil.copytree(done, dst, symlinks=True)
    return Workspace(dst)


def _chunks(ws) -> list[Path]:
    base = ws.file(".pipeline/partial/plan")
    return list(base.glob("*/chunk-*.parquet")) if base.is_dir() else []


# ---------------------------------------------------------------------------------------------
# (1) the stage and its workers die with the runner, however it dies

@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGHUP])
def test_killing_the_runner_alone_ends_its_stage_and_workers_and_a_rerun_matches(ws2d, sig):
    ws2d.write_params("data/envs/tiny2d.yaml", sample={"n_pairs": 480}, plan={"restarts": 4})
    ws2d.cli("run", "plan", check=True)
    reference = md5(ws2d.file(paths.PATHS_RAW))
    ws2d.cli("run", "sample", "--force", check=True)
    # the runner alone: not its process group (what a supervisor or `kill PID` does)
    proc = subprocess.Popen([*PIPELINE, "run", "plan", "--single", "--force"], cwd=ws2d.path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert wait_for(lambda: len(_chunks(ws2d)) >= 4, timeout=120)
    assert len(procs_in(ws2d.path)) >= 3  # runner, stage, fork server, workers
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    if sig != signal.SIGKILL:  # the runner stopped its stage before exiting, and said so once
        assert proc.returncode == 128 + sig, err
        assert "Traceback" not in err and err.count("interrupted:") == 1, err
        assert not procs_in(ws2d.path), "the runner exited while its stage still ran"
    rerun = ws2d.cli("run", "plan", "--force")  # straight away: no race with a dying stage
    assert rerun.returncode == 0, rerun.stderr
    assert md5(ws2d.file(paths.PATHS_RAW)) == reference
    assert wait_for(lambda: not procs_in(ws2d.path), timeout=30), "orphans outlived the rerun"


def test_ctrl_c_during_a_long_plan_leaves_no_process_behind(ws2d):
    ws2d.write_params("data/envs/tiny2d.yaml", sample={"n_pairs": 1200}, plan={"restarts": 4})
    ws2d.cli("run", "sample", check=True)
    proc = subprocess.Popen([*PIPELINE, "run", "plan"], cwd=ws2d.path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    assert wait_for(lambda: len(_chunks(ws2d)) >= 3, timeout=120)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert not procs_in(ws2d.path), "stage or worker processes outlived the runner"


def test_a_worker_dies_with_its_fork_server():
    """The parent-death signal itself: a forked worker whose parent is killed dies at once."""
    code = ("import os, signal, sys, time\n"
            "from pipeline.procs import die_with_parent\n"
            "pid = os.fork()\n"
            "if pid == 0:\n"
            "    die_with_parent(signal.SIGKILL, os.getppid()); time.sleep(60); os._exit(0)\n"
            "print(pid, flush=True); time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parent.parent)
    child = int(parent.stdout.readline())
    time.sleep(0.3)
    parent.kill()
    parent.wait()
    assert wait_for(lambda: not Path(f"/proc/{child}").exists()
                    or "Z" in Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1][:3], timeout=10)


# ---------------------------------------------------------------------------------------------
# (2) the cache verifies every object it restores or reads

def _cached_object(ws, rel: str) -> Path:
    out = {o["path"]: o for st in yaml.safe_load(ws.file("dvc.lock").read_text())["stages"].values()
           for o in st["outs"]}[rel]
    return ws.file(f".pipeline/cache/files/md5/{out['md5'][:2]}/{out['md5'][2:]}")


def _flip(p: Path, at: int | None = None) -> None:
    data = bytearray(p.read_bytes())
    i = len(data) // 2 if at is None else at
    data[i] ^= 0xFF
    p.write_bytes(bytes(data))


def test_a_corrupt_cache_object_is_never_restored_but_removed_and_recomputed(ws):
    good = ws.file(paths.PATHS_SMOOTH).read_bytes()
    obj = _cached_object(ws, paths.PATHS_SMOOTH)
    _flip(obj)
    ws.file(paths.PATHS_SMOOTH).unlink()  # the next run would restore it from the run-cache
    out = ws.cli("run", "smooth")
    assert out.returncode == 0, out.stderr
    assert "is corrupt" in out.stdout and "recompute" in out.stdout, out.stdout
    assert "restored from the run-cache" not in out.stdout.split("Stage 'smooth'")[-1]
    assert "Running stage 'smooth'" in out.stdout
    assert ws.file(paths.PATHS_SMOOTH).read_bytes() == good  # recomputed, identical
    assert md5(obj) == hashlib.md5(good).hexdigest()  # and the cache healed


def test_run_force_heals_a_corrupt_object(ws):
    obj = _cached_object(ws, paths.PATHS_FILTERED)
    _flip(obj)
    ws.cli("run", "filter", "--single", "--force", check=True)
    assert md5(obj) == md5(ws.file(paths.PATHS_FILTERED))


def test_diff_refuses_a_corrupt_object(ws):
    params = yaml.safe_load(ws.file("params.yaml").read_text())
    params["filter"]["max_std"] = 1.0
    ws.file("params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    ws.cli("run", "midpoints", check=True)
    assert "data/paths_filtered.parquet" in ws.cli("diff", "run:1", "run:2", check=True).stdout
    old = yaml.safe_load(sorted(ws.file(".pipeline/history").glob("*.lock"))[0].read_text())
    entry = {o["path"]: o for o in old["stages"]["filter"]["outs"]}[paths.PATHS_FILTERED]
    obj = ws.file(f".pipeline/cache/files/md5/{entry['md5'][:2]}/{entry['md5'][2:]}")
    _flip(obj)
    proc = ws.cli("diff", "run:1", "run:2")
    assert_clean_failure(proc, 6, "is corrupt", "paths_filtered.parquet")
    assert not obj.exists()  # removed, so no later read trusts it


# ---------------------------------------------------------------------------------------------
# (3) import validates the data

def _rewrite(src: Path, dst: Path, fn) -> Path:
    import pyarrow.parquet as pq

    t = pq.read_table(src)
    meta = t.schema.metadata
    t = fn(t)
    pq.write_table(t.replace_schema_metadata(meta), dst)
    return dst


def _points(table, name, values):
    import pyarrow as pa

    from pipeline import artifacts as art
    i = table.column_names.index(name)
    return table.set_column(i, pa.field(name, art.point_type(values.shape[1])), art.points_array(values))


def _mid(table, name):
    from pipeline import artifacts as art
    return art.column_points(table, name)


def _extra_alternative(table):
    """Row 0 gets one route more in alt_target than in alt_input_a / alt_input_b."""
    from pipeline import artifacts as art

    alts = [np.asarray(r, dtype=float).reshape(-1, 2) for r in table.column("alt_target").to_pylist()]
    alts[0] = np.vstack([alts[0], np.zeros((1, 2))])
    i = table.column_names.index("alt_target")
    return table.set_column(i, table.schema.field(i), art.paths_array(alts, 2))


IMPORT_CASES = {
    "routes of different counts": (_extra_alternative, "row 0: alt_input_a, alt_input_b and alt_target"),
    "one alternative column alone": (lambda t: t.drop_columns(["alt_input_a", "alt_input_b"]),
                                     "but not all of"),
    "3-D points under 2-D metadata": (
        lambda t: _points(t, "target", np.hstack([_mid(t, "target"), np.zeros((t.num_rows, 1))])),
        "column 'target' has type"),
    "missing target column": (lambda t: t.drop_columns(["target"]), "column 'target' is missing"),
    "NaN target": (lambda t: _points(t, "target", np.where(np.arange(t.num_rows)[:, None] == 5,
                                                           np.nan, _mid(t, "target"))),
                   "column 'target', row 5"),
    "infinite input": (lambda t: _points(t, "input_a", np.where(np.arange(t.num_rows)[:, None] == 9,
                                                                np.inf, _mid(t, "input_a"))),
                       "column 'input_a', row 9"),
    "a missing row": (lambda t: t.slice(1), "rows, expected 3"),
    "no rows": (lambda t: t.slice(0, 0), "has no rows"),
}


@pytest.mark.parametrize("case", sorted(IMPORT_CASES))
def test_import_refuses_bad_data_naming_column_and_row(ws, tmp_path, case):
    fn, needle = IMPORT_CASES[case]
    bad = _rewrite(ws.file(paths.MIDPOINTS), tmp_path / "bad.parquet", fn)
    before = snapshot(ws)
    assert_clean_failure(ws.cli("import", str(bad)), 6, "bad.parquet", needle)
    assert snapshot(ws) == before


def test_import_of_a_missing_or_damaged_file_speaks_of_the_file_given(ws, tmp_path):
    """A file given to `pipeline import` came from someone else: the advice is to get it again,
    never to rerun the stage that makes it (which would not make that file)."""
    before = snapshot(ws)
    missing = ws.cli("import", str(tmp_path / "nosuch.parquet"))
    assert_clean_failure(missing, 6, "nosuch.parquet: no such file to import")
    whole = ws.file(paths.MIDPOINTS).read_bytes()
    for name, data in (("cut.parquet", whole[: len(whole) // 2]),  # a copy cut short
                       ("page.parquet", b"<html>Not Found</html>\n")):  # a download that failed
        (tmp_path / name).write_bytes(data)
        proc = ws.cli("import", str(tmp_path / name))
        assert_clean_failure(proc, 6, name, "ask for the file again")
        assert "rerun the stage" not in proc.stderr
    assert snapshot(ws) == before


def test_import_of_a_file_without_alternative_routes(ws, tmp_path):
    """Midpoint files from before the alt_* columns still import, and train on them."""
    old = _rewrite(ws.file(paths.MIDPOINTS), tmp_path / "old.parquet",
                   lambda t: t.drop_columns(["alt_input_a", "alt_input_b", "alt_target"]))
    ws.cli("import", str(old), check=True)
    ws.cli("run", "train", "--single", check=True)
    assert ws.file(paths.MODEL_CARD).is_file()


# ---------------------------------------------------------------------------------------------
# (4) no tracebacks: each bad input gets one line and its documented exit code

def _env_text(ws, text: str):
    ws.file("data/envs/tiny2d.yaml").write_text(text)


def _env_edit(ws, fn):
    doc = copy.deepcopy(TINY_2D)
    fn(doc)
    ws.file("data/envs/tiny2d.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def _params_edit(ws, fn):
    doc = yaml.safe_load(ws.file("params.yaml").read_text())
    fn(doc)
    ws.file("params.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def _dvc_edit(ws, fn):
    doc = yaml.safe_load(ws.file("dvc.yaml").read_text())
    fn(doc["stages"])
    ws.file("dvc.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def _card_edit(ws, fn):
    card = json.loads(ws.file(paths.MODEL_CARD).read_text())
    ws.file(paths.MODEL_CARD).write_text(json.dumps(fn(card)))


def _bomb(levels: int = 30) -> str:
    lines = ["a0: &a0 [x, x]"] + [f"a{i}: &a{i} [*a{i - 1}, *a{i - 1}]" for i in range(1, levels)]
    body = yaml.safe_dump({k: v for k, v in TINY_2D.items() if k != "name"}, sort_keys=False)
    return "\n".join(lines) + f"\nname: *a{levels - 1}\n" + body


def _symlink_loop(ws):
    (ws.file(paths.MODEL_DIR) / "loop").symlink_to("loop")


RECALL = ("recall", "--start", "-0.8,0.8", "--goal", "0.8,-0.8")
BAD_INPUTS = {
    # name: (setup, command, exit code, needles)
    "env key is a list": (lambda w: _env_text(w, "? [a, b]\n: 1\n" + yaml.safe_dump(TINY_2D)),
                          ("run", "all"), 3, ["keys must be strings"]),
    "env key is a mapping": (lambda w: _env_text(w, "? {a: 1}\n: 1\n" + yaml.safe_dump(TINY_2D)),
                             ("run", "all"), 3, ["tiny2d.yaml"]),
    "inflation 1e160": (lambda w: _env_edit(w, lambda d: d.update(inflation=1e160)),
                        ("run", "all"), 3, ["key 'inflation'", "out of range"]),
    "radius 1e200": (lambda w: _env_edit(w, lambda d: d["obstacles"][2]["sphere"].update(radius=1e200)),
                     ("run", "all"), 3, ["obstacles[2].sphere.radius", "out of range"]),
    "env alias bomb": (lambda w: _env_text(w, _bomb()), ("run", "all"), 3, ["more than"]),
    "env not UTF-8": (lambda w: w.file("data/envs/tiny2d.yaml").write_bytes(b"name: t\xe9st\n"),
                      ("run", "all"), 3, ["not UTF-8"]),
    "n_pairs 1e12": (lambda w: _params_edit(w, lambda d: d["sample"].update(n_pairs=10**12)),
                     ("run", "all"), 4, ["key 'sample.n_pairs'", "GiB", "available"]),
    "time_limit 1e300": (lambda w: _params_edit(w, lambda d: d["plan"].update(time_limit=1e300)),
                         ("run", "all"), 4, ["key 'plan.time_limit'", "must be <="]),
    "params not UTF-8": (lambda w: w.file("params.yaml").write_bytes(
        w.file("params.yaml").read_bytes() + b"# caf\xe9\n"), ("run", "all"), 4, ["not UTF-8"]),
    "params 1e400": (lambda w: _set_line(w, r"^  lr: .*$", "  lr: 1e400"), ("run", "all"), 4,
                     ["key 'train.lr'", "finite"]),
    "dvc.yaml not UTF-8": (lambda w: w.file("dvc.yaml").write_bytes(
        w.file("dvc.yaml").read_bytes() + b"# \xff\n"), ("status",), 5, ["dvc.yaml", "not UTF-8"]),
    "dvc params entry of two keys": (
        lambda w: _dvc_edit(w, lambda s: s["plan"]["params"].append({"params.yaml": ["seed"],
                                                                      "other.yaml": ["x"]})),
        ("status",), 5, ["one key"]),
    "dvc outs entry with an integer key": (
        lambda w: _dvc_edit(w, lambda s: s["plan"]["outs"].append({7: {"cache": False}})),
        ("status",), 5, ["stages.plan.outs[", "keys must be strings, not int"]),
    "dvc deps a string": (lambda w: _dvc_edit(w, lambda s: s["plan"].update(deps="data/x")),
                          ("status",), 5, ["expected a list of paths"]),
    "dvc yaml keys a list": (lambda w: w.file("dvc.yaml").write_text(
        w.file("dvc.yaml").read_text() + "? [x]\n: 1\n"), ("status",), 5, ["keys must be strings"]),
    "symlink loop in a dependency folder": (_symlink_loop, ("status",), 6, ["loop", "cannot be read"]),
    "card is a list": (lambda w: w.file(paths.MODEL_CARD).write_text("[1, 2]"), RECALL, 6,
                       ["card.json", "expected a JSON object"]),
    "card lacks architecture": (lambda w: _card_edit(w, lambda c: {k: v for k, v in c.items()
                                                                 if k != "architecture"}),
                                RECALL, 6, ["key 'architecture'"]),
    "card lacks normalisation": (lambda w: _card_edit(w, lambda c: {k: v for k, v in c.items()
                                                                  if k != "normalisation"}),
                                 RECALL, 6, ["key 'normalisation'"]),
    "card depth disagrees with the weights": (lambda w: _card_edit(w, lambda c: {**c, "depth": 3}),
                                              RECALL, 6, ["the card and the weights disagree"]),
    "card dimension disagrees with the weights": (
        lambda w: _card_edit(w, lambda c: {**c, "dimension": 3,
                                           "normalisation": {"low": [-1] * 3, "high": [1] * 3}}),
        RECALL, 6, ["the card and the weights disagree"]),
    "card with NaN": (lambda w: w.file(paths.MODEL_CARD).write_text(
        w.file(paths.MODEL_CARD).read_text().replace('"depth": 2', '"depth": NaN')), RECALL, 6,
        ["not valid JSON"]),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_gets_one_line_and_its_exit_code(ws, case):
    setup, cmd, code, needles = BAD_INPUTS[case]
    setup(ws)
    before = snapshot(ws)
    t0 = time.monotonic()
    assert_clean_failure(ws.cli(*cmd), code, *needles)
    assert time.monotonic() - t0 < 60  # the alias bomb took 85 s before (a loaded machine: slack)
    assert snapshot(ws) == before


def test_diff_of_a_2d_file_against_a_3d_one(ws, tmp_path):
    flat = ws.file(paths.MIDPOINTS)
    tall = _rewrite(flat, tmp_path / "mid3d.parquet", lambda t: t)
    import pyarrow.parquet as pq
    t = pq.read_table(tall)
    for name in ("input_a", "input_b", "target"):
        t = _points(t, name, np.hstack([_mid(t, name), np.zeros((t.num_rows, 1))]))
    pq.write_table(t, tall)
    proc = ws.cli("diff", str(flat), str(tall))
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    assert "dimension: 2 -> 3" in proc.stdout


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.fixture
def on_tmpfs(ws):
    """Move a folder of the workspace onto a small tmpfs (needs root and mount permission)."""
    mounted = []

    def move(rel: str, size: str = "16m") -> Path:
        target = ws.path / rel
        keep = ws.path / f"{rel}.keep"
        shutil.move(target, keep)
        if not _mount_tmpfs(target, size):
            shutil.move(keep, target)
            pytest.skip("mounting a tmpfs needs root and mount permission on this machine")
        mounted.append(target)
        for p in keep.iterdir():
            if p.is_dir():
                shutil.copytree(p, target / p.name, symlinks=True)
            else:
                shutil.copy2(p, target / p.name)
        shutil.rmtree(keep)
        return target

    yield ws, move
    for target in reversed(mounted):
        subprocess.run(["umount", "-l", str(target)], check=False)


def _remount(path: Path, opts: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{opts}", str(path)], check=True)


def _used_kb(path: Path) -> int:
    st = os.statvfs(path)
    return (st.f_blocks - st.f_bfree) * st.f_frsize // 1024


def test_a_full_disk_while_writing_into_the_cache(on_tmpfs):
    ws, move = on_tmpfs
    cache = move(".pipeline/cache")
    _remount(cache, f"size={_used_kb(cache) + 4}k")
    _params_edit(ws, lambda d: d["sample"].update(n_pairs=4000))  # about 100 kB of endpoints
    proc = ws.cli("run", "sample")
    assert_clean_failure(proc, 6, "recording it failed", "No space left on device")
    status = ws.cli("status")  # exit 1: stale, truthfully
    assert status.returncode == 1 and "sample:" in status.stdout


def test_a_read_only_data_folder_during_a_run_cache_restore(on_tmpfs):
    ws, move = on_tmpfs
    before = ws.file(paths.ENDPOINTS).read_bytes()
    _params_edit(ws, lambda d: d["sample"].update(n_pairs=60))
    ws.cli("run", "sample", check=True)
    _params_edit(ws, lambda d: d["sample"].update(n_pairs=40))  # back: the run-cache has it
    data = move("data")
    _remount(data, "ro")
    proc = ws.cli("run", "sample")
    assert_clean_failure(proc, 6, "restoring data/endpoints.parquet", "Read-only file system")
    _remount(data, "rw")
    assert "restored from the run-cache" in ws.cli("run", "sample", check=True).stdout
    assert ws.file(paths.ENDPOINTS).read_bytes() == before


# ---------------------------------------------------------------------------------------------
# (5) progress with an estimate, also without a terminal, first line at once

def test_progress_lines_without_a_terminal_come_at_once_and_carry_an_estimate(ws2d):
    ws2d.write_params("data/envs/tiny2d.yaml", sample={"n_pairs": 480}, plan={"restarts": 4})
    ws2d.cli("run", "sample", check=True)
    proc = subprocess.Popen([*PIPELINE, "run", "plan"], cwd=ws2d.path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ,
                                                                    "PIPELINE_PROGRESS_S": "0.5"})
    t0 = time.monotonic()
    first = None
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if first is None and line.strip().startswith("plan: 0/480 pairs"):
            first = time.monotonic() - t0
    proc.wait(timeout=300)
    assert proc.returncode == 0, "".join(lines)
    assert first is not None and first < 10, lines
    progress = [ln for ln in lines if ln.strip().startswith("plan: ") and "/480 pairs (" in ln]
    assert any("left" in ln and "elapsed" in ln for ln in progress[1:]), progress
    assert progress[-1].strip().startswith("plan: 480/480 pairs (100%)"), progress


def test_the_heartbeat_speaks_while_nothing_finishes(capfd, monkeypatch):
    from pipeline import progress

    monkeypatch.setenv("PIPELINE_PROGRESS_S", "0.2")
    bar = progress._Lines(10, "slow")
    time.sleep(1.0)
    bar.close()
    err = capfd.readouterr().err.splitlines()
    assert len(err) >= 3, err  # the first line, then heartbeats with no progress at all
    assert all("slow: 0/10 pairs" in ln for ln in err)


# ---------------------------------------------------------------------------------------------
# (6) outputs that must be refused

@pytest.mark.parametrize("out", ["../x.parquet", "/tmp/x.parquet", "dvc.lock", "params.yaml",
                                 ".pipeline/cache/x", ".", "dvc.yaml"])
def test_outputs_outside_the_workspace_or_over_its_own_files_are_refused(ws, out):
    _dvc_edit(ws, lambda s: s["filter"]["outs"].append(out))
    before = snapshot(ws)
    for cmd in (("run", "all"), ("status",)):
        assert_clean_failure(ws.cli(*cmd), 5, "stage 'filter'", f"output '{out.rstrip('/')}'")
    assert snapshot(ws) == before


# ---------------------------------------------------------------------------------------------
# (7) params.yaml is YAML 1.2, as DVC reads it; duplicate keys are refused

def _set_line(ws, old: str, new: str):
    """Replace the first line matching ``old`` (a regular expression) by ``new``."""
    import re

    text = ws.file("params.yaml").read_text()
    assert re.search(old, text, re.M), old
    ws.file("params.yaml").write_text(re.sub(old, new, text, count=1, flags=re.M))


def test_params_are_read_as_yaml_1_2(ws):
    from pipeline.params import load_params

    old_lr = load_params(ws.file("params.yaml")).train.lr
    _set_line(ws, r"^  lr: .*$", "  lr: 7e-3")
    _set_line(ws, r"^seed: 11$", "seed: 011")
    p = load_params(ws.file("params.yaml"))
    assert p.train.lr == 0.007 and p.seed == 11  # 7e-3 a float, 011 is eleven, not octal 9
    status = ws.cli("status")
    assert status.returncode == 1 and f"param train.lr changed: {old_lr} -> 0.007" in status.stdout
    assert "sample:" not in status.stdout  # seed 011 == 11: nothing upstream changed
    _set_line(ws, r"^  lr_decay: .*$", "  lr_decay: yes")
    assert_clean_failure(ws.cli("run", "all"), 4, "key 'train.lr_decay'", "expected true or false",
                         "'yes'")


def test_duplicate_params_keys_are_refused(ws):
    before = snapshot(ws)
    ws.file("params.yaml").write_text(ws.file("params.yaml").read_text() + "seed: 12\n")
    assert_clean_failure(ws.cli("run", "all"), 4, "params.yaml", "duplicate key")
    assert_clean_failure(ws.cli("status"), 4, "duplicate key")
    ws.file("dvc.yaml").write_text(ws.file("dvc.yaml").read_text() + "stages: {}\n")
    assert_clean_failure(ws.cli("status"), 4, "duplicate key")  # params first: both are refused
    assert {k: v for k, v in snapshot(ws).items() if k not in ("params.yaml", "dvc.yaml")} == \
        {k: v for k, v in before.items() if k not in ("params.yaml", "dvc.yaml")}


# ---------------------------------------------------------------------------------------------
# (8) partial results are keyed by the stage's full fingerprint, code included

EDIT = ("states = [tuple(path.getState(i)[j] for j in range(self.dim))",
        "states = [tuple(round(path.getState(i)[j], 3) for j in range(self.dim))")


def _edit_planning(ws):
    f = ws.file("pipeline/planning.py")
    text = f.read_text()
    assert EDIT[0] in text
    f.write_text(text.replace(EDIT[0], EDIT[1]))


def test_resume_after_a_code_edit_never_mixes_work(tmp_path):
    over = {"sample": {"n_pairs": 480}, "plan": {"restarts": 4}}
    (tmp_path / "clean").mkdir()
    clean = make_workspace(tmp_path / "clean")
    clean.write_params(clean.write_env(TINY_2D), **over)
    _edit_planning(clean)
    clean.cli("run", "plan", check=True)
    (tmp_path / "killed").mkdir()
    ws = make_workspace(tmp_path / "killed")
    ws.write_params(ws.write_env(TINY_2D), **over)
    ws.cli("run", "sample", check=True)
    proc = subprocess.Popen([*PIPELINE, "run", "plan"], cwd=ws.path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    assert wait_for(lambda: len(_chunks(ws)) >= 5, timeout=120)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert wait_for(lambda: not procs_in(ws.path), timeout=30)
    _edit_planning(ws)
    out = ws.cli("run", "plan", check=True)
    assert "resuming" not in out.stderr  # the old code's chunks are not this code's work
    assert md5(ws.file(paths.PATHS_RAW)) == md5(clean.file(paths.PATHS_RAW))
    status = ws.cli("status")
    assert status.returncode == 1 and status.stdout.startswith("filter:")


def test_the_hash_cache_does_not_trust_a_file_rewritten_in_the_same_instant(ws2d):
    from pipeline.hashing import Hasher

    f = ws2d.file("data/x.bin")
    f.write_bytes(b"a" * 100)
    h = Hasher(ws2d.path)
    first = h.path("data/x.bin").md5
    h.save()
    st = f.stat()
    f.write_bytes(b"b" * 100)  # same size; restore the timestamps an editor might keep
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert Hasher(ws2d.path).path("data/x.bin").md5 != first


# ---------------------------------------------------------------------------------------------
# (9) the model folder is written whole or not at all

def test_a_full_disk_during_train_keeps_the_previous_model_whole(on_tmpfs):
    ws, move = on_tmpfs
    before = {p.name: md5(p) for p in ws.file(paths.MODEL_DIR).iterdir()}
    models = move("models")
    _remount(models, f"size={_used_kb(models) + 40}k")  # room for part of a new model only
    _params_edit(ws, lambda d: d["train"].update(max_epochs=16))
    proc = ws.cli("run", "train")
    assert proc.returncode == 6, proc.stderr
    assert "No space left on device" in proc.stderr and "Traceback" not in proc.stderr
    assert {p.name: md5(p) for p in ws.file(paths.MODEL_DIR).iterdir()} == before
    assert [p.name for p in models.iterdir()] == ["lmln"]  # no staging folder left behind
    assert ws.cli(*RECALL).returncode == 0


def test_the_model_folder_is_replaced_in_one_step(tmp_path):
    from pipeline import artifacts as art

    target = tmp_path / "m"
    target.mkdir()
    (target / "a").write_text("old a")
    (target / "b").write_text("old b")
    with art.atomic_dir(target) as tmp:
        (tmp / "a").write_text("new a")
        assert (target / "a").read_text() == "old a"  # nothing changes before the swap
    assert sorted(p.name for p in target.iterdir()) == ["a"]
    with pytest.raises(RuntimeError):
        with art.atomic_dir(target) as tmp:
            (tmp / "a").write_text("half")
            raise RuntimeError
    assert (target / "a").read_text() == "new a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


# ---------------------------------------------------------------------------------------------
# (10) import: only a stage's whole output, and under the workspace lock

def test_import_of_part_of_a_stages_output_is_refused(ws, tmp_path):
    shared = tmp_path / "evaluate.parquet"
    shared.write_bytes(ws.file(paths.EVAL_TABLE).read_bytes())
    before = snapshot(ws)
    assert_clean_failure(ws.cli("import", str(shared)), 6, "not its whole output")
    curves = tmp_path / "curves.parquet"
    curves.write_bytes(ws.file(paths.LEARNING_CURVES).read_bytes())
    assert_clean_failure(ws.cli("import", str(curves)), 6, "stage 'train'")
    assert snapshot(ws) == before


def test_import_waits_for_no_one_and_refuses_while_a_run_holds_the_workspace(ws, tmp_path):
    shared = tmp_path / "mid.parquet"
    shared.write_bytes(ws.file(paths.MIDPOINTS).read_bytes())
    with open(ws.file(".pipeline/run.lock"), "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}, started now")
        fh.flush()
        assert_clean_failure(ws.cli("import", str(shared)), 9, "another `pipeline run`")
    assert "as the output of stage 'midpoints'" in ws.cli("import", str(shared), check=True).stdout


# ---------------------------------------------------------------------------------------------
# (12) damaged state under .pipeline/ and in dvc.lock

def _lock_edit(ws, fn):
    doc = yaml.safe_load(ws.file("dvc.lock").read_text())
    fn(doc["stages"])
    ws.file("dvc.lock").write_text(yaml.safe_dump(doc, sort_keys=False))


def _make_file(p: Path):
    shutil.rmtree(p)
    p.write_text("not a folder")


DAMAGED = {
    "lock entry not a mapping": (lambda w: _lock_edit(w, lambda s: s.update(plan=[1, 2])), 5,
                                 ["dvc.lock", "stage 'plan'", "expected a mapping"]),
    "lock deps a string": (lambda w: _lock_edit(w, lambda s: s["plan"].update(deps="data/x")), 5,
                           ["'deps' must be a list"]),
    "lock out lacking path": (lambda w: _lock_edit(w, lambda s: s["plan"]["outs"][0].pop("path")), 5,
                              ["outs[0] must be a mapping with a 'path'"]),
    "lock md5 not a hash": (lambda w: _lock_edit(w, lambda s: s["plan"]["outs"][0].update(md5=[1])), 5,
                            ["md5 must be a string"]),
    "lock not UTF-8": (lambda w: w.file("dvc.lock").write_bytes(b"schema: '2.0'\n# \xfe\n"), 5,
                       ["dvc.lock", "not UTF-8"]),
    ".pipeline a regular file": (lambda w: _make_file(w.file(".pipeline")), 6,
                                 [".pipeline", "is a file"]),
}


@pytest.mark.parametrize("case", sorted(DAMAGED))
def test_damaged_state_gets_one_line_not_a_traceback(ws, case):
    setup, code, needles = DAMAGED[case]
    setup(ws)
    for cmd in (("status",), ("run", "all")):
        assert_clean_failure(ws.cli(*cmd), code, *needles)


@pytest.mark.parametrize("content", ["[1, 2, 3]", "{\"data/endpoints.parquet\": 5}", "\xff", "nul"])
def test_damaged_hash_and_import_records_are_only_caches(ws, content):
    ws.file(".pipeline/hashes.json").write_text(content)
    ws.file(".pipeline/imports.json").write_text(content)
    out = ws.cli("status")
    assert out.returncode == 0 and out.stdout.strip() == "Data and pipelines are up to date.", out
    assert "Traceback" not in out.stderr


def test_damaged_run_cache_record_is_a_miss(ws):
    records = [f for f in ws.file(".pipeline/cache/runs").rglob("*") if f.is_file()]
    assert records
    for i, rec in enumerate(records):  # damaged in every way a record can be
        rec.write_text(["outs: [{path: ../../escape, md5: " + "0" * 32 + "}]", "[1, 2", "outs: 7",
                        "\xff", "outs: [{path: data/endpoints.parquet, md5: [1]}]"][i % 5])
    ws.file(paths.ENDPOINTS).unlink()
    out = ws.cli("run", "sample")
    assert out.returncode == 0 and "Running stage 'sample'" in out.stdout, out.stdout + out.stderr
    assert not (ws.path.parent.parent / "escape").exists()


# ---------------------------------------------------------------------------------------------
# fuzz: random byte-level mutations of params.yaml, dvc.yaml and card.json through the CLI

FUZZ_PER_FILE = 40
FUZZ_TARGETS = {"params.yaml": ("run", "all", "--dry"), "dvc.yaml": ("run", "all", "--dry"),
                paths.MODEL_CARD: RECALL}


def _mutate(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.choice(["flip", "byte", "insert", "delete", "dup_line", "truncate", "swap_lines"])
        i = rng.randrange(len(b)) if b else 0
        if op == "flip" and b:
            b[i] ^= 1 << rng.randrange(8)
        elif op == "byte" and b:
            b[i] = rng.choice(b":-[]{}&*!|>'\"#\n\t ,0123456789e.\xff\x00") if rng.random() < .7 \
                else rng.randrange(256)
        elif op == "insert":
            b[i:i] = rng.choice([b"\n", b": ", b"- ", b"&a ", b"*a", b"{", b"[", b"1e999", b"\xc3",
                                 b"!!python/object:os.system ", b"<<: *a\n", b"  "])
        elif op == "delete" and b:
            del b[i:i + rng.randint(1, 40)]
        elif op == "dup_line" or op == "swap_lines":
            lines = bytes(b).split(b"\n")
            j, k = rng.randrange(len(lines)), rng.randrange(len(lines))
            if op == "dup_line":
                lines.insert(k, lines[j])
            else:
                lines[j], lines[k] = lines[k], lines[j]
            b = bytearray(b"\n".join(lines))
        elif op == "truncate":
            b = b[:i]
    return bytes(b)


@pytest.mark.parametrize("target", sorted(FUZZ_TARGETS))
def test_fuzzed_inputs_through_the_cli(ws, target):
    rng = random.Random(f"issue-12:{target}")  # seeded: the same mutations every run
    cmd = FUZZ_TARGETS[target]
    original = ws.file(target).read_bytes()
    before = {k: v for k, v in snapshot(ws).items() if k != target}
    codes = {}
    for n in range(FUZZ_PER_FILE):
        blob = _mutate(original, rng)
        ws.file(target).write_bytes(blob)
        proc = ws.cli(*cmd, timeout=120)
        where = f"mutation {n} of {target}: {blob[:2000]!r}\n{proc.stderr}"
        assert proc.returncode in DOCUMENTED - {1, 7, 8, 9, 10}, where
        assert "Traceback" not in proc.stderr + proc.stdout, where
        if proc.returncode:
            assert len(proc.stderr.strip().splitlines()) == 1, where
            assert proc.stderr.startswith("error: "), where
        assert {k: v for k, v in snapshot(ws).items() if k != target} == before, where
        codes[proc.returncode] = codes.get(proc.returncode, 0) + 1
    print(f"{target}: exit codes {dict(sorted(codes.items()))}")
    assert sum(n for code, n in codes.items() if code), codes  # the mutations were caught
