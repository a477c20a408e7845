"""A stage's interpreter, started while the stage before it still runs.

``python -m pipeline.launch FD MODULE`` imports MODULE (a stage's ``stages.NAME``,
which imports numpy, pyarrow, numba, OMPL or torch: 0.3 to 3 s of a stage's start),
then waits for one line on the pipe FD.  ``go`` runs MODULE as ``python -m MODULE``
would (:func:`runpy.run_module` as ``__main__``, ``sys.argv`` and all, with the
imports now cached); anything else, or the pipe closing, ends the process at once
and quietly.  :func:`pipeline.runner.run_stage_cmd` starts one for the next stage of a
run when a stage starts (:class:`pipeline.runner.Ahead`), so the next stage's imports
overlap this stage's work; the stage itself, its inputs and its outputs are exactly
those of its ``cmd`` (nothing of the workspace is read before ``go``).
"""

from __future__ import annotations

import importlib
import os
import runpy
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
    with os.fdopen(fd, "rb") as pipe:
        word = pipe.readline()
    if word.strip() != b"go":
        os._exit(0)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.argv = [module]  # run_module puts the module's file first, as `python -m` does
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
