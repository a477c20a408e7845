"""A stage's interpreter, started while the stage before it still runs.

``python -m pipeline.launch FD MODULE`` imports MODULE (a stage's ``stages.NAME``,
which imports numpy, pyarrow, numba, OMPL or torch: 0.3 to 3 s of a stage's start),
then waits for one line on the pipe FD, meanwhile loading the numba kernels that
those modules compiled in an earlier run (:func:`load_kernels`).  ``go`` runs MODULE
as ``python -m MODULE`` would (:func:`runpy.run_module` as ``__main__``,
``sys.argv`` and all, with the imports now cached); anything else, or the pipe
closing, ends the process at once and quietly.  :func:`pipeline.runner.run_stage_cmd`
starts one for the next stage of a run when a stage starts
(:class:`pipeline.runner.Ahead`), so the next stage's imports
overlap this stage's work; the stage itself, its inputs and its outputs are exactly
those of its ``cmd`` (nothing of the workspace is read before ``go``).
"""

from __future__ import annotations

import importlib
import os
import runpy
import select
import signal
import sys
import time


def main(argv: list[str]) -> int:
    started = time.time()
    fd, module = int(argv[0]), argv[1]
    # Ctrl-C reaches the whole process group: before its turn, this process just ends,
    # without a traceback (the runner reports the interrupt of the stage that ran).  Where
    # SIGINT was ignored (`pipeline run all &` from a script), it stays ignored throughout.
    on_sigint = signal.getsignal(signal.SIGINT)
    if on_sigint is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, lambda *_: os._exit(130))
    try:
        importlib.import_module(module)
    except BaseException:  # noqa: BLE001  the run below reports it as `python -m` would
        pass
    # run_module would warn (and run a second copy anyway) if MODULE stayed imported
    sys.modules.pop(module, None)
    with os.fdopen(fd, "rb", buffering=0) as pipe:
        load_kernels(lambda: bool(select.select([pipe], [], [], 0)[0]), since=started)
        word = pipe.readline()
    if word.strip() != b"go":
        os._exit(0)
    signal.signal(signal.SIGINT, on_sigint)  # as `python -m` would have it
    sys.argv = [module]  # run_module puts the module's file first, as `python -m` does
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


def load_kernels(stop, since: float | None = None) -> int:
    """Load the compiled numba kernels (``cache=True``: compiled by an earlier run, kept in
    ``__pycache__``) of the project's modules imported so far, for this machine, until
    ``stop()`` says the stage's turn has come.  The stage would load each at its first
    call (0.3 to 0.5 s a stage, most of it numba's own start); the code is the same
    either way.  Only what the cache holds for this CPU and these sources is loaded,
    through numba's own cache lookup, never its compiler: nothing compiles here.  A
    cache index written after ``since`` (this process's start: the stage running now
    may be compiling and saving that kernel, and numba writes the index before the
    code) is left to the stage.  This goes through numba's internals: if they differ
    (another numba), nothing is loaded and the stage loads its kernels itself, as
    always.  Returns the count loaded."""
    since = time.time() if since is None else since
    try:
        from numba.core import sigutils
        from numba.core.compiler_lock import global_compiler_lock
        from numba.core.dispatcher import Dispatcher
    except Exception:  # noqa: BLE001
        return 0
    n = 0
    names = [m for m in list(sys.modules) if m.split(".")[0] in ("pipeline", "stages")]
    try:
        for name in names:
            mod = sys.modules.get(name)
            for obj in list(vars(mod).values()) if mod is not None else ():
                if not isinstance(obj, Dispatcher) or obj.__module__ != name:
                    continue
                cache = obj._cache
                if not getattr(cache, "_enabled", False):
                    continue
                index = cache._cache_file._index_path
                if not os.path.exists(index) or os.stat(index).st_mtime >= since - 1.0:
                    continue
                codegen = obj.targetctx.codegen()
                for key in cache._cache_file._load_index():
                    if stop():
                        return n
                    sig = key[0]
                    if key != cache._index_key(sig, codegen):
                        continue  # another CPU's, or older code's
                    with global_compiler_lock:  # what Dispatcher.compile does on a cache hit
                        args, _ = sigutils.normalize_signature(sig)
                        if tuple(args) in obj.overloads:
                            continue
                        cres = cache.load_overload(sig, obj.targetctx)
                        if cres is None:
                            continue  # not loadable: the stage compiles it, as always
                        obj._cache_hits[sig] += 1
                        if not cres.objectmode:
                            obj.targetctx.insert_user_function(cres.entry_point, cres.fndesc,
                                                               [cres.library])
                        obj.add_overload(cres)
                        n += 1
    except Exception:  # noqa: BLE001  numba's internals differ: the stage loads them itself
        pass
    return n


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
