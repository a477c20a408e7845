"""Run chunks of OMPL work in parallel, each in a fresh worker process.

joblib schedules the chunks (``backend``: loky, or a cluster backend such as
dask); each scheduled task starts ``python -m pipeline.worker`` and passes it
the chunk as a pickle of plain values.  Results come back in chunk order, so
the caller can stream them to disk as they finish.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import subprocess
import sys
from pathlib import Path

from .errors import PipelineError
from .progress import progress


class WorkerCrashed(PipelineError):
    """A worker process died (a crash inside OMPL, a kill, or lost memory)."""

    exit_code = 10


def derive_seed(*parts) -> int:
    """A positive 31-bit seed from the global seed and names/indices (order matters)."""
    digest = hashlib.sha256("/".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:4], "little") % (2**31 - 2) + 1


def _project_root() -> str:
    return str(Path(__file__).resolve().parent.parent)


def run_in_subprocess(job: dict, timeout: float | None = None):
    """Run one job in a fresh ``pipeline.worker`` process and return its result."""
    env = dict(os.environ)
    env["PYTHONPATH"] = _project_root() + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("OMP_NUM_THREADS", "1")
    try:
        proc = subprocess.run([sys.executable, "-m", "pipeline.worker"], input=pickle.dumps(job),
                              capture_output=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        raise WorkerCrashed(f"worker for chunk {job.get('chunk')} ran past {timeout:.0f} s "
                            f"(pairs {_pair_span(job)})") from None
    if proc.returncode != 0:
        tail = proc.stderr.decode(errors="replace").strip().splitlines()[-3:]
        how = (f"killed by signal {-proc.returncode}" if proc.returncode < 0
               else f"exit code {proc.returncode}")
        raise WorkerCrashed(f"worker for chunk {job.get('chunk')} died ({how}); pairs "
                            f"{_pair_span(job)} were lost. {' | '.join(tail)}")
    return pickle.loads(proc.stdout)


def _pair_span(job) -> str:
    ids = [item[0] for item in job.get("items", [])]
    return f"{min(ids)}..{max(ids)}" if ids else "none"


def n_workers(n_jobs: int) -> int:
    return os.cpu_count() or 1 if n_jobs == -1 else max(1, n_jobs)


def run_chunks(jobs: list[dict], resources, desc: str, unit_counts=None, timeout=None):
    """Yield the result of every job, in order, running them on ``resources``' backend.

    ``unit_counts`` gives the progress increment of each job (for instance its
    number of pairs); the bar counts jobs when it is not given.
    """
    counts = unit_counts or [1] * len(jobs)
    bar = progress(total=sum(counts), desc=desc)
    try:
        if resources.backend == "sequential" or n_workers(resources.n_jobs) == 1 or len(jobs) == 1:
            for job, n in zip(jobs, counts):
                result = run_in_subprocess(job, timeout)
                bar.update(n)
                yield result
            return
        from joblib import Parallel, delayed

        backend_ctx = _backend(resources)
        with backend_ctx:
            par = Parallel(n_jobs=n_workers(resources.n_jobs), return_as="generator")
            results = par(delayed(run_in_subprocess)(job, timeout) for job in jobs)
            for result, n in zip(results, counts):
                bar.update(n)
                yield result
    finally:
        bar.close()


def _backend(resources):
    import contextlib

    from joblib import parallel_backend

    if resources.backend == "threading":
        # threads suffice to drive the worker processes, and start instantly
        return parallel_backend("threading", n_jobs=n_workers(resources.n_jobs))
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
