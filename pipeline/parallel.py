"""Run chunks of OMPL work in parallel, each in a fresh worker process.

OMPL's RNG can be seeded once per process, so every chunk needs a process of
its own.  Two ways to get one:

* forked from a fork server that has already imported OMPL and this package
  (about 10 ms a chunk; the ``local`` backend);
* ``python -m pipeline.worker`` as a subprocess (about 150 ms a chunk), from
  the workers of joblib's backends (loky, dask, ray), which are foreign
  processes that may not fork (dask's are daemonic).

The ``backend`` decides who schedules the chunks: ``local`` (default) threads
in this process, ``loky``, ``dask`` or ``ray`` through joblib, or
``sequential``.  Results come back in chunk order, so the caller can stream
them to disk as they finish.  A chunk whose process dies is retried once, then
reported with the pair ids it held.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import threading
from pathlib import Path

from .errors import Interrupted, PipelineError, WorkerCrashed, describe_exit
from .progress import progress

# Worker processes this process started and has not reaped, and the flag that stops new ones:
# on an interrupt (Ctrl-C, SIGTERM, the runner's death) they are killed at once instead of
# finishing their chunks, so the stage can exit and release the workspace.
_LIVE: dict[int, object] = {}
_STOP = threading.Event()


def _project_root() -> str:
    return str(Path(__file__).resolve().parent.parent)


_FORK_CTX = None


def _main_module() -> str | None:
    """The import name of the main module when it was run as ``python -m NAME`` (every
    stage is), else None."""
    name = getattr(getattr(sys.modules.get("__main__"), "__spec__", None), "name", None)
    if not name or name == "__main__" or name.endswith(".__main__"):
        return None
    return name


def _fork_context():
    global _FORK_CTX
    if _FORK_CTX is None:
        import multiprocessing as mp

        ctx = mp.get_context("forkserver")
        # Each forked child runs the main module again (multiprocessing does, as
        # __mp_main__); for `python -m stages.plan` that imported pyarrow and numba afresh
        # in every chunk's process, about 0.5 s of CPU a chunk.  Imported once in the
        # server, the children find those modules loaded and the rerun costs milliseconds.
        main = _main_module()
        ctx.set_forkserver_preload(["pipeline.worker_preload"] + ([main] if main else []))
        _FORK_CTX = ctx
    return _FORK_CTX


def _start_fork_server() -> None:
    """Start the fork server from the calling (main) thread.

    The server dies with the thread that started it (parent-death signal), so it
    must not be started by a pool thread that ends with the stage's first batch.
    """
    from multiprocessing import forkserver

    _fork_context()
    forkserver.ensure_running()


def stop_workers() -> None:
    """Kill every worker process this process still runs, and start no new one."""
    _STOP.set()
    for pid in list(_LIVE):
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def _child(job, conn) -> None:
    from . import worker_preload
    from .procs import die_with_parent
    from .worker import run_job

    server = getattr(worker_preload, "SERVER_PID", None)
    die_with_parent(signal.SIGKILL, server if server != os.getpid() else None)  # dies with the server
    try:
        conn.send(("ok", run_job(job)))
    except BaseException as exc:  # report, then exit non-zero
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        raise SystemExit(1) from None
    finally:
        conn.close()


def run_forked(job: dict, timeout: float | None = None):
    """Run one job in a process forked from the preloaded fork server."""
    if _STOP.is_set():
        raise Interrupted(signal.SIGTERM)
    ctx = _fork_context()
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(job, send), daemon=True)
    proc.start()
    _LIVE[proc.pid] = proc
    send.close()
    try:
        if not recv.poll(timeout):
            proc.kill()
            proc.join()
            raise _lost(job, f"ran past {timeout:.0f} s")
        kind, payload = recv.recv()
    except EOFError:
        kind, payload = "died", None
    except BaseException:  # an interrupt in this thread: the worker must not outlive it
        proc.kill()
        raise
    finally:
        recv.close()
        proc.join()
        _LIVE.pop(proc.pid, None)
    if _STOP.is_set():
        raise Interrupted(signal.SIGTERM)
    if kind == "ok":
        return payload
    if kind == "error":
        raise _lost(job, f"failed ({payload})")
    raise _lost(job, f"died ({describe_exit(proc.exitcode)})")


def run_with_retry(job: dict, timeout: float | None = None, retries: int = 1, spawn: bool = False):
    """A chunk whose process dies is run once more (same seed, same result) before failing.

    ``spawn``: start ``python -m pipeline.worker`` instead of forking, for
    callers that are themselves foreign worker processes (loky, dask, ray).
    """
    for attempt in range(retries + 1):
        try:
            return run_in_subprocess(job, timeout) if spawn else run_forked(job, timeout)
        except WorkerCrashed as exc:
            if attempt == retries or _STOP.is_set():
                raise
            print(f"  warning: {exc}; retrying the chunk", file=sys.stderr, flush=True)


def run_in_subprocess(job: dict, timeout: float | None = None):
    """Run one job in a fresh ``python -m pipeline.worker`` process and return its result."""
    env = dict(os.environ)
    env["PYTHONPATH"] = _project_root() + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PIPELINE_WORKER_PARENT"] = str(os.getpid())  # the worker dies with this process
    try:
        proc = subprocess.run([sys.executable, "-m", "pipeline.worker"], input=pickle.dumps(job),
                              capture_output=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        raise _lost(job, f"ran past {timeout:.0f} s") from None
    if proc.returncode != 0:
        tail = proc.stderr.decode(errors="replace").strip().splitlines()[-3:]
        raise _lost(job, f"died ({describe_exit(proc.returncode)})", " | ".join(tail))
    return pickle.loads(proc.stdout)


def _lost(job, what: str, detail: str = "") -> WorkerCrashed:
    """The error for a chunk that did not come back, naming the pairs it held."""
    ids = [item[0] for item in job.get("items", [])]
    span = f"{min(ids)}..{max(ids)}" if ids else "none"
    msg = f"worker for chunk {job.get('chunk')} {what}; pairs {span} were lost"
    return WorkerCrashed(f"{msg}. {detail}" if detail else msg)


def run_chunks(jobs, resources, desc: str, unit_counts=None, timeout=None, total=None):
    """Yield the result of every job, in order, running them on ``resources``' backend.

    ``jobs`` may be a lazy iterable: at most two jobs per worker are in flight,
    so memory does not grow with the number of chunks.  ``unit_counts`` gives
    each job's progress increment (say, its pairs), or a job may carry it as
    ``job["units"]``; ``total`` is the bar's length when ``jobs`` has no len().
    """
    if unit_counts is not None:
        jobs = [dict(j, units=n) for j, n in zip(jobs, unit_counts)]
    if total is None:
        total = sum(j.get("units", 1) for j in jobs)
    _STOP.clear()
    workers = resources.workers
    if resources.backend in ("local", "sequential"):
        _start_fork_server()
    bar = progress(total=total, desc=desc)
    try:
        if resources.backend == "sequential" or (workers == 1 and resources.backend == "local"):
            for job in jobs:
                result = run_with_retry(job, timeout)
                bar.update(job.get("units", 1))
                yield result
            return
        if resources.backend == "local":
            yield from _run_threads(jobs, workers, timeout, bar)
            return
        from joblib import Parallel, delayed

        with _backend(resources):
            if resources.backend == "ray":  # ray's joblib backend returns lists only
                yield from _run_batches(jobs, workers, timeout, bar)
                return
            par = Parallel(n_jobs=workers, return_as="generator", pre_dispatch="2*n_jobs")
            pending = []

            def feed():
                for job in jobs:
                    pending.append(job.get("units", 1))
                    yield delayed(run_with_retry)(job, timeout, 1, True)

            for result in par(feed()):
                bar.update(pending.pop(0))
                yield result
    except BaseException:
        stop_workers()  # an interrupt or a failed chunk: the other chunks' workers end too
        raise
    finally:
        bar.close()


def _run_batches(jobs, workers: int, timeout, bar):
    """For joblib backends without generator support: a few jobs per batch, in order."""
    import itertools

    from joblib import Parallel, delayed

    it = iter(jobs)
    while batch := list(itertools.islice(it, 2 * workers)):
        results = Parallel(n_jobs=workers)(delayed(run_with_retry)(j, timeout, 1, True) for j in batch)
        for job, result in zip(batch, results):
            bar.update(job.get("units", 1))
            yield result


def _run_threads(jobs, workers: int, timeout, bar):
    """Threads that each drive one forked worker process at a time; results in order."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    window = deque()
    it = iter(jobs)
    with ThreadPoolExecutor(workers) as pool:
        try:
            for job in it:
                window.append((pool.submit(run_with_retry, job, timeout), job.get("units", 1)))
                if len(window) >= 2 * workers:
                    fut, n = window.popleft()
                    result = fut.result()
                    bar.update(n)
                    yield result
            while window:
                fut, n = window.popleft()
                result = fut.result()
                bar.update(n)
                yield result
        except BaseException:
            stop_workers()  # before the pool's exit waits for the running chunks
            raise
        finally:
            for fut, _ in window:
                fut.cancel()


def _backend(resources):
    import contextlib

    from joblib import parallel_backend

    if resources.backend == "dask":
        try:
            from dask.distributed import Client
        except ImportError:
            raise PipelineError("resources.backend is 'dask' but dask.distributed is not "
                                "installed; install the extra: pip install -e '.[dask]'") from None
        if not resources.address:
            raise PipelineError("resources.backend is 'dask': set resources.address to the "
                                "scheduler, e.g. tcp://127.0.0.1:8786")
        client = Client(resources.address)
        stack = contextlib.ExitStack()
        stack.callback(client.close)
        stack.enter_context(parallel_backend("dask"))
        return stack
    if resources.backend == "ray":
        try:
            from ray.util.joblib import register_ray
        except ImportError:
            raise PipelineError("resources.backend is 'ray' but ray is not installed; "
                                "pip install 'ray[default]'") from None
        register_ray()
        return parallel_backend("ray")
    return contextlib.nullcontext()
