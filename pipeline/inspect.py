"""`pipeline inspect`: what an artefact is, how it was made, and what it holds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute: not loaded by every artefact's path here)
import pyarrow.parquet as pq

from . import artifacts as art
from .errors import ArtifactError


def _fmt(v) -> str:
    return json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else str(v)


def inspect_data(path: Path) -> dict:
    """What ``pipeline inspect --json`` prints: a card or JSON report as it is; for Parquet,
    rows, row groups, size, the decoded ``lmln.*`` metadata and a summary per column."""
    if path.is_dir():
        card = path / "card.json"
        if not card.is_file():
            raise ArtifactError(f"{path}: a directory without card.json; inspect a Parquet file or "
                                f"a model directory")
        return art.read_json(card)
    if path.suffix == ".json":
        return art.read_json(path)
    meta = art.read_metadata(path)
    try:
        pf = pq.ParquetFile(path)
        table = pf.read()
    except (pa.ArrowException, OSError) as exc:
        raise ArtifactError(f"{path}: cannot read its data ({exc}); the file is truncated or "
                            f"corrupted") from None
    return {"path": str(path), "rows": table.num_rows, "row_groups": pf.num_row_groups,
            "size": path.stat().st_size, "metadata": meta,
            "columns": [{"name": f.name, "type": str(f.type),
                         "summary": _summary(table.column(f.name)).strip()} for f in table.schema]}


def describe(path: Path) -> str:
    d = inspect_data(path)
    if "columns" not in d or "metadata" not in d:
        return json.dumps(d, indent=2, sort_keys=True)
    meta = d["metadata"]
    lines = [f"{path}", f"  rows: {d['rows']}   row groups: {d['row_groups']}   "
             f"size: {d['size']} bytes"]
    if meta:
        lines.append("  made by:")
        for key in ("kind", "stage", "schema_version", "env_name", "env_hash", "seed"):
            if key in meta:
                lines.append(f"    {key}: {_fmt(meta[key])}")
        for key in ("params", "extra", "versions"):
            if meta.get(key):
                lines.append(f"    {key}: {_fmt(meta[key])}")
    else:
        lines.append("  (no lmln metadata: not written by this pipeline)")
    lines.append("  columns:")
    for c in d["columns"]:
        lines.append(f"    {c['name']}: {c['type']}" + (f"   {c['summary']}" if c["summary"] else ""))
    return "\n".join(lines)


def _summary(col: pa.ChunkedArray) -> str:
    t = col.type
    if len(col) == 0:
        return ""
    if pa.types.is_integer(t) or pa.types.is_floating(t):
        a = col.to_numpy()
        return f"   min {a.min():.6g}  mean {a.mean():.6g}  max {a.max():.6g}"
    if pa.types.is_string(t):
        vals, counts = np.unique(np.asarray(col.to_pylist(), dtype=object).astype(str), return_counts=True)
        top = ", ".join(f"{v}: {c}" for v, c in list(zip(vals, counts))[:6])
        return f"   {top}"
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        lens = pa.compute.list_value_length(col).to_numpy(zero_copy_only=False)
        return f"   points per row: min {lens.min()}  median {int(np.median(lens))}  max {lens.max()}"
    if pa.types.is_fixed_size_list(t):
        pts = col.combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(-1, t.list_size)
        lo = np.round(pts.min(axis=0), 4).tolist()
        hi = np.round(pts.max(axis=0), 4).tolist()
        return f"   range {lo} .. {hi}"
    return ""
