"""Every input file is read here, by one mechanism.

Environment files, params.yaml, dvc.yaml, dvc.lock, model cards and the state
under ``.pipeline/`` all go through :func:`load_yaml` or :func:`load_json`,
which give the same guarantees whoever calls them:

* size: a file larger than its bound is refused before it is read;
* decoding: UTF-8 only, a bad byte is reported with its offset;
* YAML 1.2, as DVC reads it (ruamel.yaml's safe loader): ``1e-3`` is a
  float, ``010`` is ten, ``yes`` is a string; no tags that build objects;
* duplicate keys are refused, keys must be strings;
* aliases are expanded within a bound (:data:`MAX_NODES` values), so an
  alias bomb is refused in milliseconds instead of exhausting memory;
* numbers: no NaN or infinity, integers within int64.

Each failure raises the caller's :class:`~pipeline.errors.PipelineError`
subclass (so the exit code stays the documented one for that file) with one
line naming the file and, where there is one, the key.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable

MAX_NODES = 200_000  # values in one document, aliases expanded: far above any real file
MAX_TEXT_BYTES = 1 << 20  # YAML and JSON inputs are a few kilobytes
INT_LIMIT = 2**63 - 1

ErrorFactory = Callable[[str], Exception]


def short(value, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for messages (never expands a huge value)."""
    if isinstance(value, (dict, list, tuple)):
        n = len(value)
        kind = "mapping" if isinstance(value, dict) else "list"
        return f"a {kind} of {n} entr{'y' if n == 1 else 'ies'}"
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def read_text(path, error: ErrorFactory, max_bytes: int = MAX_TEXT_BYTES) -> str:
    """The file's text, decoded as UTF-8; ``error(problem)`` builds the exception to raise."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > max_bytes:
            raise error(f"file is {size} bytes; it must be under {max_bytes} bytes")
        data = p.read_bytes()
    except FileNotFoundError:
        raise error("file not found") from None
    except OSError as exc:
        raise error(f"cannot read it ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"not a text file: byte 0x{data[exc.start]:02x} at offset {exc.start} is not "
                    f"UTF-8; save it as UTF-8 text") from None


def _yaml():
    from ruamel.yaml import YAML

    y = YAML(typ="safe", pure=True)  # the pure loader is the YAML 1.2 one
    y.allow_duplicate_keys = False
    return y


def parse_yaml(text: str, error: ErrorFactory):
    """Parse YAML 1.2 text and check it (see the module docstring)."""
    from ruamel.yaml.error import MarkedYAMLError, YAMLError

    try:
        doc = _yaml().load(text)
    except MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = (exc.problem or exc.context or "").strip()
        if "duplicate key" in problem:
            problem = problem.split(" with value")[0]
        raise error(f"malformed YAML{where}: {problem}") from None
    except YAMLError as exc:
        raise error(f"malformed YAML: {str(exc).strip().splitlines()[0]}") from None
    except TypeError as exc:  # an unhashable key: a mapping used as a key inside a list key
        raise error(f"malformed YAML: a key that is not a string ({exc})") from None
    except RecursionError:
        raise error("malformed YAML: nested too deeply") from None
    check_tree(doc, error)
    return doc


def load_yaml(path, error: ErrorFactory, max_bytes: int = MAX_TEXT_BYTES):
    """Read, decode, parse and check one YAML file; an empty file is ``None``."""
    return parse_yaml(read_text(path, error, max_bytes), error)


def load_json(path, error: ErrorFactory, max_bytes: int = MAX_TEXT_BYTES):
    """Read, decode, parse and check one JSON file (no NaN or Infinity)."""
    text = read_text(path, error, max_bytes)

    def no_constant(name):
        raise ValueError(f"{name} is not a number JSON allows")

    try:
        doc = json.loads(text, parse_constant=no_constant)
    except ValueError as exc:  # JSONDecodeError included
        raise error(f"not valid JSON ({exc})") from None
    except RecursionError:
        raise error("not valid JSON (nested too deeply)") from None
    check_tree(doc, error)
    return doc


def check_tree(doc, error: ErrorFactory, max_nodes: int = MAX_NODES) -> None:
    """String keys, finite numbers, int64 integers, at most ``max_nodes`` values.

    The walk follows shared (aliased) values each time they occur, as any use
    of the document would, and stops at ``max_nodes``: an alias bomb or a
    self-referencing alias is refused after a bounded amount of work.
    """
    stack = [(doc, "")]
    count = 0
    while stack:
        node, where = stack.pop()
        count += 1
        if count > max_nodes:
            raise error(f"more than {max_nodes} values (YAML aliases that expand without bound?); "
                        f"write the values out")
        if isinstance(node, dict):
            for k, v in node.items():
                if not isinstance(k, str):
                    raise error(f"key '{where}{short(k)}': keys must be strings, not "
                                f"{type(k).__name__}")
                stack.append((v, f"{where}{k}."))
        elif isinstance(node, list):
            stack.extend((v, f"{where.rstrip('.')}[{i}].") for i, v in enumerate(node))
        elif isinstance(node, float) and not math.isfinite(node):
            raise error(f"key '{where.rstrip('.')}': expected a finite number, got {node}")
        elif isinstance(node, int) and not isinstance(node, bool) and abs(node) > INT_LIMIT:
            raise error(f"key '{where.rstrip('.')}': {short(node, 24)} is too large "
                        f"(at most {INT_LIMIT})")


def expect_mapping(doc, error: ErrorFactory, what: str) -> dict:
    if not isinstance(doc, dict):
        raise error(f"expected {what}, got {short(doc)}")
    return doc
