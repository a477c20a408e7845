"""Stage `filter`: drop unsolved paths and length outliers (`data/paths_filtered.parquet`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline import artifacts as art
from pipeline import paths
from pipeline.env import load_env
from pipeline.params import Params
from pipeline.progress import say
from pipeline.stage_main import stage_main


def run_filter(params: Params, root: Path = Path(".")) -> dict:
    """Two passes: the length statistics from two columns, then row group by row group."""
    env = load_env(root / params.env)
    pf = art.StreamedParquet(root / paths.PATHS_RAW, "raw_paths", env)
    cols = pf.columns(["status", "length"])
    solved_all = pc.equal(cols.column("status"), "exact").to_numpy(zero_copy_only=False)
    lengths_all = cols.column("length").to_numpy()
    ok = lengths_all[solved_all]
    mean = float(ok.mean()) if len(ok) else float("nan")
    std = float(ok.std()) if len(ok) else float("nan")
    max_std = params.filter.max_std
    dropped, rows_in, rows_kept, pairs_in, pairs_kept = [], 0, 0, set(), set()
    stats_meta = {"length_mean": mean, "length_std": std, "max_std": max_std}
    meta = art.make_metadata("raw_paths", "filter", params.section_dict("filter"), env, params.seed,
                             stats_meta)
    with art.ParquetSink(root / paths.PATHS_FILTERED, pf.schema.remove_metadata(), meta) as sink:
        for g in range(pf.num_row_groups):
            t = pf.row_group(g)
            solved = pc.equal(t.column("status"), "exact").to_numpy(zero_copy_only=False)
            lengths = t.column("length").to_numpy()
            keep = solved & (np.abs(lengths - mean) <= max_std * std) if std > 0 else solved.copy()
            pid = t.column("pair_id").to_numpy()
            rst = t.column("restart").to_numpy()
            status = t.column("status").to_pylist()
            for i in np.flatnonzero(~keep):
                reason = f"status {status[i]}" if not solved[i] else "length outlier"
                dropped.append({"pair_id": int(pid[i]), "restart": int(rst[i]), "reason": reason,
                                "length": float(lengths[i]),
                                "z": float((lengths[i] - mean) / std) if solved[i] and std > 0 else None})
            sink.write(t.filter(pa.array(keep)))
            rows_in += len(t)
            rows_kept += int(keep.sum())
            pairs_in.update(pid.tolist())
            pairs_kept.update(pid[keep].tolist())
    stats = {"rows_in": rows_in, "rows_kept": rows_kept, **stats_meta,
             "pairs_in": len(pairs_in), "pairs_kept": len(pairs_kept)}
    art.write_json(root / paths.FILTER_REPORT, {**stats, "dropped": dropped})
    n_out = sum(d["reason"] == "length outlier" for d in dropped)
    say(f"filter: kept {rows_kept}/{rows_in} paths ({n_out} length outliers, "
        f"{len(dropped) - n_out} unsolved); {len(pairs_kept)}/{len(pairs_in)} pairs remain")
    return stats


if __name__ == "__main__":
    stage_main("filter", run_filter)
