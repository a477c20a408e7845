"""Where numba keeps the compiled kernels of :mod:`pipeline.fastpath`: one folder per version
of the source file, shared by every copy of the code on this machine.

numba's own cache (``cache=True``) sits in ``__pycache__`` beside the source, so each
checkout, each workspace of ``bench/suite.py`` and each test workspace compiles the
recall kernels afresh: on this project's 2-core machine that is most of a first
`pipeline run all` (the train stage took 152 s of which 8 s training; a warm rerun of
every stage 25 s).  numba's cache index is keyed by a hash of the source file's
contents (numba >= 0.61), so the compiled code of one copy is valid for any other with
the same bytes; this locator puts it in ``<cache>/<module>-<sha256 of the file>/``,
where ``<cache>`` is ``$LMLN_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/lmln-pipeline/kernels``,
else ``~/.cache/lmln-pipeline/kernels``.  A change to the file is a new folder (the old
ones can be deleted at any time: they are only compiled code).  Nothing else is shared:
numba's index still checks the numba version, the CPU and each kernel's signature.

Where ``NUMBA_CACHE_DIR`` is set, numba's own locator for it is left to do what the user
asked; where the folder cannot be written, numba's usual ``__pycache__`` is used.  Only
this package's files are located here; every other library's kernels go where numba
puts them.  This goes through numba's cache classes: with a numba that lacks them,
:func:`install` does nothing and the kernels are cached in ``__pycache__`` as before.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent

try:  # numba's cache classes (numba 0.68): without them, install() does nothing
    from numba.core.caching import CacheImpl, _CacheLocator, _SourceFileBackedLocatorMixin
except ImportError:
    CacheImpl = None


def cache_root() -> Path:
    """The folder that holds one sub-folder of kernels per version of a source file."""
    explicit = os.environ.get("LMLN_KERNEL_CACHE")
    if explicit:
        return Path(explicit).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "lmln-pipeline" / "kernels"


def _in_package(py_file: str) -> bool:
    """Is ``py_file`` one of this package's modules?"""
    try:
        return Path(py_file).resolve().parent == PACKAGE_DIR
    except OSError:
        return False


if CacheImpl is not None:

    class SharedKernelLocator(_SourceFileBackedLocatorMixin, _CacheLocator):
        """The kernels of this package's files, in ``cache_root()/<module>-<hash>``: the
        hash is the mixin's source stamp, numba's SHA-256 of the file's bytes, which also
        validates the index as in numba's own locators."""

        def __init__(self, py_func, py_file):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            stamp = self.get_source_stamp()
            if not isinstance(stamp, bytes):  # a numba whose stamp is not a content hash
                raise OSError("no content hash to name the folder by")
            self._cache_path = str(cache_root() / f"{Path(py_file).stem}-{stamp.hex()[:20]}")

        def get_cache_path(self):
            return self._cache_path

        @classmethod
        def from_function(cls, py_func, py_file):
            if os.environ.get("NUMBA_CACHE_DIR") or not _in_package(py_file):
                return None  # the user chose numba's own folder, or not our code
            try:  # numba's mixin: None where the folder cannot be made or written (then
                # the next locator, numba's __pycache__ one, is tried)
                return super().from_function(py_func, py_file)
            except (OSError, RuntimeError):  # (RuntimeError: no home folder to be found)
                return None


def install() -> bool:
    """Put the shared locator first in numba's list (before the first ``@njit(cache=True)``
    of this package is decorated: the locator is chosen then).  True where it is in place."""
    if CacheImpl is None:
        return False
    if CacheImpl._locator_classes[:1] != [SharedKernelLocator]:
        CacheImpl._locator_classes = [SharedKernelLocator] + [
            c for c in CacheImpl._locator_classes if c is not SharedKernelLocator]
    return True


_NOTICE = None
SLOW_COMPILE_S = 5.0  # a compile that took longer is reported when it ends


def announce_compiles() -> None:
    """Say on stderr (:func:`pipeline.progress.say`) when numba starts compiling one of this
    package's kernels, once per process, and how long each compile that took over
    ``SLOW_COMPILE_S`` took: on a machine that has not run this version of the code
    before, a stage would otherwise sit silent for a minute or more.  A kernel loaded
    from the cache is no compile and says nothing.  Through numba's event API
    (``numba.core.event``); without it, nothing is said."""
    global _NOTICE
    if _NOTICE is not None:
        return
    try:
        from numba.core import event
    except ImportError:
        return

    class CompileNotice(event.Listener):
        def __init__(self):
            self.depth = 0  # compiles nest: a kernel compiles the kernels it calls
            self.started = 0.0
            self.said = False

        def on_start(self, ev):
            self.depth += 1
            if self.depth != 1 or not _ours(ev):
                return
            self.started = time.perf_counter()
            if not self.said:
                self.said = True
                from .progress import say

                where = getattr(getattr(ev.data["dispatcher"], "_cache", None), "_cache_path",
                                None)
                keep = f"; later runs load them from {where}" if where else ""
                say(f"numba: compiling {Path(_source(ev)).name} kernels that this machine has not "
                    f"compiled for this version of the code{keep}")

        def on_end(self, ev):
            self.depth -= 1
            if self.depth != 0 or not _ours(ev):
                return
            took = time.perf_counter() - self.started
            if took > SLOW_COMPILE_S:
                from .progress import say

                say(f"numba: compiled {ev.data['dispatcher'].py_func.__name__} in {took:.0f} s")

    _NOTICE = CompileNotice()
    event.register("numba:compile", _NOTICE)


def _source(ev) -> str:
    return ev.data["dispatcher"].py_func.__code__.co_filename


def _ours(ev) -> bool:
    try:
        return _in_package(_source(ev))
    except (KeyError, AttributeError):
        return False
