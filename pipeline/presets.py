"""Named parameter sets (presets/NAME.yaml): complete params files, comments and all."""

from __future__ import annotations

import re
from pathlib import Path

from . import artifacts as art
from .errors import ParamsError
from .inputs import parse_yaml, read_text
from .params import parse_params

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
    if target.is_file():
        m = ENV_LINE.search(read_text(target, lambda problem: ParamsError(f"{target}: {problem}")))
        env_line = m.group(0) if m else None
    if env_line:
        text = ENV_LINE.sub(lambda _m: env_line, text, count=1)
    doc = parse_yaml(text, lambda problem: ParamsError(f"{src} with your env line: {problem}"))
    parse_params(doc, str(src))  # never write an invalid params.yaml
    art.write_bytes(target, text.encode())
    return f"params.yaml now holds preset '{name}' ({env_line or 'env from the preset'})"
