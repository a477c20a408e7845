"""Obstacle environments: the YAML schema, its validation, and free-space queries.

The schema is a public interface (other people's files must load)::

    name: paper2d
    dimension: 2
    bounds:       {low: [-1, -1], high: [1, 1]}
    start_region: {low: [-1, 0.5], high: [-0.5, 1]}
    goal_region:  {low: [0.5, -1], high: [1, -0.5]}
    inflation: 0.1
    obstacles:
      - box:    {low: [-0.5, -0.1], high: [-0.2, 0.2]}
      - sphere: {center: [0.3, 0.3], radius: 0.1}

Every problem is reported as :class:`EnvironmentFileError` naming the file and
the key.  Inflation grows a box by ``inflation`` on every side (a conservative
superset of the rounded Minkowski sum) and a sphere's radius by ``inflation``.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import EnvironmentFileError
from .inputs import load_yaml, short
from .geometry import Box, Sphere, Obstacle

MAX_ENV_BYTES = 1 << 20  # an environment file is a few hundred bytes; refuse huge ones
MAX_COORD = 1e9  # |coordinate|, radius, inflation: squared distances stay far from overflow
NAME_RE = re.compile(r"^[a-z0-9_-]+$")
TOP_KEYS = {"name", "dimension", "bounds", "start_region", "goal_region", "inflation", "obstacles"}
REQUIRED_KEYS = TOP_KEYS - {"inflation", "obstacles"}


@dataclass(frozen=True)
class Region:
    """An axis-aligned box region ``low <= x <= high``."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    def as_box(self) -> Box:
        return Box(self.low, self.high)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        low = np.asarray(self.low)
        high = np.asarray(self.high)
        return low + (high - low) * rng.random((n, len(low)))

    def contains(self, points: np.ndarray) -> np.ndarray:
        pts = np.atleast_2d(points)
        return np.all((pts >= np.asarray(self.low)) & (pts <= np.asarray(self.high)), axis=1)

    def to_json(self) -> dict:
        return {"low": list(self.low), "high": list(self.high)}


@dataclass(frozen=True)
class Environment:
    """A validated obstacle environment.  Build it with :func:`load_env`."""

    name: str
    dimension: int
    bounds: Region
    start_region: Region
    goal_region: Region
    inflation: float
    obstacles: tuple[Obstacle, ...]

    # -- identity -------------------------------------------------------
    def to_json(self) -> dict:
        return {
            "name": self.name,
            "dimension": self.dimension,
            "bounds": self.bounds.to_json(),
            "start_region": self.start_region.to_json(),
            "goal_region": self.goal_region.to_json(),
            "inflation": self.inflation,
            "obstacles": [o.to_json() for o in self.obstacles],
        }

    def canonical_json(self) -> str:
        """Key-sorted, whitespace-free JSON: equal environments give equal strings."""
        return json.dumps(self.to_json(), sort_keys=True, separators=(",", ":"))

    @property
    def hash(self) -> str:
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()[:16]

    # -- geometry -------------------------------------------------------
    def inflated(self, extra: float | None = None) -> tuple[Obstacle, ...]:
        """Obstacles grown by the planning clearance (``extra`` overrides it)."""
        r = self.inflation if extra is None else extra
        return tuple(o.inflate(r) for o in self.obstacles)

    def in_bounds(self, points: np.ndarray) -> np.ndarray:
        return self.bounds.contains(points)

    def free(self, points: np.ndarray, inflated: bool = True) -> np.ndarray:
        """Boolean mask: inside bounds and outside every (inflated) obstacle."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        ok = self.in_bounds(pts)
        for o in self.inflated() if inflated else self.obstacles:
            ok &= ~o.contains(pts)
        return ok


# ---------------------------------------------------------------------------
# loading and validation


class _Checker:
    """Collects the context (file path) for error messages."""

    def __init__(self, path):
        self.path = path

    def fail(self, key, problem):
        raise EnvironmentFileError(self.path, key, problem)

    def number(self, value, key, *, positive=False, nonneg=False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"expected a number, got {short(value)}")
        v = float(value)
        if not math.isfinite(v):
            self.fail(key, f"expected a finite number, got {short(value)}")
        if abs(v) > MAX_COORD:
            self.fail(key, f"{v:g} is out of range: coordinates and sizes must lie within "
                           f"+-{MAX_COORD:g}; rescale the environment")
        if positive and v <= 0:
            self.fail(key, f"must be > 0, got {v}")
        if nonneg and v < 0:
            self.fail(key, f"must be >= 0, got {v}")
        return v

    def vector(self, value, key, dim) -> tuple[float, ...]:
        if not isinstance(value, (list, tuple)):
            self.fail(key, f"expected a list of {dim} numbers, got {short(value)}")
        if len(value) != dim:
            self.fail(key, f"expected {dim} numbers (dimension is {dim}), got {len(value)}")
        return tuple(self.number(v, f"{key}[{i}]") for i, v in enumerate(value))

    def mapping(self, value, key, allowed, required=None) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"expected a mapping with keys {sorted(allowed)}, got {short(value)}")
        unknown = set(map(str, value)) - set(allowed)
        if unknown:
            self.fail(
                f"{key}.{sorted(unknown)[0]}" if key else sorted(unknown)[0],
                f"unknown key; expected one of {sorted(allowed)}",
            )
        for req in sorted(required if required is not None else allowed):
            if req not in value:
                self.fail(f"{key}.{req}" if key else req, "missing required key")
        return value

    def region(self, value, key, dim) -> Region:
        m = self.mapping(value, key, {"low", "high"})
        low = self.vector(m["low"], f"{key}.low", dim)
        high = self.vector(m["high"], f"{key}.high", dim)
        for i, (lo, hi) in enumerate(zip(low, high)):
            if lo > hi:
                self.fail(f"{key}", f"low[{i}] = {lo} is greater than high[{i}] = {hi}")
        return Region(low, high)


def parse_env(doc, path="<environment>") -> Environment:
    """Validate a parsed YAML document and build an :class:`Environment`."""
    c = _Checker(path)
    if not isinstance(doc, dict):
        c.fail(None, f"expected a YAML mapping with keys {sorted(TOP_KEYS)}, got {type(doc).__name__}")
    c.mapping(doc, "", TOP_KEYS, REQUIRED_KEYS)
    name = doc["name"]
    if not isinstance(name, str) or not NAME_RE.match(name):
        c.fail("name", f"expected a name of lowercase letters, digits, '_' or '-', got {short(name)}")
    dim = doc["dimension"]
    if isinstance(dim, bool) or not isinstance(dim, int) or dim < 2:
        c.fail("dimension", f"expected an integer >= 2, got {short(dim)}")
    bounds = c.region(doc["bounds"], "bounds", dim)
    for i, (lo, hi) in enumerate(zip(bounds.low, bounds.high)):
        if not hi > lo:
            c.fail("bounds", f"the bounds must have positive extent, got low[{i}] = high[{i}] = {lo}")
    regions = {}
    for key in ("start_region", "goal_region"):
        reg = c.region(doc[key], key, dim)
        inside = all(bl <= lo and hi <= bh for lo, hi, bl, bh in
                     zip(reg.low, reg.high, bounds.low, bounds.high))
        if not inside:
            c.fail(key, f"the region {reg.to_json()} lies (partly) outside the bounds {bounds.to_json()}")
        regions[key] = reg
    inflation = c.number(doc.get("inflation", 0.0), "inflation", nonneg=True)
    raw_obs = doc.get("obstacles", [])
    if raw_obs is None:
        raw_obs = []
    if not isinstance(raw_obs, list):
        c.fail("obstacles", f"expected a list of obstacles, got {short(raw_obs)}")
    obstacles = []
    for i, item in enumerate(raw_obs):
        key = f"obstacles[{i}]"
        if not isinstance(item, dict) or len(item) != 1:
            c.fail(key, "expected exactly one of 'box: {low, high}' or 'sphere: {center, radius}'")
        (kind, body), = item.items()
        if kind == "box":
            reg = c.region(body, f"{key}.box", dim)
            obstacles.append(Box(reg.low, reg.high))
        elif kind == "sphere":
            m = c.mapping(body, f"{key}.sphere", {"center", "radius"})
            center = c.vector(m["center"], f"{key}.sphere.center", dim)
            radius = c.number(m["radius"], f"{key}.sphere.radius", nonneg=True)
            obstacles.append(Sphere(center, radius))
        else:
            c.fail(f"{key}.{kind}", "unknown obstacle type; expected 'box' or 'sphere'")
    env = Environment(name, dim, bounds, regions["start_region"], regions["goal_region"],
                      inflation, tuple(obstacles))
    for key in ("start_region", "goal_region"):
        if not _region_has_free_point(env, getattr(env, key)):
            c.fail(key, "the region lies entirely inside inflated obstacles; move it or reduce "
                        "'inflation'")
    return env


def _region_has_free_point(env: Environment, region: Region, per_axis: int = 9) -> bool:
    """True if a grid of points over the region (dimension <= 3) or random ones has a free point."""
    rng = np.random.default_rng(0)
    points = [region.sample(rng, 512)]
    if env.dimension <= 3:
        axes = [np.linspace(lo, hi, per_axis) for lo, hi in zip(region.low, region.high)]
        points.append(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, env.dimension))
    return bool(env.free(np.vstack(points)).any())


def load_env(path) -> Environment:
    """Read and validate an environment YAML file."""
    p = Path(path)
    if not p.is_file():
        raise EnvironmentFileError(p, None, "file not found; 'env:' in params.yaml must name an "
                                            "environment file such as data/envs/paper2d.yaml")
    doc = load_yaml(p, lambda problem: EnvironmentFileError(p, None, problem), MAX_ENV_BYTES)
    return parse_env(doc, p)


def env_from_json(text: str) -> Environment:
    """Rebuild an environment from its canonical JSON (as stored in artefacts)."""
    try:
        doc = json.loads(text)
    except (TypeError, ValueError) as exc:
        raise EnvironmentFileError("<artefact metadata>", None, f"not valid JSON ({exc})") from None
    return parse_env(doc, "<artefact metadata>")
