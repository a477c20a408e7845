"""`pipeline inspect`: what an artefact is, how it was made, and what it holds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute: not loaded by every artefact's path here)
import pyarrow.parquet as pq

from . import artifacts as art
from .errors import ArtifactError, InputError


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
    if path.is_file() and path.suffix != ".parquet":
        try:
            with open(path, "rb") as fh:
                head = fh.read(8)
        except OSError as exc:
            raise ArtifactError(f"{path}: cannot be read ({exc.strerror or exc})") from None
        if head.startswith(b"\x89MCAP") or path.suffix == ".mcap":
            return _mcap_data(path)
        if path.suffix == ".safetensors":
            return _safetensors_data(path)
        if not head.startswith(b"PAR1"):
            raise InputError(f"{path}: not a file that inspect reads: it reads Parquet datasets, "
                             f"model folders (models/lmln), JSON reports, MCAP files and "
                             f"safetensors weights")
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


def _mcap_data(path: Path) -> dict:
    """An MCAP file's summary: its channels (topic, encoding, schema) with their message counts
    and the log-time range, as the file's own summary section records them."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            header = reader.get_header()
            summary = reader.get_summary()
    except (McapError, OSError, ValueError, EOFError) as exc:
        raise ArtifactError(f"{path}: not a readable MCAP file ({exc}); it may be truncated or "
                            f"corrupted: rerun the stage that makes it") from None
    if summary is None or summary.statistics is None:
        raise ArtifactError(f"{path}: an MCAP file without its summary section; it may be "
                            f"truncated: rerun the stage that makes it")
    st = summary.statistics
    schemas = summary.schemas
    return {"path": str(path), "format": "mcap", "size": path.stat().st_size,
            "library": header.library, "profile": header.profile,
            "messages": st.message_count,
            "log_time_s": [st.message_start_time / 1e9, st.message_end_time / 1e9],
            "channels": [{"topic": ch.topic, "encoding": ch.message_encoding,
                          "schema": schemas[ch.schema_id].name if ch.schema_id in schemas else None,
                          "messages": st.channel_message_counts.get(cid, 0)}
                         for cid, ch in sorted(summary.channels.items())]}


def _safetensors_data(path: Path) -> dict:
    """A safetensors file's tensors: name, dtype and shape (the header only)."""
    try:
        with open(path, "rb") as fh:
            n = int.from_bytes(fh.read(8), "little")
            if not 0 < n <= path.stat().st_size - 8:
                raise ValueError("a header length beyond the file")
            header = json.loads(fh.read(n))
        if not isinstance(header, dict) or not all(
                isinstance(v, dict) for k, v in header.items() if k != "__metadata__"):
            raise ValueError("its header is not a map of tensors")
    except (OSError, ValueError) as exc:
        raise ArtifactError(f"{path}: not a readable safetensors file ({exc}); it may be "
                            f"truncated or corrupted: rerun the stage that makes it") from None
    meta = header.pop("__metadata__", None)
    return {"path": str(path), "format": "safetensors", "size": path.stat().st_size,
            "metadata": meta,
            "tensors": [{"name": k, "dtype": v.get("dtype"), "shape": v.get("shape")}
                        for k, v in sorted(header.items())]}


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
