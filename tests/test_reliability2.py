"""Reliability, second pass (issue 12): every input file read through one mechanism, stage
processes that die with their runner, a cache that verifies what it restores, and nothing that
grows as 2^dimension.  Driven through the CLI with real files and processes where it matters."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from pipeline.env import parse_env


def _box_env(dim: int):
    return parse_env({
        "name": f"boxes{dim}d", "dimension": dim,
        "bounds": {"low": [0.0] * dim, "high": [1.0] * dim},
        "start_region": {"low": [0.0] * dim, "high": [0.1] * dim},
        "goal_region": {"low": [0.9] * dim, "high": [1.0] * dim},
        "inflation": 0.01,
        "obstacles": [{"box": {"low": [0.4] * dim, "high": [0.6] * dim}},
                      {"sphere": {"center": [0.3] * dim, "radius": 0.05}}],
    })


# -- (11) nothing allocates by 2^d -------------------------------------------------------------

@pytest.mark.parametrize("dim", [4, 50])
def test_path_plot_of_a_high_dimensional_box_does_not_enumerate_its_corners(tmp_path, dim):
    from pipeline import plots

    env = _box_env(dim)
    rng = np.random.default_rng(0)
    recalled = rng.random((3, 5, dim))
    rrt = [rng.random((4, dim)) for _ in range(3)]
    tracemalloc.start()
    plots.paths_plot(tmp_path / "paths.png", env, recalled, rrt, np.array([False, True, False]), "t")
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert (tmp_path / "paths.png").read_bytes()[:4] == b"\x89PNG"
    assert peak < 200 * 2**20, peak  # 2^50 corners would be petabytes
