"""dvc.yaml: loading, ``${...}`` interpolation, validation and ordering.

dvc.yaml is the one source of truth, in DVC's own schema, so ``dvc repro``
can run the same pipeline.  Everything here is pure (no stage is executed):
:func:`load_dag` checks the graph when it is loaded, and :func:`plan_order`
picks the stages to run in dependency order.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .errors import DagError, InputError

DVC_FILE = "dvc.yaml"
PARAMS_FILE = "params.yaml"
STAGE_KEYS = {"cmd", "deps", "params", "outs", "metrics", "plots", "desc", "wdir", "always_changed",
              "frozen", "meta"}
OUT_FLAGS = {"cache", "persist", "desc", "push", "checkpoint", "remote", "type", "labels", "meta",
             "template", "x", "y", "title", "x_label", "y_label"}
_INTERP = re.compile(r"\$\{\s*([A-Za-z0-9_.\-]+)\s*\}")


@dataclass(frozen=True)
class Stage:
    name: str
    cmd: str
    deps: tuple[str, ...] = ()
    params: tuple[str, ...] = ()  # dotted keys into params.yaml
    outs: tuple[str, ...] = ()  # outs + metrics + plots: everything the stage writes
    uncached: tuple[str, ...] = ()  # outputs declared with cache: false


@dataclass
class Dag:
    stages: dict[str, Stage]
    params_doc: dict
    root: Path
    producers: dict[str, str] = field(default_factory=dict)  # out path -> stage name

    def upstream(self, name: str) -> list[str]:
        """Stages whose outputs ``name`` depends on (direct only)."""
        st = self.stages[name]
        ups = []
        for dep in st.deps:
            prod = self.producer_of(dep)
            if prod and prod != name and prod not in ups:
                ups.append(prod)
        return ups

    def producer_of(self, path: str) -> str | None:
        norm = _norm(path)
        for out, stage in self.producers.items():
            if norm == out or norm.startswith(out + "/") or out.startswith(norm + "/"):
                return stage
        return None

    def downstream(self, name: str) -> list[str]:
        return [s for s in self.stages if name in self.upstream(s)]


def _norm(path: str) -> str:
    return str(Path(path)).rstrip("/")


def lookup(doc: dict, dotted: str):
    cur = doc
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise KeyError(dotted)
        cur = cur[part]
    return cur


def interpolate(value, doc: dict, where: str):
    """Replace ``${key}`` with values from params.yaml, as DVC does."""
    if isinstance(value, str):
        def sub(m):
            try:
                v = lookup(doc, m.group(1))
            except KeyError:
                raise DagError(f"{where}: '${{{m.group(1)}}}' is not a key of {PARAMS_FILE}") from None
            if isinstance(v, (dict, list)):
                raise DagError(f"{where}: '${{{m.group(1)}}}' is a {type(v).__name__}, not a value")
            return str(v)

        return _INTERP.sub(sub, value)
    if isinstance(value, list):
        return [interpolate(v, doc, where) for v in value]
    if isinstance(value, dict):
        return {interpolate(k, doc, where): interpolate(v, doc, where) for k, v in value.items()}
    return value


def _paths(entries, where: str) -> tuple[list[str], list[str]]:
    """Entries of deps/outs: plain strings or ``{path: {flags}}``; returns (paths, uncached)."""
    out, uncached = [], []
    for e in entries or []:
        if isinstance(e, str):
            out.append(_norm(e))
        elif isinstance(e, dict) and len(e) == 1:
            (path, flags), = e.items()
            flags = flags or {}
            if not isinstance(flags, dict) or set(flags) - OUT_FLAGS:
                raise DagError(f"{where}: unknown flags {sorted(set(flags) - OUT_FLAGS)} for {path}")
            out.append(_norm(path))
            if flags.get("cache") is False:
                uncached.append(_norm(path))
        else:
            raise DagError(f"{where}: expected a path or '{{path: {{flags}}}}', got {e!r}")
    return out, uncached


def _param_keys(entries, params_doc, where: str) -> list[str]:
    keys = []
    for e in entries or []:
        if isinstance(e, str):
            names = [e]
        elif isinstance(e, dict):  # {other_params.yaml: [keys]} — only params.yaml is supported
            (fname, names), = e.items()
            if fname != PARAMS_FILE:
                raise DagError(f"{where}: params from '{fname}' are not supported; use {PARAMS_FILE}")
        else:
            raise DagError(f"{where}: expected a params key, got {e!r}")
        for k in names:
            try:
                lookup(params_doc, k)
            except KeyError:
                raise DagError(f"{where}: param '{k}' is not a key of {PARAMS_FILE}; add it there "
                               f"or remove it from the stage") from None
            keys.append(k)
    return keys


def parse_dag(doc, params_doc: dict, root: Path, source: str = DVC_FILE) -> Dag:
    if not isinstance(doc, dict) or not isinstance(doc.get("stages"), dict) or not doc["stages"]:
        raise DagError(f"{source}: expected a top-level 'stages:' mapping with at least one stage")
    unknown_top = set(doc) - {"stages", "vars", "params", "metrics", "plots", "artifacts"}
    if unknown_top:
        raise DagError(f"{source}: unknown top-level key '{sorted(unknown_top)[0]}'")
    stages: dict[str, Stage] = {}
    producers: dict[str, str] = {}
    for name, body in doc["stages"].items():
        where = f"{source}: stage '{name}'"
        if not isinstance(body, dict):
            raise DagError(f"{where}: expected a mapping with 'cmd', 'deps', 'outs', ...")
        unknown = set(body) - STAGE_KEYS
        if unknown:
            raise DagError(f"{where}: unknown key '{sorted(unknown)[0]}'; expected {sorted(STAGE_KEYS)}")
        if "foreach" in body or "matrix" in body:
            raise DagError(f"{where}: foreach/matrix stages are not supported")
        body = interpolate(body, params_doc, where)
        cmd = body.get("cmd")
        if not isinstance(cmd, str) or not cmd.strip():
            raise DagError(f"{where}: missing 'cmd'")
        deps, _ = _paths(body.get("deps"), where)
        outs, uncached = [], []
        for key in ("outs", "metrics", "plots"):
            o, u = _paths(body.get(key), where)
            outs += o
            uncached += u
        for o in outs:
            if o in producers:
                raise DagError(f"{where}: output '{o}' is also an output of stage '{producers[o]}'; "
                               f"each artefact must have one producer")
            for other, st in producers.items():
                if o.startswith(other + "/") or other.startswith(o + "/"):
                    raise DagError(f"{where}: output '{o}' overlaps '{other}' of stage '{st}'")
            if o in deps:
                raise DagError(f"{where}: '{o}' is both a dependency and an output")
            producers[o] = name
        params = _param_keys(body.get("params"), params_doc, where)
        stages[name] = Stage(name, cmd.strip(), tuple(deps), tuple(params), tuple(outs), tuple(uncached))
    dag = Dag(stages, params_doc, root, producers)
    for st in stages.values():
        for dep in st.deps:
            if dag.producer_of(dep) is None and not (root / dep).exists():
                raise DagError(f"{source}: stage '{st.name}': dependency '{dep}' does not exist and "
                               f"no stage produces it")
    _check_acyclic(dag)
    return dag


def _check_acyclic(dag: Dag) -> None:
    state: dict[str, int] = {}

    def visit(n, trail):
        if state.get(n) == 1:
            cyc = trail[trail.index(n):] + [n]
            raise DagError(f"{DVC_FILE}: the stages form a cycle: {' -> '.join(cyc)}")
        if state.get(n) == 2:
            return
        state[n] = 1
        for u in dag.upstream(n):
            visit(u, trail + [n])
        state[n] = 2

    for n in dag.stages:
        visit(n, [])


def load_dag(root: Path = Path(".")) -> Dag:
    root = Path(root)
    params_doc = _load_yaml(root / PARAMS_FILE)
    return parse_dag(_load_yaml(root / DVC_FILE), params_doc, root)


def _load_yaml(path: Path):
    if not path.is_file():
        raise DagError(f"{path}: not found; run from the project root (where dvc.yaml and "
                       f"params.yaml live)")
    try:
        return yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise DagError(f"{path}: malformed YAML: {str(exc).splitlines()[0]}") from None


def topo_order(dag: Dag) -> list[str]:
    """All stages in dependency order; ties keep dvc.yaml's order."""
    done: list[str] = []

    def visit(n):
        if n in done:
            return
        for u in dag.upstream(n):
            visit(u)
        done.append(n)

    for n in dag.stages:
        visit(n)
    return done


def plan_order(dag: Dag, target: str | None, downstream: bool = False, single: bool = False) -> list[str]:
    """The stages a run of ``target`` touches, in order.

    ``target`` None or 'all': every stage.  Otherwise the target and its
    upstream stages; ``single``: the target alone; ``downstream``: the target
    and everything that depends on it.
    """
    order = topo_order(dag)
    if target in (None, "all"):
        return order
    if target not in dag.stages:
        raise InputError(f"unknown stage '{target}'; stages are: {', '.join(order)}")
    if single:
        return [target]
    wanted = {target}
    if downstream:
        frontier = [target]
        while frontier:
            n = frontier.pop()
            for d in dag.downstream(n):
                if d not in wanted:
                    wanted.add(d)
                    frontier.append(d)
    else:
        frontier = [target]
        while frontier:
            n = frontier.pop()
            for u in dag.upstream(n):
                if u not in wanted:
                    wanted.add(u)
                    frontier.append(u)
    return [n for n in order if n in wanted]
