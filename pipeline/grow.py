"""More pairs where the networks underfit: `pipeline run all` grows ``sample.n_pairs``.

Where recall answers fewer than ``train.fit_target`` of the training pairs with a clear
path (the card's ``training.clear_share``, after ``train.fit_rounds``), the networks
underfit the layout: wide start and goal regions among many obstacles.  More epochs on
the same pairs raise that share and not the rate on fresh queries; more pairs do (README:
Layouts of other kinds, measured).  So after a complete run, ``pipeline run all`` doubles
``sample.n_pairs`` in params.yaml, at most to ``run.max_pairs``, and runs again, until the
share reaches the target or the pairs the cap (0, or a cap at or below n_pairs: never;
``pipeline run all --no-grow``: not this time).

The count lives in params.yaml, the file every stage reads, not in some state of the
runner: dvc.lock records it, ``pipeline diff`` shows it, and ``dvc repro`` or a colleague's
``pipeline run all`` on the committed files reproduces the grown dataset without growing.
The line's value changes, its comment is kept and says where the number came from.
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
_N_PAIRS = re.compile(r"^(\s+n_pairs\s*:\s*)([^\s#]+)(.*)$")
_INDENT = re.compile(r"^(\s+)\S")
GROWN = "grown from {n} by pipeline run all (run.max_pairs)"


@dataclass(frozen=True)
class Growth:
    old: int
    new: int
    share: float
    target: float
    cap: int
    blocked: str | None = None  # why the pairs cannot grow although the networks underfit

    def message(self) -> str:
        why = (f"run all: recall answers {self.share * 100:.1f}% of the training pairs with a "
               f"clear path (train.fit_target {self.target * 100:g}%): the networks underfit "
               f"this layout")
        if self.blocked:
            return f"{why}; sample.n_pairs stays {self.old}: {self.blocked}"
        return (f"{why}; sample.n_pairs {self.old} -> {self.new} in params.yaml (run.max_pairs "
                f"{self.cap}), and the stages run again on the new pairs")


def decide(root: Path, results=()) -> Growth | None:
    """The growth the finished run calls for, or None: the share reached the target, the
    pairs reached ``run.max_pairs``, or the run used an imported dataset (the pairs are
    then the colleague's, not ours to redraw).  A growth whose pairs would not fit in
    memory comes back ``blocked``, with the reason."""
    if any(r.detail in ("imported", "superseded by import") for r in results):
        return None
    params = load_params(root / PARAMS)
    n, cap, target = params.sample.n_pairs, params.run.max_pairs, params.train.fit_target
    if cap <= n:
        return None
    try:
        share = read_card(root / paths.MODEL_CARD)["training"]["clear_share"]["train"]
    except (PipelineError, KeyError, TypeError):
        return None  # no model, a damaged one, or one from before the share was measured
    if not isinstance(share, (int, float)) or share != share or share >= target:
        return None
    growth = Growth(old=n, new=min(cap, 2 * n), share=float(share), target=target, cap=cap)
    bigger = dataclasses.replace(params, sample=dataclasses.replace(params.sample, n_pairs=growth.new))
    try:
        check_sizes(bigger, load_env(root / params.env).dimension)
    except PipelineError as exc:
        return dataclasses.replace(growth, blocked=str(exc))
    return growth


def set_n_pairs(path: Path, old: int, new: int) -> None:
    """Write ``sample.n_pairs: new`` into the params file at ``path``, changing only that
    line's value (its comment gains where the number came from), or adding the line where
    the file leaves the key to its default.  The result must parse to the same document
    with that one value changed, or nothing is written (:class:`ParamsError` says so)."""
    def fail(problem: str):
        return ParamsError(f"{path}: {problem}")

    def cannot(why: str):
        return fail(f"could not set sample.n_pairs to {new} ({why}); set it yourself, or set "
                    f"run.max_pairs: 0")

    text = read_text(path, fail)
    bom = BOM if text.startswith(BOM) else ""
    text = text[len(bom):]
    expected = parse_yaml(text, fail)
    if not isinstance(expected, dict):
        raise cannot("the file is not a mapping")
    sample = expected.get("sample")
    if sample is None:
        sample = expected["sample"] = {}
    if not isinstance(sample, dict):
        raise cannot("its key 'sample' is not a mapping")
    sample["n_pairs"] = new
    lines = text.splitlines(keepends=True)
    newline = "\r\n" if lines and lines[0].endswith("\r\n") else "\n"
    section, sample_at, indent, hit = None, None, None, None
    for i, line in enumerate(lines):
        m = _SECTION.match(line)
        if m:
            section = m.group(1)
            if section == "sample":
                if m.group(2).split("#", 1)[0].strip():
                    raise cannot("its key 'sample' is not written as a block, one key per line")
                sample_at = i
            continue
        if section == "sample":
            if indent is None and (ind := _INDENT.match(line)) and not line.lstrip().startswith("#"):
                indent = ind.group(1)
            if _N_PAIRS.match(line):
                hit = i
    note = GROWN.format(n=old)
    if hit is not None:
        body = lines[hit].rstrip("\r\n")
        end = lines[hit][len(body):]
        m = _N_PAIRS.match(body)
        comment = m.group(3)
        if "grown from" not in comment:
            if "#" in comment:
                head, tail = comment.split("#", 1)
                comment = f"{head}# {note}" + (f"; {tail.strip()}" if tail.strip() else "")
            else:
                comment = f"  # {note}"
        lines[hit] = f"{m.group(1)}{new}{comment}{end}"
    elif sample_at is not None:
        lines.insert(sample_at + 1, f"{indent or '  '}n_pairs: {new}  # {note}{newline}")
    else:
        if lines and not lines[-1].endswith(("\n", "\r")):
            lines[-1] += newline
        lines.append(f"sample:{newline}  n_pairs: {new}  # {note}{newline}")
    out = "".join(lines)
    try:
        got = parse_yaml(out, fail)
    except ParamsError:
        raise cannot("this file's layout") from None
    if got != expected:  # the edit changed more than that value: a layout this edit misread
        raise cannot("this file's layout")
    parse_params(got, str(path))
    art.write_bytes(path, (bom + out).encode())
