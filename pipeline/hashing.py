"""File and directory hashes as DVC 3 computes them, with a hash cache.

* A file's hash is the MD5 of its bytes.
* A directory's hash is the MD5 of ``json.dumps(entries, sort_keys=True)``
  where ``entries`` is ``[{"md5": ..., "relpath": "a/b"}, ...]`` sorted by
  relpath (POSIX separators), with ``.dir`` appended; its size is the sum of
  its files' sizes and ``nfiles`` their count.

Hashes of unchanged files are not recomputed: ``.pipeline/hashes.json`` keeps
(inode, mtime_ns, size) -> md5, as DVC's state database does.  This module
imports nothing heavy, so ``pipeline status`` starts fast.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

STATE_DIR = ".pipeline"
HASH_CACHE = ".pipeline/hashes.json"
RACY_NS = 100_000_000  # a file changed in the last 0.1 s (timestamp granularity) is rehashed next time


def check_state_dir(root: Path) -> None:
    """``.pipeline`` must be a folder (or absent): say so plainly when it is not."""
    p = Path(root) / STATE_DIR
    if p.exists() and not p.is_dir():
        from .errors import ArtifactError

        raise ArtifactError(f"{p}: is a file, but it must be the pipeline's state folder; move "
                            f"it away (the next run recreates the folder)")


def _load_hash_cache(path: Path) -> dict:
    """The hash cache, or an empty one if it is missing or damaged: it is only a cache."""
    try:
        if path.stat().st_size > 256 << 20:
            return {}
        doc = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):
        return {}
    if not isinstance(doc, dict):
        return {}
    return {k: v for k, v in doc.items()
            if isinstance(v, list) and len(v) == 5 and isinstance(v[3], str)
            and all(isinstance(x, int) and not isinstance(x, bool) for x in v[:3] + v[4:])}


@dataclass(frozen=True)
class HashInfo:
    md5: str
    size: int
    nfiles: int | None = None  # directories only

    @property
    def is_dir(self) -> bool:
        return self.md5.endswith(".dir")

    def lock_entry(self, path: str) -> dict:
        entry = {"path": path, "hash": "md5", "md5": self.md5, "size": self.size}
        if self.nfiles is not None:
            entry["nfiles"] = self.nfiles
        return entry


def md5_bytes(data: bytes) -> str:
    return hashlib.md5(data).hexdigest()


def md5_file(path: Path) -> str:
    h = hashlib.md5()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def dir_manifest(entries: list[dict]) -> str:
    """The bytes DVC hashes for a directory (and what the cache stores as its manifest)."""
    return json.dumps(sorted(entries, key=lambda e: e["relpath"]), sort_keys=True)


class Hasher:
    """Hashes files and directories under ``root``, remembering unchanged files."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._path = self.root / HASH_CACHE
        self._cache = _load_hash_cache(self._path)
        self._dirty = False
        self.computed = 0  # how many files were actually read (tests and benchmarks look)

    def file(self, rel: str) -> HashInfo | None:
        p = self.root / rel
        try:
            st = p.stat()
            key = str(Path(rel))
            stamp = [st.st_ino, st.st_mtime_ns, st.st_size, st.st_ctime_ns]
            hit = self._cache.get(key)
            if hit and hit[:3] + hit[4:5] == stamp:
                return HashInfo(hit[3], st.st_size)
            md5 = md5_file(p)
        except FileNotFoundError:
            return None
        except OSError as exc:  # a symlink loop, a folder without read permission, ...
            from .errors import ArtifactError

            raise ArtifactError(f"{rel}: cannot be read ({exc.strerror or exc}); fix or remove it "
                                f"(a symbolic link that points to itself?)") from None
        self.computed += 1
        # An entry is trusted only for a file last changed well before it was hashed: a file
        # rewritten within the file system's timestamp granularity keeps its mtime ("racy git").
        if time.time_ns() - max(st.st_mtime_ns, st.st_ctime_ns) > RACY_NS:
            self._cache[key] = [st.st_ino, st.st_mtime_ns, st.st_size, md5, st.st_ctime_ns]
            self._dirty = True
        return HashInfo(md5, st.st_size)

    def entries(self, rel: str) -> list[dict]:
        """Per file of a directory: {md5, relpath, size}, sorted by relpath."""
        base = self.root / rel
        out = []
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames.sort()
            for name in sorted(filenames):
                full = Path(dirpath) / name
                relpath = full.relative_to(base).as_posix()
                info = self.file(str(Path(rel) / relpath))
                if info is not None:
                    out.append({"md5": info.md5, "relpath": relpath, "size": info.size})
        return sorted(out, key=lambda e: e["relpath"])

    def path(self, rel: str) -> HashInfo | None:
        p = self.root / rel
        if p.is_dir():
            entries = self.entries(rel)
            manifest = dir_manifest([{"md5": e["md5"], "relpath": e["relpath"]} for e in entries])
            return HashInfo(md5_bytes(manifest.encode()) + ".dir", sum(e["size"] for e in entries),
                            len(entries))
        return self.file(rel)

    def save(self) -> None:
        """Persist the hash cache; it is only a cache, so a read-only or full disk is no error."""
        if not self._dirty:
            return
        tmp = self._path.with_name(f".hashes.{os.getpid()}.tmp")
        try:
            self._path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(self._cache))
            os.replace(tmp, self._path)
        except OSError:
            tmp.unlink(missing_ok=True)
            return
        self._dirty = False
