"""More pairs, then wider networks, where the networks underfit: `pipeline run all` grows
``sample.n_pairs`` and then ``train.hidden_units``.

Where recall answers fewer than ``train.fit_target`` of the training pairs with a clear
path (the card's ``training.clear_share``, after ``train.fit_rounds``), the networks
underfit the layout: wide start and goal regions among many obstacles.  More epochs on
the same pairs raise that share and not the rate on fresh queries; more pairs do (README:
Layouts of other kinds, measured).  So after a complete run, ``pipeline run all`` doubles
``sample.n_pairs`` in params.yaml, at most to ``run.max_pairs``, and runs again, until the
share reaches the target or the pairs the cap.  Where the pairs are at the cap and the
networks still underfit, the networks are too small for the layout: it doubles
``train.hidden_units``, at most to ``run.max_hidden_units``, and trains again (a cap of 0,
or one at or below the current value: never; ``pipeline run all --no-grow``: not this
time).

The values live in params.yaml, the file every stage reads, not in some state of the
runner: dvc.lock records them, ``pipeline diff`` shows them, and ``dvc repro`` or a
colleague's ``pipeline run all`` on the committed files reproduces the grown model without
growing.  The line's value changes, its comment is kept and says where the number came from.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

from . import artifacts as art
from . import paths
from .env import load_env
from .errors import ParamsError, PipelineError
from .inputs import parse_yaml, read_text
from .modelcard import read_card
from .params import check_sizes, load_params, parse_params

PARAMS = "params.yaml"
BOM = "\ufeff"
_SECTION = re.compile(r"^([A-Za-z_][\w-]*)\s*:(.*)$")
_INDENT = re.compile(r"^(\s+)\S")
GROWN = "grown from {n} by pipeline run all ({cap})"


@dataclass(frozen=True)
class Growth:
    old: int
    new: int
    share: float
    target: float
    cap: int
    blocked: str | None = None  # why the pairs cannot grow although the networks underfit
    key: str = "sample.n_pairs"  # what grows: the pairs, or (at their cap) the networks' width
    cap_key: str = "run.max_pairs"
    pairs: int = 0  # with the width: the pairs, which grow no further, and their cap
    pairs_cap: int = 0
    depth_limited: bool = False  # blocked because the depth's points are the limit, not the fit

    def message(self) -> str:
        why = (f"run all: recall answers {self.share * 100:.1f}% of the training pairs with a "
               f"clear path (train.fit_target {self.target * 100:g}%)")
        if self.depth_limited:
            return f"{why}; {self.key} stays {self.old}: {self.blocked}"
        why += ": the networks underfit this layout"
        if self.blocked:
            return f"{why}; {self.key} stays {self.old}: {self.blocked}"
        if self.key == "train.hidden_units":
            return (f"{why}, and sample.n_pairs {self.pairs} grows no further (run.max_pairs "
                    f"{self.pairs_cap}); {self.key} {self.old} -> {self.new} in params.yaml "
                    f"({self.cap_key} {self.cap}), and the networks train again, wider")
        return (f"{why}; {self.key} {self.old} -> {self.new} in params.yaml ({self.cap_key} "
                f"{self.cap}), and the stages run again on the new pairs")


def decide(root: Path, results=()) -> Growth | None:
    """The growth the finished run calls for, or None: the share reached the target, the
    pairs reached ``run.max_pairs`` and the width ``run.max_hidden_units``, or the run used
    an imported dataset (the pairs are then the colleague's, not ours to redraw, nor the
    model ours to widen).  A growth of the pairs that would not fit in memory comes back
    ``blocked``, with the reason."""
    if any(r.detail in ("imported", "superseded by import") for r in results):
        return None
    params = load_params(root / PARAMS)
    n, cap, target = params.sample.n_pairs, params.run.max_pairs, params.train.fit_target
    width, width_cap = params.train.hidden_units, params.run.max_hidden_units
    if cap <= n and width_cap <= width:
        return None
    try:
        share = read_card(root / paths.MODEL_CARD)["training"]["clear_share"]["train"]
    except (PipelineError, KeyError, TypeError):
        return None  # no model, a damaged one, or one from before the share was measured
    if not isinstance(share, (int, float)) or share != share or share >= target:
        return None
    from .training import depth_limit  # (the train stage's warning says the same)

    limit = depth_limit(root, float(share), target)
    if limit:  # not the networks: the depth's points, which more pairs or width do not move
        key, old, top, cap_key = (("sample.n_pairs", n, cap, "run.max_pairs") if cap > n else
                                  ("train.hidden_units", width, width_cap, "run.max_hidden_units"))
        return Growth(old=old, new=old, share=float(share), target=target, cap=top,
                      blocked=limit, key=key, cap_key=cap_key, depth_limited=True)
    if cap <= n:  # the pairs at their cap: the networks are too small for this layout
        return Growth(old=width, new=min(width_cap, 2 * width), share=float(share),
                      target=target, cap=width_cap, key="train.hidden_units",
                      cap_key="run.max_hidden_units", pairs=n, pairs_cap=cap)
    growth = Growth(old=n, new=min(cap, 2 * n), share=float(share), target=target, cap=cap)
    bigger = dataclasses.replace(params, sample=dataclasses.replace(params.sample, n_pairs=growth.new))
    try:
        check_sizes(bigger, load_env(root / params.env).dimension)
    except PipelineError as exc:
        return dataclasses.replace(growth, blocked=str(exc))
    return growth


def apply(path: Path, growth: Growth) -> None:
    """Write the growth's new value into the params file at ``path`` (:func:`set_param`)."""
    set_param(path, growth.key, growth.old, growth.new, growth.cap_key)


def set_n_pairs(path: Path, old: int, new: int) -> None:
    """``sample.n_pairs: new`` into the params file at ``path`` (:func:`set_param`)."""
    set_param(path, "sample.n_pairs", old, new, "run.max_pairs")


def set_param(path: Path, key: str, old: int, new: int, cap_key: str) -> None:
    """Write ``key`` (``section.name``) ``: new`` into the params file at ``path``, changing
    only that line's value (its comment gains where the number came from, ``cap_key``), or
    adding the line where the file leaves the key to its default.  The result must parse to the same document
    with that one value changed, or nothing is written (:class:`ParamsError` says so)."""
    def fail(problem: str):
        return ParamsError(f"{path}: {problem}")

    name_of, key_of = key.split(".")
    line_re = re.compile(rf"^(\s+{re.escape(key_of)}\s*:\s*)([^\s#]+)(.*)$")

    def cannot(why: str):
        return fail(f"could not set {key} to {new} ({why}); set it yourself, or set "
                    f"{cap_key}: 0 (or run with --no-grow)")

    text = read_text(path, fail)
    bom = BOM if text.startswith(BOM) else ""
    text = text[len(bom):]
    expected = parse_yaml(text, fail)
    if not isinstance(expected, dict):
        raise cannot("the file is not a mapping")
    block = expected.get(name_of)
    if block is None:
        block = expected[name_of] = {}
    if not isinstance(block, dict):
        raise cannot(f"its key '{name_of}' is not a mapping")
    block[key_of] = new
    lines = text.splitlines(keepends=True)
    newline = "\r\n" if lines and lines[0].endswith("\r\n") else "\n"
    section, block_at, indent, hit = None, None, None, None
    for i, line in enumerate(lines):
        m = _SECTION.match(line)
        if m:
            section = m.group(1)
            if section == name_of:
                if m.group(2).split("#", 1)[0].strip():
                    raise cannot(f"its key '{name_of}' is not written as a block, one key per line")
                block_at = i
            continue
        if section == name_of:
            if indent is None and (ind := _INDENT.match(line)) and not line.lstrip().startswith("#"):
                indent = ind.group(1)
            if line_re.match(line):
                hit = i
    note = GROWN.format(n=old, cap=cap_key)
    if hit is not None:
        body = lines[hit].rstrip("\r\n")
        end = lines[hit][len(body):]
        m = line_re.match(body)
        comment = m.group(3)
        if "grown from" not in comment:
            if "#" in comment:
                head, tail = comment.split("#", 1)
                comment = f"{head}# {note}" + (f"; {tail.strip()}" if tail.strip() else "")
            else:
                comment = f"  # {note}"
        lines[hit] = f"{m.group(1)}{new}{comment}{end}"
    elif block_at is not None:
        lines.insert(block_at + 1, f"{indent or '  '}{key_of}: {new}  # {note}{newline}")
    else:
        if lines and not lines[-1].endswith(("\n", "\r")):
            lines[-1] += newline
        lines.append(f"{name_of}:{newline}  {key_of}: {new}  # {note}{newline}")
    out = "".join(lines)
    try:
        got = parse_yaml(out, fail)
    except ParamsError:
        raise cannot("this file's layout") from None
    if got != expected:  # the edit changed more than that value: a layout this edit misread
        raise cannot("this file's layout")
    parse_params(got, str(path))
    art.write_bytes(path, (bom + out).encode())
