"""Incremental reruns after an environment edit (``plan.reuse: valid``, ``train.reuse: warm``).

A stage that reuses takes the previous version of an artefact, the one its own
entry in ``dvc.lock`` names, from the content-addressed cache (ours, or DVC's
``.dvc/cache`` when DVC ran it), never from the workspace file alone: DVC
deletes a stage's outputs before it runs it, and a workspace file may have been
edited.  The reused result is then a function of (that previous artefact, the
new environment, the params), and the artefact's metadata names it.

The runner (``PIPELINE_FORCE=1`` under ``pipeline run --force``) asks for a
fresh result; a stage then ignores the previous version.

Geometry helpers: exact batched path checks against the inflated obstacles
(:class:`pipeline.fastpath.Obstacles`), and the *freed space* of an edit (the
points that were inside an inflated obstacle of the old environment and are
free in the new one), used to find the pairs whose paths could now be shorter.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import yaml

from .fastpath import Obstacles

FORCE_ENV = "PIPELINE_FORCE"
CACHE_DIRS = (".pipeline/cache/files/md5", ".dvc/cache/files/md5")
GRID_CELLS = 40  # freed-space samples per axis of the bounds' longest side


def forced() -> bool:
    """True when the run asked for a fresh result (``pipeline run --force``)."""
    return os.environ.get(FORCE_ENV) == "1"


def _md5(path: Path) -> str:
    h = hashlib.md5()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# libyaml's parser where PyYAML has it (the same documents; a tenth of the time: 0.01 against
# 0.1 s for a 10,000-pair run's dvc.lock, read five times by an incremental run)
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _locked(root: Path, stage: str, section: str, rel: str) -> str | None:
    try:
        doc = yaml.load((Path(root) / "dvc.lock").read_text(), Loader=_LOADER) or {}
    except (OSError, yaml.YAMLError):
        return None
    entry = (doc.get("stages") or {}).get(stage) or {}
    for item in entry.get(section) or []:
        if isinstance(item, dict) and item.get("path") == rel and item.get("md5"):
            return str(item["md5"])
    return None


# how to reuse, not what a solve or a smoothing is: a change of these keeps the previous version
HOW_TO_REUSE = ("reuse", "reuse_gain")


def made_with(meta: dict, section: dict, seed) -> bool:
    """Whether an artefact's recorded params (its metadata) are ``section`` and its seed
    ``seed``, apart from the reuse settings (also inside nested sections): a solve or a
    smoothing made with other params is not what this run would make, so not reused."""
    def strip(d):
        return {k: strip(v) for k, v in d.items() if k not in HOW_TO_REUSE} if isinstance(d, dict) else d

    return strip(meta.get("params")) == strip(section) and meta.get("seed") == seed


def previous_version(root: Path, stage: str, rel: str, section: str = "outs"):
    """``(path, md5)`` of the version of ``rel`` that ``stage``'s lock entry records
    (``section`` ``outs`` or ``deps``), found in a cache or, when its bytes match,
    in the workspace; None when there is none."""
    root = Path(root)
    md5 = _locked(root, stage, section, rel)
    if md5 is None:
        return None
    for d in CACHE_DIRS:
        p = root / d / md5[:2] / md5[2:]
        if p.is_file():
            return p, md5
    ws = root / rel
    if ws.is_file() and _md5(ws) == md5:
        return ws, md5
    return None


def inflated_obstacles(env, grow: float | None = None) -> Obstacles:
    """The kernels' arrays of ``env``'s obstacles grown by ``grow`` (default: the inflation)."""
    return Obstacles(SimpleNamespace(dimension=env.dimension, obstacles=env.inflated(grow),
                                     bounds=env.bounds))


def paths_free(obs: Obstacles, paths: list, dim: int, batch: int = 4096) -> np.ndarray:
    """Exact check of ragged paths (list of (n_i, dim)); each is padded with its last vertex."""
    free = np.zeros(len(paths), dtype=bool)
    for lo in range(0, len(paths), batch):
        part = paths[lo:lo + batch]
        m = max((len(p) for p in part), default=1)
        arr = np.empty((len(part), max(m, 1), dim))
        ok = np.ones(len(part), dtype=bool)
        for i, p in enumerate(part):
            p = np.asarray(p, dtype=float).reshape(-1, dim)
            if not len(p):
                ok[i] = False
                arr[i] = 0.0
                continue
            arr[i, :len(p)] = p
            arr[i, len(p):] = p[-1]
        free[lo:lo + len(part)] = obs.paths_free(arr) & ok
    return free


def freed_points(old_env, new_env) -> tuple[np.ndarray, float]:
    """Grid samples of the space an edit freed, and the slack that makes them a cover.

    A sample is kept when it lies within ``slack`` of a point that was inside an
    inflated obstacle of ``old_env`` and is free in ``new_env`` (old obstacles
    grown by ``slack``, new ones shrunk by it), so every freed point is within
    ``slack`` of a kept sample.
    """
    dim = new_env.dimension
    low, high = np.asarray(new_env.bounds.low), np.asarray(new_env.bounds.high)
    h = float(np.max(high - low)) / GRID_CELLS
    slack = h * np.sqrt(dim) / 2
    shrunk = new_env.inflated(new_env.inflation - slack)
    pts = []
    for raw in old_env.obstacles:
        if raw in new_env.obstacles and old_env.inflation <= new_env.inflation:
            continue  # the same obstacle is still there, as large: nothing freed
        o = raw.inflate(old_env.inflation + slack)
        blo, bhi = _bbox(o)
        lo, hi = np.maximum(blo, low), np.minimum(bhi, high)
        if np.any(hi < lo):
            continue
        axes = [np.arange(a, b + h / 2, h) if b > a else np.array([a]) for a, b in zip(lo, hi)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
        keep = o.contains(grid)
        for n in shrunk:
            keep &= ~n.contains(grid)
        pts.append(grid[keep])
    pts = np.concatenate(pts) if pts else np.zeros((0, dim))
    return pts, float(slack)


def _bbox(o):
    if hasattr(o, "center"):
        c = np.asarray(o.center, dtype=float)
        return c - o.radius, c + o.radius
    return np.asarray(o.low, dtype=float), np.asarray(o.high, dtype=float)


def detour_bound(starts: np.ndarray, goals: np.ndarray, pts: np.ndarray, slack: float,
                 batch: int = 256) -> np.ndarray:
    """Per pair, a lower bound on the length of any path from start to goal through
    the freed space: min over samples x of |s - x| + |x - g|, less 2 * slack
    (the function is 2-Lipschitz in x).  +inf where nothing was freed."""
    out = np.full(len(starts), np.inf)
    if not len(pts) or not len(starts):
        return out
    for lo in range(0, len(starts), batch):
        s = starts[lo:lo + batch, None, :]
        g = goals[lo:lo + batch, None, :]
        d = np.linalg.norm(s - pts[None], axis=-1) + np.linalg.norm(pts[None] - g, axis=-1)
        out[lo:lo + batch] = d.min(axis=1) - 2 * slack
    return out


def near_points(paths: list, pts: np.ndarray, radius: float, dim: int, batch: int = 4096) -> np.ndarray:
    """Per path (list of (n_i, dim)), whether any of its segments passes within
    ``radius`` of one of ``pts`` (exact point-to-segment distances)."""
    out = np.zeros(len(paths), dtype=bool)
    if not len(pts) or not paths:
        return out
    a, b, owner = [], [], []
    for i, p in enumerate(paths):
        p = np.asarray(p, dtype=float).reshape(-1, dim)
        if len(p) == 1:
            p = np.vstack([p, p])
        a.append(p[:-1])
        b.append(p[1:])
        owner.append(np.full(len(p) - 1, i))
    a, b, owner = np.concatenate(a), np.concatenate(b), np.concatenate(owner)
    lo, hi = pts.min(axis=0) - radius, pts.max(axis=0) + radius
    reach = ~(np.any(np.maximum(a, b) < lo, axis=1) | np.any(np.minimum(a, b) > hi, axis=1))
    a, b, owner = a[reach], b[reach], owner[reach]
    for s in range(0, len(a), batch):
        aa, ab = a[s:s + batch, None, :], (b - a)[s:s + batch, None, :]
        t = np.clip(np.sum((pts[None] - aa) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-300),
                    0.0, 1.0)
        d2 = np.sum((aa + t[..., None] * ab - pts[None]) ** 2, axis=-1).min(axis=1)
        out[np.unique(owner[s:s + batch][d2 <= radius * radius])] = True
    return out
