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

from .errors import PipelineError
from .params import load_params


def stage_main(name: str, func) -> None:
    verbose = os.environ.get("PIPELINE_VERBOSE") == "1" or "-v" in sys.argv[1:]
    try:
        params = load_params(Path("params.yaml"))
        func(params, Path("."))
    except PipelineError as exc:
        if verbose:
            traceback.print_exc()
        print(f"error: stage {name}: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        if os.environ.get("PIPELINE_UNDER_RUNNER") != "1":
            print(f"interrupted: stage {name} stopped; its outputs were not replaced",
                  file=sys.stderr)
        sys.exit(128 + signal.SIGINT)
