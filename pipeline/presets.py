"""Named parameter sets (presets/NAME.yaml): complete params files, comments and all."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from . import artifacts as art
from .errors import ParamsError
from .params import parse_params

ENV_LINE = re.compile(r"^env:.*$", re.MULTILINE)


def available(root: Path) -> list[str]:
    return sorted(p.stem for p in (root / "presets").glob("*.yaml"))


def apply_preset(name: str, root: Path) -> str:
    src = root / "presets" / f"{name}.yaml"
    if not src.is_file():
        raise ParamsError(f"unknown preset '{name}'; available: {', '.join(available(root)) or 'none'}")
    text = src.read_text()
    target = root / "params.yaml"
    env_line = None
    if target.is_file():
        m = ENV_LINE.search(target.read_text())
        env_line = m.group(0) if m else None
    if env_line:
        text = ENV_LINE.sub(lambda _m: env_line, text, count=1)
    parse_params(yaml.safe_load(text), str(src))  # never write an invalid params.yaml
    art.write_bytes(target, text.encode())
    return f"params.yaml now holds preset '{name}' ({env_line or 'env from the preset'})"
