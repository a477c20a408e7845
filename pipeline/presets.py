"""Named parameter sets (presets/NAME.yaml): complete params files, comments and all."""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

from . import artifacts as art
from .errors import ParamsError
from .inputs import parse_yaml, read_text
from .params import parse_params, to_plain

ENV_LINE = re.compile(r"^env:.*$", re.MULTILINE)


def available(root: Path) -> list[str]:
    return sorted(p.stem for p in (root / "presets").glob("*.yaml"))


def apply_preset(name: str, root: Path) -> str:
    src = root / "presets" / f"{name}.yaml"
    if not src.is_file():
        raise ParamsError(f"unknown preset '{name}'; available: {', '.join(available(root)) or 'none'}")
    text = read_text(src, lambda problem: ParamsError(f"{src}: {problem}"))
    target = root / "params.yaml"
    env_line = None
    old = None
    if target.is_file():
        before = read_text(target, lambda problem: ParamsError(f"{target}: {problem}"))
        m = ENV_LINE.search(before)
        env_line = m.group(0) if m else None
        try:
            old = parse_yaml(before, lambda problem: ParamsError(problem))
        except ParamsError:
            old = None  # not YAML: nothing to list
    if env_line:
        text = ENV_LINE.sub(lambda _m: env_line, text, count=1)
    doc = parse_yaml(text, lambda problem: ParamsError(f"{src} with your env line: {problem}"))
    parse_params(doc, str(src))  # never write an invalid params.yaml
    art.write_bytes(target, text.encode())
    out = f"params.yaml now holds preset '{name}' ({env_line or 'env from the preset'})"
    changed = _changes(old, doc) if isinstance(old, dict) else []
    if changed:  # what the replaced file said otherwise: a user's own edits among them
        out += "; the values it replaced (old -> new):\n" + "\n".join(f"  {c}" for c in changed)
    return out


def _resolved(doc: dict) -> dict:
    """Every value a params document means, its defaults filled in (the document as it is
    where it does not parse)."""
    try:
        p = parse_params(doc)
    except ParamsError:
        return doc
    return {"env": p.env, "seed": p.seed,
            **{f.name: to_plain(getattr(p, f.name)) for f in fields(p)
               if f.name not in ("env", "seed", "raw")}}


def _changes(old: dict, new: dict) -> list[str]:
    """``key: old -> new`` for each value the new params file sets otherwise (a key only one of
    them names: ``(unset)``)."""
    from .diff import flatten  # `pipeline diff`'s params, dotted the same way

    ra, rb = _resolved(old), _resolved(new)
    if ra is old or rb is new:  # one does not parse: both as written
        ra, rb = old, new
    a, b = flatten(ra), flatten(rb)
    return [f"{k}: {a.get(k, '(unset)')} -> {b.get(k, '(unset)')}"
            for k in sorted(set(a) | set(b)) if a.get(k, "(unset)") != b.get(k, "(unset)")]
