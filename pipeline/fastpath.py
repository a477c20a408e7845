"""Compiled kernels for verified recall: the hierarchy's forward pass and the exact
segment tests, one query or many, in a few microseconds.

At this size a recall is a few thousand multiply-adds; numpy spends more time
dispatching its ~50 calls per query than computing (FINDINGS.md: 24 us for
depth 3).  numba compiles the whole query (every expert's hierarchy, the
candidate lengths, the exact check of each candidate against the real
obstacles, the choice) into one call.  The kernels are cached on disk
(``cache=True``) in a folder per version of this file that every copy of the code
on the machine shares (:mod:`pipeline.kernel_cache`), so only the first use of a
version on a machine pays the compile.

Conventions (shared with :mod:`pipeline.recall`):

* ``W, b`` (the hierarchy's networks) and ``GW, Gb`` (the gate) are :func:`pack_layers`
  stacks of all networks' layers, float32, normalisation already folded in.  Node k
  (heap order, 1-based) of expert j is network ``j * E + k - 1`` for the E top nodes
  that every expert has its own copy of, and the shared ``K * E + k - 1 - E`` below
  them (:func:`pipeline.nets.network_layout`).
* Obstacles are closed sets (touching collides), as in :mod:`pipeline.geometry`:
  boxes ``(nb, dim)`` low/high, spheres ``(ns, dim)`` centres and squared radii.
* The kernels of one query compile without numba's reference counting (``_nrt=False``,
  numba's option for code that allocates nothing): they allocate no array and return
  none (:func:`_net` says which of its two buffers holds its output), so binding,
  slicing or passing an array costs nothing.  With reference counts, each of those is
  an atomic increment and decrement: a profile of the batched recall (perf, paper2d)
  put 26-32% of its time in NRT_incref/NRT_decref.  The small helpers are also inlined
  by numba into their callers.  Measured on this machine, one thread, paper2d's 500
  queries: 599,000-650,000 paths/s, against 543,000 with the reference counts gone but
  no inlining and 420,000 with both (the same answers, to the byte).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

from . import kernel_cache

kernel_cache.install()  # before the first @njit(cache=True) below: its locator is chosen then
kernel_cache.announce_compiles()


MAX_MIXES = 64  # choices of experts above the last expert level that _mixed tries (K at 2 levels)
PLAN_BLOCK = 64  # queries per block of _plan_many: each block allocates its scratch once
MIXED = -1  # the expert of an answer that mixes the experts' top levels (_mixed)
STITCHED = -2  # the expert of an answer stitched from two halves (_stitch)
PENDING = -3  # _answer found no clear path and left its full pass to _unanswered (full=False)
LANES = 8  # floats per vector of _layer (256 bits: AVX2, or two NEON registers)
RUN = 4  # vectors of outputs that _layer accumulates at once (32 outputs)
GROUP = 4  # queries that _layer_g runs through one network at once
GROUP_RUN = 2  # vectors of outputs per query that _layer_g accumulates at once


def _layer_codegen(n_queries: int, run_vecs: int):
    """LLVM code of one layer for ``n_queries`` inputs at once (:func:`_layer`, :func:`_layer_g`):
    ``run_vecs`` vectors of outputs accumulated per query and pass over the inputs.  Each
    output of each query is its bias, then one fused multiply-add per input in input
    order, so a query's outputs are the same bits whichever of the two kernels, and with
    how many other queries, computes them."""

    def codegen(context, builder, signature, args):
        t_w, t_b, t_layer, t_net, t_x, t_y, t_relu, t_out, t_in = signature.args
        w_v, b_v, layer_v, net_v, x_v, y_v, relu_v, out_v, in_v = args
        i64 = ir.IntType(64)
        vec = ir.VectorType(ir.FloatType(), LANES)
        vptr = vec.as_pointer()
        zero = ir.Constant(i64, 0)
        layer_v = context.cast(builder, layer_v, t_layer, types.int64)
        net_v = context.cast(builder, net_v, t_net, types.int64)
        out_v = context.cast(builder, out_v, t_out, types.int64)
        in_v = context.cast(builder, in_v, t_in, types.int64)
        relu_v = context.cast(builder, relu_v, t_relu, types.boolean)
        wa = context.make_array(t_w)(context, builder, w_v)
        ba = context.make_array(t_b)(context, builder, b_v)
        w_shape = cgutils.unpack_tuple(builder, wa.shape)
        w_rows = cgutils.get_item_pointer2(context, builder, wa.data, w_shape,
                                           cgutils.unpack_tuple(builder, wa.strides), t_w.layout,
                                           [layer_v, net_v, zero, zero])
        b_row = cgutils.get_item_pointer2(context, builder, ba.data,
                                          cgutils.unpack_tuple(builder, ba.shape),
                                          cgutils.unpack_tuple(builder, ba.strides), t_b.layout,
                                          [layer_v, net_v, zero])
        xa = context.make_array(t_x)(context, builder, x_v)
        ya = context.make_array(t_y)(context, builder, y_v)
        x_p, y_p = xa.data, ya.data
        # floats from one query's row of x (of y) to the next: the 2-D arrays' row length
        ldx = cgutils.unpack_tuple(builder, xa.shape)[-1]
        ldy = cgutils.unpack_tuple(builder, ya.shape)[-1]
        row_len = w_shape[3]  # floats from one input's row of weights to the next
        fmuladd = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(vec, [vec, vec, vec]), f"llvm.fmuladd.v{LANES}f32")
        vzero = ir.Constant(vec, [0.0] * LANES)
        splat = ir.Constant(ir.VectorType(ir.IntType(32), LANES), [0] * LANES)

        def const(k):
            return ir.Constant(i64, k)

        def load(p, offset):
            return builder.load(builder.bitcast(builder.gep(p, [offset]), vptr), align=4)

        def run(j0, n_vec):
            """Outputs j0 .. j0 + n_vec * LANES of every query."""
            bias = [load(b_row, builder.add(j0, const(k * LANES))) for k in range(n_vec)]
            acc = [[cgutils.alloca_once_value(builder, bias[k]) for k in range(n_vec)]
                   for _ in range(n_queries)]  # entry-block slots: LLVM keeps them in registers
            with cgutils.for_range(builder, in_v) as loop:
                row = builder.add(builder.mul(loop.index, row_len), j0)
                w = [load(w_rows, builder.add(row, const(k * LANES))) for k in range(n_vec)]
                for q in range(n_queries):
                    at = builder.add(builder.mul(const(q), ldx), loop.index)
                    xi = builder.insert_element(ir.Constant(vec, ir.Undefined),
                                                builder.load(builder.gep(x_p, [at])),
                                                ir.Constant(ir.IntType(32), 0))
                    xi = builder.shuffle_vector(xi, ir.Constant(vec, ir.Undefined), splat)
                    for k in range(n_vec):
                        builder.store(builder.call(fmuladd, [w[k], xi, builder.load(acc[q][k])]),
                                      acc[q][k])
            for q in range(n_queries):
                for k in range(n_vec):
                    v = builder.load(acc[q][k])
                    v = builder.select(relu_v, builder.select(builder.fcmp_ordered(">", v, vzero),
                                                              v, vzero), v)
                    at = builder.add(builder.mul(const(q), ldy), builder.add(j0, const(k * LANES)))
                    builder.store(v, builder.bitcast(builder.gep(y_p, [at]), vptr), align=4)

        step = run_vecs * LANES
        n_runs = builder.sdiv(out_v, const(step))
        with cgutils.for_range(builder, n_runs) as loop:
            run(builder.mul(loop.index, const(step)), run_vecs)
        done = builder.mul(n_runs, const(step))
        with cgutils.for_range(builder, builder.sdiv(builder.sub(out_v, done), const(LANES))) as loop:
            run(builder.add(done, builder.mul(loop.index, const(LANES))), 1)
        return context.get_dummy_value()

    return codegen


def _layer_sig(W, b, layer, net, x, y, relu, n_out, n_in, io_ndim):
    arrays = (W, 4), (b, 3), (x, io_ndim), (y, io_ndim)
    if not all(isinstance(a, types.Array) and a.dtype == types.float32 and a.layout == "C"
               and a.ndim == nd for a, nd in arrays):
        return None  # the code reads rows by shape: C-contiguous float32 only
    return types.void(W, b, layer, net, x, y, relu, n_out, n_in)


@intrinsic
def _layer(typingctx, W, b, layer, net, x, y, relu, n_out, n_in):
    """y[:n_out] = W[layer, net, :n_in, :n_out]^T x + b[layer, net, :n_out] (ReLU where
    ``relu``), a layer stored (in, out) as :func:`pack_layers` stores every layer but the
    last; n_out a multiple of LANES (the padded hidden width).

    Written as LLVM vector code: for each input i, the row W[i, j:j + 32] times x[i] is
    added into four vectors of accumulators held in registers, so no dot product ends in
    a horizontal sum (the (out, in) form of :func:`_dense` spends as many instructions on
    those sums as on the multiply-adds).  numba's own loops could not say this: its
    vectoriser keeps such accumulators in memory (measured slower, 0.57-1.18 us per
    network).  Measured on this project's 2-core machine, a 4 x 30 network of 2D inputs
    over 28 networks in turn: 0.23 us against 0.32 us (0.16 against 0.29 us when one
    network's weights stay in L1)."""
    sig = _layer_sig(W, b, layer, net, x, y, relu, n_out, n_in, 1)
    return None if sig is None else (sig, _layer_codegen(1, RUN))


@intrinsic
def _layer_g(typingctx, W, b, layer, net, x, y, relu, n_out, n_in):
    """:func:`_layer` for GROUP queries at once through the same network: x (GROUP, >= n_in)
    and y (GROUP, >= n_out), a query per row.  Each row of weights is loaded once for the
    group, so the weights are read from memory once per GROUP queries, not per query;
    a query's outputs are the same bits as :func:`_layer`'s.  Measured on this project's
    2-core machine (a one-off microbenchmark, 4 x 30 networks of 2D inputs, 70 networks
    in turn): 0.12 us per network and query against 0.21 us; 2 vectors of outputs per
    query at once were faster than 4 (0.16 us), and groups of 4 than of 6, 8 or 16
    (0.12-0.26 us)."""
    sig = _layer_sig(W, b, layer, net, x, y, relu, n_out, n_in, 2)
    return None if sig is None else (sig, _layer_codegen(GROUP, GROUP_RUN))


@intrinsic
def _runtime(typingctx, value):
    """``value`` as a run-time value, not a compile-time constant.  numba compiles a kernel
    once per literal argument value a caller passes (``_answer(..., 0, False, True)`` and
    ``_answer(..., tried, full)`` are two kernels, each compiled with everything it calls
    inlined): passed through this, every caller shares one.  Measured on a cold cache
    (this project's 2-core machine, paper2d's model): _answer compiled three times
    (15-42 s each) and _mixed twice (11-14 s each) before; the answers are the same bits."""
    plain = types.unliteral(value)

    def codegen(context, builder, signature, args):
        return context.cast(builder, args[0], value, plain)

    return plain(value), codegen


@njit(cache=True, nogil=True, fastmath=True, inline="always", _nrt=False)
def _dense(W, b, layer, net, x, y, relu, n_out, n_in):
    """y = W[layer, net, :n_out, :n_in] x + b[layer, net, :n_out] (ReLU where ``relu``), a layer
    stored (out, in): the output layer, whose few outputs (a point's coordinates, the
    gate's scores) would fill a fraction of :func:`_layer`'s vectors.  Eight outputs per
    pass over x, each a contiguous dot product that the compiler vectorises (fastmath
    lets it reorder the sum); eight at once hide the latency of each sum's reduction.
    Indexed in place: a view per layer would cost two atomic reference counts."""
    j = 0
    while j + 8 <= n_out:
        a0 = b[layer, net, j]
        a1 = b[layer, net, j + 1]
        a2 = b[layer, net, j + 2]
        a3 = b[layer, net, j + 3]
        a4 = b[layer, net, j + 4]
        a5 = b[layer, net, j + 5]
        a6 = b[layer, net, j + 6]
        a7 = b[layer, net, j + 7]
        for i in range(n_in):
            xi = x[i]
            a0 += W[layer, net, j, i] * xi
            a1 += W[layer, net, j + 1, i] * xi
            a2 += W[layer, net, j + 2, i] * xi
            a3 += W[layer, net, j + 3, i] * xi
            a4 += W[layer, net, j + 4, i] * xi
            a5 += W[layer, net, j + 5, i] * xi
            a6 += W[layer, net, j + 6, i] * xi
            a7 += W[layer, net, j + 7, i] * xi
        if relu:
            z = np.float32(0.0)
            a0 = max(a0, z)
            a1 = max(a1, z)
            a2 = max(a2, z)
            a3 = max(a3, z)
            a4 = max(a4, z)
            a5 = max(a5, z)
            a6 = max(a6, z)
            a7 = max(a7, z)
        y[j] = a0
        y[j + 1] = a1
        y[j + 2] = a2
        y[j + 3] = a3
        y[j + 4] = a4
        y[j + 5] = a5
        y[j + 6] = a6
        y[j + 7] = a7
        j += 8
    while j < n_out:
        acc = b[layer, net, j]
        for i in range(n_in):
            acc += W[layer, net, j, i] * x[i]
        y[j] = max(acc, np.float32(0.0)) if relu else acc
        j += 1


@njit(cache=True, nogil=True, fastmath=True, _nrt=False)
def _net(net, x, W, b, n_in, n_out, h0, h1):
    """Forward network ``net`` on input x (n_in,); returns True if the output (its first n_out
    entries) is in h1, False if in h0.

    All layers of all networks are one contiguous stack (:func:`pack_layers`): layer l of
    network ``net`` is ``W[l, net]`` (H, H), the hidden layers stored (in, out) for
    :func:`_layer` (the input layer uses the first n_in rows) and the output layer (out,
    in) for :func:`_dense` (its first n_out rows); H is the hidden width padded to a
    multiple of 8 with zeros.  Measured on this project's 2-core machine: about 0.23 us
    per 4x30 network (0.32 us with every layer in :func:`_dense`, 2.6 us when the layers
    were a tuple indexed at run time: the compiler then vectorised nothing)."""
    hid = W.shape[2]
    last = W.shape[0] - 1
    _layer(W, b, 0, net, x, h0, True, hid, n_in)
    a, c = h0, h1
    in_h1 = True  # where c is
    for layer in range(1, last):
        _layer(W, b, layer, net, a, c, True, hid, hid)
        a, c = c, a
        in_h1 = not in_h1
    _dense(W, b, last, net, a, c, False, n_out, hid)
    return in_h1


@njit(cache=True, nogil=True, fastmath=True, _nrt=False)
def _net_g(net, X, W, b, n_in, n_out, H0, H1, Y):
    """:func:`_net` for GROUP queries through network ``net`` at once: X (GROUP, >= n_in) their
    inputs, a query per row, Y (GROUP, >= n_out) their outputs; H0, H1 (GROUP, >= H) the
    hidden buffers.  Each query's outputs are the same bits as :func:`_net`'s."""
    hid = W.shape[2]
    last = W.shape[0] - 1
    _layer_g(W, b, 0, net, X, H0, True, hid, n_in)
    a, c = H0, H1
    for layer in range(1, last):
        _layer_g(W, b, layer, net, a, c, True, hid, hid)
        a, c = c, a
    for q in range(GROUP):
        _dense(W, b, last, net, a[q], Y[q], False, n_out, hid)


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _node_point(W, b, net, ia, ib, t, pts, x, h0, h1):
    """pts[t] = network ``net``'s point between pts[ia] and pts[ib]: the middle of its two
    inputs plus its offset (the scale folded into its last layer), so a point that lies
    on the chord costs the network nothing."""
    dim = pts.shape[1]
    for c in range(dim):
        x[c] = pts[ia, c]
        x[dim + c] = pts[ib, c]
    _place(pts, t, x, h1 if _net(net, x, W, b, 2 * dim, dim, h0, h1) else h0)


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _place(pts, t, x, y):
    """pts[t] = the middle of a network's two inputs x (2 dim) plus its output y (dim)."""
    dim = pts.shape[1]
    for c in range(dim):
        pts[t, c] = 0.5 * (x[c] + x[dim + c]) + y[c]


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _straighten(pts, pts64, ia, ib):
    """The points between ia and ib evenly on the chord pts64[ia] -> pts64[ib]."""
    for v in range(ia + 1, ib):
        f = (v - ia) / (ib - ia)
        for c in range(pts.shape[1]):
            pts[v, c] = pts64[ia, c] + f * (pts64[ib, c] - pts64[ia, c])


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _gate_key(score):
    """An expert's sort key from its gate score: highest first, a NaN last."""
    return -score if score == score else np.inf


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _net_of(node, expert, n_experts, m_e):
    """The network of ``node`` (heap order, 1-based) in ``expert``'s hierarchy."""
    return expert * m_e + node - 1 if node <= m_e else n_experts * m_e + node - 1 - m_e


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _recall_levels(W, b, expert, n_experts, m_e, depth, lvl_from, lvl_to, pts, x, h0, h1):
    """Fill the points of levels lvl_from..lvl_to of pts (2^depth + 1, dim) with expert
    ``expert``'s hierarchical recall (pts[0], pts[-1] and the levels above already set)."""
    m = 1 << depth
    for level in range(lvl_from, lvl_to + 1):
        n = 1 << (level - 1)
        step = m // n
        for i in range(n):
            ia = i * step  # node n + i, heap order (1-based)
            _node_point(W, b, _net_of(n + i, expert, n_experts, m_e), ia, ia + step,
                        ia + step // 2, pts, x, h0, h1)


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _recall_span(W, b, n_experts, m_e, depth, lvl_from, lo, hi, pts, x, h0, h1):
    """:func:`_recall_levels` from level lvl_from down, for the points inside pts[lo..hi] only
    (a segment of the path whose ends are set; its nodes are the shared ones)."""
    m = 1 << depth
    for level in range(lvl_from, depth + 1):
        n = 1 << (level - 1)
        step = m // n
        for i in range(lo // step, hi // step):
            ia = i * step
            _node_point(W, b, _net_of(n + i, 0, n_experts, m_e), ia, ia + step, ia + step // 2,
                        pts, x, h0, h1)


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _span_free(pts, pts64, lo, hi, low, high, box_lo, box_hi, sph_c, sph_r2):
    """Points lo..hi of pts inside the bounds, and the chain between them clear."""
    dim = pts.shape[1]
    for v in range(lo, hi + 1):
        for c in range(dim):
            pts64[v, c] = pts[v, c]
            if pts64[v, c] < low[c] or pts64[v, c] > high[c]:
                return False
    return not _segments_hit(pts64, lo, hi, 1, box_lo, box_hi, sph_c, sph_r2)


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _point_blocked(v, pts64, low, high, box_lo, box_hi, sph_c, sph_r2):
    """Is the point v (a row of float32) outside the bounds (NaN too) or in an obstacle?
    In an obstacle by the exact check's own test of the segment from v to itself (on
    pts64's first two rows, overwritten)."""
    for c in range(v.shape[0]):
        if not (low[c] <= v[c] <= high[c]):  # NaN too
            return True
        pts64[0, c] = v[c]
        pts64[1, c] = v[c]
    if box_lo.shape[0] == 0 and sph_c.shape[0] == 0:
        return False
    return _segments_hit(pts64, 0, 1, 1, box_lo, box_hi, sph_c, sph_r2)


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _vertex_blocked(v, low, high, box_lo, box_hi):
    """Is the recalled point v (a row of float32) outside the bounds (NaN too) or in a box
    (closed)?  Then no path with v as a vertex is clear by the exact check: the bounds by
    its own comparisons, a box (a closed set) because the slab test of a segment ending at v
    meets the box at t = 1 (rounding is monotone: the difference of two float32 values is
    exact in float64); and a path that :func:`_refine` completes keeps
    each point it recalls as a vertex, with the segments on both sides of it tested (a
    chord with an end in a box is never straightened).  Spheres are left to the exact check
    (its closest-point test rounds otherwise).  :func:`_point_blocked`'s answer without
    spheres (it tests the segment from v to itself), on no scratch."""
    for c in range(v.shape[0]):
        if not (low[c] <= v[c] <= high[c]):  # NaN too
            return True
    for o in range(box_lo.shape[0]):
        inside = True
        for c in range(v.shape[0]):
            p = np.float64(v[c])
            if p < box_lo[o, c] or p > box_hi[o, c]:
                inside = False
                break
        if inside:
            return True
    return False


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _points_blocked(pts, span, low, high, box_lo, box_hi):
    """Is a point pts[k * span] (0 < k * span < last) outside the bounds or in a box
    (:func:`_vertex_blocked`)?  Each ends a segment of :func:`_mixed`, whose exact check
    (:func:`_span_free`) then fails for every completion of it, so a choice with such a
    point is passed over with the answers unchanged."""
    for t in range(span, pts.shape[0] - 1, span):
        if _vertex_blocked(pts[t], low, high, box_lo, box_hi):
            return True
    return False


@njit(cache=True, nogil=True, _nrt=False)
def _mixed(W, b, order, n_experts, m_e, depth, top, pts, pts64, x, h0, h1, low, high, box_lo,
           box_hi, sph_c, sph_r2, max_combos, margin, adaptive, open_):
    """Search the experts' top levels node by node for a clear path into pts (its ends set):
    True if one is found.

    Every network is trained on the true endpoints of its interval (teacher-forced), so
    any expert's network of a node can take any other expert's points as inputs.  Below
    the last expert level (``top``) the segments are independent given their ends: for
    each choice of experts at the nodes above it (tried in ``order``, at most
    ``max_combos`` choices), each segment takes the first expert in ``order`` whose
    segment, completed by the shared levels, is clear.  So it finds a clear mix of
    experts wherever one exists among the choices tried, at K x 2^(top - 1) segment
    recalls per choice.  ``adaptive``: each segment recalled by :func:`_refine`."""
    if top < 2:
        return False  # one expert level: a mix is one expert's candidate, already tried
    m = 1 << depth
    n_up = (1 << (top - 1)) - 1  # expert nodes above the last expert level
    n_seg = n_up + 1  # segments (nodes) of the last expert level
    span = m // n_seg
    combos = 1
    for _ in range(n_up):
        combos = min(combos * n_experts, max_combos)
    for combo in range(combos):
        rest = combo
        for node in range(1, n_up + 1):  # heap order: every node after its parents
            e = order[rest % n_experts]
            rest //= n_experts
            level = 0
            while (1 << (level + 1)) <= node:
                level += 1
            step = m >> level
            ia = (node - (1 << level)) * step
            _node_point(W, b, _net_of(node, e, n_experts, m_e), ia, ia + step, ia + step // 2,
                        pts, x, h0, h1)
        if _points_blocked(pts, span, low, high, box_lo, box_hi):
            continue
        clear = True
        for sgi in range(n_seg):
            lo = sgi * span
            found = False
            for r in range(n_experts):
                e = order[r]
                if adaptive:
                    if not _refine(W, b, e, n_experts, m_e, depth, top - 1, lo, top, pts, pts64,
                                   x, h0, h1, margin, box_lo, box_hi, sph_c, sph_r2, open_, True,
                                   low, high):
                        continue  # a recalled point outside the bounds or in a box
                else:
                    _node_point(W, b, _net_of(n_seg + sgi, e, n_experts, m_e), lo, lo + span,
                                lo + span // 2, pts, x, h0, h1)
                    _recall_span(W, b, n_experts, m_e, depth, top + 1, lo, lo + span, pts, x,
                                 h0, h1)
                if _span_free(pts, pts64, lo, lo + span, low, high, box_lo, box_hi, sph_c,
                              sph_r2):
                    found = True
                    break
            if not found:
                clear = False
                break
        if clear:
            return True
    return False


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _segments_hit(v, first, last, step, box_lo, box_hi, sph_c, sph_r2, margin=0.0):
    """Does any segment v[k] -> v[k + step], k = first, first + step, ... < last (float64),
    meet an obstacle (grown by ``margin`` on every side, as :meth:`Env.inflated` grows
    them; 0: the obstacles themselves)?  Exact slab / closest-point tests.

    One call tests a whole chain: measured here, a call per segment cost about 0.1 us
    each (6 us for a 65-point path among 3 boxes, against 0.8 us in one call).  A box
    that lies clearly outside a segment's bounding box (by a margin of 1e-9, so that
    rounding never decides) is passed over with comparisons alone, before the slab
    test's divisions: the same answers."""
    dim = v.shape[1]
    for k in range(first, last, step):
        e = k + step
        for o in range(box_lo.shape[0]):
            apart = False
            for i in range(dim):
                lo = min(v[k, i], v[e, i])
                hi = max(v[k, i], v[e, i])
                eps = 1e-9 * (1.0 + abs(lo) + abs(hi))
                if box_hi[o, i] + margin < lo - eps or box_lo[o, i] - margin > hi + eps:
                    apart = True
                    break
            if apart:
                continue
            t0 = 0.0
            t1 = 1.0
            hit = True
            for i in range(dim):
                pi = v[k, i]
                d = v[e, i] - pi
                lo = box_lo[o, i] - margin
                hi = box_hi[o, i] + margin
                if d == 0.0:
                    if pi < lo or pi > hi:
                        hit = False
                        break
                    continue
                ta = (lo - pi) / d
                tb = (hi - pi) / d
                if ta > tb:
                    ta, tb = tb, ta
                if ta > t0:
                    t0 = ta
                if tb < t1:
                    t1 = tb
                if t0 > t1:
                    hit = False
                    break
            if hit:
                return True
        if sph_c.shape[0]:
            dd = 0.0
            for i in range(dim):
                w = v[e, i] - v[k, i]
                dd += w * w
            for o in range(sph_c.shape[0]):
                t = 0.0
                if dd > 0.0:
                    for i in range(dim):
                        t += (sph_c[o, i] - v[k, i]) * (v[e, i] - v[k, i])
                    t /= dd
                    t = min(1.0, max(0.0, t))
                s = 0.0
                for i in range(dim):
                    w = v[k, i] + t * (v[e, i] - v[k, i]) - sph_c[o, i]
                    s += w * w
                if margin == 0.0:
                    r2 = sph_r2[o]
                else:
                    rm = np.sqrt(sph_r2[o]) + margin
                    r2 = rm * rm
                if s <= r2:
                    return True
    return False


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _path_free(pts, low, high, box_lo, box_hi, sph_c, sph_r2):
    """Every vertex inside the bounds and no segment meeting an obstacle."""
    m, dim = pts.shape
    for v in range(m):
        for c in range(dim):
            if pts[v, c] < low[c] or pts[v, c] > high[c]:
                return False
    return not _segments_hit(pts, 0, m - 1, 1, box_lo, box_hi, sph_c, sph_r2)


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _length(pts):
    total = 0.0
    for v in range(pts.shape[0] - 1):
        s = 0.0
        for c in range(pts.shape[1]):
            s += (np.float64(pts[v + 1, c]) - np.float64(pts[v, c])) ** 2
        total += np.sqrt(s)
    return total


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _coarse_length(pts, stride):
    total = 0.0
    for v in range(0, pts.shape[0] - stride, stride):
        s = 0.0
        for c in range(pts.shape[1]):
            s += (np.float64(pts[v + stride, c]) - np.float64(pts[v, c])) ** 2
        total += np.sqrt(s)
    return total


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _refine(W, b, expert, n_experts, m_e, depth, known, lo, level0, pts, pts64, x, h0, h1,
            margin, box_lo, box_hi, sph_c, sph_r2, open_, early, low, high):
    """Complete the span of pts that a node of level ``level0`` splits, from pts[lo] to
    pts[lo + 2^(depth - level0 + 1)] (its ends set; the levels up to ``known`` already
    recalled), coarse to fine with ``expert``'s networks, running a node's network only
    where its span's chord meets an obstacle grown by ``margin`` (the environment's
    inflation: the clearance the training paths keep).  A span whose chord keeps that
    clearance is straightened, its inner points placed evenly on the chord, and nothing
    below it is recalled.

    Every point it recalls is the one the full hierarchy recalls (a node's inputs are its
    span's ends, which are the same), so where the full span is clear this one is too,
    and no longer; the caller checks the result exactly.

    ``early``: stop, the span left unfinished, at the first point recalled outside the
    bounds (``low``, ``high``) or in a box, and return False: the exact check of the span
    would fail there (:func:`_vertex_blocked`), so every answer is the same.  Else (and
    without ``early``) True.  Set where a try is unlikely to be clear: in the mix search
    (:func:`_mixed`) and the stitch's halves (:func:`_answer`'s ``early``);
    :func:`_grouped_tries` makes the same test from its second round on.  A query's first
    try goes without it: most first tries are clear, and there the test is all cost
    (``bench/batch_split.py`` splits a batch's time by how its queries were answered)."""
    dim = pts.shape[1]
    m = 1 << depth
    span = m >> (level0 - 1)
    hi = lo + span
    for v in range(lo, hi + 1):
        open_[v] = False
    open_[lo] = True
    for c in range(dim):
        pts64[lo, c] = pts[lo, c]
        pts64[hi, c] = pts[hi, c]
    for level in range(level0, depth + 1):
        n = 1 << (level - 1)
        step = m // n
        half = step // 2
        for i in range(lo // step, hi // step):
            ia = i * step
            if not open_[ia]:
                continue
            ib = ia + step
            if not _segments_hit(pts64, ia, ib, step, box_lo, box_hi, sph_c, sph_r2, margin):
                _straighten(pts, pts64, ia, ib)
                open_[ia] = False
                continue
            t = ia + half
            if level > known:
                _node_point(W, b, _net_of(n + i, expert, n_experts, m_e), ia, ib, t, pts, x,
                            h0, h1)
                if early and _vertex_blocked(pts[t], low, high, box_lo, box_hi):
                    return False
            for c in range(dim):
                pts64[t, c] = pts[t, c]
            open_[t] = True
    return True


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _straightens(margin, low, high):
    """May recall straighten spans (:func:`_refine`)?  Only where the clearance ``margin``
    dwarfs the float32 rounding of a straightened span's points (a relative 6e-8): 1e-5
    of the bounds' scale.  Without it a chord that only just misses an obstacle could
    have a rounded point inside it, and a network's point beside it would be lost."""
    scale = 1.0
    for c in range(low.shape[0]):
        scale = max(scale, abs(low[c]), abs(high[c]))
    return margin > 1e-5 * scale


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _refined_free(pts, pts64, open_, low, high, box_lo, box_hi, sph_c, sph_r2):
    """Is a path that :func:`_refine` completed clear (exactly, the real obstacles)?

    Its segments are of two kinds: those between points of the last level it recalled
    (``open_`` marks their first points), tested here; and those inside a straightened
    span, whose points lie on a chord that clears every obstacle by the margin, up to
    the float32 rounding of the points, far narrower (:func:`_straightens`): clear
    without a test."""
    m1, dim = pts.shape
    for v in range(m1):
        for c in range(dim):
            if pts[v, c] < low[c] or pts[v, c] > high[c]:
                return False
    for v in range(m1 - 1):
        if open_[v]:
            for c in range(dim):
                pts64[v, c] = pts[v, c]
                pts64[v + 1, c] = pts[v + 1, c]
            if _segments_hit(pts64, v, v + 1, 1, box_lo, box_hi, sph_c, sph_r2):
                return False
    return True


@njit(cache=True, nogil=True)
def _scratch(W, GW, n_experts, m1, dim):
    """:func:`_answer`'s scratch arrays for paths of m1 points: the two hidden buffers, the
    network input, the float64 copy of a candidate, the open spans, the experts' sort
    keys and their order."""
    width = max(W.shape[2], GW.shape[2])
    return (np.empty(width, dtype=np.float32), np.empty(width, dtype=np.float32),
            np.empty(2 * dim, dtype=np.float32), np.empty((m1, dim)),
            np.empty(m1, dtype=np.bool_), np.empty(n_experts), np.empty(n_experts, dtype=np.int64))


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _order(keys, order):
    """order = the indices of keys ascending, ties by index (a stable insertion sort: K is
    at most 16; np.argsort would allocate per query, and from 16 keys its quicksort no
    longer keeps ties in index order)."""
    n = keys.shape[0]
    for i in range(n):
        j = i
        while j > 0 and keys[order[j - 1]] > keys[i]:
            order[j] = order[j - 1]
            j -= 1
        order[j] = i


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _copy_path(cand, e, out):
    """out = cand[e], element by element (a slice assignment would make views)."""
    for v in range(out.shape[0]):
        for c in range(out.shape[1]):
            out[v, c] = cand[e, v, c]


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _copy_ends(cand, out):
    m = out.shape[0] - 1
    for c in range(out.shape[1]):
        out[0, c] = cand[0, 0, c]
        out[m, c] = cand[0, m, c]


@njit(cache=True, nogil=True, _nrt=False)
def _answer(W, b, GW, Gb, use_gate, n_experts, m_e, depth, start, goal, low, high, box_lo,
            box_hi, sph_c, sph_r2, margin, adaptive, cand, out, work, tried=0, full=True,
            early=False):
    """Answer one query into out (m, dim); returns (chosen expert, verified).

    The experts are tried in the order of the gate's scores (the expert it expects
    to win for these endpoints), or without a gate in the order of their coarse
    (top-level) lengths; each candidate is completed with the shared deeper levels
    and checked exactly against the obstacles, and the first collision-free one is
    the answer, so the usual query completes one candidate, not K.  If none is, a clear
    mix of the experts' top levels is searched for (:func:`_mixed`; expert -1); failing
    that, the shortest candidate is returned, unverified.

    ``adaptive`` (where :func:`_straightens` allows it): each candidate is first
    completed by :func:`_refine` (networks only where a chord needs them; ``margin``
    the clearance a straightened span keeps), the mix is searched with such segments,
    and the full hierarchy of every expert is tried after that only if nothing was
    clear, so what it answers without ``adaptive`` it answers with it (with a path no
    longer than the same expert's full one), and an unanswered query gets the same
    answer either way (after the adaptive tries: it costs more).

    ``work``: the scratch arrays of :func:`_scratch`, reused query after query (each
    array allocated per query cost about 0.05 us).  ``tried``: how many of the first
    adaptive tries are known not to be clear (:func:`_grouped_tries` made them): they
    are passed over, and everything else is as without it.

    ``full`` False (where recall straightens): after the adaptive tries and the mix, the
    full pass is left out, as it cannot find what they missed (a full candidate that is
    clear makes the same expert's adaptive one clear: the adaptive one is its segments
    where a span was recalled and, where one was straightened, a chord that clears every
    obstacle by the margin).  Only the experts' level-1 points are recalled into cand
    (:func:`_stitch` splits at them) and (PENDING, False) returned, out holding scratch:
    :func:`_full_pass` then gives the unverified answer where it is needed.

    ``early`` (the stitch's halves): each adaptive try stops at its first point recalled
    outside the bounds or in a box (:func:`_refine`), with the same answers."""
    h0, h1, x, pts64, open_, keys, order = work
    dim = start.shape[0]
    m = 1 << depth
    top = 0
    while (1 << (top + 1)) - 1 <= m_e and top < depth:
        top += 1
    levels = top  # the levels with a copy per expert
    for e in range(n_experts):
        for c in range(dim):
            cand[e, 0, c] = start[c]
            cand[e, m, c] = goal[c]
    if use_gate:
        for c in range(dim):
            x[c] = start[c]
            x[dim + c] = goal[c]
        scores = h1 if _net(0, x, GW, Gb, 2 * dim, n_experts, h0, h1) else h0
        for e in range(n_experts):
            keys[e] = _gate_key(scores[e])
        top = 0  # every level is computed when the candidate's turn comes
    elif n_experts == 1:
        keys[0] = 0.0
        top = 0
    else:
        for e in range(n_experts):
            _recall_levels(W, b, e, n_experts, m_e, depth, 1, top, cand[e], x, h0, h1)
            length = _coarse_length(cand[e], m >> top)
            keys[e] = length if length == length else np.inf
    _order(keys, order)
    adaptive = adaptive and _straightens(margin, low, high)
    if adaptive:
        for r in range(tried, n_experts):
            e = order[r]
            if not _refine(W, b, e, n_experts, m_e, depth, top, 0, 1, cand[e], pts64, x, h0, h1,
                           margin, box_lo, box_hi, sph_c, sph_r2, open_, early, low, high):
                continue  # (early) a recalled point outside the bounds or in a box
            if _refined_free(cand[e], pts64, open_, low, high, box_lo, box_hi, sph_c, sph_r2):
                _copy_path(cand, e, out)
                return e, True
        _copy_ends(cand, out)
        if n_experts > 1 and _mixed(W, b, order, n_experts, m_e, depth, levels, out, pts64, x,
                                    h0, h1, low, high, box_lo, box_hi, sph_c, sph_r2, MAX_MIXES,
                                    margin, _runtime(True), open_):
            return MIXED, True
        if not full:
            for e in range(n_experts):
                _recall_levels(W, b, e, n_experts, m_e, depth, 1, 1, cand[e], x, h0, h1)
            return PENDING, False
        top = 0  # straightened spans overwrote recalled points: the full pass redoes them
    best, ok = _full_pass(W, b, order, n_experts, m_e, depth, top + 1, cand, out, pts64, x, h0,
                          h1, low, high, box_lo, box_hi, sph_c, sph_r2)
    if ok:
        return best, True
    _copy_ends(cand, out)
    if not adaptive and n_experts > 1 and _mixed(W, b, order, n_experts, m_e, depth, levels,
                                                 out, pts64, x, h0, h1, low, high, box_lo,
                                                 box_hi, sph_c, sph_r2, MAX_MIXES, margin,
                                                 _runtime(False), open_):
        return MIXED, True
    _copy_path(cand, best, out)
    return best, False


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _full_pass(W, b, order, n_experts, m_e, depth, lvl_from, cand, out, pts64, x, h0, h1, low,
               high, box_lo, box_hi, sph_c, sph_r2):
    """Every expert's full hierarchy (levels lvl_from..depth recalled into cand), in
    ``order``: (e, True) with out = cand[e] for the first that is exactly clear, else (the
    shortest one, False), out unchanged."""
    m1, dim = out.shape
    best = order[0]
    best_len = np.inf
    for r in range(n_experts):
        e = order[r]
        _recall_levels(W, b, e, n_experts, m_e, depth, lvl_from, depth, cand[e], x, h0, h1)
        for v in range(m1):
            for c in range(dim):
                pts64[v, c] = cand[e, v, c]
        if _path_free(pts64, low, high, box_lo, box_hi, sph_c, sph_r2):
            _copy_path(cand, e, out)
            return e, True
        length = _length(cand[e])
        if length < best_len:
            best, best_len = e, length
    return best, False


@njit(cache=True, nogil=True, _nrt=False)
def _stitch(W, b, GW, Gb, use_gate, n_experts, m_e, depth, start, goal, low, high, box_lo,
            box_hi, sph_c, sph_r2, margin, adaptive, cand, out, work, swork):
    """After :func:`_answer` found no clear path for start -> goal (``cand`` then holds
    at least every expert's level-1 point): split the query at a network's midpoint and answer
    each half afresh, as a query of its own, one level shallower (2^(d-1) + 1 points
    each, so the stitched path has the 2^d + 1 points of any answer).  The midpoints
    are the experts' level-1 points, in the order the experts were tried; a midpoint
    outside the bounds or in an obstacle is passed over.  Only networks and the exact
    check are involved: each half is the whole recall (gate, experts, mixes) on a
    shorter query, whose route is less often ambiguous than the whole one's.  True (out
    holds the stitched path, checked exactly, half by half) or False (out unchanged).

    ``swork``: :func:`_stitch_scratch` (its last array keeps the outer order of the experts:
    :func:`_unanswered` reads it after a stitch that fails).  Depth 2 or more (a half of
    depth 1 at least).

    Each half gets the whole of :func:`_answer`, mix included (the full pass too where
    recall does not straighten; where it does, the full pass cannot answer what the
    adaptive tries missed, see ``full`` there, and is left out): measured on
    12 kept models with unanswered queries, halves with the candidates' first pass only
    answered 0.2-1.8 points fewer queries (clutter3d 98.2% against 99.0%, a 3D slab
    88.8% against 90.6%), for a query that still fails costing 0.9-1.6 times its
    unstitched time instead of 1.1-4 times (0.2-2.4 ms; its RRT repair costs more)."""
    if depth < 2:
        return False
    h0, h1, x, pts64, open_, keys, order = work
    cand2, first, second, tried = swork
    m = out.shape[0] - 1
    half = m // 2
    dim = out.shape[1]
    for r in range(n_experts):
        tried[r] = order[r]  # the halves' answers reorder ``order``
    hwork = (h0, h1, x, pts64[:half + 1], open_[:half + 1], keys, order)
    for r in range(n_experts):
        e = tried[r]
        usable = True
        for q in range(r):  # the same point as an earlier expert's: tried already
            same = True
            for c in range(dim):
                if cand[tried[q], half, c] != cand[e, half, c]:
                    same = False
                    break
            if same:
                usable = False
                break
        if not usable or _point_blocked(cand[e, half], pts64, low, high, box_lo, box_hi, sph_c,
                                        sph_r2):
            continue
        mid = cand[e, half]
        if not _answer(W, b, GW, Gb, use_gate, n_experts, m_e, depth - 1, start, mid, low, high,
                       box_lo, box_hi, sph_c, sph_r2, margin, adaptive, cand2, first, hwork,
                       _runtime(0), _runtime(False), _runtime(True))[1]:
            continue
        if not _answer(W, b, GW, Gb, use_gate, n_experts, m_e, depth - 1, mid, goal, low, high,
                       box_lo, box_hi, sph_c, sph_r2, margin, adaptive, cand2, second, hwork,
                       _runtime(0), _runtime(False), _runtime(True))[1]:
            continue
        for v in range(half + 1):
            for c in range(dim):
                out[v, c] = first[v, c]
                out[half + v, c] = second[v, c]
        return True
    return False


@njit(cache=True, nogil=True)
def _stitch_scratch(n_experts, m1, dim):
    """:func:`_stitch`'s arrays for paths of m1 points: the halves' candidates, the two
    halves and the outer order of the experts."""
    h1 = (m1 - 1) // 2 + 1
    return (np.empty((n_experts, h1, dim), dtype=np.float32), np.empty((h1, dim), dtype=np.float32),
            np.empty((h1, dim), dtype=np.float32), np.empty(n_experts, dtype=np.int64))


@njit(cache=True, nogil=True, inline="always")
def _unanswered(W, b, GW, Gb, use_gate, n_experts, m_e, depth, start, goal, low, high, box_lo,
                box_hi, sph_c, sph_r2, margin, adaptive, e, cand, out, work, swork):
    """After :func:`_answer` (``full`` False) returned (e, False): :func:`_stitch` (expert
    STITCHED), and where that fails too, the unverified answer of the full pass that
    :func:`_answer` left out (e PENDING).  The full pass comes last, where nothing was
    clear: where recall straightens it cannot answer what the adaptive tries missed
    (``full`` in :func:`_answer`), so the answers are those of the full pass made before
    the stitch, and a query that the stitch answers costs no full pass (pillars2d-s1:
    8 experts x 31 networks, of a 450 us query).  ``swork``: :func:`_stitch_scratch`."""
    if _stitch(W, b, GW, Gb, use_gate, n_experts, m_e, depth, start, goal, low, high, box_lo,
               box_hi, sph_c, sph_r2, margin, adaptive, cand, out, work, swork):
        return STITCHED, True
    if e != PENDING:
        return e, False
    order = swork[3] if depth >= 2 else work[6]  # the halves reordered work's (_stitch)
    best, ok = _full_pass(W, b, order, n_experts, m_e, depth, 2, cand, out, work[3], work[2],
                          work[0], work[1], low, high, box_lo, box_hi, sph_c, sph_r2)
    if not ok:
        _copy_path(cand, best, out)
    return best, ok


@njit(cache=True, nogil=True)
def _plan_one(W, b, GW, Gb, use_gate, n_experts, m_e, depth, ends, low, high, box_lo, box_hi,
              sph_c, sph_r2, margin, adaptive, stitch, out):
    """One query, ``ends`` (2, dim) its start and goal: :func:`_answer`, then where it found
    no clear path and ``stitch`` is set, :func:`_unanswered`.  Few arguments, as each array
    costs the call's dispatch about 0.12 us; the stitch's scratch is allocated only for
    a query that needs it."""
    cand = np.empty((n_experts, out.shape[0], out.shape[1]), dtype=np.float32)
    work = _scratch(W, GW, n_experts, out.shape[0], out.shape[1])
    e, ok = _answer(W, b, GW, Gb, use_gate, n_experts, m_e, depth, ends[0], ends[1], low, high,
                    box_lo, box_hi, sph_c, sph_r2, margin, adaptive, cand, out, work,
                    _runtime(0), not stitch, _runtime(False))
    if ok or not stitch:
        return e, ok
    return _unanswered(W, b, GW, Gb, use_gate, n_experts, m_e, depth, ends[0], ends[1], low,
                       high, box_lo, box_hi, sph_c, sph_r2, margin, adaptive, e, cand, out,
                       work, _stitch_scratch(n_experts, out.shape[0], out.shape[1]))


@njit(cache=True, nogil=True)
def _group_scratch(W, GW, n_experts, m1, dim):
    """:func:`_grouped_tries`' arrays for a block of PLAN_BLOCK queries of m1 points: the
    float64 points and open spans of each query, its order of the experts (and their keys),
    the queries still unanswered, one level's network items (query, span start, network)
    and their order by network, and a group's inputs, hidden buffers and outputs."""
    width = max(W.shape[2], GW.shape[2], 2 * dim)
    n_items = PLAN_BLOCK * max(1, (m1 - 1) // 2)
    return (np.empty((PLAN_BLOCK, m1, dim)), np.empty((PLAN_BLOCK, m1), dtype=np.bool_),
            np.empty((PLAN_BLOCK, n_experts), dtype=np.int64), np.empty((PLAN_BLOCK, n_experts)),
            np.empty(PLAN_BLOCK, dtype=np.int64), np.empty((3, n_items), dtype=np.int64),
            np.empty(n_items, dtype=np.int64), np.empty(max(W.shape[1], 1) + 1, dtype=np.int64),
            np.empty((GROUP, 2 * dim), dtype=np.float32),
            np.empty((GROUP, width), dtype=np.float32), np.empty((GROUP, width), dtype=np.float32),
            np.empty((GROUP, width), dtype=np.float32), np.empty(PLAN_BLOCK, dtype=np.bool_))


@njit(cache=True, nogil=True, inline="always", _nrt=False)
def _group_rounds(use_gate, n_experts):
    """How many tries :func:`_grouped_tries` makes: one per expert with a gate, else one."""
    return n_experts if use_gate else 1


@njit(cache=True, nogil=True, _nrt=False)
def _grouped_tries(W, b, GW, Gb, use_gate, n_experts, m_e, depth, starts, goals, lo, hi, low,
                   high, box_lo, box_hi, sph_c, sph_r2, margin, out, chosen, verified, work,
                   gwork):
    """:func:`_answer`'s adaptive tries for queries lo..hi (at most PLAN_BLOCK) together: in
    round r, each query not yet answered tries the r-th expert of its order (the gate's
    scores, highest first; or the one expert), completed level by level by
    :func:`_refine`'s rule (a span's network only where its chord comes within ``margin``
    of an obstacle).  Where a level needs the same network for several queries, GROUP of
    them go through it at once (:func:`_net_g`), so its weights are read once for the
    group; one left over goes alone (:func:`_node_point`).  The gate runs the same way.

    For each query that a try answers (its path exactly clear, :func:`_refined_free`):
    out[i] holds it, chosen[i] its expert and verified[i] is True, as :func:`_answer`
    would return them, to the bit (a query's sums are the same whichever kernel computes
    them, and a level's spans depend only on the levels above).  For the others
    verified[i] is False and out[i] holds scratch; they had :func:`_group_rounds` tries,
    for :func:`_answer` (``tried``) to go on from.  Only with a gate or one expert, and where
    recall straightens (:func:`_straightens`).

    From the second round on (a query whose first try was not clear), a try stops at its
    first point recalled outside the bounds or in a box (:func:`_vertex_blocked`: its exact
    check would fail), so the answers are the same; the first round goes without the
    test, as most first tries are clear."""
    h0, h1, x = work[0], work[1], work[2]
    pts64, open_, orders, keys, active, items, by_net, count, xg, h0g, h1g, yg, dead = gwork
    dim = starts.shape[1]
    m = 1 << depth
    nq = hi - lo
    n_nets = W.shape[1]
    if use_gate:  # each query's order of the experts: its gate scores, as in _answer
        for g0 in range(0, nq, GROUP):
            for r in range(GROUP):
                i = lo + g0 + min(r, nq - g0 - 1)  # a short group repeats its last query
                for c in range(dim):
                    xg[r, c] = starts[i, c]
                    xg[r, dim + c] = goals[i, c]
            _net_g(0, xg, GW, Gb, 2 * dim, n_experts, h0g, h1g, yg)
            for r in range(min(GROUP, nq - g0)):
                for e in range(n_experts):
                    keys[g0 + r, e] = _gate_key(yg[r, e])
                _order(keys[g0 + r], orders[g0 + r])
    else:
        for q in range(nq):
            orders[q, 0] = 0
    for q in range(nq):
        active[q] = q
        verified[lo + q] = False
    n_active = nq
    rounds = _group_rounds(use_gate, n_experts)
    for rnd in range(rounds):
        if n_active == 0:
            break
        for a in range(n_active):
            q = active[a]
            i = lo + q
            dead[q] = False
            for v in range(m + 1):
                open_[q, v] = False
            open_[q, 0] = True
            for c in range(dim):
                out[i, 0, c] = starts[i, c]
                out[i, m, c] = goals[i, c]
                pts64[q, 0, c] = out[i, 0, c]
                pts64[q, m, c] = out[i, m, c]
        for level in range(1, depth + 1):
            n = 1 << (level - 1)
            step = m // n
            half = step // 2
            n_items = 0
            for a in range(n_active):
                q = active[a]
                if dead[q]:  # this try met a blocked point: not clear, its spans left
                    continue
                i = lo + q
                for s in range(n):
                    ia = s * step
                    if not open_[q, ia]:
                        continue
                    ib = ia + step
                    if not _segments_hit(pts64[q], ia, ib, step, box_lo, box_hi, sph_c, sph_r2,
                                         margin):
                        _straighten(out[i], pts64[q], ia, ib)
                        open_[q, ia] = False
                        continue
                    items[0, n_items] = q
                    items[1, n_items] = ia
                    items[2, n_items] = _net_of(n + s, orders[q, rnd], n_experts, m_e)
                    n_items += 1
            for k in range(n_nets + 1):  # the level's items in order of their network
                count[k] = 0
            for k in range(n_items):
                count[items[2, k] + 1] += 1
            for k in range(n_nets):
                count[k + 1] += count[k]
            for k in range(n_items):
                net = items[2, k]
                by_net[count[net]] = k
                count[net] += 1
            k0 = 0
            while k0 < n_items:
                net = items[2, by_net[k0]]
                k1 = k0
                while k1 < n_items and k1 - k0 < GROUP and items[2, by_net[k1]] == net:
                    k1 += 1
                if k1 - k0 == 1:  # one query through this network: alone
                    k = by_net[k0]
                    q, ia = items[0, k], items[1, k]
                    _node_point(W, b, net, ia, ia + step, ia + half, out[lo + q], x, h0, h1)
                else:
                    for r in range(GROUP):
                        k = by_net[k0 + min(r, k1 - k0 - 1)]  # a short group repeats its last
                        q, ia = items[0, k], items[1, k]
                        for c in range(dim):
                            xg[r, c] = out[lo + q, ia, c]
                            xg[r, dim + c] = out[lo + q, ia + step, c]
                    _net_g(net, xg, W, b, 2 * dim, dim, h0g, h1g, yg)
                    for r in range(k1 - k0):
                        k = by_net[k0 + r]
                        _place(out[lo + items[0, k]], items[1, k] + half, xg[r], yg[r])
                for r in range(k0, k1):
                    k = by_net[r]
                    q, t = items[0, k], items[1, k] + half
                    for c in range(dim):
                        pts64[q, t, c] = out[lo + q, t, c]
                    open_[q, t] = True
                    if rnd > 0 and _vertex_blocked(out[lo + q, t], low, high, box_lo, box_hi):
                        dead[q] = True
                k0 = k1
        still = 0
        for a in range(n_active):
            q = active[a]
            i = lo + q
            if not dead[q] and _refined_free(out[i], pts64[q], open_[q], low, high, box_lo,
                                             box_hi, sph_c, sph_r2):
                verified[i] = True
                chosen[i] = orders[q, rnd]
            else:
                active[still] = q
                still += 1
        n_active = still


@njit(cache=True, parallel=True)
def _plan_many(W, b, GW, Gb, use_gate, n_experts, m_e, depth, starts, goals, low, high, box_lo,
               box_hi, sph_c, sph_r2, margin, adaptive, stitch, threads, out, chosen, verified):
    """``Model.plan``: the grouped tries block by block in parallel, then the queries they
    left (every query without them) one at a time, dealt to the threads in turn (the
    k-th left to thread k mod T): those few queries (mixes, later tries, stitches) take
    most of a hard layout's time, and a thread's contiguous share of them left the other
    thread idle (pillars2d-s1, a batch of its 500 queries: four of its five stitched
    ones among its first 256).  ``threads``: numba's thread count (``get_num_threads`` called
    in here would keep the kernel out of numba's cache)."""
    n = starts.shape[0]
    m = out.shape[1]
    dim = starts.shape[1]
    n_blocks = (n + PLAN_BLOCK - 1) // PLAN_BLOCK
    grouped = (use_gate or n_experts == 1) and adaptive and _straightens(margin, low, high)
    tried = 0
    if grouped:
        tried = _group_rounds(use_gate, n_experts)
        for blk in prange(n_blocks):
            lo, hi = blk * PLAN_BLOCK, min(n, (blk + 1) * PLAN_BLOCK)
            _grouped_tries(W, b, GW, Gb, use_gate, n_experts, m_e, depth, starts, goals, lo, hi,
                           low, high, box_lo, box_hi, sph_c, sph_r2, margin, out, chosen,
                           verified, _scratch(W, GW, n_experts, m, dim),
                           _group_scratch(W, GW, n_experts, m, dim))
    left = np.empty(n, dtype=np.int64)
    n_left = 0
    for i in range(n):
        if not (grouped and verified[i]):
            left[n_left] = i
            n_left += 1
    if n_left == 0:  # the usual batch of an easy layout: no second parallel region (~10 us)
        return
    n_threads = min(max(threads, 1), n_left)
    for t in prange(n_threads):
        cand = np.empty((n_experts, m, dim), dtype=np.float32)
        work = _scratch(W, GW, n_experts, m, dim)
        swork = _stitch_scratch(n_experts, m, dim)
        for k in range(t, n_left, n_threads):
            i = left[k]
            e, ok = _answer(W, b, GW, Gb, use_gate, n_experts, m_e, depth, starts[i], goals[i],
                            low, high, box_lo, box_hi, sph_c, sph_r2, margin, adaptive, cand,
                            out[i], work, tried, not stitch, _runtime(False))
            if not ok and stitch:
                e, ok = _unanswered(W, b, GW, Gb, use_gate, n_experts, m_e, depth, starts[i],
                                    goals[i], low, high, box_lo, box_hi, sph_c, sph_r2, margin,
                                    adaptive, e, cand, out[i], work, swork)
            chosen[i] = e
            verified[i] = ok


@njit(cache=True, parallel=True)
def _paths_free(paths, low, high, box_lo, box_hi, sph_c, sph_r2, free):
    n, m, dim = paths.shape
    for i in prange(n):
        free[i] = _path_free(paths[i], low, high, box_lo, box_hi, sph_c, sph_r2)


def pack_layers(layers):
    """[(W (N, in, out), b (N, out))] of an MLP with equal hidden layers -> the kernels'
    (W (L, N, H, H), b (L, N, H)): layer l of network n is ``W[l, n]``, stored (in, out)
    for every layer but the last (:func:`_layer`) and (out, in) for the last
    (:func:`_dense`); float32, contiguous, zero-padded to H, the hidden width rounded up
    to a multiple of LANES, 8 (and at least the input and output sizes).  A padded unit is
    ReLU(0) = 0 with outgoing weights 0, so the outputs are those of the unpadded
    network; the kernels loop over the real input sizes of the input layer and the real
    output sizes of the last layer, and over the padded width in between."""
    if len(layers) < 2:
        raise ValueError("an MLP for the kernels needs at least one hidden layer")
    n = layers[0][0].shape[0]
    width = max(max(w.shape[1], w.shape[2]) for w, _ in layers)
    hp = -(-width // LANES) * LANES  # whole vectors of _layer: every output is written
    w_all = np.zeros((len(layers), n, hp, hp), np.float32)
    b_all = np.zeros((len(layers), n, hp), np.float32)
    for li, (w, bias) in enumerate(layers):
        n_in, n_out = w.shape[1], w.shape[2]
        if li < len(layers) - 1:
            w_all[li, :, :n_in, :n_out] = w
        else:
            w_all[li, :, :n_out, :n_in] = np.transpose(w, (0, 2, 1))
        b_all[li, :, :n_out] = bias
    return w_all, b_all


@njit(cache=True, parallel=True)
def _points_at_fractions(verts, counts, seg, fractions, out):
    """Per polyline i (``verts[i, :counts[i]]``, segment lengths ``seg[i]``): its points at
    the given fractions of arc length, into out (n, k, dim).  The arithmetic of
    :func:`pipeline.geometry.point_at_fraction` step for step (cumulative sum, binary
    search, clipped interpolation), so the points are the same to the bit."""
    n, _l, dim = verts.shape
    k = fractions.shape[0]
    for i in prange(n):
        m = counts[i]
        if m == 0:
            out[i] = 0.0
            continue
        nseg = m - 1
        cum = np.empty(m)
        cum[0] = 0.0
        for a in range(nseg):
            cum[a + 1] = cum[a] + seg[i, a]
        total = cum[nseg]
        if total == 0.0:  # every point is the start
            for j in range(k):
                for c in range(dim):
                    out[i, j, c] = verts[i, 0, c]
            continue
        for j in range(k):
            target = fractions[j] * total
            lo = 0  # searchsorted(cum, target, side="right"): first index with cum > target
            hi = m
            while lo < hi:
                mid = (lo + hi) // 2
                if cum[mid] <= target:
                    lo = mid + 1
                else:
                    hi = mid
            idx = min(max(lo - 1, 0), nseg - 1)
            local = (target - cum[idx]) / seg[i, idx] if seg[i, idx] > 0 else 0.0
            local = min(max(local, 0.0), 1.0)
            for c in range(dim):
                out[i, j, c] = verts[i, idx, c] + local * (verts[i, idx + 1, c] - verts[i, idx, c])


class Obstacles:
    """An environment's real obstacles and bounds as the kernels' arrays."""

    def __init__(self, env):
        from .geometry import Box, Sphere

        dim = env.dimension
        boxes = [o for o in env.obstacles if isinstance(o, Box)]
        spheres = [o for o in env.obstacles if isinstance(o, Sphere)]
        self.low = np.asarray(env.bounds.low, dtype=np.float64)
        self.high = np.asarray(env.bounds.high, dtype=np.float64)
        self.box_lo = np.asarray([b.low for b in boxes], dtype=np.float64).reshape(-1, dim)
        self.box_hi = np.asarray([b.high for b in boxes], dtype=np.float64).reshape(-1, dim)
        self.sph_c = np.asarray([s.center for s in spheres], dtype=np.float64).reshape(-1, dim)
        self.sph_r2 = np.asarray([s.radius * s.radius for s in spheres], dtype=np.float64)

    def args(self):
        return self.low, self.high, self.box_lo, self.box_hi, self.sph_c, self.sph_r2

    def paths_free(self, paths: np.ndarray) -> np.ndarray:
        """Per path (n, m, dim): inside the bounds and clear of every obstacle (exact)."""
        paths = np.ascontiguousarray(paths, dtype=np.float64)
        free = np.empty(len(paths), dtype=np.bool_)
        if len(paths):
            _paths_free(paths, *self.args(), free)
        return free


# ---------------------------------------------------------------------------
# route consensus: one route per region of endpoints


@njit(cache=True, parallel=True)
def knn(feats, k):
    """Indices (n, k) of each row's k nearest other rows (squared Euclidean, ties by index),
    brute force with a sorted insertion list: O(n^2 k), no n-sized sort per row."""
    n = feats.shape[0]
    k = min(k, n - 1)
    out = np.empty((n, k), dtype=np.int64)
    for i in prange(n):
        best_d = np.full(k, np.inf)
        best_j = np.full(k, -1, dtype=np.int64)
        for j in range(n):
            if j == i:
                continue
            s = 0.0
            for c in range(feats.shape[1]):
                s += (feats[i, c] - feats[j, c]) ** 2
            if s < best_d[k - 1]:
                r = k - 1
                while r > 0 and best_d[r - 1] > s:
                    best_d[r] = best_d[r - 1]
                    best_j[r] = best_j[r - 1]
                    r -= 1
                best_d[r] = s
                best_j[r] = j
        out[i] = best_j
    return out


@njit(cache=True, nogil=True)
def _poly_length(v, n):
    total = 0.0
    for a in range(n - 1):
        s = 0.0
        for c in range(v.shape[1]):
            s += (v[a + 1, c] - v[a, c]) ** 2
        total += np.sqrt(s)
    return total


@njit(cache=True, nogil=True)
def _shortcut(v, n, out, low, high, box_lo, box_hi, sph_c, sph_r2):
    """Greedy shortcut of the free polyline v[:n]: from each vertex jump to the farthest
    vertex a free segment reaches.  Writes out, returns its vertex count."""
    dim = v.shape[1]
    for c in range(dim):
        out[0, c] = v[0, c]
    m = 1
    i = 0
    while i < n - 1:
        j = n - 1
        while j > i + 1:
            if not _segments_hit(v, i, i + 1, j - i, box_lo, box_hi, sph_c, sph_r2):
                break
            j -= 1
        for c in range(dim):
            out[m, c] = v[j, c]
        m += 1
        i = j
    return m


@njit(cache=True, nogil=True)
def _moved_route(verts, counts, i, j, cand):
    """Pair j's route moved onto pair i's endpoints (j's interior vertices between i's start
    and goal), written into ``cand``; returns its vertex count."""
    m = counts[j]
    for c in range(verts.shape[2]):
        cand[0, c] = verts[i, 0, c]
        cand[m - 1, c] = verts[i, counts[i] - 1, c]
    for v in range(1, m - 1):
        cand[v] = verts[j, v]
    return m


@njit(cache=True, parallel=True)
def consensus_round(verts, counts, nn, low, high, box_lo, box_hi, sph_c, sph_r2, out, out_counts,
                    source, min_gain):
    """One round: each pair takes the shortest of its own path and its neighbours' routes
    moved onto its endpoints (their interior vertices between its start and goal), where
    that is exactly free of the (inflated) obstacles, shortcut greedily.  ``source[i]`` is
    the neighbour whose route pair i took, or -1 where it kept its own."""
    n, l_max, dim = verts.shape
    for i in prange(n):
        cand = np.empty((l_max, dim))
        short = np.empty((l_max, dim))
        best_len = _poly_length(verts[i], counts[i])
        out[i, :counts[i]] = verts[i, :counts[i]]
        out_counts[i] = counts[i]
        source[i] = -1
        for r in range(nn.shape[1]):
            j = nn[i, r]
            m = _moved_route(verts, counts, i, j, cand)
            if _poly_length(cand, m) >= best_len * (1.0 - min_gain):
                continue
            if not _path_free(cand[:m], low, high, box_lo, box_hi, sph_c, sph_r2):
                continue
            m2 = _shortcut(cand, m, short, low, high, box_lo, box_hi, sph_c, sph_r2)
            if _poly_length(short, m2) >= best_len * (1.0 - min_gain):
                continue
            best_len = _poly_length(short, m2)
            out[i, :m2] = short[:m2]
            out_counts[i] = m2
            source[i] = j


@njit(cache=True, parallel=True)
def route_alternatives(verts, counts, rows, donors, low, high, box_lo, box_hi, sph_c, sph_r2,
                       max_ratio, out, out_counts):
    """Each pair's other valid routes: donor j's route moved onto pair i's endpoints (its
    interior vertices between i's start and goal), kept where it is exactly free of the
    (inflated) obstacles and, shortcut, at most ``max_ratio`` times pair i's own length.
    For pair ``i = rows[a]``, ``out[a, r, :out_counts[a, r]]`` is the route from
    ``donors[a, r]``; count 0: none."""
    _n, l_max, dim = verts.shape
    for a in prange(rows.shape[0]):
        i = rows[a]
        cand = np.empty((l_max, dim))
        short = np.empty((l_max, dim))
        own = _poly_length(verts[i], counts[i])
        for r in range(donors.shape[1]):
            out_counts[a, r] = 0
            if donors[a, r] == i:
                continue
            m = _moved_route(verts, counts, i, donors[a, r], cand)
            if not _path_free(cand[:m], low, high, box_lo, box_hi, sph_c, sph_r2):
                continue
            m2 = _shortcut(cand, m, short, low, high, box_lo, box_hi, sph_c, sph_r2)
            if _poly_length(short, m2) > own * max_ratio:
                continue
            out[a, r, :m2] = short[:m2]
            out_counts[a, r] = m2


@njit(cache=True, parallel=True)
def distinct_routes(primary, hps, cc, half, max_alternatives, tol, keep):
    """Per pair a: which of its candidate routes ``hps[a, r]`` (``cc[a, r] > 0``: a valid one)
    to keep, greedily in order r = 0, 1, ...: a candidate is kept when, at some point, it
    lies more than ``tol`` half-widths away from the pair's own route ``primary[a]`` and
    from every candidate kept before it, and fewer than ``max_alternatives`` are kept.
    Writes the kept r's into ``keep[a, :count]``; returns the counts.  The rule of a
    numpy ``all(np.abs((hp - k) / half).max() > tol for k in kept)`` loop, the same
    answers (a NaN difference counts as near, as numpy's max makes it)."""
    n, n_r, m, dim = hps.shape
    counts = np.zeros(n, dtype=np.int64)
    for a in prange(n):
        c = 0
        for r in range(n_r):
            if cc[a, r] == 0 or c + 1 > max_alternatives:
                continue
            far = _far(hps[a, r], primary[a], half, tol)
            q = 0
            while far and q < c:
                far = _far(hps[a, r], hps[a, keep[a, q]], half, tol)
                q += 1
            if far:
                keep[a, c] = r
                c += 1
        counts[a] = c
    return counts


@njit(cache=True, nogil=True, inline="always")
def _far(p, q, half, tol):
    """max |(p - q) / half| > tol, with numpy's max semantics (any NaN: not far)."""
    far = False
    for v in range(p.shape[0]):
        for c in range(p.shape[1]):
            d = abs((p[v, c] - q[v, c]) / half[c])
            if d != d:
                return False
            if d > tol:
                far = True
    return far
