"""The entry point shared by every ``python -m stages.NAME`` command.

A stage command loads params.yaml from the working directory, runs its library
function and maps errors to exit codes, so that the runner, ``dvc repro`` and a
user at a shell all see the same behaviour.
"""

from __future__ import annotations

import atexit
import os
import signal
import sys
import threading
import traceback
from pathlib import Path

from .errors import PipelineError, interrupt_exit_code
from .params import load_params
from .procs import alive, die_with_parent, flush_std_streams, raise_on_termination


def _die_with_runner() -> None:
    """Under `pipeline run`: get SIGTERM when the runner dies, however it dies."""
    runner = os.environ.get("PIPELINE_RUNNER_PID", "")
    if runner.isdigit():
        die_with_parent(signal.SIGTERM)  # our parent: the runner, or the shell it started
        if not alive(int(runner)):
            os.kill(os.getpid(), signal.SIGTERM)


def stage_main(name: str, func) -> None:
    verbose = os.environ.get("PIPELINE_VERBOSE") == "1" or "-v" in sys.argv[1:]
    try:
        raise_on_termination()
        _die_with_runner()
        params = load_params(Path("params.yaml"))
        func(params, Path("."))
    except PipelineError as exc:
        if verbose:
            traceback.print_exc()
        print(f"error: stage {name}: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, SIGHUP, or the runner's death
        parallel = sys.modules.get(f"{__package__}.parallel")  # loaded only by stages with workers
        if parallel is not None:
            parallel.stop_workers()
        if os.environ.get("PIPELINE_UNDER_RUNNER") != "1":
            print(f"interrupted: stage {name} stopped; its outputs were not replaced",
                  file=sys.stderr)
        sys.exit(interrupt_exit_code(exc))
    finish(0)


def finish(code: int = 0):
    """End the stage's process as a normal exit would, less the interpreter's teardown.

    What a normal exit does that matters is done here, in its order: threading's own
    shutdown (its exit hooks, e.g. a thread pool's, then joining the threads that are not
    daemons), the atexit handlers (multiprocessing's and the fork server's shutdown,
    tempfile's and weakref.finalize's clean-up), flushing stdout and stderr (skipping one
    that is closed; exit 120 where a flush fails, as CPython).  What is left out is Python
    freeing every module and object one by one, which with torch, numba and pyarrow
    loaded took 0.5 to 0.7 s after the stage's work was done (measured, importing them
    and exiting: 2.06 against 1.51 s, 2.94 against 1.68 s), and where pyarrow's thread
    pools can abort the process (see ``pipeline.cli._exit``); the operating system frees
    the memory at once.  Only after success: every output is written and closed
    (atomically renamed) by then.  The normal exit instead: for a failing stage, under a
    profiler, tracer or monitoring tool (cProfile, coverage, a debugger: they write their
    results at exit), with ``python -i``, with ``PIPELINE_FAST_EXIT=0``, and on a Python
    without ``threading._shutdown`` (the hook the interpreter itself calls at exit,
    private to CPython).  An interrupt (SIGTERM, Ctrl-C) while the threads are joined is
    reported and the exit goes on, as CPython's does."""
    shutdown = getattr(threading, "_shutdown", None)
    if shutdown is None or _observed() or os.environ.get("PIPELINE_FAST_EXIT") == "0":
        sys.exit(code)
    try:
        shutdown()
    except BaseException:  # noqa: BLE001  CPython: "Exception ignored", and on with the exit
        traceback.print_exc()
    atexit._run_exitfuncs()
    if not flush_std_streams():
        code = code or 120
    os._exit(code)


def _observed() -> bool:
    """Whether something watches this process and acts at its normal exit: a profiler or
    tracer (sys.setprofile / settrace), a sys.monitoring tool (Python 3.12+), ``-i``."""
    if sys.getprofile() is not None or sys.gettrace() is not None:
        return True
    if sys.flags.inspect or os.environ.get("PYTHONINSPECT"):
        return True
    monitoring = getattr(sys, "monitoring", None)
    if monitoring is not None:
        return any(monitoring.get_tool(i) is not None for i in range(6))
    return False
