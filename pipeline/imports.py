"""`pipeline import FILE.parquet`: take a shared dataset as the output of the stage that made it.

The file is checked (schema version, kind, the active environment), copied to
the stage's output path, and recorded in ``.pipeline/imports.json`` with its
hash.  While the workspace file still has that hash, the runner treats the
stage as done and skips every stage upstream of it, so training and evaluation
run from the import without planning again.  ``pipeline run --force`` on the
stage, or on one upstream of it, drops the import and recomputes.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from . import paths
from .dag import Dag
from .errors import ArtifactError
from .hashing import STATE_DIR, HashInfo, Hasher

IMPORTS = f"{STATE_DIR}/imports.json"
# outputs that only their own stage reads again (plan.reuse), so a shared dataset of that
# stage is its other output alone: data/paths_smooth.parquet imports without them
REUSE_STORES = frozenset({paths.SMOOTH_RESTARTS})


def read_imports(root: Path) -> dict:
    """The import records; a damaged file counts as no imports (the stages then just run)."""
    try:
        doc = json.loads((Path(root) / IMPORTS).read_text())
    except (OSError, ValueError, RecursionError):
        return {}
    if not isinstance(doc, dict):
        return {}
    return {k: v for k, v in doc.items() if isinstance(v, dict) and isinstance(v.get("path"), str)
            and isinstance(v.get("md5"), str)}


def write_imports(root: Path, doc: dict) -> None:
    p = Path(root) / IMPORTS
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".imports.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True))
    os.replace(tmp, p)


def _active_env(root: Path):
    """(name, hash) of the environment params.yaml names, or None if it cannot be read here
    (``pipeline run`` reports that itself before any stage)."""
    from .env import load_env
    from .errors import PipelineError
    from .params import load_params

    try:
        env = load_env(Path(root) / load_params(Path(root) / "params.yaml").env)
    except PipelineError:
        return None
    return env.name, env.hash


def check_imports(dag: Dag, hasher: Hasher, restore: bool = False) -> tuple[dict, dict]:
    """The imports that stand, ``{stage: record}``, and the problems of the others,
    ``{stage: message}``, each message naming the one command that gets out.

    An imported file is kept in the cache: when it is missing or was edited, ``restore``
    (``pipeline run``) brings the imported version back; ``pipeline status`` says so.  An
    import made for another environment than the active one does not stand: status flags
    its stage, and ``pipeline run`` refuses before any stage runs.
    """
    from .cache import Cache

    valid, problems = {}, {}
    records = {k: v for k, v in read_imports(dag.root).items() if k in dag.stages}
    if not records:
        return valid, problems
    active = _active_env(dag.root)
    cache = Cache(dag.root)
    for stage, rec in records.items():
        out = rec["path"]
        if active and rec.get("env_hash") and rec["env_hash"] != active[1]:
            problems[stage] = (
                f"the imported {out} ({rec.get('source')}) was made for environment "
                f"'{rec.get('env_name')}' (hash {rec['env_hash']}), the active one is '{active[0]}' "
                f"(hash {active[1]}); `pipeline run {stage} --force` drops the import and computes "
                f"the stage for the active environment")
            continue
        info = hasher.path(out)
        if info is not None and info.md5 == rec["md5"]:
            valid[stage] = rec
            continue
        what = "missing" if info is None else "modified"
        kept = HashInfo(rec["md5"], 0)
        if cache.has(kept):
            if restore:
                cache.restore(out, kept)
                valid[stage] = rec
            else:
                problems[stage] = (f"the imported {out} is {what}; `pipeline run` restores it from "
                                   f"the cache")
            continue
        problems[stage] = (f"the imported {out} is {what} and not in the cache; `pipeline run "
                           f"{stage} --force` drops the import and computes the stage")
    return valid, problems


def valid_imports(dag: Dag, hasher: Hasher) -> dict:
    """Imports that stand now: {stage: record}."""
    return check_imports(dag, hasher)[0]


def drop_imports(root: Path, stages) -> list[str]:
    doc = read_imports(root)
    dropped = [s for s in stages if s in doc]
    for s in dropped:
        del doc[s]
    if dropped:
        write_imports(root, doc)
    return dropped


RERUN_ADVICE = ": rerun the stage that makes it"


def _shared_file_problem(exc: ArtifactError) -> str:
    """A read failure of a file given to `pipeline import`, with advice about that file (it
    came from someone else: no stage here makes it) instead of the readers' "rerun the stage"."""
    text = str(exc)
    if text.endswith(RERUN_ADVICE):
        text = text[:-len(RERUN_ADVICE)]
    return (f"{text}; ask for the file again (a whole copy of a dataset this pipeline "
            f"wrote), or import another")


def import_dataset(dag: Dag, src: Path, env) -> str:
    from . import artifacts as art
    from .validate import validate

    src = Path(src)
    if not src.is_file():
        raise ArtifactError(f"{src}: no such file to import")
    try:
        meta = art.read_metadata(src)
    except ArtifactError as exc:  # a reader's advice is to rerun a stage: not this file's case
        raise ArtifactError(_shared_file_problem(exc)) from None
    art.check_metadata(src, meta, None, env)
    stage = meta.get("stage")
    if stage not in dag.stages:
        raise ArtifactError(f"{src}: made by stage '{stage}', which this pipeline does not have")
    st = dag.stages[stage]
    # uncached outs are side reports; a reuse store is read back only by the stage's own
    # incremental run, through the version dvc.lock records, never while an import stands
    cached = [o for o in st.outs if o not in st.uncached and o not in REUSE_STORES]
    if len(cached) != 1 or not cached[0].endswith(".parquet"):
        raise ArtifactError(f"{src}: is one of the outputs of stage '{stage}' ({', '.join(cached)}), "
                            f"not its whole output; importing it would leave the others stale or "
                            f"missing while `pipeline status` says up to date. Import the datasets "
                            f"of the dataset stages (endpoints, paths, midpoints)")
    try:
        table, _ = art.read_table(src, meta.get("kind"), env)  # the whole file must read
    except ArtifactError as exc:
        raise ArtifactError(_shared_file_problem(exc)) from None
    validate(src, table, meta.get("kind"), env.dimension, meta)  # what the stage's writer ensures
    del table
    target = cached[0]
    with art.atomic_path(Path(dag.root) / target) as tmp:
        shutil.copyfile(src, tmp)
    hasher = Hasher(Path(dag.root))
    info = hasher.path(target)
    hasher.save()
    from .cache import Cache

    Cache(Path(dag.root)).store(target, info)  # kept: a deleted or edited import comes back
    doc = read_imports(dag.root)
    doc[stage] = {"path": target, "md5": info.md5, "source": str(src),
                  "env_name": meta.get("env_name"), "env_hash": meta.get("env_hash"),
                  "kind": meta.get("kind")}
    write_imports(dag.root, doc)
    return (f"imported {src} as the output of stage '{stage}' ({target}); stages upstream of it "
            f"will be skipped while it is unchanged")


def superseded(dag: Dag, names: list[str], imported: dict, targets: list[str]) -> set[str]:
    """Stages of ``names`` not needed: reached from ``targets`` only through imported stages."""
    required: set[str] = set()
    frontier = [t for t in targets if t in names]
    while frontier:
        n = frontier.pop()
        if n in required:
            continue
        required.add(n)
        if n in imported:
            continue  # the import stands in for everything upstream of it
        frontier.extend(u for u in dag.upstream(n) if u in names)
    return {n for n in names if n not in required}
