"""The entry point shared by every ``python -m stages.NAME`` command.

A stage command loads params.yaml from the working directory, runs its library
function and maps errors to exit codes, so that the runner, ``dvc repro`` and a
user at a shell all see the same behaviour.
"""

from __future__ import annotations

import os
import signal
import sys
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
