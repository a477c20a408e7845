"""One exception hierarchy for the whole tool.

Every error a user can cause is a :class:`PipelineError` whose message says
what is wrong and how to fix it.  The CLI maps each class to an exit code
(documented in the README) and prints a traceback only with ``-v``.
"""

from __future__ import annotations


def describe_exit(code: int | None) -> str:
    """'killed by signal 9' or 'exit code 3', for a process's return code."""
    return f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"


class PipelineError(Exception):
    """Base class: a problem the user can fix; the message says how."""

    exit_code = 1


class EnvironmentFileError(PipelineError):
    """An environment YAML file is malformed or inconsistent."""

    exit_code = 3

    def __init__(self, path, key: str | None, problem: str):
        self.path = str(path)
        self.key = key
        self.problem = problem
        where = f"{self.path}: key '{key}'" if key else self.path
        super().__init__(f"{where}: {problem}")


class ParamsError(PipelineError):
    """params.yaml has a wrong type, an out-of-range value or an unknown key."""

    exit_code = 4


class DagError(PipelineError):
    """dvc.yaml is inconsistent (cycle, unknown stage, duplicate output, ...)."""

    exit_code = 5


class ArtifactError(PipelineError):
    """An artefact is missing, corrupt, or made for another schema/environment."""

    exit_code = 6


class UnsolvableError(PipelineError):
    """The planner cannot connect the start and goal regions."""

    exit_code = 7


class StageFailed(PipelineError):
    """A stage command exited non-zero."""

    exit_code = 8


class RunLocked(PipelineError):
    """Another `pipeline run` holds the workspace lock."""

    exit_code = 9


class InputError(PipelineError):
    """A bad value on the command line (for instance a recall point in an obstacle)."""

    exit_code = 2


class WorkerCrashed(PipelineError):
    """A worker process died (a crash inside OMPL, a kill, or lost memory)."""

    exit_code = 10


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP, unwound like Ctrl-C; the exit code is 128 + the signal number."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def interrupt_exit_code(exc: BaseException) -> int:
    """130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP."""
    import signal

    return 128 + int(getattr(exc, "signum", signal.SIGINT))
