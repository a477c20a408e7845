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
from .procs import alive, die_with_parent, raise_on_termination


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
    tempfile's and weakref.finalize's clean-up), flushing stdout and stderr.  What is
    left out is Python freeing every module and object one by one, which with torch,
    numba and pyarrow loaded took 0.5 to 0.7 s after the stage's work was done
    (measured, importing them and exiting: 2.06 against 1.51 s, 2.94 against 1.68 s);
    the operating system frees the memory at once.  Only after success: every output
    is written and closed (atomically renamed) by then; a failing stage exits the
    normal way, and so does every stage on a Python without ``threading._shutdown``
    (the hook the interpreter itself calls at exit, private to CPython)."""
    shutdown = getattr(threading, "_shutdown", None)
    if shutdown is None:
        sys.exit(code)
    shutdown()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
