"""Geometry: region sampling, exact segment tests against dense sampling, checker agreement."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from pipeline.env import Region
from pipeline.geometry import (Box, Sphere, make_point_checker, make_segment_checker,
                               path_length, point_at_fraction, segments_collide)

DIMS = st.sampled_from([2, 3, 4])
coord = st.floats(-2, 2, allow_nan=False, allow_infinity=False)


@st.composite
def boxes(draw, dim):
    a = np.array(draw(st.lists(coord, min_size=dim, max_size=dim)))
    size = np.array(draw(st.lists(st.floats(0.01, 1.5), min_size=dim, max_size=dim)))
    return Box(tuple(a.tolist()), tuple((a + size).tolist()))  # plain floats, as env files give


@st.composite
def spheres(draw, dim):
    c = draw(st.lists(coord, min_size=dim, max_size=dim))
    return Sphere(tuple(c), draw(st.floats(0.01, 1.2)))


@st.composite
def case(draw):
    dim = draw(DIMS)
    ob = draw(st.one_of(boxes(dim), spheres(dim)))
    p = np.array(draw(st.lists(st.floats(-3, 3), min_size=dim, max_size=dim)))
    q = np.array(draw(st.lists(st.floats(-3, 3), min_size=dim, max_size=dim)))
    return dim, ob, p, q


def _dense_hit(ob, p, q, n=4001):
    t = np.linspace(0, 1, n)[:, None]
    return bool(ob.contains(p + t * (q - p)).any())


def _distance(ob, x):
    """Euclidean distance of points x (n, dim) to the obstacle (0 inside)."""
    if isinstance(ob, Box):
        d = np.maximum(np.asarray(ob.low) - x, 0) + np.maximum(x - np.asarray(ob.high), 0)
        return np.linalg.norm(d, axis=1)
    return np.maximum(np.linalg.norm(x - np.asarray(ob.center), axis=1) - ob.radius, 0)


@settings(max_examples=400, deadline=None)
@given(case())
def test_exact_segment_test_agrees_with_dense_sampling(c):
    dim, ob, p, q = c
    exact = bool(ob.segments_hit(p[None], q[None])[0])
    if _dense_hit(ob, p, q):
        assert exact  # sampling can only miss collisions, never invent them
    if exact:
        # the exact test found a hit: the segment passes within one sampling step of the obstacle
        t = np.linspace(0, 1, 4001)[:, None]
        step = np.linalg.norm(q - p) / 4000
        assert _distance(ob, p + t * (q - p)).min() <= step + 1e-9


@settings(max_examples=400, deadline=None)
@given(case())
def test_python_checkers_agree_with_numpy(c):
    dim, ob, p, q = c
    free = make_segment_checker([ob], dim)
    assert free(p.tolist(), q.tolist()) == (not ob.segments_hit(p[None], q[None])[0])
    valid = make_point_checker([ob], dim)
    assert valid(p.tolist()) == (not ob.contains(p[None])[0])


@settings(max_examples=200, deadline=None)
@given(DIMS.flatmap(lambda d: st.tuples(st.just(d), st.lists(st.tuples(coord, st.floats(0, 2)),
                                                             min_size=d, max_size=d))),
       st.integers(0, 2**31 - 1))
def test_region_samples_lie_inside(dim_spec, seed):
    dim, spans = dim_spec
    low = tuple(a for a, _ in spans)
    high = tuple(a + w for a, w in spans)
    region = Region(low, high)
    pts = region.sample(np.random.default_rng(seed), 200)
    assert pts.shape == (200, dim)
    assert region.contains(pts).all()


def test_degenerate_segments():
    box = Box((0.0, 0.0), (1.0, 1.0))
    inside = np.array([[0.5, 0.5]])
    outside = np.array([[2.0, 2.0]])
    assert box.segments_hit(inside, inside)[0]
    assert not box.segments_hit(outside, outside)[0]
    # axis-parallel segment grazing the face counts as a collision (closed obstacles)
    assert box.segments_hit(np.array([[-1.0, 1.0]]), np.array([[2.0, 1.0]]))[0]
    assert not box.segments_hit(np.array([[-1.0, 1.01]]), np.array([[2.0, 1.01]]))[0]
    s = Sphere((0.0, 0.0), 1.0)
    assert s.segments_hit(np.array([[-2.0, 0.0]]), np.array([[2.0, 0.0]]))[0]
    assert not s.segments_hit(np.array([[-2.0, 1.01]]), np.array([[2.0, 1.01]]))[0]
    # a segment through the corner region of the box but outside it
    assert not segments_collide(np.array([[1.5, 0.0]]), np.array([[3.0, 1.5]]), [box])[0]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=2, max_size=12),
       st.floats(0, 1))
def test_point_at_fraction_splits_arc_length(points, f):
    path = np.array(points)
    total = path_length(path)
    assume(total > 1e-6)
    x = point_at_fraction(path, [f])[0]
    # the arc length from the start to x along the path equals f * total
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0], np.cumsum(seg)])
    target = f * total
    i = min(np.searchsorted(cum, target, side="right") - 1, len(seg) - 1)
    before = cum[i] + np.linalg.norm(x - path[i])
    assert before == pytest.approx(target, abs=1e-7 * max(1, total))


def test_point_at_fraction_endpoints_and_zero_length():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    pts = point_at_fraction(path, [0, 0.25, 0.5, 0.75, 1])
    assert np.allclose(pts, [[0, 0], [0.5, 0], [1, 0], [1, 0.5], [1, 1]])
    assert np.allclose(point_at_fraction(np.array([[2.0, 2.0], [2.0, 2.0]]), [0.5]), [[2, 2]])


def _pow_rounds_differently(n=200_000, seed=0, keep=40):
    """Radii whose square by ``r ** 2`` (libm pow) is not the product ``r * r`` (about one
    radius in 1,200 here)."""
    rng = np.random.default_rng(seed)
    return [r for r in rng.uniform(0.01, 1.2, n).tolist() if r ** 2 != r * r][:keep]


def test_every_checker_squares_the_same_way_on_a_sphere_surface():
    """A point exactly on a sphere's surface touches it (obstacles are closed) for the numpy
    tests, the plain-Python OMPL checkers and the compiled kernels alike.  Found by the
    Hypothesis test above: with r = 0.22836714253261986, ``r ** 2`` is one unit in the last
    place above ``r * r``, and checkers that squared one way or the other disagreed."""
    from types import SimpleNamespace

    from pipeline.fastpath import Obstacles

    radii = [0.22836714253261986] + _pow_rounds_differently()
    assert len(radii) > 10  # the case this guards must occur in the sample
    for r in radii:
        s = Sphere((0.0, 0.0), r)
        p = np.array([0.0, r])
        a, b = np.array([-1.0, r]), np.array([1.0, r])  # tangent at p
        assert s.contains(p[None])[0], r
        assert s.segments_hit(a[None], b[None])[0], r
        assert not make_point_checker([s], 2)(p.tolist()), r
        assert not make_segment_checker([s], 2)(a.tolist(), b.tolist()), r
        s3 = Sphere((0.0, 0.0, 0.0), r)
        assert not make_point_checker([s3], 3)([0.0, r, 0.0]), r
        assert not make_segment_checker([s3], 3)([-1.0, r, 0.0], [1.0, r, 0.0]), r
        env = SimpleNamespace(dimension=2, obstacles=[s],
                              bounds=SimpleNamespace(low=(-2.0, -2.0), high=(2.0, 2.0)))
        assert not Obstacles(env).paths_free(np.array([[a, b]]))[0], r
