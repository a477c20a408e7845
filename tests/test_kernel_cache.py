"""The compiled numba kernels of pipeline/fastpath.py: one cache folder per version of the
file, shared by every copy of the code (pipeline.kernel_cache), real numba in real
processes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import ROOT

# one small kernel (compiles in about a second), then what numba's dispatcher says about it
PROBE = """
import json, os
import numpy as np
from pipeline import fastpath
fastpath._poly_length(np.zeros((3, 2)), 3)
d = fastpath._poly_length
print(json.dumps({"hits": sum(d._cache_hits.values()), "misses": sum(d._cache_misses.values()),
                  "path": d._cache._cache_path}))
"""


def _copy(dst: Path) -> Path:
    shutil.copytree(ROOT / "pipeline", dst / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def _probe(code_dir: Path, **env):
    full = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "PIPELINE_QUIET")}
    full.update(env)
    proc = subprocess.run([sys.executable, "-c", PROBE], cwd=code_dir, capture_output=True,
                          text=True, timeout=300, env=full, check=True)
    return json.loads(proc.stdout.splitlines()[-1]), proc.stderr


def _in_tree(code_dir: Path) -> list:
    pyc = code_dir / "pipeline" / "__pycache__"
    return sorted(p.name for p in pyc.glob("*.nb*")) if pyc.is_dir() else []


def test_two_copies_of_the_code_share_one_compile_and_an_edit_gets_its_own(tmp_path):
    cache = tmp_path / "kernels"
    a, b = _copy(tmp_path / "a"), _copy(tmp_path / "b")
    first, said = _probe(a, LMLN_KERNEL_CACHE=str(cache))
    assert first["misses"] == 1 and first["hits"] == 0  # compiled here
    assert "numba: compiling fastpath.py kernels" in said and str(cache) in said
    (version,) = cache.iterdir()  # one folder: this version of fastpath.py
    assert version.name.startswith("fastpath-") and first["path"] == str(version)
    assert any(version.glob("fastpath._poly_length-*.nbi")) and not _in_tree(a)

    again, said = _probe(b, LMLN_KERNEL_CACHE=str(cache))  # another copy, the same bytes
    assert again == {**first, "hits": 1, "misses": 0}  # loaded, not compiled
    assert "numba" not in said and not _in_tree(b)

    with open(b / "pipeline" / "fastpath.py", "a") as f:  # an edit: a version of its own
        f.write("\n# edited\n")
    edited, said = _probe(b, LMLN_KERNEL_CACHE=str(cache))
    assert edited["misses"] == 1 and edited["path"] != first["path"]
    assert "numba: compiling" in said and len(list(cache.iterdir())) == 2
    quiet, said = _probe(_copy(tmp_path / "c"), LMLN_KERNEL_CACHE=str(tmp_path / "k2"),
                         PIPELINE_QUIET="1")
    assert quiet["misses"] == 1 and said == ""  # -q: compiled without a word


def test_numba_cache_dir_and_an_unwritable_cache_fall_back_to_numbas_own_locators(tmp_path):
    a = _copy(tmp_path / "a")
    user = tmp_path / "numba_dir"
    doc, _ = _probe(a, NUMBA_CACHE_DIR=str(user), LMLN_KERNEL_CACHE=str(tmp_path / "unused"))
    assert doc["misses"] == 1 and Path(doc["path"]).is_relative_to(user)
    assert not (tmp_path / "unused").exists()  # the user's NUMBA_CACHE_DIR is what they get

    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    doc, _ = _probe(a, LMLN_KERNEL_CACHE=str(blocker / "kernels"))  # cannot be made
    assert doc["misses"] == 1 and doc["path"] == str(a / "pipeline" / "__pycache__")
    assert any(n.startswith("fastpath._poly_length-") for n in _in_tree(a))


def test_each_query_kernel_is_compiled_once_for_all_its_callers(finished):
    """_answer (one query's tries) is called from the batch kernel, the single-query kernel
    and the stitch's halves, and _mixed from two places in _answer: numba compiles a kernel
    once per literal argument value, so each caller that passed a constant made a kernel of
    its own (three _answer kernels, two _mixed, 15-42 s of compile each).  After both
    entry points are compiled (here or by an earlier run of this code), the cache index of
    each holds one signature."""
    import numpy as np

    from pipeline import fastpath, paths
    from pipeline.recall import load_model

    model = load_model(finished.file(paths.MODEL_DIR))
    s = np.tile(model.low + 0.3 * (model.high - model.low), (3, 1)).astype(np.float32)
    g = np.tile(model.low + 0.7 * (model.high - model.low), (3, 1)).astype(np.float32)
    for adaptive in (True, False):
        model.plan(s, g, adaptive=adaptive)
        model.plan_one(s[0], g[0], adaptive=adaptive)
    for kernel in (fastpath._answer, fastpath._mixed, fastpath._stitch):
        index = kernel._cache._cache_file._load_index()
        assert len({key[0] for key in index}) == 1, (kernel.py_func.__name__, list(index))
