"""What a dataset file must hold, checked column by column: the guarantees of the stage's
own writer, for files that come from elsewhere (`pipeline import`).

Schema (every column, its type, the environment's dimension), no missing
values, finite numbers, and the row counts the stage writes (at least one row;
for midpoints, one row per network and pair).  A file that fails is refused
with one message naming the column and the row.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)

from .errors import ArtifactError

POINT, PATH = "point", "path"

# kind -> column -> type; POINT and PATH take the environment's dimension
COLUMNS = {
    "endpoints": {"pair_id": pa.int64(), "start": POINT, "goal": POINT},
    "raw_paths": {"pair_id": pa.int64(), "restart": pa.int32(), "status": pa.string(),
                  "checks": pa.int64(), "n_states": pa.int32(), "length": pa.float64(),
                  "states": PATH},
    "smooth_paths": {"pair_id": pa.int64(), "restart": pa.int32(), "n_candidates": pa.int32(),
                     "raw_length": pa.float64(), "length": pa.float64(), "start": POINT,
                     "goal": POINT, "states": PATH},
    "midpoints": {"network": pa.int32(), "level": pa.int32(), "pair_id": pa.int64(),
                  "input_a": POINT, "input_b": POINT, "target": POINT},
}

# columns a file of that kind may hold (older files lack them): the midpoint table's other
# valid routes of each pair (train's experts learn them; without them, one route per pair)
OPTIONAL = {"midpoints": {"alt_input_a": PATH, "alt_input_b": PATH, "alt_target": PATH}}


def _type(spec, dim: int) -> pa.DataType:
    if spec == POINT:
        return pa.list_(pa.float64(), dim)
    if spec == PATH:
        return pa.list_(pa.list_(pa.float64(), dim))
    return spec


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _check_finite(path, name: str, col: pa.ChunkedArray) -> None:
    arr = col.combine_chunks()
    if arr.null_count:
        raise ArtifactError(f"{path}: column '{name}', row {_first(~arr.is_valid().to_numpy(zero_copy_only=False))}: "
                            f"missing value; the stage's writer never leaves one")
    if pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
        if pa.types.is_list(arr.type):
            offsets = arr.offsets.to_numpy()
            inner = arr.flatten()
        else:
            offsets = None
            inner = arr
        if inner.null_count:
            raise ArtifactError(f"{path}: column '{name}': a point is missing")
        dim = inner.type.list_size
        flat = inner.flatten()
        if flat.null_count:
            raise ArtifactError(f"{path}: column '{name}': a coordinate is missing")
        values = flat.to_numpy(zero_copy_only=False).reshape(-1, dim)
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            point = _first(bad)
            row = point if offsets is None else int(np.searchsorted(offsets, point, side="right") - 1)
            raise ArtifactError(f"{path}: column '{name}', row {row}: {values[point].tolist()} is not "
                                f"finite (NaN or infinity); the file is not a valid dataset")
    elif pa.types.is_floating(arr.type):
        values = arr.to_numpy(zero_copy_only=False)
        bad = ~np.isfinite(values)
        if bad.any():
            raise ArtifactError(f"{path}: column '{name}', row {_first(bad)}: {values[_first(bad)]} "
                                f"is not finite (NaN or infinity)")


def validate(path, table: pa.Table, kind: str, dim: int, meta: dict) -> None:
    """Raise ArtifactError naming the column (and row) of the first problem."""
    if kind not in COLUMNS:
        raise ArtifactError(f"{path}: holds '{kind}' data, which is not a dataset a stage can take "
                            f"as its output; importable kinds: {sorted(COLUMNS)}")
    want = dict(COLUMNS[kind])
    have = {f.name: f.type for f in table.schema}
    want.update({c: t for c, t in OPTIONAL.get(kind, {}).items() if c in have})
    for name, spec in want.items():
        typ = _type(spec, dim)
        if name not in have:
            raise ArtifactError(f"{path}: column '{name}' is missing ({kind} files have "
                                f"{', '.join(want)})")
        if have[name] != typ:
            raise ArtifactError(f"{path}: column '{name}' has type {have[name]}, expected {typ} "
                                f"(the active environment has dimension {dim})")
    extra = sorted(set(have) - set(want))
    if extra:
        raise ArtifactError(f"{path}: column '{extra[0]}' is not one a {kind} file has")
    if table.num_rows == 0:
        raise ArtifactError(f"{path}: has no rows; a stage never writes an empty {kind} file")
    for name in want:
        _check_finite(path, name, table.column(name))
    for name in OPTIONAL.get(kind, {}):
        if name in have:
            _check_finite(path, name, table.column(name))
    if kind == "midpoints":
        _check_midpoint_rows(path, table, meta)
        alts = [c for c in OPTIONAL["midpoints"] if c in have]
        if alts:
            if len(alts) != 3:
                raise ArtifactError(f"{path}: has {', '.join(alts)} but not all of "
                                    f"{', '.join(OPTIONAL['midpoints'])}")
            lens = [pa.compute.list_value_length(table.column(c)).to_numpy(zero_copy_only=False)
                    for c in alts]
            bad = (lens[0] != lens[1]) | (lens[0] != lens[2])
            if bad.any():
                raise ArtifactError(f"{path}: row {_first(bad)}: alt_input_a, alt_input_b and "
                                    f"alt_target hold different numbers of routes")


def _check_midpoint_rows(path, table: pa.Table, meta: dict) -> None:
    depth = (meta.get("params") or {}).get("depth") if isinstance(meta.get("params"), dict) else None
    if depth == "auto" and isinstance(meta.get("extra"), dict):  # the depth auto chose
        depth = meta["extra"].get("depth")
    if isinstance(depth, bool) or not isinstance(depth, int) or not 1 <= depth <= 16:
        raise ArtifactError(f"{path}: its metadata names no midpoint depth (lmln.params.depth)")
    k = 2 ** depth - 1
    net = table.column("network").to_numpy()
    bad = (net < 1) | (net > k)
    if bad.any():
        raise ArtifactError(f"{path}: column 'network', row {_first(bad)}: {int(net[_first(bad)])} is "
                            f"not a network of depth {depth} (1..{k})")
    pairs = table.column("pair_id").to_numpy()
    ids, counts = np.unique(pairs, return_counts=True)
    if (counts != k).any():
        i = _first(counts != k)
        raise ArtifactError(f"{path}: pair {int(ids[i])} has {int(counts[i])} rows, expected {k} (one "
                            f"per network at depth {depth}); rows are missing or duplicated")
