"""A stage's full fingerprint: what its output depends on, code included.

Partial results that outlive a run (the plan stage's finished chunks) are
kept under this key, so a resumed run only ever reuses work done by the same
code, params and inputs; anything else is discarded.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path


def code_fingerprint() -> str:
    """MD5 over the source of the running package and the stage modules (sorted by name)."""
    pkg = Path(__file__).resolve().parent
    h = hashlib.md5()
    for base in (pkg, pkg.parent / "stages"):
        for f in sorted(base.rglob("*.py")):
            h.update(f.relative_to(pkg.parent).as_posix().encode() + b"\0")
            h.update(f.read_bytes() + b"\0")
    return h.hexdigest()


def stage_fingerprint(extra: dict) -> str:
    """sha256 over the running code (every module of the package and the stages) and
    ``extra``: the stage's params, seed, environment and input hashes.

    The code is hashed whole rather than per stage's dvc.yaml deps so that a stage
    run by hand or by ``dvc repro`` gets the same key as under `pipeline run`; an
    edit anywhere in the package at worst discards partial work, never mixes it.
    """
    key = {"code": code_fingerprint(), "extra": extra}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
