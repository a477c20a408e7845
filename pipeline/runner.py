"""Execute the stages of dvc.yaml: skip what is up to date, restore what the
run-cache has seen, run the rest, and record each finished stage in dvc.lock.

Planning (which stages, in which order) lives in :mod:`pipeline.dag`; this
module owns execution: the workspace lock, force, the skipping of everything
downstream of a failed stage, and the cache.  Each stage's ``cmd`` runs in a
shell at the project root, as DVC runs it, with ``python`` resolving to this
interpreter; a ``cmd`` that is exactly ``python -m MODULE`` (every shipped stage)
runs the same module in an interpreter started when the stage before it started,
its imports done by then (:class:`Ahead`).  A stage's lock entry is written only
after it succeeds, so a killed or failed stage stays stale and reruns next time.
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from . import codedeps
from .cache import Cache, CorruptObject
from .dag import Dag, plan_order, topo_order
from .errors import ArtifactError, Interrupted, RunLocked, StageFailed, describe_exit
from .hashing import STATE_DIR, Hasher, check_state_dir
from .imports import check_imports, drop_imports, superseded
from .lockfile import (StageStatus, current_entry, info_of, lock_text, read_lock, stage_status,
                       write_lock)
from .procs import alive, child_dies_with_us, raise_on_termination, restore

RUN_LOCK = f"{STATE_DIR}/run.lock"
HISTORY = f"{STATE_DIR}/history"


@dataclass
class StageResult:
    name: str
    status: str  # ran | restored | skipped | failed | blocked | dry
    seconds: float = 0.0
    detail: str = ""


DVC_LOCK = ".dvc/tmp/lock"
ORPHAN_WAIT_S = 60.0  # how long a run waits for the stage of a killed run to stop


def _flock(path: Path):
    """An open file holding an exclusive ``flock`` on ``path``, or None if another holds it."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(path, "a+")
    except OSError as exc:
        raise ArtifactError(f"{path}: cannot create the workspace lock ({exc.strerror or exc}); "
                            f"check the permissions and free space of its folder") from None
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        holder = fh.read().strip() or "unknown"
        fh.close()
        return None, holder
    return fh, None


def _holder_pid(holder: str) -> int | None:
    pid = holder.split(",")[0].removeprefix("pid ").strip()
    return int(pid) if pid.isdigit() else None


def _run_lock(root: Path):
    """The workspace's run lock; waits while its holder is the stage of a killed run."""
    deadline, said = time.monotonic() + ORPHAN_WAIT_S, False
    while True:
        fh, holder = _flock(root / RUN_LOCK)
        if fh is not None:
            return fh
        pid = _holder_pid(holder)
        if pid is None or alive(pid):
            raise RunLocked(f"another `pipeline run` ({holder}) is running in this workspace; wait "
                            f"for it to finish (outputs are never written by two runs at once)")
        if time.monotonic() > deadline:
            raise RunLocked(f"the stage of an interrupted run ({holder}) still holds this workspace "
                            f"after {ORPHAN_WAIT_S:.0f} s; find it with `fuser {RUN_LOCK}` and stop it")
        if not said:  # its runner is gone: the holder is its stage, stopping
            print(f"waiting for the stage of an interrupted run ({holder}) to stop", file=sys.stderr,
                  flush=True)
            said = True
        time.sleep(0.05)


@contextlib.contextmanager
def workspace_lock(root: Path):
    """Hold an exclusive lock on the workspace for the whole run; yields the locked files.

    The lock is an ``flock`` on ``.pipeline/run.lock``: the kernel releases it
    when the last process holding it dies, so a run killed with SIGKILL never
    leaves a lock that blocks the next one; the pid in the file only serves the
    message.  Where ``.dvc/`` exists, DVC's own repository lock
    (``.dvc/tmp/lock``, an ``flock`` too, through zc.lockfile) is taken as well,
    so ``pipeline run`` and ``dvc repro`` exclude each other in both directions.
    Re-entrant within one process: an inner ``with`` on a workspace whose lock the process
    holds yields the same files and leaves the release to the outer one.
    Stage processes inherit both: while the stage of a killed run is still
    stopping (it gets SIGTERM when its runner dies), the locks are held, and a
    new run waits for it instead of racing it over the stage's files.
    """
    root = Path(root)
    key = root.resolve()
    if key in _HELD:  # this process holds it already (`pipeline run all` growing the pairs)
        yield _HELD[key]
        return
    check_state_dir(root)
    held = []
    try:
        held.append(_run_lock(root))
        if (root / ".dvc").is_dir():
            dfh, holder = _flock(root / DVC_LOCK)
            if dfh is None:
                raise RunLocked(f"a dvc command (`dvc repro`?) holds {DVC_LOCK} (pid {holder}) in this "
                                f"workspace; wait for it to finish (outputs are never written by two "
                                f"runs at once)")
            held.append(dfh)
        for f in held:
            f.seek(0)
            f.truncate()
            f.write(str(os.getpid()) if f is not held[0] else
                    f"pid {os.getpid()}, started {time.strftime('%Y-%m-%d %H:%M:%S')}")
            f.flush()
        _HELD[key] = held
        yield held
    finally:
        _HELD.pop(key, None)
        for f in held:
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()


_HELD: dict[Path, list] = {}  # the workspaces whose lock this process holds, by resolved root


def _stage_env(verbose: bool, force: bool = False) -> dict:
    env = dict(os.environ)
    env["PIPELINE_FORCE"] = "1" if force else "0"  # a stage that can reuse its last version won't
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env["PIPELINE_UNDER_RUNNER"] = "1"  # the runner reports interrupts, in one line
    env["PIPELINE_RUNNER_PID"] = str(os.getpid())  # the stage dies with this process
    if verbose:
        env["PIPELINE_VERBOSE"] = "1"
    return env


def run_stage_cmd(dag: Dag, name: str, verbose: bool = False, lock_fds: tuple = (),
                  force: bool = False, ahead: "Ahead | None" = None) -> float:
    """Run one stage's command; raise StageFailed on a non-zero exit.

    The stage gets SIGTERM from the kernel if this process dies (even by
    SIGKILL), holds the workspace locks too (``lock_fds``), and is waited for on
    an interrupt: this process never exits while its stage still runs.  ``ahead``:
    the stage's interpreter, started (and its imports done) while the stage before
    it ran; it runs the same command's module, or, if it is gone, the command runs
    as always.
    """
    st = dag.stages[name]
    t0 = time.monotonic()
    proc = ahead.go() if ahead is not None else None
    if proc is None:
        proc = subprocess.Popen(st.cmd, shell=True, cwd=dag.root, env=_stage_env(verbose, force),
                                preexec_fn=child_dies_with_us(signal.SIGTERM),
                                pass_fds=tuple(lock_fds))
    try:
        rc = proc.wait()
    except KeyboardInterrupt as exc:  # Ctrl-C (the stage got it too), SIGTERM, SIGHUP
        _stop_stage(proc, signal.SIGINT if not isinstance(exc, Interrupted) else signal.SIGTERM)
        raise
    if rc in (128 + signal.SIGINT, -signal.SIGINT):
        raise KeyboardInterrupt
    if rc in (128 + signal.SIGTERM, -signal.SIGTERM, 128 + signal.SIGHUP, -signal.SIGHUP):
        raise Interrupted(abs(rc) & 127 if rc < 0 else rc - 128)
    if rc != 0:
        exc = StageFailed(f"stage '{name}' failed ({describe_exit(rc)}); its outputs were not recorded in "
                          f"dvc.lock. Fix the problem above and rerun `pipeline run {name}`.")
        if rc in _PASSED_THROUGH:
            exc.exit_code = rc  # a bad environment, params or artefact keeps its own exit code
        raise exc
    return time.monotonic() - t0


class Ahead:
    """The next stage's interpreter, started when a stage starts: ``python -m
    pipeline.launch`` imports the stage's module (numpy, pyarrow, numba, OMPL, torch:
    0.3 to 3 s per stage, most of all the train stage's torch) while the stage before
    it runs, and waits; :meth:`go` lets it run the module as ``python -m MODULE``,
    :meth:`close` ends it unused (the stage turned out up to date, restored, or a
    stage before it failed).  Only for a ``cmd`` that is exactly ``python -m MODULE``
    where importing MODULE runs nothing but definitions (:func:`codedeps.defines_only`:
    every shipped stage): a script whose work is at its top level would do that work on
    import, before the stage before it has finished, on stale inputs.  Any other command
    runs as written, in a shell, when its turn comes.  (What the module imports is
    imported early too: a stage module that reads inputs when imported would have to say
    so at its top level.)  ``PIPELINE_AHEAD=0`` turns it off (bench/stage_start.py
    compares).
    """

    def __init__(self, name: str, proc, pipe_w: int):
        self.name, self.proc, self._w = name, proc, pipe_w

    @classmethod
    def start(cls, dag: Dag, name: str, verbose: bool, force: bool, lock_fds: tuple):
        if os.environ.get("PIPELINE_AHEAD", "1") == "0":
            return None
        cmd = dag.stages[name].cmd
        module = codedeps.module_only(cmd)
        if module is None or not codedeps.defines_only(Path(dag.root) / codedeps.stage_module(cmd)):
            return None
        env = _stage_env(verbose, force)
        exe = shutil.which(cmd.split()[0], path=env["PATH"])
        if exe is None:
            return None
        try:
            r, w = os.pipe()
        except OSError:
            return None
        try:
            proc = subprocess.Popen([exe, "-m", "pipeline.launch", str(r), module],
                                    cwd=dag.root, env=env, preexec_fn=child_dies_with_us(signal.SIGTERM),
                                    pass_fds=(r, *lock_fds))
        except (OSError, subprocess.SubprocessError):
            os.close(w)
            return None
        finally:
            os.close(r)
        return cls(name, proc, w)

    def go(self):
        """The process, told to run its stage now; None if it is gone (run the cmd then)."""
        try:
            if self.proc.poll() is not None:
                return None
            os.write(self._w, b"go\n")
            return self.proc
        except OSError:  # it died between the poll and the write
            self._end()
            return None
        finally:
            self._close_pipe()

    def close(self) -> None:
        """End it unused.  It has only imported modules (nothing of the workspace is open),
        so it is killed rather than left to finish a 3 s import of torch first."""
        self._close_pipe()
        self._end()

    def _end(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()

    def _close_pipe(self) -> None:
        if self._w >= 0:
            os.close(self._w)
            self._w = -1


def _stop_stage(proc, sig: int, grace: float = 20.0) -> None:
    """Ask the stage to stop, wait for it, and kill it if it does not; never leave it running."""
    deadline = time.monotonic() + grace
    while True:
        try:
            proc.send_signal(sig)
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            return
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return
        except KeyboardInterrupt:  # a second signal while waiting: keep waiting, harder
            sig = signal.SIGTERM


def _passed_through() -> set[int]:
    from . import errors

    return {cls.exit_code for cls in vars(errors).values()
            if isinstance(cls, type) and issubclass(cls, errors.PipelineError)} - {1}


_PASSED_THROUGH = _passed_through()


def preflight(root: Path) -> None:
    """Check params.yaml and the environment file before any stage runs."""
    from .env import load_env
    from .params import check_sizes, load_params

    params = load_params(Path(root) / "params.yaml")
    env = load_env(Path(root) / params.env)
    check_sizes(params, env.dimension)


def incremental(entry: dict) -> bool:
    """Whether a stage with these params derives its result from its previous version
    (any of its params sections sets ``reuse`` to something other than ``none``)."""
    for vals in (entry.get("params") or {}).values():
        for v in (vals or {}).values():
            if isinstance(v, dict) and v.get("reuse", "none") != "none":
                return True
    return False


def base_key(previous: dict | None) -> str | None:
    """What identifies the previous version a reusing stage derives from: the hashes
    of its last recorded dependencies and outputs."""
    if not previous:
        return None
    items = [[d.get("path"), d.get("md5")] for d in previous.get("deps", []) + previous.get("outs", [])]
    return json.dumps(items, sort_keys=True)


class Runner:
    def __init__(self, dag: Dag, echo=print, verbose: bool = False):
        self.dag = dag
        self.root = Path(dag.root)
        self.echo = echo
        self.verbose = verbose
        check_state_dir(self.root)
        self.hasher = Hasher(self.root)
        self.cache = Cache(self.root)
        self.cache.link_own_cache()  # after `dvc init`: what .pipeline/cache holds, into DVC's cache
        self.lock = read_lock(self.root)
        self._ahead: Ahead | None = None  # the next stage's interpreter, while a stage runs

    def _base(self, name: str, entry: dict) -> str | None:
        """The run-cache's extra key part for a stage that reuses its previous version."""
        return base_key(self.lock.get(name)) if incremental(entry) else None

    def _record(self, name: str, base: str | None = None) -> dict:
        """Hash the stage's outputs, cache them, and write its lock entry."""
        try:
            return self._record_unguarded(name, base)
        except OSError as exc:
            raise ArtifactError(f"stage '{name}' finished, but recording it failed "
                                f"({exc.strerror or exc}: {exc.filename or ''}); it stays stale in "
                                f"dvc.lock. Free space or fix permissions, then rerun "
                                f"`pipeline run {name}`") from None

    def _record_unguarded(self, name: str, base: str | None) -> dict:
        stage = self.dag.stages[name]
        entry = current_entry(self.dag, stage, self.hasher)
        for out in entry["outs"]:
            if "md5" not in out:
                raise StageFailed(f"stage '{name}' finished but did not write its output "
                                  f"'{out['path']}'; the stage is left stale")
            info = info_of(out)
            entries = self.hasher.entries(out["path"]) if info.is_dir else None
            self.cache.store(out["path"], info, entries)
        self.cache.save_run(entry, base)
        self.lock[name] = entry
        write_lock(self.root, self.lock, topo_order(self.dag))
        self.hasher.save()
        return entry

    def _try_restore(self, name: str) -> bool:
        """Restore the stage's outputs from the run-cache, every object verified first.

        A corrupt object is reported, removed, and the stage runs instead; it
        never reaches the workspace.
        """
        stage = self.dag.stages[name]
        probe = current_entry(self.dag, stage, self.hasher, with_outs=False)
        if any("md5" not in d for d in probe.get("deps", [])):
            return False
        base = self._base(name, probe)
        outs = self.cache.lookup_run(probe, sorted(stage.outs), base)
        if outs is None or sorted(o["path"] for o in outs) != sorted(stage.outs):
            return False
        try:
            for out in outs:
                self.cache.verify(out["path"], info_of(out))
        except FileNotFoundError:  # the cache lost an object since the lookup: just run
            return False
        except CorruptObject as exc:
            self.echo(f"warning: {exc}")
            return False
        try:
            for out in outs:
                self.cache.restore(out["path"], info_of(out))
        except CorruptObject as exc:
            self.echo(f"warning: {exc}")
            return False
        except OSError as exc:
            raise ArtifactError(f"stage '{name}': restoring {out['path']} from the run-cache failed "
                                f"({exc.strerror or exc}: {exc.filename or ''}); the previous "
                                f"version, if any, is unchanged. Free space or fix permissions, "
                                f"then rerun") from None
        self._record(name, base)
        return True

    def run(self, target="all", *, downstream=False, single=False, force=False, dry=False):
        names = plan_order(self.dag, target, downstream=downstream, single=single)
        preflight(self.root)
        results: list[StageResult] = []
        handlers = raise_on_termination()  # SIGTERM, SIGHUP: unwind like Ctrl-C, stop the stage
        try:
            return self._run(names, results, force, dry)
        finally:
            restore(handlers)

    def _run(self, names, results, force, dry):
        with workspace_lock(self.root) if not dry else contextlib.nullcontext() as lock:
            if force and not dry:
                for stage in drop_imports(self.root, names):
                    self.echo(f"Dropped the imported dataset of stage '{stage}' (--force)")
            imported, skip, problems = self.imports(names, restore=not dry)
            if problems:
                raise ArtifactError("; ".join(f"stage '{k}': {v}" for k, v in problems.items()))
            before = copy.deepcopy(self.lock)
            try:
                self._run_stages(names, results, force, dry, lock, imported, skip)
            finally:
                try:
                    if self._ahead is not None:
                        self._ahead.close()
                        self._ahead = None
                finally:
                    # a run that failed or was interrupted after some stages ran is a version
                    # too: dvc.lock holds them, so `pipeline diff`'s run:-1 must be after them
                    if not dry and (self.lock != before
                                    or any(r.status in ("ran", "restored") for r in results)):
                        self._save_history(complete=len(results) == len(names) and not any(
                            r.status in ("failed", "blocked") for r in results))
        self.hasher.save()
        return results

    def _run_stages(self, names, results, force, dry, lock, imported, skip):
        for i, name in enumerate(names):
            if self._ahead is not None and self._ahead.name != name:
                self._ahead.close()  # started for a stage that turned out not to run
                self._ahead = None
            if name in skip:
                self.echo(f"Stage '{name}' skipped: not needed, an imported dataset downstream replaces its work")
                results.append(StageResult(name, "skipped", detail="superseded by import"))
                continue
            if name in imported:
                self.echo(f"Stage '{name}' uses the imported {imported[name]['source']}")
                results.append(StageResult(name, "skipped", detail="imported"))
                continue
            status = stage_status(self.dag, self.dag.stages[name], self.lock.get(name), self.hasher)
            if not status.stale and not force:
                self.echo(f"Stage '{name}' is up to date, skipping")
                results.append(StageResult(name, "skipped"))
                continue
            why = "; ".join(status.reasons[:3]) if status.stale else "forced"
            if dry:
                self.echo(f"would run stage '{name}' ({why}): {self.dag.stages[name].cmd}")
                results.append(StageResult(name, "dry", detail=why))
                continue
            if not force and self._try_restore(name):
                self.echo(f"Stage '{name}' restored from the run-cache ({why})")
                results.append(StageResult(name, "restored"))
                continue
            self.echo(f"Running stage '{name}' ({why}): {self.dag.stages[name].cmd}")
            # a forced run is fresh, and is cached as fresh; otherwise a reusing stage's
            # result is keyed also by the version it derived from
            base = None if force else self._base(name, current_entry(
                self.dag, self.dag.stages[name], self.hasher, with_outs=False))
            mine, self._ahead = self._ahead, None
            following = names[i + 1] if i + 1 < len(names) else None
            lock_fds = tuple(f.fileno() for f in lock)
            if following is not None and following not in skip and following not in imported:
                try:
                    self._ahead = Ahead.start(self.dag, following, self.verbose, force, lock_fds)
                except BaseException:  # an interrupt while it forks: end this stage's too
                    if mine is not None:
                        mine.close()
                    raise
            try:
                secs = run_stage_cmd(self.dag, name, self.verbose, lock_fds, force, ahead=mine)
                self._record(name, base)
            except (StageFailed, ArtifactError) as exc:
                results.append(StageResult(name, "failed", detail=str(exc)))
                for rest in names[i + 1:]:
                    self.echo(f"Skipped stage '{rest}': an upstream stage failed")
                    results.append(StageResult(rest, "blocked"))
                self.hasher.save()
                raise
            self.echo(f"Stage '{name}' done in {secs:.1f} s")
            results.append(StageResult(name, "ran", secs))

    def imports(self, names: list[str], restore: bool = False) -> tuple[dict, set, dict]:
        """Imports that stand, the stages of ``names`` they make unnecessary, and the
        problems of the imports that do not stand (see :func:`check_imports`)."""
        valid, problems = check_imports(self.dag, self.hasher, restore=restore)
        imported = {k: v for k, v in valid.items() if k in names}
        problems = {k: v for k, v in problems.items() if k in names}
        if not imported:
            return {}, set(), problems
        sinks = [n for n in names if not any(d in names for d in self.dag.downstream(n))]
        return imported, superseded(self.dag, names, imported, sinks), problems

    def _save_history(self, complete: bool = True) -> None:
        """Keep a copy of dvc.lock per run, for `pipeline diff run:N` (a full disk only warns);
        ``complete`` False: the run failed or was interrupted after some of its stages ran
        (the copy says so: ``"stopped": true`` in its first line)."""
        hist = self.root / HISTORY
        try:
            hist.mkdir(parents=True, exist_ok=True)
            n = len(list(hist.glob("*.lock")))
            meta = {"time": time.strftime("%Y-%m-%d %H:%M:%S")}
            if not complete:
                meta["stopped"] = True
            target = hist / f"{n + 1:05d}.lock"
            tmp = hist / f".{n + 1:05d}.lock.{os.getpid()}.tmp"
            try:
                tmp.write_text(f"# {json.dumps(meta)}\n" + lock_text(self.lock, topo_order(self.dag)))
                os.replace(tmp, target)
            finally:
                tmp.unlink(missing_ok=True)
        except OSError as exc:
            self.echo(f"warning: this run was not added to the history for `pipeline diff` "
                      f"({exc.strerror or exc})")


def run(dag: Dag, target="all", *, downstream=False, single=False, force=False, dry=False,
        verbose=False, echo=print):
    return Runner(dag, echo, verbose).run(target, downstream=downstream, single=single,
                                          force=force, dry=dry)


def status(dag: Dag) -> list:
    """Per stage, why it is stale; imported stages and those they supersede are not."""
    runner = Runner(dag, echo=lambda *_: None)
    names = topo_order(dag)
    imported, skip, problems = runner.imports(names)
    out = [StageStatus(n, [problems[n]]) if n in problems else
           stage_status(dag, dag.stages[n], runner.lock.get(n), runner.hasher)
           for n in names if n not in imported and n not in skip]
    runner.hasher.save()
    return out
