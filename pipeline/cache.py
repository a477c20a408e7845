"""The content-addressed cache and the run-cache, in DVC's format and location.

Where: with a ``.dvc/`` directory the cache is DVC's (``cache.dir`` of
``.dvc/config.local`` or ``.dvc/config``, relative to ``.dvc/``; default
``.dvc/cache``), so ``pipeline`` and ``dvc`` share one workspace; objects that
an earlier run left in ``.pipeline/cache`` are linked (or copied) over on the
first run or status after ``dvc init``.  Without ``.dvc/``: ``.pipeline/cache``.

* ``files/md5/ab/cdef...`` holds every version of every output once (DVC 3's
  layout); a directory is stored as its files plus a ``.dir`` manifest (the
  JSON list DVC hashes).
* ``runs/<key[:2]>/<key>/<value>`` is DVC's run-cache: ``key`` is the SHA-256
  of the stage's lock entry (command, dependency hashes, param values, output
  paths; sizes left out), ``value`` that of the whole entry with the output
  hashes, and the file is that entry as YAML.  Either tool restores what the
  other computed: change an obstacle, run, change it back, and the second
  rerun is a copy, by ``pipeline run`` or by ``dvc repro``.

Objects are copied into the workspace, never linked, so editing a workspace
file can never corrupt the cache.  Every write is atomic and keeps the umask.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from pathlib import Path

from .errors import ArtifactError
from .hashing import STATE_DIR, HashInfo, dir_manifest, md5_bytes, md5_file

_MD5 = re.compile(r"[0-9a-f]{32}(\.dir)?")


def _safe_relpath(rel: str) -> bool:
    p = Path(rel)
    return bool(rel) and not p.is_absolute() and ".." not in p.parts and "\x00" not in rel


class CorruptObject(ArtifactError):
    """A cached object whose bytes no longer have the hash it is stored under."""


def _copy_hashed(src: Path, dst: Path) -> str:
    """Copy ``src`` to ``dst`` and return the MD5 of the bytes copied."""
    h = hashlib.md5()
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        for block in iter(lambda: fi.read(1 << 20), b""):
            h.update(block)
            fo.write(block)
    return h.hexdigest()

OWN_CACHE = f"{STATE_DIR}/cache"
DVC_DIR = ".dvc"
MIGRATED = f"{STATE_DIR}/cache-linked-to"


def _dvc_config_cache_dir(dvc_dir: Path) -> str | None:
    """``cache.dir`` from DVC's config files (config.local wins), or None."""
    found = None
    for name in ("config", "config.local"):
        try:
            text = (dvc_dir / name).read_text()
        except OSError:
            continue
        section = None
        for raw in text.splitlines():
            line = raw.strip()
            if not line or line[0] in "#;":
                continue
            if line.startswith("["):
                section = line.strip("[]").strip("'\" ")
                continue
            key, eq, value = line.partition("=")
            if eq and section == "cache" and key.strip() == "dir":
                found = value.strip().strip("'\"")
    return found


def cache_root(root: Path) -> Path:
    """The cache directory the workspace at ``root`` uses (see the module docstring)."""
    root = Path(root)
    dvc_dir = root / DVC_DIR
    if dvc_dir.is_dir():
        configured = _dvc_config_cache_dir(dvc_dir)
        return (dvc_dir / configured) if configured else dvc_dir / "cache"
    return root / OWN_CACHE


def dvc_active(root: Path) -> bool:
    return (Path(root) / DVC_DIR).is_dir()


def _dict_filter(d, exclude):
    if isinstance(d, list):
        return [_dict_filter(e, exclude) for e in d]
    if isinstance(d, dict):
        return {k: _dict_filter(v, exclude) for k, v in d.items() if k not in exclude}
    return d


def _dvc_sha256(d) -> str:
    """DVC's ``dict_sha256(d, exclude=["size", "nfiles"])`` (dvc/stage/cache.py)."""
    data = json.dumps(_dict_filter(d, ("size", "nfiles")), sort_keys=True).encode("utf-8")
    return hashlib.sha256(data).hexdigest()


class Cache:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.dir = cache_root(self.root)
        self.base = self.dir / "files" / "md5"
        self.runs = self.dir / "runs"

    # -- objects ----------------------------------------------------------
    def object_path(self, md5: str) -> Path:
        if not isinstance(md5, str) or not _MD5.fullmatch(md5):
            raise ArtifactError(f"'{str(md5)[:40]}' is not an md5 hash; dvc.lock or the run-cache "
                                f"is damaged: rerun `pipeline run all --force`")
        return self.base / md5[:2] / md5[2:]

    def has(self, info: HashInfo) -> bool:
        if not self.object_path(info.md5).is_file():
            return False
        if info.is_dir:
            try:
                return all(self.object_path(e["md5"]).is_file() for e in self.manifest(info.md5))
            except CorruptObject:
                return False
        return True

    def _bad(self, md5: str, what: str) -> CorruptObject:
        """Remove a corrupt object and build the error that reports it."""
        obj = self.object_path(md5)
        obj.unlink(missing_ok=True)
        try:
            shown = obj.relative_to(self.root)
        except ValueError:
            shown = obj
        return CorruptObject(f"{what}: the cached object {shown} is corrupt (its bytes no longer "
                             f"have md5 {md5.removesuffix('.dir')}); it was removed, and the stage "
                             f"that makes it will recompute it")

    def manifest(self, md5: str) -> list[dict]:
        """A directory's file list, verified against its hash."""
        data = self.read(md5, "a directory manifest")
        try:
            entries = json.loads(data)
        except (ValueError, RecursionError):
            entries = None
        if not isinstance(entries, list) or not all(
                isinstance(e, dict) and isinstance(e.get("md5"), str) and _MD5.fullmatch(e["md5"])
                and isinstance(e.get("relpath"), str) and _safe_relpath(e["relpath"])
                for e in entries):
            raise self._bad(md5, "a directory manifest")
        return entries

    def read(self, md5: str, what: str = "a cached file") -> bytes:
        """An object's bytes, verified against its hash (a bad object is removed and reported)."""
        data = self.object_path(md5).read_bytes()
        if md5_bytes(data) != md5.removesuffix(".dir"):
            raise self._bad(md5, what)
        return data

    def _put(self, md5: str, write) -> None:
        """Store an object once: ``write(tmp)`` fills a temporary file, renamed into place.

        An object already there is kept only if its bytes still have its hash, so
        `pipeline run --force` heals a corrupted cache.
        """
        dst = self.object_path(md5)
        if dst.is_file() and md5_file(dst) == md5.removesuffix(".dir"):
            return
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
        try:
            write(tmp)
            os.replace(tmp, dst)
        finally:
            tmp.unlink(missing_ok=True)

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

    def verify(self, rel: str, info: HashInfo) -> None:
        """Check every object of ``info`` against its hash; raise CorruptObject (after removing
        the bad object) on the first that fails."""
        if not info.is_dir:
            if md5_file(self.object_path(info.md5)) != info.md5:
                raise self._bad(info.md5, rel)
            return
        for e in self.manifest(info.md5):
            if md5_file(self.object_path(e["md5"])) != e["md5"]:
                raise self._bad(e["md5"], f"{rel}/{e['relpath']}")

    def restore(self, rel: str, info: HashInfo) -> None:
        """Make the workspace's ``rel`` the cached version ``info`` (atomically per file).

        Every byte is hashed as it is copied: a corrupt object never replaces the
        workspace's file (CorruptObject, after removing the object).  Files get
        the umask's mode (cache objects may be read-only: DVC protects them), as
        ``dvc checkout`` does.
        """
        dst = self.root / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if not info.is_dir:
            tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
            try:
                if _copy_hashed(self.object_path(info.md5), tmp) != info.md5:
                    raise self._bad(info.md5, rel)
                os.replace(tmp, dst)
            finally:
                tmp.unlink(missing_ok=True)
            return
        staging = dst.with_name(f".{dst.name}.{os.getpid()}.restore")
        shutil.rmtree(staging, ignore_errors=True)
        try:
            for e in self.manifest(info.md5):
                f = staging / e["relpath"]
                f.parent.mkdir(parents=True, exist_ok=True)
                if _copy_hashed(self.object_path(e["md5"]), f) != e["md5"]:
                    raise self._bad(e["md5"], f"{rel}/{e['relpath']}")
            old = dst.with_name(f".{dst.name}.{os.getpid()}.old")
            if dst.exists():
                os.replace(dst, old)
            os.replace(staging, dst)
            shutil.rmtree(old, ignore_errors=True)
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    # -- DVC's run-cache ----------------------------------------------------
    @staticmethod
    def run_key(entry: dict, out_paths: list[str], base: str | None = None) -> str:
        """DVC's run-cache key: the lock entry with its outputs as bare paths, sizes left out;
        for a stage that derives its result from its previous version, that version too
        (DVC never asks for such a key, so it never restores an incremental result)."""
        key = {k: v for k, v in entry.items() if k != "outs"}
        key["outs"] = list(out_paths)
        if base is not None:
            key["derived_from"] = base
        return _dvc_sha256(key)

    @staticmethod
    def _hashable(entry: dict) -> bool:
        """DVC caches a run only with a command, deps (all hashed) and outputs."""
        deps = entry.get("deps") or []
        return bool(entry.get("cmd") and deps and entry.get("outs")) and all("md5" in d for d in deps)

    def save_run(self, entry: dict, base: str | None = None) -> None:
        if not self._hashable(entry):
            return
        from .lockfile import dvc_yaml_text

        key = self.run_key(entry, [o["path"] for o in entry["outs"]], base)
        path = self.runs / key[:2] / key / _dvc_sha256(entry)
        if path.is_file():
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(dvc_yaml_text(entry))
        os.replace(tmp, path)

    def lookup_run(self, entry: dict, out_paths: list[str], base: str | None = None) -> list[dict] | None:
        """The outputs of the newest run-cache entry for ``entry`` whose objects are all cached."""
        if not self._hashable({**entry, "outs": out_paths}):
            return None
        key = self.run_key(entry, out_paths, base)
        try:
            files = sorted(self.runs.joinpath(key[:2], key).iterdir(),
                           key=lambda f: f.stat().st_mtime, reverse=True)
        except OSError:
            return None
        import yaml

        for f in files:
            if f.name.startswith("."):
                continue
            try:
                outs = yaml.safe_load(f.read_text())["outs"]
                if not all(isinstance(o, dict) and isinstance(o.get("path"), str)
                           and isinstance(o.get("md5"), str) and _MD5.fullmatch(o["md5"])
                           for o in outs):
                    continue  # a damaged record is a miss: the stage just runs
                infos = [HashInfo(o["md5"], o.get("size", 0), o.get("nfiles")) for o in outs]
            except (OSError, ValueError, yaml.YAMLError, TypeError, KeyError, RecursionError):
                continue
            if sorted(o["path"] for o in outs) == sorted(out_paths) and all(map(self.has, infos)):
                return outs
            return None  # DVC, too, looks at the newest entry only
        return None

    # -- one workspace with DVC ----------------------------------------------
    def link_own_cache(self) -> int:
        """With ``.dvc/``: link (or copy) the objects and runs that only ``.pipeline/cache``
        holds into DVC's cache, once.  Returns how many files were brought over."""
        own = (self.root / OWN_CACHE).resolve()
        if not dvc_active(self.root) or not own.is_dir() or own == self.dir.resolve():
            return 0
        stamp = self.root / MIGRATED
        target = str(self.dir.resolve())
        try:
            if stamp.read_text() == target:
                return 0
        except OSError:
            pass
        n = 0
        for sub in ("files", "runs"):
            src_top = own / sub
            for dirpath, _dirs, files in os.walk(src_top):
                for name in files:
                    if name.startswith("."):
                        continue
                    src = Path(dirpath) / name
                    dst = self.dir / sub / src.relative_to(src_top)
                    if dst.exists():
                        continue
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    try:
                        os.link(src, dst)
                    except OSError:
                        tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
                        shutil.copyfile(src, tmp)
                        os.replace(tmp, dst)
                    n += 1
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(target)
        return n
