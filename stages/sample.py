"""Stage `sample`: draw start/goal pairs from the two regions (`data/endpoints.parquet`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline import artifacts as art
from pipeline import paths
from pipeline.env import load_env
from pipeline.params import Params, check_sizes
from pipeline.progress import say
from pipeline.sampling import sample_endpoints
from pipeline.seeds import derive_seed
from pipeline.stage_main import stage_main


def run_sample(params: Params, root: Path = Path(".")) -> dict:
    env = load_env(root / params.env)
    check_sizes(params, env.dimension)
    p = params.sample
    starts, goals, stats = sample_endpoints(env, p.n_pairs, derive_seed(params.seed, "sample"),
                                            p.max_redraws)
    table = pa.table({
        "pair_id": pa.array(np.arange(len(starts)), pa.int64()),
        "start": art.points_array(starts),
        "goal": art.points_array(goals),
    })
    meta = art.make_metadata("endpoints", "sample", params.section_dict("sample"), env,
                             params.seed, stats)
    art.write_table(root / paths.ENDPOINTS, table, meta)
    say(f"sample: {len(starts)} pairs in {env.name} ({stats['redrawn_endpoints']} endpoints "
        f"redrawn, {stats['dropped_pairs']} pairs dropped)")
    return stats


if __name__ == "__main__":
    stage_main("sample", run_sample)
