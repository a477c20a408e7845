"""Exact geometry of axis-aligned boxes and spheres in any dimension.

Two flavours of every test:

* numpy, vectorised over many points or segments (evaluation, sampling);
* plain Python closures over tuples (:func:`make_point_checker`,
  :func:`make_segment_checker`), for OMPL's per-state and per-motion callbacks,
  where allocating a numpy array per call costs more than the test itself
  (FINDINGS.md: 40 ms against 2.4 ms per path).

Obstacles are closed sets: touching counts as a collision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    low: tuple[float, ...]
    high: tuple[float, ...]

    @property
    def dimension(self) -> int:
        return len(self.low)

    def inflate(self, r: float) -> "Box":
        return Box(tuple(v - r for v in self.low), tuple(v + r for v in self.high))

    def contains(self, points: np.ndarray) -> np.ndarray:
        pts = np.atleast_2d(points)
        return np.all((pts >= np.asarray(self.low)) & (pts <= np.asarray(self.high)), axis=-1)

    def segments_hit(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Exact slab test: does segment p->q (arrays of shape (n, dim)) meet the box?"""
        p = np.atleast_2d(p).astype(float)
        d = np.atleast_2d(q).astype(float) - p
        lo = np.asarray(self.low)
        hi = np.asarray(self.high)
        t0 = np.zeros(len(p))
        t1 = np.ones(len(p))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # +-inf: unbounded slab
            ta = (lo - p) / d
            tb = (hi - p) / d
        parallel = d == 0
        outside = parallel & ((p < lo) | (p > hi))
        tmin = np.where(parallel, -np.inf, np.minimum(ta, tb))
        tmax = np.where(parallel, np.inf, np.maximum(ta, tb))
        t0 = np.maximum(t0, tmin.max(axis=1))
        t1 = np.minimum(t1, tmax.min(axis=1))
        return (t0 <= t1) & ~outside.any(axis=1)

    def to_json(self) -> dict:
        return {"box": {"low": list(self.low), "high": list(self.high)}}


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, ...]
    radius: float

    @property
    def dimension(self) -> int:
        return len(self.center)

    def inflate(self, r: float) -> "Sphere":
        return Sphere(self.center, self.radius + r)

    def contains(self, points: np.ndarray) -> np.ndarray:
        pts = np.atleast_2d(points)
        off = pts - np.asarray(self.center)
        return np.sum(off * off, axis=-1) <= self.radius * self.radius

    def segments_hit(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Exact test: is the closest point of segment p->q within the radius?"""
        p = np.atleast_2d(p).astype(float)
        d = np.atleast_2d(q).astype(float) - p
        c = np.asarray(self.center)
        dd = np.sum(d * d, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dd > 0, np.sum((c - p) * d, axis=1) / dd, 0.0)
        t = np.clip(t, 0.0, 1.0)
        closest = p + t[:, None] * d
        off = closest - c
        return np.sum(off * off, axis=1) <= self.radius * self.radius

    def to_json(self) -> dict:
        return {"sphere": {"center": list(self.center), "radius": self.radius}}


Obstacle = Box | Sphere


def points_free(points: np.ndarray, obstacles, low, high) -> np.ndarray:
    """Mask of points inside [low, high] and outside every obstacle."""
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    ok = np.all((pts >= np.asarray(low)) & (pts <= np.asarray(high)), axis=1)
    for o in obstacles:
        ok &= ~o.contains(pts)
    return ok


def segments_collide(p: np.ndarray, q: np.ndarray, obstacles) -> np.ndarray:
    """Mask of segments p[i]->q[i] that meet any obstacle (exact, not sampled)."""
    p = np.atleast_2d(p)
    hit = np.zeros(len(p), dtype=bool)
    for o in obstacles:
        hit |= o.segments_hit(p, q)
    return hit


def path_collisions(paths: np.ndarray, obstacles, low, high):
    """Per path of shape (n, m, dim): mask of colliding segments (n, m-1) and bad vertices (n, m)."""
    paths = np.asarray(paths, dtype=float)
    n, m, dim = paths.shape
    bad_vertex = ~points_free(paths.reshape(-1, dim), obstacles, low, high).reshape(n, m)
    p = paths[:, :-1].reshape(-1, dim)
    q = paths[:, 1:].reshape(-1, dim)
    bad_segment = segments_collide(p, q, obstacles).reshape(n, m - 1)
    return bad_segment, bad_vertex


# ---------------------------------------------------------------------------
# plain-Python checkers for OMPL callbacks


def _split(obstacles):
    boxes = tuple((tuple(o.low), tuple(o.high)) for o in obstacles if isinstance(o, Box))
    spheres = tuple((tuple(o.center), o.radius * o.radius) for o in obstacles if isinstance(o, Sphere))
    return boxes, spheres


def make_point_checker(obstacles, dim: int):
    """Return ``valid(x) -> bool`` for a sequence of ``dim`` floats (bounds not checked)."""
    boxes, spheres = _split(obstacles)
    rng = range(dim)

    if dim == 2:
        boxes2 = tuple((lo[0], lo[1], hi[0], hi[1]) for lo, hi in boxes)
        spheres2 = tuple((c[0], c[1], r2) for c, r2 in spheres)

        def valid2(x) -> bool:
            x0 = x[0]
            x1 = x[1]
            for a0, a1, b0, b1 in boxes2:
                if a0 <= x0 <= b0 and a1 <= x1 <= b1:
                    return False
            for c0, c1, r2 in spheres2:
                e0 = x0 - c0
                e1 = x1 - c1
                if e0 * e0 + e1 * e1 <= r2:
                    return False
            return True

        return valid2

    def valid(x) -> bool:
        xs = [x[i] for i in rng]
        for lo, hi in boxes:
            for i in rng:
                if not lo[i] <= xs[i] <= hi[i]:
                    break
            else:
                return False
        for c, r2 in spheres:
            s = 0.0
            for i in rng:
                e = xs[i] - c[i]
                s += e * e
            if s <= r2:
                return False
        return True

    return valid


def make_segment_checker(obstacles, dim: int):
    """Return ``free(p, q) -> bool``: segment p->q (lists of floats) misses every obstacle."""
    boxes, spheres = _split(obstacles)
    rng = range(dim)

    def free(p, q) -> bool:
        d = [q[i] - p[i] for i in rng]
        for lo, hi in boxes:
            t0 = 0.0
            t1 = 1.0
            for i in rng:
                di = d[i]
                pi = p[i]
                if di == 0.0:
                    if pi < lo[i] or pi > hi[i]:
                        break
                    continue
                ta = (lo[i] - pi) / di
                tb = (hi[i] - pi) / di
                if ta > tb:
                    ta, tb = tb, ta
                if ta > t0:
                    t0 = ta
                if tb < t1:
                    t1 = tb
                if t0 > t1:
                    break
            else:
                return False
        if spheres:
            dd = 0.0
            for i in rng:
                dd += d[i] * d[i]
            for c, r2 in spheres:
                if dd > 0.0:
                    t = 0.0
                    for i in rng:
                        t += (c[i] - p[i]) * d[i]
                    t /= dd
                    t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
                else:
                    t = 0.0
                s = 0.0
                for i in rng:
                    e = p[i] + t * d[i] - c[i]
                    s += e * e
                if s <= r2:
                    return False
        return True

    return free


# ---------------------------------------------------------------------------
# path measures


def path_length(states: np.ndarray) -> float:
    s = np.asarray(states, dtype=float)
    if len(s) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(s, axis=0), axis=1)))


def point_at_fraction(states: np.ndarray, fractions) -> np.ndarray:
    """Points at the given fractions of arc length along a polyline (shape (k, dim))."""
    s = np.asarray(states, dtype=float)
    seg = np.linalg.norm(np.diff(s, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    fr = np.asarray(fractions, dtype=float)
    if total == 0.0:
        return np.repeat(s[:1], len(fr), axis=0)
    target = fr * total
    idx = np.clip(np.searchsorted(cum, target, side="right") - 1, 0, len(seg) - 1)
    # skip zero-length segments: searchsorted(side=right) already lands past them
    with np.errstate(invalid="ignore", divide="ignore"):
        local = np.where(seg[idx] > 0, (target - cum[idx]) / seg[idx], 0.0)
    local = np.clip(local, 0.0, 1.0)
    return s[idx] + local[:, None] * (s[idx + 1] - s[idx])
