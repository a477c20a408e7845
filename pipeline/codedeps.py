"""The code a stage runs: the project files its module imports, found in the source.

A stage's code dependencies in ``dvc.yaml`` are exactly this list, so that
editing one stage's code makes that stage (and its downstream) stale, never
its upstream.  ``tests/test_codedeps.py`` checks that ``dvc.yaml`` says the
same; ``python -m pipeline.codedeps`` prints each stage's list.

What counts as an import, statically (the module's whole source, also imports
inside functions, since they run when the function does):

* ``import a.b`` and ``from a.b import c`` (``c`` too when it is a module),
  relative or absolute, for modules whose file lies under the project root;
* a string constant that is exactly a project module's dotted name
  (``"pipeline.worker"``): the way a module names one that runs in another
  process (``python -m pipeline.worker``, the fork server's preload);
* the ``__init__.py`` of every package on the way.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGES = ("pipeline", "stages")


def _module_file(root: Path, dotted: str) -> Path | None:
    parts = dotted.split(".")
    if parts[0] not in PACKAGES:
        return None
    base = root.joinpath(*parts)
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def _package_inits(root: Path, dotted: str) -> list[Path]:
    parts = dotted.split(".")
    return [f for i in range(1, len(parts) + 1)
            if (f := root.joinpath(*parts[:i], "__init__.py")).is_file()]


def _dotted(root: Path, file: Path) -> str:
    rel = file.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(root: Path, file: Path) -> set[Path]:
    """The project files that ``file`` imports directly (see the module docstring)."""
    me = _dotted(root, file)
    package = me if file.name == "__init__.py" else me.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(file.read_text(), str(file))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names.add(mod)
            names.update(f"{mod}.{a.name}" for a in node.names)  # kept only if a module
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if node.value.split(".")[0] in PACKAGES and node.value.replace(".", "").isidentifier():
                names.add(node.value)
    found: set[Path] = set()
    for name in names:
        f = _module_file(root, name)
        if f is not None:
            found.add(f)
            found.update(_package_inits(root, name))
    found.discard(file)
    return found


def code_closure(root: Path, start: str | Path) -> list[str]:
    """Every project file ``start`` (a path relative to ``root``) runs, sorted, as posix paths."""
    root = Path(root).resolve()
    first = (root / start).resolve()
    seen: set[Path] = set()
    todo = [first, *_package_inits(root, _dotted(root, first))]
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        todo.extend(imports_of(root, f))
    return sorted(f.relative_to(root).as_posix() for f in seen)


def _python_m(cmd: str) -> list[str] | None:
    """The words of a command ``python... -m MODULE [ARGS]`` (MODULE a dotted name), else None."""
    words = cmd.split()
    if (len(words) >= 3 and words[0].startswith("python") and words[1] == "-m"
            and all(part.isidentifier() for part in words[2].split("."))):
        return words
    return None


def stage_module(cmd: str) -> str | None:
    """``stages/NAME.py`` for a command ``python -m stages.NAME``, else None."""
    words = _python_m(cmd)
    return words[2].replace(".", "/") + ".py" if words else None


def module_only(cmd: str) -> str | None:
    """MODULE for a command that is exactly ``python -m MODULE`` (no arguments), else None."""
    words = _python_m(cmd)
    return words[2] if words and len(words) == 3 else None


def defines_only(file: Path) -> bool:
    """Whether importing ``file`` runs nothing but definitions: its top level holds only a
    docstring, imports, function and class definitions, assignments without calls, and
    ``if __name__ == "__main__":`` blocks (without ``else``), as every shipped stage's
    does.  False for a file that cannot be read or parsed."""
    try:
        tree = ast.parse(Path(file).read_bytes())
    except (OSError, SyntaxError, ValueError):
        return False
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom, ast.FunctionDef, ast.AsyncFunctionDef,
                             ast.ClassDef)):
            continue
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            continue  # a docstring
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            if node.value is None or not any(isinstance(n, (ast.Call, ast.Await, ast.Yield))
                                             for n in ast.walk(node.value)):
                continue
            return False
        if (isinstance(node, ast.If) and not node.orelse and isinstance(node.test, ast.Compare)
                and isinstance(node.test.left, ast.Name) and node.test.left.id == "__name__"
                and len(node.test.ops) == 1 and isinstance(node.test.ops[0], ast.Eq)
                and isinstance(node.test.comparators[0], ast.Constant)
                and node.test.comparators[0].value == "__main__"):
            continue
        return False
    return True


def main(argv: list[str]) -> int:
    import yaml

    root = Path(argv[0]) if argv else Path(".")
    stages = yaml.safe_load((root / "dvc.yaml").read_text())["stages"]
    for name, body in stages.items():
        mod = stage_module(body["cmd"])
        if mod:
            print(f"{name}:")
            for f in code_closure(root, mod):
                print(f"      - {f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
