"""Stage `midpoints`: consistent routes, the hierarchy's depth, and the hierarchical
arc-length midpoints, one training table per network (`data/midpoints.parquet`)."""

from __future__ import annotations

from pathlib import Path

from pipeline import artifacts as art
from pipeline import paths
from pipeline.dataset import midpoint_schema, midpoint_table
from pipeline.env import load_env
from pipeline.params import Params
from pipeline.progress import say
from pipeline.routes import alternative_routes, choose_depth, consistent_routes, oracle_rates
from pipeline.seeds import derive_seed
from pipeline.stage_main import stage_main

ROWS_PER_GROUP = 8192  # pairs per row group of the output


def run_midpoints(params: Params, root: Path = Path(".")) -> dict:
    """Read every smoothed path, share routes between neighbouring pairs, choose the depth
    (``depth: auto``), then write the midpoint rows in row groups."""
    env = load_env(root / params.env)
    mp = params.midpoints
    pf = art.StreamedParquet(root / paths.PATHS_SMOOTH, "smooth_paths", env)
    pair_ids, states = [], []
    for g in range(pf.num_row_groups):
        t = pf.row_group(g, columns=["pair_id", "states"])
        pair_ids.extend(t.column("pair_id").to_pylist())
        states.extend(art.column_paths(t, "states"))
    routes, consensus = consistent_routes(env, states, mp.consensus_rounds, mp.neighbours)
    if mp.depth == "auto":
        depth, rates = choose_depth(env, routes, mp.oracle_target, mp.max_depth, mp.clearance)
    else:
        depth = mp.depth
        rates = oracle_rates(env, routes, [depth], mp.clearance * env.inflation)
    real = oracle_rates(env, routes, [depth])[depth]
    alts, alt_stats = alternative_routes(env, routes, depth, mp.neighbours, mp.route_clusters,
                                         mp.alternative_ratio, mp.alternatives,
                                         derive_seed(params.seed, "route_clusters"))
    choice = {"rule": "auto" if mp.depth == "auto" else "fixed", "target": mp.oracle_target,
              "clearance": mp.clearance, "oracle_by_depth": {str(k): v for k, v in rates.items()},
              "oracle_real_obstacles": real}
    meta = art.make_metadata("midpoints", "midpoints", params.section_dict("midpoints"), env,
                             params.seed, {"depth": depth, "networks": 2**depth - 1,
                                           "depth_choice": choice, "consensus": consensus,
                                           "alternatives": alt_stats})
    with art.ParquetSink(root / paths.MIDPOINTS, midpoint_schema(env.dimension), meta) as sink:
        for lo in range(0, len(routes), ROWS_PER_GROUP):
            sink.write(midpoint_table(pair_ids[lo:lo + ROWS_PER_GROUP], routes[lo:lo + ROWS_PER_GROUP],
                                      depth, env.dimension, alts[lo:lo + ROWS_PER_GROUP]))
    shown = ", ".join(f"d{k} {v * 100:.1f}%" for k, v in rates.items())
    say(f"midpoints: routes shared in {consensus['rounds_run']} rounds "
        f"({consensus['pairs_rerouted']} of {len(routes)} pairs took a shorter route); depth {depth} "
        f"({choice['rule']}; paths clear by {mp.clearance:g} x inflation: {shown}; "
        f"real obstacles at depth {depth}: {real * 100:.1f}%): {2**depth - 1} network tables; "
        f"{alt_stats['pairs_with_alternatives']} "
        f"{'pair has' if alt_stats['pairs_with_alternatives'] == 1 else 'pairs have'} other valid routes "
        f"({alt_stats['mean_alternatives']:.2f} per pair, at most {alt_stats['max_alternatives']})")
    if mp.depth == "auto" and rates[depth] < mp.oracle_target:
        say(f"midpoints: warning: even depth {depth} (midpoints.max_depth) keeps only "
            f"{rates[depth] * 100:.1f}% of the paths clear (target {mp.oracle_target * 100:.1f}%); "
            f"raise midpoints.max_depth for more points per path")
    return {"depth": depth, "networks": 2**depth - 1, "pairs": len(routes)}


if __name__ == "__main__":
    stage_main("midpoints", run_midpoints)
