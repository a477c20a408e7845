"""The OMPL worker process: ``python -m pipeline.worker`` reads one pickled job
on stdin and writes its pickled result on stdout.

Every chunk of OMPL work runs in a fresh process of its own because OMPL has
one global RNG whose seed can be set only once per process.  A fresh process
per chunk, seeded from the chunk index, makes every chunk's result a pure
function of (seed, chunk), whichever worker, backend or machine runs it.  It
also isolates crashes: a segfault inside OMPL loses one chunk, which the
parent reports by pair id, never the whole stage.

A job is a dict of plain values (lists, tuples, floats, strings) plus
``job["op"]``, the module-level function that does the work (for example
:func:`pipeline.planning.plan_chunk`).  Pickle carries a function by its module
and name, so this module imports no planning code itself: each stage imports
the ops it uses, and its code dependencies say so.  OMPL objects are built by
the op, here.
"""

from __future__ import annotations

import pickle
import sys


def run_job(job):
    from ompl import util as ou

    ou.RNG.setSeed(int(job["seed"]))  # first OMPL call of this process: before any planner
    return job["op"](job)


def main() -> int:
    import os
    import signal

    from .procs import die_with_parent

    parent = os.environ.get("PIPELINE_WORKER_PARENT")
    if parent and parent.isdigit():
        die_with_parent(signal.SIGKILL, int(parent))
    job = pickle.loads(sys.stdin.buffer.read())
    result = run_job(job)
    sys.stdout.buffer.write(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
