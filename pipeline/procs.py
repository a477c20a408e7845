"""Processes that die with their parent, and signals that unwind like Ctrl-C.

Whatever kills `pipeline run` (SIGKILL, SIGTERM, SIGHUP, Ctrl-C), its stage
process and the stage's OMPL workers must not outlive it: an orphan keeps
writing `.pipeline/partial/` while the next run starts.  Three pieces:

* :func:`die_with_parent`: the kernel sends a signal when the parent dies
  (Linux ``prctl(PR_SET_PDEATHSIG)``; elsewhere a no-op).  The stage gets
  SIGTERM, so it can clean up; workers get SIGKILL, they hold nothing.
* :func:`raise_on_termination`: SIGTERM and SIGHUP raise :class:`Interrupted`
  (a KeyboardInterrupt), so ``finally`` blocks remove temporary files and stop
  workers, exactly as on Ctrl-C.
* the stage inherits the runner's workspace lock, so a rerun waits for a dying
  stage instead of racing it (:mod:`pipeline.runner`).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

from .errors import Interrupted

PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGKILL, parent: int | None = None) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent dies.

    ``parent``: the pid the parent must still have; if it already died (we were
    re-parented before the call), the signal is raised at once.  Returns False
    where the platform has no such facility.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if parent is not None and os.getppid() != parent:
        os.kill(os.getpid(), sig)
    return True


def child_dies_with_us(sig: int = signal.SIGTERM, parent: int | None = None):
    """A ``preexec_fn`` for :class:`subprocess.Popen`: the child gets ``sig`` when we die."""
    parent = os.getpid() if parent is None else parent

    def setup():
        die_with_parent(sig, parent)

    return setup


def _raise(signum, _frame):
    raise Interrupted(signum)


def raise_on_termination() -> dict:
    """SIGTERM and SIGHUP raise :class:`Interrupted` in the main thread; returns the old handlers."""
    old = {}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        try:
            old[sig] = signal.signal(sig, _raise)
        except (ValueError, OSError):  # not the main thread
            pass
    return old


def restore(old: dict) -> None:
    for sig, handler in old.items():
        signal.signal(sig, handler)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def flush_std_streams() -> bool:
    """Flush ``sys.stdout`` and ``sys.stderr`` as CPython does at exit before a process
    leaves by ``os._exit``: a stream that is None (its descriptor was closed at start,
    ``>&-``) or closed is skipped.  False where a flush failed (a reader that went away):
    CPython then exits 120."""
    ok = True
    for stream in (sys.stdout, sys.stderr):
        if stream is None or getattr(stream, "closed", False):
            continue
        try:
            stream.flush()
        except (OSError, ValueError):
            ok = False
    return ok
