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

from .errors import DagError, EnvironmentFileError, InputError, ParamsError
from .inputs import load_yaml, short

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


# Files an output may never be: the pipeline's own definition and state.
RESERVED = ("dvc.yaml", "dvc.lock", PARAMS_FILE, ".pipeline", ".dvc", ".git")


def _paths(entries, where: str) -> tuple[list[str], list[str]]:
    """Entries of deps/outs: plain strings or ``{path: {flags}}``; returns (paths, uncached)."""
    if entries is None:
        return [], []
    if not isinstance(entries, list):
        raise DagError(f"{where}: expected a list of paths, got {short(entries)}")
    out, uncached = [], []
    for e in entries:
        path = e if isinstance(e, str) else next(iter(e), None) if isinstance(e, dict) else None
        if isinstance(path, str) and ("\x00" in path or not path.strip()):
            raise DagError(f"{where}: {short(path)} is not a usable path")
        if isinstance(e, str):
            out.append(_norm(e))
        elif isinstance(e, dict) and len(e) == 1 and isinstance(next(iter(e)), str):
            (path, flags), = e.items()
            flags = flags or {}
            if not isinstance(flags, dict) or set(flags) - OUT_FLAGS:
                bad = sorted(set(flags) - OUT_FLAGS) if isinstance(flags, dict) else short(flags)
                raise DagError(f"{where}: unknown flags {bad} for {path}")
            out.append(_norm(path))
            if flags.get("cache") is False:
                uncached.append(_norm(path))
        else:
            raise DagError(f"{where}: expected a path or '{{path: {{flags}}}}', got {short(e)}")
    return out, uncached


def _check_out_path(path: str, where: str) -> None:
    """An output must lie inside the workspace and must not be the pipeline's own files.

    DVC refuses outputs outside the repository; a stage writing dvc.lock,
    params.yaml or ``.pipeline/`` would destroy the record of what was run.
    """
    p = Path(path)
    if p.is_absolute() or ".." in p.parts or path in (".", ""):
        raise DagError(f"{where}: output '{path}' is outside the workspace; outputs must be paths "
                       f"inside it, such as data/x.parquet")
    if p.parts[0] in RESERVED:
        raise DagError(f"{where}: output '{path}' is the pipeline's own {p.parts[0]}; choose "
                       f"another path")


def _param_keys(entries, params_doc, where: str) -> list[str]:
    if entries is None:
        return []
    if not isinstance(entries, list):
        raise DagError(f"{where}: 'params' must be a list of keys of {PARAMS_FILE}, got "
                       f"{short(entries)}")
    keys = []
    for e in entries:
        if isinstance(e, str):
            names = [e]
        elif isinstance(e, dict):  # {other_params.yaml: [keys]} — only params.yaml is supported
            if len(e) != 1:
                raise DagError(f"{where}: a params entry that names a file must have one key (the "
                               f"file), got {short(e)}")
            (fname, names), = e.items()
            if fname != PARAMS_FILE:
                raise DagError(f"{where}: params from '{fname}' are not supported; use {PARAMS_FILE}")
            if not isinstance(names, list) or not all(isinstance(k, str) for k in names):
                raise DagError(f"{where}: params of {PARAMS_FILE} must be a list of keys, got "
                               f"{short(names)}")
        else:
            raise DagError(f"{where}: expected a params key, got {short(e)}")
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
        if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", name):
            raise DagError(f"{source}: stage name {short(name)}: use letters, digits, '_', '-', '.'")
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
            _check_out_path(o, where)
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
                env_rel = params_doc.get("env") if isinstance(params_doc, dict) else None
                if isinstance(env_rel, str) and dep == _norm(env_rel):
                    # the active environment, named in params.yaml: the user's to fix there
                    raise EnvironmentFileError(dep, None, "file not found; 'env:' in params.yaml "
                                                          "must name an environment file such as "
                                                          "data/envs/paper2d.yaml")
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
    params_doc = _load_yaml(root / PARAMS_FILE, ParamsError)
    if not isinstance(params_doc, dict):
        raise ParamsError(f"{root / PARAMS_FILE}: expected a YAML mapping at the top level")
    return parse_dag(_load_yaml(root / DVC_FILE, DagError), params_doc, root)


def _load_yaml(path: Path, error):
    if not path.is_file():
        raise error(f"{path}: not found; run from the project root (where dvc.yaml and "
                    f"params.yaml live)")
    return load_yaml(path, lambda problem: error(f"{path}: {problem}")) or {}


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
