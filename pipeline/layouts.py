"""Seeded generator of obstacle layouts nobody drew by hand.

Families (any dimension >= 2 unless noted; bounds [-1, 1]^dim, start region in
one corner, goal region in the opposite one, as in the paper):

* ``rooms``   walls across axis 0, each with one door, doors alternating between
              the two ends of axis 1: the path snakes (S-shaped rooms).
* ``walls``   walls across axis 0, each with one gap at a random place on every
              other axis: the path must find every gap.
* ``forest``  discs / balls of random radii scattered over the space.
* ``pillars`` a jittered grid of square pillars (boxes): many near-equal routes.
* ``block``   one central block that can be passed on every side, with smaller
              blocks beside it: a symmetric layout where routes tie.

:func:`generate` returns an environment document (the YAML schema of
:mod:`pipeline.env`) that is validated and proven solvable where the grid
check can decide (dimension <= 3); layouts it cannot use are redrawn with the
next sub-seed, so the same (family, dimension, seed) always gives the same file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from .env import parse_env
from .errors import InputError
from . import feasibility

FAMILIES = ("rooms", "walls", "forest", "pillars", "block")
MAX_TRIES = 50

# The generated suite that bench/suite.py measures on: two layouts of each
# family and dimensions 2, 3 and 4, none drawn by hand.
SUITE = (("rooms", 2, 1), ("rooms", 3, 1), ("walls", 2, 1), ("walls", 3, 1), ("walls", 4, 1),
         ("forest", 2, 1), ("forest", 3, 1), ("pillars", 2, 1), ("pillars", 3, 1),
         ("block", 2, 1), ("block", 3, 1), ("block", 4, 1))


def _regions(dim: int):
    """Start region near (-1, 1, 1, ...), goal region near (1, -1, -1, ...)."""
    s_lo = [-1.0] + [0.6] * (dim - 1)
    s_hi = [-0.6] + [1.0] * (dim - 1)
    g_lo = [0.6] + [-1.0] * (dim - 1)
    g_hi = [1.0] + [-0.6] * (dim - 1)
    return {"low": s_lo, "high": s_hi}, {"low": g_lo, "high": g_hi}


def _box(lo, hi):
    return {"box": {"low": [round(float(v), 4) for v in lo], "high": [round(float(v), 4) for v in hi]}}


def _sphere(c, r):
    return {"sphere": {"center": [round(float(v), 4) for v in c], "radius": round(float(r), 4)}}


def _wall(dim, x0, x1, gap_lo, gap_hi):
    """Boxes filling the slab x0 <= x[0] <= x1 except the window gap_lo..gap_hi (axes 1..dim-1)."""
    boxes = []
    lo = [x0] + [-1.0] * (dim - 1)
    hi = [x1] + [1.0] * (dim - 1)
    # peel the slab axis by axis: below and above the window on axis a, the rest narrowed to it
    cur_lo, cur_hi = list(lo), list(hi)
    for a in range(1, dim):
        if gap_lo[a - 1] > -1.0:
            b_hi = list(cur_hi)
            b_hi[a] = gap_lo[a - 1]
            boxes.append(_box(cur_lo, b_hi))
        if gap_hi[a - 1] < 1.0:
            b_lo = list(cur_lo)
            b_lo[a] = gap_hi[a - 1]
            boxes.append(_box(b_lo, cur_hi))
        cur_lo[a], cur_hi[a] = gap_lo[a - 1], gap_hi[a - 1]
    return boxes


def _rooms(dim, rng):
    n_walls = int(rng.integers(2, 4))
    xs = np.linspace(-1, 1, n_walls + 2)[1:-1] + rng.uniform(-0.08, 0.08, n_walls)
    obstacles = []
    for i, x in enumerate(xs):
        t = rng.uniform(0.04, 0.07)
        w = rng.uniform(0.35, 0.5)  # door width on axis 1
        at_top = i % 2 == 0
        g_lo = [1.0 - w if at_top else -1.0] + [-1.0] * (dim - 2)
        g_hi = [1.0 if at_top else -1.0 + w] + [1.0] * (dim - 2)
        obstacles += _wall(dim, x - t, x + t, g_lo, g_hi)
    return obstacles, 0.05


def _walls(dim, rng):
    n_walls = int(rng.integers(2, 4)) if dim <= 3 else 2
    xs = np.linspace(-1, 1, n_walls + 2)[1:-1] + rng.uniform(-0.06, 0.06, n_walls)
    obstacles = []
    for x in xs:
        t = rng.uniform(0.03, 0.06)
        # a window of a fixed share of the wall: wider per axis as the dimension grows
        w = rng.uniform(0.4, 0.6, dim - 1) * (1.0 if dim <= 3 else 1.4)
        c = rng.uniform(-1 + w / 2, 1 - w / 2)
        obstacles += _wall(dim, x - t, x + t, list(c - w / 2), list(c + w / 2))
    return obstacles, 0.05


def _forest(dim, rng):
    n = int(rng.integers(10, 16)) if dim == 2 else int(rng.integers(14, 22))
    obstacles = []
    for _ in range(n):
        r = rng.uniform(0.08, 0.18) if dim == 2 else rng.uniform(0.12, 0.25)
        c = rng.uniform(-0.85, 0.85, dim)
        obstacles.append(_sphere(c, r))
    return obstacles, 0.04


def _pillars(dim, rng):
    per_axis = 3 if dim <= 3 else 2
    axes = [np.linspace(-0.6, 0.6, per_axis) for _ in range(dim)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
    obstacles = []
    for c in grid:
        c = c + rng.uniform(-0.06, 0.06, dim)
        h = rng.uniform(0.09, 0.15)
        obstacles.append(_box(c - h, c + h))
    return obstacles, 0.04


def _block(dim, rng):
    h = rng.uniform(0.25, 0.35)
    obstacles = [_box([-h] * dim, [h] * dim)]
    # a small block beside the central one on each axis, both sides: symmetric up to jitter
    for a in range(dim):
        for sign in (-1, 1):
            c = np.zeros(dim)
            c[a] = sign * rng.uniform(0.65, 0.75)
            e = rng.uniform(0.06, 0.1)
            obstacles.append(_box(c - e, c + e))
    return obstacles, 0.05


_BUILDERS = {"rooms": _rooms, "walls": _walls, "forest": _forest, "pillars": _pillars, "block": _block}


def generate(family: str, dim: int, seed: int) -> dict:
    """A validated, solvable environment document for (family, dimension, seed)."""
    if family not in _BUILDERS:
        raise InputError(f"unknown layout family '{family}'; choose one of {', '.join(FAMILIES)}")
    if dim < 2:
        raise InputError(f"--dim: layouts need dimension >= 2, got {dim}")
    if seed < 0:
        raise InputError(f"--seed: must be >= 0, got {seed}")
    s_reg, g_reg = _regions(dim)
    for attempt in range(MAX_TRIES):
        rng = np.random.default_rng([seed, dim, FAMILIES.index(family), attempt])
        obstacles, inflation = _BUILDERS[family](dim, rng)
        doc = {"name": f"{family}{dim}d-s{seed}", "dimension": dim,
               "bounds": {"low": [-1.0] * dim, "high": [1.0] * dim},
               "start_region": s_reg, "goal_region": g_reg,
               "inflation": inflation, "obstacles": obstacles}
        try:
            env = parse_env(doc, f"<generated {family} {dim}D seed {seed}>")
        except Exception:  # a region swallowed by obstacles: redraw
            continue
        if _blocks_regions(env) or feasibility.check(env) == feasibility.PROVEN_UNSOLVABLE:
            continue
        return doc
    raise InputError(f"no solvable {family} layout in {dim}D found for seed {seed} "
                     f"in {MAX_TRIES} tries; try another seed")


def _blocks_regions(env, min_free: float = 0.6) -> bool:
    """True if the inflated obstacles cover much of a start or goal region."""
    rng = np.random.default_rng(0)
    for reg in (env.start_region, env.goal_region):
        if env.free(reg.sample(rng, 400)).mean() < min_free:
            return True
    return False


def to_yaml(doc: dict, comment: str = "") -> str:
    head = f"# {comment}\n" if comment else ""
    return head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100)


def write_layout(family: str, dim: int, seed: int, target: Path, force: bool = False) -> Path:
    """Write the layout to ``target``.  An existing file is replaced only with ``force`` or
    where it already holds exactly these bytes (the same command run again): otherwise
    :class:`InputError`, so that a hand-edited environment, or params.yaml, dvc.yaml or
    dvc.lock named by mistake, is never lost."""
    from . import artifacts as art

    text = _layout_bytes(family, dim, seed)
    target = Path(target)
    _check_target(target, text, force, "name the environment file to write (-o FILE)",
                  "pass --force to replace it, or -o another file")
    art.write_bytes(target, text)
    return target


def _check_target(target: Path, text: bytes, force: bool, if_dir: str, way_out: str) -> None:
    """InputError where ``target`` is a folder, or (without ``force``) a file that writing
    ``text`` would lose (:func:`_refuse_other`)."""
    if target.is_dir():
        raise InputError(f"{target}: is a folder; {if_dir}")
    if not force:
        _refuse_other(target, text, way_out)


def _refuse_other(target: Path, text: bytes, way_out: str) -> None:
    """InputError where ``target`` exists and does not hold exactly ``text`` (or cannot be
    read): a file that writing ``text`` would lose."""
    if not target.exists():
        return
    try:
        same = target.read_bytes() == text
    except OSError as exc:
        raise InputError(f"{target}: exists and cannot be read ({exc.strerror or exc}); "
                         f"-o another file") from None
    if not same:
        raise InputError(f"{target}: exists and holds something else (edited by hand, or another "
                         f"file); {way_out}")


def _layout_bytes(family: str, dim: int, seed: int) -> bytes:
    return to_yaml(generate(family, dim, seed),
                   f"generated by `pipeline layout {family} --dim {dim} --seed {seed}`").encode()


def write_suite(folder: Path, members=SUITE, force: bool = False) -> list[Path]:
    """Write every layout of the suite into ``folder``; return their paths.  Nothing is
    written where any of them would replace a file that holds something else (without
    ``force``)."""
    from . import artifacts as art

    folder = Path(folder)
    files = [(folder / f"{family}{dim}d-s{seed}.yaml", _layout_bytes(family, dim, seed))
             for family, dim, seed in members]  # each layout generated once
    for target, text in files:  # every target first: nothing is written where one is refused
        _check_target(target, text, force, "write the suite into another folder",
                      "pass --force to replace the suite's files, or write it into another folder")
    for target, text in files:
        art.write_bytes(target, text)
    return [target for target, _ in files]
