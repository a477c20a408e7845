"""`pipeline diff`: what changed between two versions of the pipeline, or two datasets.

A version is one of:

* ``workspace``: the files as they are now (hashed, so unrun edits show);
* ``run:N``: the dvc.lock recorded after the N-th run (``run:-1`` the latest,
  ``run:-2`` the one before); every `pipeline run` that ran or restored a
  stage records one under ``.pipeline/history/``, also one that failed or was
  interrupted after some of its stages ran (dvc.lock then holds those);
* any git revision (``HEAD``, ``HEAD~1``, a tag): that commit's dvc.lock.

Old artefacts are read from the content-addressed cache by their hash, so a
diff needs no checkout.  For Parquet datasets the diff is about the data: rows,
schema, distribution of path lengths and midpoints, pairs added or dropped.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from .cache import Cache, CorruptObject
from .dag import PARAMS_FILE, Dag, topo_order
from .errors import ArtifactError, InputError, PipelineError
from .hashing import Hasher
from .inputs import load_yaml, parse_yaml
from .lockfile import _damaged, current_entry, parse_lock
from .progress import decimals, fixed
from .runner import HISTORY


class Version:
    def __init__(self, label: str, stages: dict):
        self.label = label
        self.stages = stages  # lock-style entries per stage

    def outs(self) -> dict:
        return {o["path"]: o for st in self.stages.values() for o in st.get("outs", []) if "md5" in o}

    def params(self) -> dict:
        out = {}
        for st in self.stages.values():
            out.update(flatten((st.get("params") or {}).get(PARAMS_FILE, {})))
        return out


def flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _history(root: Path) -> list[Path]:
    return sorted((root / HISTORY).glob("*.lock"))


def _stopped(path: Path) -> bool:
    """Whether this history copy is of a run that failed or was interrupted (its first line's
    ``"stopped": true``, :meth:`pipeline.runner.Runner._save_history`)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            head = fh.readline()
        return head.startswith("#") and bool(json.loads(head[1:]).get("stopped"))
    except (OSError, ValueError, AttributeError):
        return False


def resolve(spec: str, dag: Dag) -> Version:
    root = Path(dag.root)
    if spec == "workspace":
        hasher = Hasher(root)
        stages = {n: current_entry(dag, dag.stages[n], hasher) for n in topo_order(dag)}
        hasher.save()
        return Version("workspace", stages)
    if spec.startswith("run:"):
        runs = _history(root)
        try:
            n = int(spec[4:])
            if n == 0:
                raise IndexError
            path = runs[n] if n < 0 else runs[n - 1]
        except (ValueError, IndexError):
            raise InputError(f"no recorded run '{spec}': {len(runs)} runs are recorded; use "
                             f"run:1..run:{len(runs)} or run:-1 (the latest)") from None
        version = Version(spec, parse_lock(load_yaml(path, lambda pr: _damaged(path, pr)), path))
        if _stopped(path):
            version.label = f"{spec} (a run that stopped after some stages)"
        return version
    try:
        data = subprocess.run(["git", "show", f"{spec}:dvc.lock"], cwd=root, capture_output=True,
                              check=True).stdout
    except (subprocess.CalledProcessError, FileNotFoundError):
        raise InputError(f"'{spec}' is neither 'workspace', 'run:N', nor a git revision with a "
                         f"committed dvc.lock") from None
    where = f"{spec}:dvc.lock"
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise _damaged(where, "not UTF-8 text") from None
    return Version(spec, parse_lock(parse_yaml(text, lambda pr: _damaged(where, pr)), where))


def default_pair(dag: Dag) -> tuple[str, str]:
    runs = _history(Path(dag.root))
    if len(runs) >= 2:
        return "run:-2", "workspace"
    if runs:
        return "run:-1", "workspace"
    raise PipelineError("nothing to compare yet: run the pipeline first, or name two versions "
                        "(`pipeline diff run:1 workspace`, `pipeline diff HEAD workspace`)")


# ---------------------------------------------------------------------------


def _open_version_file(cache: Cache, root: Path, entry: dict, label: str) -> bytes:
    obj = cache.object_path(entry["md5"])
    if obj.is_file():
        return cache.read(entry["md5"], f"{entry['path']} of {label}")  # verified: never garbage
    if label == "workspace":
        return (root / entry["path"]).read_bytes()
    raise ArtifactError(f"{entry['path']} of {label} (md5 {entry['md5']}) is not in the cache "
                        f"({cache.dir}); it was made elsewhere")


def diff_data(dag: Dag, a: str, b: str) -> dict:
    """What changed from version ``a`` to ``b``, as plain data (``pipeline diff --json``).

    ``params``: ``{key: {"old": v, "new": v}}`` (a side is absent where the key is);
    ``artefacts``: ``{path: {"change": added|removed|modified, "old_md5", "new_md5",
    "details": [lines], "metrics": {name: {"old", "new", "delta"}}}}``.
    """
    root = Path(dag.root)
    va, vb = resolve(a, dag), resolve(b, dag)
    cache = Cache(root)
    pa_, pb = va.params(), vb.params()
    params = {}
    for k in sorted(set(pa_) | set(pb)):
        if pa_.get(k) != pb.get(k):
            params[k] = {**({"old": pa_[k]} if k in pa_ else {}), **({"new": pb[k]} if k in pb else {})}
    oa, ob = va.outs(), vb.outs()
    arts = {}
    for path in sorted(set(oa) | set(ob)):
        if oa.get(path, {}).get("md5") == ob.get(path, {}).get("md5"):
            continue
        rec = {"change": "added" if path not in oa else "removed" if path not in ob else "modified",
               "old_md5": oa.get(path, {}).get("md5"), "new_md5": ob.get(path, {}).get("md5")}
        arts[path] = rec
        if rec["change"] != "modified":
            continue
        try:
            if path.endswith(".parquet"):
                old = _open_version_file(cache, root, oa[path], va.label)
                new = _open_version_file(cache, root, ob[path], vb.label)
                rec["details"] = data_diff(old, new).splitlines()
            elif path.endswith(".json") and path.startswith("metrics"):
                old = _json(_open_version_file(cache, root, oa[path], va.label), path, va.label)
                new = _json(_open_version_file(cache, root, ob[path], vb.label), path, vb.label)
                rec["metrics"] = metrics_changes(old, new)
        except CorruptObject:
            raise  # a diff of damaged bytes would print garbage: refuse, the object is removed
        except ArtifactError as exc:
            rec["error"] = str(exc)
    return {"a": va.label, "b": vb.label, "params": params, "artefacts": arts}


def diff_versions(dag: Dag, a: str, b: str) -> str:
    d = diff_data(dag, a, b)
    lines = [f"diff {d['a']} -> {d['b']}"]
    lines.append("params:" if d["params"] else "params: unchanged")
    for k, v in d["params"].items():
        lines.append(f"    {k}: {v.get('old', '(absent)')} -> {v.get('new', '(absent)')}")
    lines.append("artefacts:" if d["artefacts"] else "artefacts: unchanged")
    for path, rec in d["artefacts"].items():
        lines.append(f"    {rec['change']:9s} {path}")
        if "details" in rec:
            lines += ["        " + x for x in rec["details"]]
        if "metrics" in rec:
            lines += ["        " + x for x in _metrics_text(rec["metrics"]).splitlines()]
        if "error" in rec:
            lines.append(f"        (no data diff: {rec['error']})")
    return "\n".join(lines)


def _json(data: bytes, path: str, label: str) -> dict:
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):
        doc = None
    if not isinstance(doc, dict):
        raise ArtifactError(f"{path} of {label} is not a JSON object")
    return doc


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def metrics_changes(old: dict, new: dict) -> dict:
    """Per metric: old, new and (for numbers) delta; unchanged non-numbers are left out."""
    out = {}
    for k in sorted(set(old) | set(new)):
        o, n = old.get(k), new.get(k)
        if _number(o) and _number(n):
            out[k] = {"old": o, "new": n, "delta": n - o}
        elif o != n:
            out[k] = {"old": o, "new": n}
    return out


def _metrics_text(changes: dict) -> str:
    out = [f"{'metric':32s} {'old':>14s} {'new':>14s} {'delta':>12s}"]
    for k, c in changes.items():
        if "delta" in c:
            out.append(f"{k:32s} {c['old']:14.6g} {c['new']:14.6g} {c['delta']:+12.4g}")
        else:
            out.append(f"{k:32s} {str(c['old']):>14s} {str(c['new']):>14s}")
    return "\n".join(out)


def metrics_diff(old: dict, new: dict) -> str:
    return _metrics_text(metrics_changes(old, new))


# ---------------------------------------------------------------------------
# data diff of two Parquet datasets


def _read(data):
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        src = pa.BufferReader(data) if isinstance(data, bytes) else str(data)
        return pq.read_table(src)
    except (pa.ArrowException, OSError) as exc:
        raise ArtifactError(f"cannot read a Parquet file to diff ({exc})") from None


def _lengths(table):
    import numpy as np

    from .artifacts import column_paths
    from .geometry import path_length

    if "length" in table.column_names:
        return table.column("length").to_numpy()
    for name in ("states", "recalled"):
        if name in table.column_names:
            return np.array([path_length(p) for p in column_paths(table, name)])
    return None


def data_diff(old, new) -> str:
    """Rows, schema, length and midpoint distributions, and pairs added or dropped."""
    import numpy as np

    from .artifacts import column_points, decode_metadata

    ta, tb = _read(old), _read(new)
    out = [f"rows: {ta.num_rows} -> {tb.num_rows} ({tb.num_rows - ta.num_rows:+d})"]
    fa = {f.name: str(f.type) for f in ta.schema}
    fb = {f.name: str(f.type) for f in tb.schema}
    for name in sorted(set(fa) | set(fb)):
        if name not in fa:
            out.append(f"schema: column added {name}: {fb[name]}")
        elif name not in fb:
            out.append(f"schema: column removed {name}: {fa[name]}")
        elif fa[name] != fb[name]:
            out.append(f"schema: column {name}: {fa[name]} -> {fb[name]}")
    ma, mb = decode_metadata(ta.schema.metadata), decode_metadata(tb.schema.metadata)
    if ma.get("env_hash") != mb.get("env_hash"):
        out.append(f"environment: {ma.get('env_name')} ({ma.get('env_hash')}) -> "
                   f"{mb.get('env_name')} ({mb.get('env_hash')})")
    out += derivation_lines(mb)
    if "pair_id" in fa and "pair_id" in fb:
        ia = set(ta.column("pair_id").to_pylist())
        ib = set(tb.column("pair_id").to_pylist())
        added, dropped = sorted(ib - ia), sorted(ia - ib)
        out.append(f"pairs: {len(ia)} -> {len(ib)}; added {len(added)}{_ids(added)}, "
                   f"dropped {len(dropped)}{_ids(dropped)}")
    la, lb = _lengths(ta), _lengths(tb)
    if la is not None and lb is not None and len(la) and len(lb):
        out.append("path length: mean {} -> {}, median {} -> {}, std {} -> {}".format(
            *(fixed(v, 4) for v in (la.mean(), lb.mean(), np.median(la), np.median(lb),
                                    la.std(), lb.std()))))
    da, db = _dimension(ta), _dimension(tb)
    if da != db:
        out.append(f"dimension: {da} -> {db}; points are not compared across dimensions")
    elif "target" in fa and "target" in fb and "network" in fa and "network" in fb:
        ya, yb = column_points(ta, "target"), column_points(tb, "target")
        na, nb = ta.column("network").to_numpy(), tb.column("network").to_numpy()
        for k in sorted(set(na.tolist()) & set(nb.tolist())):
            ca, cb = ya[na == k].mean(axis=0), yb[nb == k].mean(axis=0)
            sa, sb = ya[na == k].std(axis=0).mean(), yb[nb == k].std(axis=0).mean()
            out.append(f"N{k} midpoints: mean {_point(ca)} -> {_point(cb)}"
                       f" (moved {fixed(np.linalg.norm(cb - ca), 4)}), spread {fixed(sa, 4)} -> "
                       f"{fixed(sb, 4)}")
    return "\n".join(out)


def _point(p) -> str:
    """A point's coordinates with 4 decimals, more where its largest has fewer than 3
    significant digits (:func:`pipeline.progress.fixed`)."""
    import numpy as np

    digits = decimals(np.abs(p).max(), 4) if len(p) else 4
    return "[" + ", ".join(f"{v:.{digits}f}" for v in p) + "]"


def _dimension(table) -> int | None:
    """The dimension of the first point or path column, or None if there is none."""
    import pyarrow as pa

    for f in table.schema:
        t = f.type
        if pa.types.is_list(t) or pa.types.is_large_list(t):
            t = t.value_type
        if pa.types.is_fixed_size_list(t):
            return t.list_size
    return None


def derivation_lines(meta: dict) -> list[str]:
    """What a reused (incremental) artefact says about the version it was derived from."""
    extra = meta.get("extra") if isinstance(meta.get("extra"), dict) else {}
    src = extra.get("derived_from")
    if not src:
        return ["made: fresh (not derived from an earlier version)"] if meta else []
    env = f" (environment {src['env_name']} {src['env_hash']})" if src.get("env_hash") else ""
    lines = [f"made: incrementally, from {src['path']} md5 {src['md5']}{env}"]
    r = extra.get("reuse") or {}
    if "solves_kept" in r:
        lines.append(f"reuse: kept {r['solves_kept']} solves, replanned {r['solves_replanned']} "
                     f"({100 * r.get('replanned_fraction', 0):.1f}%): {r['invalid_solves']} collided "
                     f"with the new obstacles, {r['freed_space_pairs']} pairs near freed space, "
                     f"{r['new_pairs']} new pairs, {r['unsolved_solves']} unsolved before")
    elif "pairs_kept" in r:
        again = (f" ({r['restarts_reused']} of their restarts smoothed before)"
                 if "restarts_reused" in r else "")  # older versions did not count them
        lines.append(f"reuse: {r['pairs_kept']} pairs kept, {r['pairs_partly']} with new restarts, "
                     f"{r['pairs_redone']} chosen again{again}; {r['restarts_smoothed']} of "
                     f"{r['restarts']} restarts smoothed")
    return lines


def _ids(ids) -> str:
    if not ids:
        return ""
    shown = ", ".join(map(str, ids[:8]))
    return f" ({shown}{', ...' if len(ids) > 8 else ''})"


def diff_files(a: Path, b: Path) -> str:
    for p in (a, b):
        if not p.is_file():
            raise ArtifactError(f"{p}: not found")
    return f"diff {a} -> {b}\n" + data_diff(a, b)
