"""All reads and writes of artefacts go through this module.

* Parquet files carry key-value metadata (``lmln.*``): schema version, kind,
  stage, the stage's params, the environment (canonical JSON and hash), seed
  and package versions, so a shared file says how it was made.
* Every write is atomic: the bytes go to a temporary file beside the target,
  are flushed to disk, then renamed over it.  A killed stage never leaves a
  half-written file under the final name, and the previous version stays
  intact until the new one is complete.
* Read failures become :class:`ArtifactError` naming the file and what to do.

Points are stored as ``fixed_size_list<double>[dim]`` and paths as
``list<fixed_size_list<double>[dim]>``: polars loads them as ``Array`` and
``List(Array)``, pandas and DuckDB as nested lists.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import tempfile
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .errors import ArtifactError

SCHEMA_VERSION = 2  # 2: every lmln.* value is JSON (1 mixed bare strings and JSON)
PREFIX = "lmln."
_VERSION_PACKAGES = ("lmln-pipeline", "ompl", "numpy", "pyarrow", "torch")


def package_versions() -> dict:
    out = {"python": platform.python_version()}
    for name in _VERSION_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = None
    return out


# ---------------------------------------------------------------------------
# atomic files


def _umask() -> int:
    """The process's umask, read without changing it (os.umask would, for every thread)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(target):
    """Yield a temporary path beside ``target``; rename it over ``target`` on success."""
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; a file keeps the user's umask
    except OSError as exc:
        raise ArtifactError(f"{target}: cannot write here ({exc.strerror}); check the folder's "
                            f"permissions and free space") from None
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ArtifactError(f"{target}: write failed ({exc.strerror or exc}); the previous version, "
                            f"if any, is unchanged") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(target, data: bytes) -> None:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def write_json(target, obj) -> None:
    write_bytes(target, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def read_json(path) -> dict:
    from .inputs import load_json

    p = Path(path)
    if not p.exists():
        raise ArtifactError(f"{p}: not found; run the stage that makes it first "
                            f"(`pipeline run all`)")
    return load_json(p, lambda problem: ArtifactError(f"{p}: {problem}; rerun the stage that "
                                                      f"makes it"), max_bytes=64 << 20)


# ---------------------------------------------------------------------------
# arrow helpers


def point_type(dim: int) -> pa.DataType:
    return pa.list_(pa.float64(), dim)


def path_type(dim: int) -> pa.DataType:
    return pa.list_(point_type(dim))


def points_array(points: np.ndarray) -> pa.Array:
    pts = np.ascontiguousarray(points, dtype=np.float64)
    n, dim = pts.shape
    return pa.FixedSizeListArray.from_arrays(pa.array(pts.reshape(-1)), dim)


def paths_array(paths, dim: int) -> pa.Array:
    """A list of (m_i, dim) arrays as one ``list<fixed_size_list>`` column."""
    lengths = np.array([len(p) for p in paths], dtype=np.int32)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    flat = (np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, dim) for p in paths])
            if len(paths) and lengths.sum() else np.zeros((0, dim)))
    inner = points_array(flat)
    return pa.ListArray.from_arrays(pa.array(offsets), inner)


def column_points(table: pa.Table, name: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    dim = col.type.list_size
    return col.flatten().to_numpy(zero_copy_only=False).reshape(-1, dim)


def column_paths(table: pa.Table, name: str) -> list[np.ndarray]:
    col = table.column(name).combine_chunks()
    dim = col.type.value_type.list_size
    offsets = col.offsets.to_numpy()
    flat = col.flatten().flatten().to_numpy(zero_copy_only=False).reshape(-1, dim)
    return [flat[offsets[i]:offsets[i + 1]] for i in range(len(col))]


# ---------------------------------------------------------------------------
# metadata


def make_metadata(kind: str, stage: str, params: dict, env, seed: int | None, extra=None) -> dict:
    meta = {
        "schema_version": SCHEMA_VERSION,
        "kind": kind,
        "stage": stage,
        "params": params,
        "env_hash": env.hash,
        "env_name": env.name,
        "seed": seed,
        "versions": package_versions(),
        "extra": extra or {},
    }
    out = {f"{PREFIX}{k}".encode(): json.dumps(v, sort_keys=True).encode() for k, v in meta.items()}
    out[f"{PREFIX}env".encode()] = env.canonical_json().encode()  # JSON already, canonical
    return dict(sorted(out.items()))


def decode_metadata(raw: dict | None) -> dict:
    """The ``lmln.*`` values of a Parquet footer, each parsed as JSON (a value that is not,
    from a foreign or a version-1 file, stays a string)."""
    out = {}
    for k, v in (raw or {}).items():
        key = k.decode(errors="replace")
        if key.startswith(PREFIX):
            text = v.decode(errors="replace")
            try:
                out[key[len(PREFIX):]] = json.loads(text)
            except json.JSONDecodeError:
                out[key[len(PREFIX):]] = text
    return out


# ---------------------------------------------------------------------------
# parquet


class ParquetSink:
    """Streamed, atomic Parquet writer: append tables, commit on close.

    Appended tables are coalesced into row groups of about ``row_group_rows``
    rows, so memory stays bounded by one row group however large the file, and
    readers do not pay for thousands of tiny groups.  The grouping depends only
    on the rows written, so the bytes are reproducible.
    """

    def __init__(self, target, schema: pa.Schema, metadata: dict, row_group_rows: int = 8192):
        self.target = Path(target)
        self.schema = schema.with_metadata(metadata)
        self.row_group_rows = row_group_rows
        self._ctx = atomic_path(self.target)
        self._writer = None
        self._buffer: list[pa.Table] = []
        self._buffered = 0

    def __enter__(self):
        self._tmp = self._ctx.__enter__()
        self._writer = pq.ParquetWriter(self._tmp, self.schema, compression="zstd",
                                        write_statistics=True, write_page_checksum=True)
        return self

    def write(self, table: pa.Table) -> None:
        if not table.num_rows:
            return
        self._buffer.append(table.cast(self.schema.remove_metadata()))
        self._buffered += table.num_rows
        if self._buffered >= self.row_group_rows:
            self._flush(whole_groups_only=True)

    def _flush(self, whole_groups_only: bool = False) -> None:
        if not self._buffered:
            return
        whole = pa.concat_tables(self._buffer).combine_chunks()
        size, off = self.row_group_rows, 0
        while whole.num_rows - off >= size or (not whole_groups_only and off < whole.num_rows):
            part = whole.slice(off, size)
            self._writer.write_table(part.replace_schema_metadata(self.schema.metadata),
                                     row_group_size=size)
            off += part.num_rows
        rest = whole.slice(off)
        self._buffer = [rest] if rest.num_rows else []
        self._buffered = rest.num_rows

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                self._flush()
            self._writer.close()
        except BaseException as err:  # a full disk shows up here too: keep the old version
            with contextlib.suppress(BaseException):
                self._writer.close()
            # atomic_path removes the temporary file and re-raises (an OSError as
            # ArtifactError).  When it re-raises `err` itself, its __exit__ returns False, which
            # from here would tell the `with` that nothing went wrong: a Ctrl-C or a failed
            # cast while committing was swallowed and the file silently not written.
            if not self._ctx.__exit__(type(err), err, err.__traceback__):
                raise
            return False
        return self._ctx.__exit__(exc_type, exc, tb)


def write_table(target, table: pa.Table, metadata: dict) -> None:
    with ParquetSink(target, table.schema, metadata) as sink:
        sink.write(table)


def read_metadata(path) -> dict:
    p = Path(path)
    try:
        raw = pq.read_metadata(p).metadata  # the footer's key-values, ARROW:schema included
        meta = decode_metadata(raw)
        # Parquet checksums pages, not the footer: a damaged key there can hide the stored
        # Arrow schema, and the columns then read back as other types (lists, not points).
        # Every file this pipeline writes stores it.
        if "schema_version" in meta and b"ARROW:schema" not in raw:
            raise ArtifactError(f"{p}: its footer is damaged (the stored Arrow schema is gone); "
                                f"the file is corrupted: rerun the stage that makes it")
        return meta
    except FileNotFoundError:
        raise ArtifactError(f"{p}: not found; run the stage that makes it first "
                            f"(`pipeline run all`)") from None
    except (pa.ArrowException, OSError, UnicodeDecodeError) as exc:  # (a damaged column name)
        raise ArtifactError(f"{p}: not a readable Parquet file ({_first_line(exc)}); it may be "
                            f"truncated or corrupted: rerun the stage that makes it") from None


def read_table(path, kind: str | None = None, env=None) -> tuple[pa.Table, dict]:
    """Read a whole artefact, checking schema version, kind and (optionally) environment."""
    p = Path(path)
    meta = read_metadata(p)
    check_metadata(p, meta, kind, env)
    try:
        table = pq.read_table(p, page_checksum_verification=True)  # a flipped byte is caught
    except (pa.ArrowException, OSError) as exc:
        raise ArtifactError(f"{p}: cannot read its data ({_first_line(exc)}); the file is "
                            f"truncated or corrupted: rerun the stage that makes it") from None
    return table, meta


class StreamedParquet:
    """An artefact read row group by row group, with checksums verified and every
    read failure turned into :class:`ArtifactError` naming the file."""

    def __init__(self, path, kind: str | None = None, env=None):
        self.path = Path(path)
        self.meta = read_metadata(self.path)
        check_metadata(self.path, self.meta, kind, env)
        self._pf = self._guard(lambda: pq.ParquetFile(self.path, page_checksum_verification=True))

    def _guard(self, fn):
        try:
            return fn()
        except (pa.ArrowException, OSError) as exc:
            raise ArtifactError(f"{self.path}: cannot read its data ({_first_line(exc)}); the file "
                                f"is truncated or corrupted: rerun the stage that makes it") from None

    @property
    def num_row_groups(self) -> int:
        return self._pf.num_row_groups

    @property
    def schema(self) -> pa.Schema:
        return self._pf.schema_arrow

    def row_group(self, i: int, columns=None) -> pa.Table:
        return self._guard(lambda: self._pf.read_row_group(i, columns=columns))

    def columns(self, columns) -> pa.Table:
        return self._guard(lambda: self._pf.read(columns=columns))


def check_metadata(path, meta: dict, kind: str | None, env) -> None:
    if "schema_version" not in meta:
        raise ArtifactError(f"{path}: has no lmln metadata; it was not written by this pipeline")
    if meta["schema_version"] != SCHEMA_VERSION:
        raise ArtifactError(f"{path}: schema version {meta['schema_version']}, this pipeline reads "
                            f"version {SCHEMA_VERSION}; regenerate it with this version")
    if kind is not None and meta.get("kind") != kind:
        raise ArtifactError(f"{path}: holds '{meta.get('kind')}' data, expected '{kind}'")
    if env is not None and meta.get("env_hash") != env.hash:
        raise ArtifactError(
            f"{path}: made for environment '{meta.get('env_name')}' (hash {meta.get('env_hash')}), "
            f"but the active one is '{env.name}' (hash {env.hash}); rerun the pipeline or switch "
            f"'env:' in params.yaml")


def _first_line(exc) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


# ---------------------------------------------------------------------------
# atomic folders


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


@contextlib.contextmanager
def atomic_dir(target):
    """Yield a fresh folder beside ``target``; it replaces ``target`` whole on success.

    Readers see the old folder or the new one, never a mix (a full disk halfway
    through a model leaves the previous model, card and weights together).
    """
    import shutil

    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would make the model private
    except OSError as exc:
        raise ArtifactError(f"{target}: cannot write here ({exc.strerror}); check the folder's "
                            f"permissions and free space") from None
    try:
        yield tmp
        if target.is_dir() and not target.is_symlink():
            if not _exchange(tmp, target):
                old = target.with_name(f".{target.name}.{os.getpid()}.old")
                os.replace(target, old)
                os.replace(tmp, target)
                tmp = old
        else:
            if target.exists() or target.is_symlink():
                target.unlink()
            os.replace(tmp, target)
    except OSError as exc:
        raise ArtifactError(f"{target}: write failed ({exc.strerror or exc}); the previous version, "
                            f"if any, is unchanged") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
