"""Imported once by the fork server, so every forked worker starts with OMPL loaded.

Importing OMPL creates no RNG: the seed is still set first thing in each child
(see :func:`pipeline.worker.run_job`).  A test compares 1 and 2 workers.
"""

from ompl import base, geometric, util  # noqa: F401

from . import env, geometry, planning, worker  # noqa: F401  (the ops' own modules load on unpickling)

# Ctrl-C reaches the whole process group.  Workers ignore it from birth (the fork
# server passes its handlers to the children it forks): the stage process alone
# reports it, once, and its exit ends the daemonic workers.
import os  # noqa: E402
import signal  # noqa: E402

from .procs import die_with_parent  # noqa: E402

import warnings  # noqa: E402

# The server also imports the stage's main module (pipeline.parallel); each child runs that
# module once more as __mp_main__, as multiprocessing always does, and runpy then warns that
# it is imported already.  The rerun is what it always was; only its imports are now cached.
warnings.filterwarnings("ignore", message=r".* found in sys\.modules after import of package",
                        category=RuntimeWarning)

signal.signal(signal.SIGINT, signal.SIG_IGN)
SERVER_PID = os.getpid()  # the fork server's pid, as its forked children see it
die_with_parent(signal.SIGKILL)  # the stage process's death ends the fork server at once
