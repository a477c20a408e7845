"""A stage's interpreter, started while the stage before it still runs.

``python -m pipeline.launch FD MODULE`` imports MODULE (a stage's ``stages.NAME``,
which imports numpy, pyarrow, numba, OMPL or torch: 0.3 to 3 s of a stage's start),
then waits for one line on the pipe FD, meanwhile loading the numba kernels that
those modules compiled in an earlier run (:func:`load_kernels`).  ``go`` runs MODULE
as ``python -m MODULE`` would (:func:`runpy.run_module` as ``__main__``,
``sys.argv`` and all, with the imports now cached); anything else, or the pipe closing, ends the process at once
and quietly.  :func:`pipeline.runner.run_stage_cmd` starts one for the next stage of a
run when a stage starts (:class:`pipeline.runner.Ahead`), so the next stage's imports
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


def main(argv: list[str]) -> int:
    fd, module = int(argv[0]), argv[1]
    # Ctrl-C reaches the whole process group: before its turn, this process just ends,
    # without a traceback (the runner reports the interrupt of the stage that ran).
    signal.signal(signal.SIGINT, lambda *_: os._exit(130))
    try:
        importlib.import_module(module)
    except BaseException:  # noqa: BLE001  the run below reports it as `python -m` would
        pass
    # run_module would warn (and run a second copy anyway) if MODULE stayed imported
    sys.modules.pop(module, None)
    with os.fdopen(fd, "rb", buffering=0) as pipe:
        load_kernels(lambda: bool(select.select([pipe], [], [], 0)[0]))
        word = pipe.readline()
    if word.strip() != b"go":
        os._exit(0)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.argv = [module]  # run_module puts the module's file first, as `python -m` does
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


def load_kernels(stop) -> int:
    """Load the compiled numba kernels (``cache=True``: compiled by an earlier run, kept in
    ``__pycache__``) of the project's modules imported so far, for this machine, until
    ``stop()`` says the stage's turn has come.  The stage would load each at its first
    call (0.3 to 0.5 s a stage, most of it numba's own start); the code is the same
    either way.  Only what the cache index holds for this CPU and these sources is
    loaded, so nothing compiles here.  This reads numba's cache index through its
    internals: if they differ (another numba), nothing is loaded and the stage loads
    its kernels itself, as always.  Returns the count loaded."""
    try:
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
                codegen = obj.targetctx.codegen()
                for key in cache._cache_file._load_index():
                    if stop():
                        return n
                    sig = key[0]
                    if key == cache._index_key(sig, codegen) and tuple(sig) not in obj.overloads:
                        obj.compile(sig)
                        n += 1
    except Exception:  # noqa: BLE001  numba's internals differ: the stage loads them itself
        pass
    return n


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
