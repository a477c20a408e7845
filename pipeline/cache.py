"""The content-addressed cache and the run-cache, under ``.pipeline/``.

* ``.pipeline/cache/files/md5/ab/cdef...`` holds every version of every output
  once (DVC's layout); a directory is stored as its files plus a ``.dir``
  manifest (the JSON list DVC hashes).
* ``.pipeline/runs/<key>.json`` maps a stage's (command, dependency hashes,
  param values) to the outputs it produced, so an identical rerun restores them
  instead of recomputing: change an obstacle, run, change it back, run again,
  and the second rerun is a copy.

Objects are copied, never hard-linked, so editing a workspace file can never
corrupt the cache.  Every write is atomic.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from .hashing import STATE_DIR, HashInfo, dir_manifest

CACHE_DIR = f"{STATE_DIR}/cache/files/md5"
RUNS_DIR = f"{STATE_DIR}/runs"


class Cache:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.base = self.root / CACHE_DIR
        self.runs = self.root / RUNS_DIR

    # -- objects ----------------------------------------------------------
    def object_path(self, md5: str) -> Path:
        return self.base / md5[:2] / md5[2:]

    def has(self, info: HashInfo) -> bool:
        if not self.object_path(info.md5).is_file():
            return False
        if info.is_dir:
            return all(self.object_path(e["md5"]).is_file() for e in self.manifest(info.md5))
        return True

    def manifest(self, md5: str) -> list[dict]:
        return json.loads(self.object_path(md5).read_text())

    def _put(self, md5: str, write) -> None:
        """Store an object once: ``write(tmp)`` fills a temporary file, renamed into place."""
        dst = self.object_path(md5)
        if dst.is_file():
            return
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
        write(tmp)
        os.replace(tmp, dst)

    def store(self, rel: str, info: HashInfo, entries: list[dict] | None = None) -> None:
        """Put the workspace's ``rel`` (hashed as ``info``) into the cache."""
        src = self.root / rel
        if not info.is_dir:
            self._put(info.md5, lambda tmp: shutil.copyfile(src, tmp))
            return
        for e in entries:
            self._put(e["md5"], lambda tmp, f=src / e["relpath"]: shutil.copyfile(f, tmp))
        manifest = dir_manifest([{"md5": e["md5"], "relpath": e["relpath"]} for e in entries])
        self._put(info.md5, lambda tmp: tmp.write_bytes(manifest.encode()))

    def read(self, md5: str) -> bytes:
        return self.object_path(md5).read_bytes()

    def restore(self, rel: str, info: HashInfo) -> None:
        """Make the workspace's ``rel`` the cached version ``info`` (atomically per file)."""
        dst = self.root / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if not info.is_dir:
            tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
            shutil.copyfile(self.object_path(info.md5), tmp)
            os.replace(tmp, dst)
            return
        staging = dst.with_name(f".{dst.name}.{os.getpid()}.restore")
        shutil.rmtree(staging, ignore_errors=True)
        for e in self.manifest(info.md5):
            f = staging / e["relpath"]
            f.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(self.object_path(e["md5"]), f)
        old = dst.with_name(f".{dst.name}.{os.getpid()}.old")
        if dst.exists():
            os.replace(dst, old)
        os.replace(staging, dst)
        shutil.rmtree(old, ignore_errors=True)

    # -- run-cache --------------------------------------------------------
    @staticmethod
    def run_key(entry: dict) -> str:
        """DVC-like run-cache key: the command, each dependency's hash, the param values."""
        key = {"cmd": entry["cmd"],
               "deps": [[d["path"], d.get("md5")] for d in entry.get("deps", [])],
               "params": entry.get("params", {})}
        return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()

    def save_run(self, entry: dict) -> None:
        path = self.runs / f"{self.run_key(entry)}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"outs": entry["outs"]}, sort_keys=True))
        os.replace(tmp, path)

    def lookup_run(self, entry: dict) -> list[dict] | None:
        path = self.runs / f"{self.run_key(entry)}.json"
        try:
            outs = json.loads(path.read_text())["outs"]
        except (OSError, ValueError, KeyError):
            return None
        if all(self.has(HashInfo(o["md5"], o.get("size", 0), o.get("nfiles"))) for o in outs):
            return outs
        return None
