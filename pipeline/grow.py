"""More pairs where the networks underfit: `pipeline run all` grows ``sample.n_pairs``.

Where recall answers fewer than ``train.fit_target`` of the training pairs with a clear
path (the card's ``training.clear_share``, after ``train.fit_rounds``), the networks
underfit the layout: wide start and goal regions among many obstacles.  More epochs on
the same pairs raise that share and not the rate on fresh queries; more pairs do (README:
Layouts of other kinds, measured).  So after a complete run, ``pipeline run all`` doubles
``sample.n_pairs`` in params.yaml, at most to ``train.fit_pairs``, and runs again, until the
share reaches the target or the pairs the cap (0 or a cap at or below n_pairs: never).

The count lives in params.yaml, the file every stage reads, not in some state of the
runner: dvc.lock records it, ``pipeline diff`` shows it, and ``dvc repro`` or a colleague's
``pipeline run all`` on the committed files reproduces the grown dataset without growing.
The line's value changes, its comment is kept and says where the number came from.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

from . import artifacts as art
from . import paths
from .errors import ParamsError
from .inputs import parse_yaml, read_text
from .params import load_params, parse_params

PARAMS = "params.yaml"
_SECTION = re.compile(r"^([A-Za-z_][\w-]*)\s*:(.*)$")
_N_PAIRS = re.compile(r"^(\s+n_pairs\s*:\s*)([^\s#]+)(.*)$")
GROWN = "grown from {n} by `pipeline run all` (train.fit_pairs)"


@dataclass(frozen=True)
class Growth:
    old: int
    new: int
    share: float
    target: float
    cap: int

    def message(self) -> str:
        return (f"run all: recall answers {self.share * 100:.1f}% of the training pairs with a "
                f"clear path (train.fit_target {self.target * 100:g}%): the networks underfit "
                f"this layout; sample.n_pairs {self.old} -> {self.new} in params.yaml "
                f"(train.fit_pairs {self.cap}), and the stages run again on the new pairs")


def decide(root: Path, results=()) -> Growth | None:
    """The growth the finished run calls for, or None: the share reached the target, the
    pairs reached ``train.fit_pairs``, or the run used an imported dataset (the pairs are
    then the colleague's, not ours to redraw)."""
    if any(r.detail in ("imported", "superseded by import") for r in results):
        return None
    params = load_params(root / PARAMS)
    n, cap, target = params.sample.n_pairs, params.train.fit_pairs, params.train.fit_target
    if cap <= n:
        return None
    try:
        card = json.loads((root / paths.MODEL_CARD).read_text())
        share = card["training"]["clear_share"]["train"]
    except (OSError, ValueError, KeyError, TypeError):
        return None  # no model, or one from before the share was measured
    if not isinstance(share, (int, float)) or share != share or share >= target:
        return None
    return Growth(old=n, new=min(cap, 2 * n), share=float(share), target=target, cap=cap)


def set_n_pairs(path: Path, old: int, new: int) -> None:
    """Write ``sample.n_pairs: new`` into the params file at ``path``, changing only that
    line's value (its comment gains where the number came from), or adding the line where
    the file leaves the key to its default; the result is parsed before it is written."""
    def fail(problem: str):
        return ParamsError(f"{path}: {problem}")

    text = read_text(path, fail)
    lines = text.splitlines(keepends=True)
    section, sample_at, hit = None, None, None
    for i, line in enumerate(lines):
        m = _SECTION.match(line)
        if m:
            section = m.group(1)
            rest = m.group(2).split("#", 1)[0].strip()
            if section == "sample":
                if rest:
                    raise fail("key 'sample' is written inline; to let `pipeline run all` grow "
                               f"sample.n_pairs to {new}, write it as a block (one key per "
                               f"line), or set train.fit_pairs: 0")
                sample_at = i
            continue
        if section == "sample" and _N_PAIRS.match(line):
            hit = i
    if hit is not None:
        m = _N_PAIRS.match(lines[hit].rstrip("\r\n"))
        end = lines[hit][len(lines[hit].rstrip("\r\n")):]
        comment = m.group(3)
        if "grown from" not in comment:
            note = GROWN.format(n=old)
            comment = (re.sub(r"#\s*", f"# {note}; ", comment, count=1) if "#" in comment
                       else f"  # {note}")
        lines[hit] = f"{m.group(1)}{new}{comment}{end}"
    elif sample_at is not None:
        lines.insert(sample_at + 1, f"  n_pairs: {new}  # {GROWN.format(n=old)}\n")
    else:
        if lines and not lines[-1].endswith("\n"):
            lines[-1] += "\n"
        lines.append(f"sample:\n  n_pairs: {new}  # {GROWN.format(n=old)}\n")
    out = "".join(lines)
    doc = parse_yaml(out, fail)
    if parse_params(doc, str(path)).sample.n_pairs != new:  # a layout this edit misread
        raise fail(f"could not set sample.n_pairs to {new} in this file's layout; set it "
                   f"yourself, or set train.fit_pairs: 0")
    art.write_bytes(path, out.encode())


def grow(root: Path, growth: Growth) -> None:
    set_n_pairs(root / PARAMS, growth.old, growth.new)
