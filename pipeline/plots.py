"""PNG plots, like the paper's figures: learning curves (Fig. 5a), recalled
midpoints against true ones (Fig. 5b, 6b, 7b), recalled paths beside RRT paths
in the environment (Fig. 8 in 2D, Fig. 10 in 3D)."""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # also gives figures the "3d" projection

from . import artifacts as art
from .geometry import Box, Sphere


def _png(fig: Figure) -> bytes:
    """The figure as PNG bytes.  The figures are matplotlib's object API (``Figure``, drawn by
    Agg when saved), never pyplot: no global backend is chosen, so importing this module
    leaves a notebook's alone, and there is no figure registry to close them in."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight", metadata={"Software": None})
    return buf.getvalue()


def _save(fig, target: Path) -> None:
    art.write_bytes(target, _png(fig))


def learning_curves(target: Path, curves: dict, k: int, constant=()) -> None:
    art.write_bytes(target, learning_curves_png(curves, k, constant))


def learning_curves_png(curves: dict, k: int, constant=()) -> bytes:
    """The learning curves (``curves``: epoch, train, val lists as the train stage keeps
    them) of ``k`` networks as PNG bytes; ``constant``: the networks (0-based, the card's
    ``training.constant_networks``) that were never trained, left out and counted (their
    losses are the same every epoch, often 0, which a log scale cannot show)."""
    fig = Figure(figsize=(7, 4.2))
    ax = fig.subplots()
    epochs = np.asarray(curves["epoch"])
    train = np.asarray(curves["train"], dtype=np.float64).reshape(len(epochs), k)
    val = np.asarray(curves["val"], dtype=np.float64).reshape(len(epochs), k) if curves["val"] else None
    nets = np.setdiff1d(np.arange(k), np.asarray(constant, dtype=np.int64))
    gone = k - len(nets)
    note = (f"{gone} constant network{'s' if gone > 1 else ''} (never trained) left out"
            if gone else None)
    if k > 7:  # too many networks for a line each: the median and the range over them
        for data, ls, name in ((train, "-", "train"), (val, "--", "validation")):
            if data is None:
                continue
            data = data[:, nets]
            ax.plot(epochs, np.median(data, axis=1), color="tab:blue", ls=ls, lw=1.4,
                    label=f"{name}, median of {len(nets)} networks")
            ax.fill_between(epochs, data.min(axis=1), data.max(axis=1), color="tab:blue",
                            alpha=0.12 if ls == "-" else 0.06)
        nets, wide = [], False
    else:
        wide = len(nets) > 3
    colors = matplotlib.colormaps["viridis"](np.linspace(0, 0.9, max(k, 1)))
    for net in nets:
        ax.plot(epochs, train[:, net], color=colors[net], lw=1.2, label=f"N{net + 1} train")
        if val is not None:
            ax.plot(epochs, val[:, net], color=colors[net], lw=1.0, ls="--", label=f"N{net + 1} val")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (normalised coordinates)")
    ax.set_title("Learning curves: training (solid) and validation (dashed)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(ncol=2 if wide else 1, fontsize=7, title=note, title_fontsize=7)
    return _png(fig)


# ---------------------------------------------------------------------------
# environment drawing


def _draw_env_2d(ax, env):
    lo, hi = env.bounds.low, env.bounds.high
    for reg, color, label in ((env.start_region, "tab:green", "start region"),
                              (env.goal_region, "tab:red", "goal region")):
        ax.add_patch(Rectangle(reg.low, reg.high[0] - reg.low[0], reg.high[1] - reg.low[1],
                               color=color, alpha=0.12, label=label))
    for o, oi in zip(env.obstacles, env.inflated()):
        if isinstance(o, Box):
            ax.add_patch(Rectangle(oi.low, oi.high[0] - oi.low[0], oi.high[1] - oi.low[1],
                                   fill=False, ls=":", ec="0.5"))
            ax.add_patch(Rectangle(o.low, o.high[0] - o.low[0], o.high[1] - o.low[1], color="0.25"))
        else:
            ax.add_patch(Circle(o.center[:2], oi.radius, fill=False, ls=":", ec="0.5"))
            ax.add_patch(Circle(o.center[:2], o.radius, color="0.25"))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect(_stretch(env))


MAX_SHAPE = 4.0  # a 2D plot's axes are at most this many times wider than tall, or taller


def _drawn_shape(env) -> float:
    """Height over width of the 2D axes as drawn: the bounds' own, to scale, unless they
    are more than MAX_SHAPE times wider than tall (or taller than wide); then the short
    axis is stretched to that shape, or a 20:1 corridor would be a line."""
    return min(max(_bounds_shape(env), 1 / MAX_SHAPE), MAX_SHAPE)


def _bounds_shape(env) -> float:
    return ((env.bounds.high[1] - env.bounds.low[1])
            / (env.bounds.high[0] - env.bounds.low[0]))


def _stretch(env) -> float:
    """The 2D axes' aspect (a y unit's length over an x unit's): 1 unless stretched."""
    return _drawn_shape(env) / _bounds_shape(env)


def _near_square(shape: float) -> bool:
    """Are axes ``shape`` times as tall as wide drawn square (within 1:2 to 2:1)?"""
    return 0.5 <= shape <= 2


def _figure_size(shape: float, square: float, side: float, margin: float) -> tuple:
    """Width and height in inches of a figure (or panel) for axes ``shape`` times as tall
    as wide: ``square`` by ``square`` where :func:`_near_square`, else the long side
    ``side`` and the short side to scale plus ``margin`` (room for a legend or titles)."""
    if _near_square(shape):
        return square, square
    return (side, side * shape + margin) if shape < 1 else (side / shape + margin, side)


def _stretch_note(env) -> str:
    a = _stretch(env)
    if a == 1:
        return ""
    return f" (y stretched x{a:.3g})" if a > 1 else f" (x stretched x{1 / a:.3g})"


def _box_faces(lo, hi):
    """The 6 faces of the box's projection on x, y, z: 8 corners whatever the dimension (a
    box of dimension d has 2^d corners; at d = 50 enumerating them exhausted memory)."""
    c = np.array(list(itertools.product(*zip(lo[:3], hi[:3]))))  # index bits = (x, y, z)
    quads = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [c[list(q)] for q in quads]


def _draw_env_3d(ax, env):
    for o in env.obstacles:
        if isinstance(o, Box):
            ax.add_collection3d(Poly3DCollection(_box_faces(o.low, o.high), facecolor="0.55",
                                                 edgecolor="0.3", alpha=0.35, lw=0.4))
        elif isinstance(o, Sphere):
            u, v = np.mgrid[0:2 * np.pi:24j, 0:np.pi:12j]
            c, r = o.center[:3], o.radius  # above 3D: its x-y-z projection
            ax.plot_wireframe(c[0] + r * np.cos(u) * np.sin(v), c[1] + r * np.sin(u) * np.sin(v),
                              c[2] + r * np.cos(v), color="0.4", lw=0.4)
    for reg, color in ((env.start_region, "tab:green"), (env.goal_region, "tab:red")):
        ax.add_collection3d(Poly3DCollection(_box_faces(reg.low, reg.high), facecolor=color,
                                             alpha=0.08, edgecolor=color, lw=0.3))
    lo, hi = env.bounds.low, env.bounds.high
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")


def paths_plot(target: Path, env, recalled: np.ndarray, rrt: list, collided: np.ndarray,
               title: str) -> None:
    """Recalled paths (blue, red where they collide) beside smoothed RRT paths (orange)."""
    square = True
    if env.dimension == 2:
        shape = _drawn_shape(env)
        square = _near_square(shape)
        # far from square: the long side 9 in, the legend below the axes
        fig = Figure(figsize=_figure_size(shape, 6.4, 9, 1.5))
        ax = fig.subplots()
        _draw_env_2d(ax, env)
        title += _stretch_note(env)
        for path in rrt:
            ax.plot(path[:, 0], path[:, 1], color="tab:orange", lw=1.0, alpha=0.8)
        for path, bad in zip(recalled, collided):
            ax.plot(path[:, 0], path[:, 1], "-o", color="tab:red" if bad else "tab:blue", lw=1.2,
                    ms=2.5, alpha=0.9)
    else:
        fig = Figure(figsize=(7.5, 7))
        ax = fig.add_subplot(projection="3d")
        _draw_env_3d(ax, env)
        for path in rrt:
            ax.plot(path[:, 0], path[:, 1], path[:, 2], color="tab:orange", lw=1.0, alpha=0.8)
        for path, bad in zip(recalled, collided):
            ax.plot(path[:, 0], path[:, 1], path[:, 2], "-o", color="tab:red" if bad else "tab:blue",
                    lw=1.2, ms=2.0)
        ax.view_init(elev=22, azim=-60)
    handles = [Line2D([], [], color="tab:blue", marker="o", ms=3, label="recalled (L-MLN)"),
               Line2D([], [], color="tab:orange", label="RRT + smoothing"),
               Line2D([], [], color="tab:red", marker="o", ms=3, label="recalled, colliding")]
    if square:
        ax.legend(handles=handles, loc="upper right", fontsize=8)
    else:  # inside, it would hide much of a thin strip
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3,
                  fontsize=8, frameon=False)
    ax.set_title(title, fontsize=10)
    _save(fig, target)


def midpoints_plot(target: Path, env, true_pts: np.ndarray, recalled_pts: np.ndarray) -> None:
    """One panel per network: true targets (black) against recalled points (blue), Fig. 5b-7b.

    ``true_pts`` and ``recalled_pts`` have shape (K, n, dim); 3D shows x-y.  Only the first
    three levels (N1..N7) get a panel: deeper ones are too many to read.
    """
    k = min(len(true_pts), 7)
    cols = min(k, 4)
    rows = int(np.ceil(k / cols))
    shape = _drawn_shape(env) if env.dimension == 2 else 1.0
    pw, ph = _figure_size(shape, 3.4, 4.6, 0.7)  # a panel: square, or the drawn shape
    fig = Figure(figsize=(pw * cols, ph * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    for net in range(k):
        ax = axes[net // cols][net % cols]
        if env.dimension == 2:
            _draw_env_2d(ax, env)
        else:
            ax.set_xlim(env.bounds.low[0], env.bounds.high[0])
            ax.set_ylim(env.bounds.low[1], env.bounds.high[1])
            ax.set_aspect("equal")
        t, r = true_pts[net], recalled_pts[net]
        # one collection of segments, true to recalled: a Line2D each (7 x 100) drew 0.3 s slower
        ax.add_collection(LineCollection(np.stack([t[:, :2], r[:, :2]], axis=1), colors="0.6",
                                         lw=0.5))
        ax.scatter(t[:, 0], t[:, 1], s=6, color="black", label="true")
        ax.scatter(r[:, 0], r[:, 1], s=6, color="tab:blue", label="recalled")
        err = np.median(np.linalg.norm(t - r, axis=1))
        ax.set_title(f"N{net + 1}: median error {err:.3g}", fontsize=9)
        ax.tick_params(labelsize=7)
    for j in range(k, rows * cols):
        axes[j // cols][j % cols].axis("off")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=len(labels), frameon=False,
               bbox_to_anchor=(0.5, -0.02))
    fig.suptitle("Points of the recalled paths against the dataset's own (test pairs"
                 + (", x-y view" if env.dimension >= 3 else "") + ")"
                 + (_stretch_note(env) if env.dimension == 2 else ""), fontsize=10)
    _save(fig, target)


def _curves_child(argv: list[str]) -> int:
    """The child of :class:`pipeline.training.CurvesPlot` (argv: its package root, the
    parent's pid, a JSON file of {"curves", "k"}): write the PNG to stdout."""
    import json
    import signal
    import sys

    from .procs import die_with_parent

    die_with_parent(signal.SIGKILL, int(argv[1]))  # never outlive the train stage
    with open(argv[2]) as fh:
        doc = json.load(fh)
    sys.stdout.buffer.write(learning_curves_png(doc["curves"], int(doc["k"]),
                                                doc.get("constant", ())))
    sys.stdout.buffer.flush()
    return 0
