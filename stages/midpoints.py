"""Stage `midpoints`: hierarchical arc-length midpoints, one training table per network
(`data/midpoints.parquet`)."""

from __future__ import annotations

from pathlib import Path

from pipeline import artifacts as art
from pipeline import paths
from pipeline.dataset import midpoint_schema, midpoint_table
from pipeline.env import load_env
from pipeline.params import Params
from pipeline.progress import say
from pipeline.stage_main import stage_main


def run_midpoints(params: Params, root: Path = Path(".")) -> dict:
    """Streamed: one row group of midpoint rows per row group of smoothed paths."""
    env = load_env(root / params.env)
    pf = art.StreamedParquet(root / paths.PATHS_SMOOTH, "smooth_paths", env)
    depth = params.midpoints.depth
    n = 0
    meta = art.make_metadata("midpoints", "midpoints", params.section_dict("midpoints"), env,
                             params.seed, {"depth": depth, "networks": 2**depth - 1})
    with art.ParquetSink(root / paths.MIDPOINTS, midpoint_schema(env.dimension), meta) as sink:
        for g in range(pf.num_row_groups):
            t = pf.row_group(g, columns=["pair_id", "states"])
            sink.write(midpoint_table(t.column("pair_id").to_numpy(), art.column_paths(t, "states"),
                                      depth, env.dimension))
            n += len(t)
    say(f"midpoints: depth {depth}: {2**depth - 1} network tables of {n} pairs")
    return {"depth": depth, "networks": 2**depth - 1, "pairs": n}


if __name__ == "__main__":
    stage_main("midpoints", run_midpoints)
