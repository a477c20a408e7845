"""constraints.txt, the locked environment that `make run` and `make test` install.

dvc.lock's hashes hold only for the versions they were made with (every artefact records
its writer's numpy, ompl, pyarrow and torch, and Parquet's footer the pyarrow): these
tests check that the lock pins every package the project pulls in, at versions that
pyproject.toml's ranges allow, so a fresh machine installs exactly that environment.
"""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parent.parent
PROJECT = "lmln-pipeline"


def _locked() -> dict[str, Version]:
    pins = {}
    for n, line in enumerate((ROOT / "constraints.txt").read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;]+)", line)
        assert m, f"constraints.txt:{n}: {line!r} is no exact pin NAME==VERSION"
        name = canonicalize_name(m[1])
        assert name not in pins, f"constraints.txt:{n}: {m[1]} pinned twice"
        pins[name] = Version(m[2])
    return pins


def _wanted() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["test"]]


def test_every_direct_dependency_is_pinned_within_its_range():
    pins = _locked()
    assert canonicalize_name(PROJECT) not in pins, "the project itself is installed editable, not pinned"
    for req in _wanted():
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} ({req}) is not in constraints.txt: run `make lock`"
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"constraints.txt pins {req.name}=={pins[name]}, outside pyproject.toml's {req}")


def test_the_lock_is_closed_over_the_installed_requirements():
    """Every package that the project and its test extra pull in, walked through the
    installed packages' own requirements (markers evaluated for this interpreter), is
    pinned: nothing of the install is left to the newest release of the day."""
    pins = _locked()
    env = default_environment()
    seen, todo, missing = set(), [(PROJECT, ("test",))], []
    while todo:
        name, extras = todo.pop()
        key = (canonicalize_name(name), extras)
        if key in seen:
            continue
        seen.add(key)
        if key[0] != canonicalize_name(PROJECT) and key[0] not in pins:
            missing.append(name)
        dist = metadata.distribution(name)
        for text in dist.requires or []:
            req = Requirement(text)
            active = req.marker is None or any(
                req.marker.evaluate({**env, "extra": extra}) for extra in ("",) + extras)
            if active:
                todo.append((req.name, tuple(sorted(req.extras))))
    assert not missing, f"installed but not pinned in constraints.txt: {sorted(set(missing))}"
    assert len({n for n, _ in seen}) > 20  # the walk reached the dependency tree


def test_the_artefacts_version_packages_are_pinned():
    """The packages whose versions every artefact records (pipeline.artifacts) are the
    ones whose upgrade changes every hash in dvc.lock: each is pinned."""
    from pipeline import artifacts

    pins = _locked()
    for name in artifacts._VERSION_PACKAGES:
        if canonicalize_name(name) != canonicalize_name(PROJECT):
            assert canonicalize_name(name) in pins, name
