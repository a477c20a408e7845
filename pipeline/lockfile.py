"""dvc.lock in DVC 3's format (schema '2.0'), and why a stage is stale.

A stage's entry holds its ``cmd``, then ``deps``, ``params`` and ``outs``:
deps and outs sorted by path, each ``{path, hash: md5, md5, size[, nfiles]}``;
params by value, grouped under ``params.yaml``.  The file is written
atomically and only ever for stages that finished.

The text is DVC's own: written by ruamel.yaml configured as DVC configures it
(``dvc/utils/serialize/_yaml.py``), from plain copies of the entries, so no
anchors (``&id001``), and the same key order, quoting and line breaks as
``dvc repro`` or ``dvc commit`` give; ``tests/test_dvc_interop.py`` compares
the bytes.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .dag import PARAMS_FILE, Dag, Stage, lookup
from .errors import DagError
from .hashing import HashInfo, Hasher
from .inputs import load_yaml, short

LOCK_FILE = "dvc.lock"
SCHEMA = "2.0"


def read_lock(root: Path) -> dict:
    p = Path(root) / LOCK_FILE
    if not p.exists():
        return {}
    return parse_lock(load_yaml(p, lambda problem: _damaged(p, problem)), p)


def _damaged(p, problem: str) -> DagError:
    return DagError(f"{p}: {problem}; delete it and rerun `pipeline run all` to rebuild it")


def parse_lock(doc, p) -> dict:
    """The stages of a parsed lock file, after checking every entry has DVC 3's shape."""
    doc = doc or {}
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        schema = doc.get("schema") if isinstance(doc, dict) else None
        raise _damaged(p, f"not a DVC 3 lock file (schema {short(schema)})")
    stages = doc.get("stages") or {}
    if not isinstance(stages, dict):
        raise _damaged(p, f"'stages' must be a mapping, got {short(stages)}")
    for name, entry in stages.items():
        where = f"stage '{name}'"
        if not isinstance(entry, dict):
            raise _damaged(p, f"{where}: expected a mapping with cmd, deps, params, outs, got "
                              f"{short(entry)}")
        if not isinstance(entry.get("cmd", ""), str):
            raise _damaged(p, f"{where}: 'cmd' must be a string")
        if not isinstance(entry.get("params") or {}, dict):
            raise _damaged(p, f"{where}: 'params' must be a mapping")
        for key in ("deps", "outs"):
            items = entry.get(key) or []
            if not isinstance(items, list):
                raise _damaged(p, f"{where}: '{key}' must be a list, got {short(items)}")
            for i, item in enumerate(items):
                if not isinstance(item, dict) or not isinstance(item.get("path"), str):
                    raise _damaged(p, f"{where}: {key}[{i}] must be a mapping with a 'path'")
                if "md5" in item and not isinstance(item["md5"], str):
                    raise _damaged(p, f"{where}: {key}[{i}].md5 must be a string")
                if not isinstance(item.get("size", 0), int) or not isinstance(
                        item.get("nfiles", 0), int):
                    raise _damaged(p, f"{where}: {key}[{i}]: size and nfiles must be integers")
    return stages


def dvc_yaml_text(doc) -> str:
    """``doc`` as DVC dumps YAML (its lock file and run-cache entries), byte for byte."""
    from ruamel.yaml import YAML

    dumper = YAML()  # DVC: YAML() round-trip, default_flow_style False, width 80
    dumper.default_flow_style = False
    stream = io.StringIO()
    # a plain copy: shared sub-dicts (the same params in two stages) would become anchors
    dumper.dump(json.loads(json.dumps(doc)), stream)
    return stream.getvalue()


def lock_text(stages: dict, order: list[str]) -> str:
    ordered = {name: stages[name] for name in order if name in stages}
    return dvc_yaml_text({"schema": SCHEMA, "stages": ordered})


def write_lock(root: Path, stages: dict, order: list[str]) -> None:
    p = Path(root) / LOCK_FILE
    tmp = p.with_name(f".dvc.lock.{os.getpid()}.tmp")
    tmp.write_text(lock_text(stages, order))
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, p)


def stage_params(dag: Dag, stage: Stage) -> dict:
    """The current values of a stage's params, as dvc.lock stores them."""
    vals = {k: lookup(dag.params_doc, k) for k in sorted(stage.params)}
    return {PARAMS_FILE: vals} if vals else {}


def current_entry(dag: Dag, stage: Stage, hasher: Hasher, with_outs: bool = True) -> dict:
    """What the lock entry of ``stage`` would be now (deps/outs hashed from the workspace)."""
    entry = {"cmd": stage.cmd}
    deps = []
    for d in sorted(stage.deps):
        info = hasher.path(d)
        deps.append(info.lock_entry(d) if info else {"path": d})
    if deps:
        entry["deps"] = deps
    params = stage_params(dag, stage)
    if params:
        entry["params"] = params
    if with_outs:
        outs = []
        for o in sorted(stage.outs):
            info = hasher.path(o)
            outs.append(info.lock_entry(o) if info else {"path": o})
        entry["outs"] = outs
    return entry


@dataclass
class StageStatus:
    name: str
    reasons: list[str] = field(default_factory=list)

    @property
    def stale(self) -> bool:
        return bool(self.reasons)


def _by_path(entries) -> dict:
    return {e["path"]: e for e in entries or []}


def _fmt(v) -> str:
    return yaml.safe_dump(v, default_flow_style=True, width=10**6).strip().replace("\n...", "")


def _param_changes(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        key = f"{prefix}{k}"
        if k not in old:
            out.append(f"param {key} added: {_fmt(new[k])}")
        elif k not in new:
            out.append(f"param {key} removed (was {_fmt(old[k])})")
        elif isinstance(old[k], dict) and isinstance(new[k], dict):
            out += _param_changes(old[k], new[k], key + ".")
        elif old[k] != new[k]:
            out.append(f"param {key} changed: {_fmt(old[k])} -> {_fmt(new[k])}")
    return out


def stage_status(dag: Dag, stage: Stage, locked: dict | None, hasher: Hasher) -> StageStatus:
    """Why ``stage`` is stale against its lock entry (empty reasons: up to date)."""
    st = StageStatus(stage.name)
    if not locked:
        st.reasons.append("never run (no entry in dvc.lock)")
        return st
    if locked.get("cmd") != stage.cmd:
        st.reasons.append(f"command changed: {locked.get('cmd')!r} -> {stage.cmd!r}")
    now = current_entry(dag, stage, hasher)
    st.reasons += _entry_changes(locked.get("deps"), now.get("deps"), "dependency", "deleted")
    old_p = (locked.get("params") or {}).get(PARAMS_FILE, {})
    new_p = (now.get("params") or {}).get(PARAMS_FILE, {})
    st.reasons += _param_changes(old_p, new_p)
    st.reasons += _entry_changes(locked.get("outs"), now.get("outs"), "output", "missing")
    return st


def _entry_changes(old_entries, new_entries, noun: str, gone: str) -> list[str]:
    """Reasons from comparing locked deps (or outs) with the workspace's, path by path."""
    old, new = _by_path(old_entries), _by_path(new_entries)
    out = []
    for path in sorted(set(old) | set(new)):
        if path not in old:
            out.append(f"new {noun}: {path}")
        elif path not in new:
            out.append(f"{noun} no longer listed: {path}")
        elif "md5" not in new[path]:
            out.append(f"{noun} {gone}: {path}")
        elif new[path]["md5"] != old[path].get("md5"):
            out.append(f"{noun} modified: {path}")
    return out


def info_of(entry: dict) -> HashInfo:
    return HashInfo(entry["md5"], entry.get("size", 0), entry.get("nfiles"))
