"""The ``pipeline`` command: a thin layer over the library.

Each command turns its arguments into one library call and prints the result.
Errors are :class:`~pipeline.errors.PipelineError` subclasses, printed as one
``error: ...`` line with the exit code of their class; ``-v`` adds the traceback.
"""

from __future__ import annotations

import json
import os
import re
import sys
import traceback
from pathlib import Path

import click

from .errors import InputError, PipelineError, interrupt_exit_code
from .procs import flush_std_streams


def _exit(code: int) -> None:
    """Flush and leave at once, skipping the interpreter's teardown.

    pyarrow's thread pools can abort the process while it tears down
    ("terminate called without an active exception", exit 134, about 1 run in
    50 of `pipeline diff`: apache/arrow#34314), after the command has already
    succeeded.  Every result is written and flushed by then, so skipping the
    teardown loses nothing and keeps the documented exit code.
    """
    flush_std_streams()
    os._exit(code)


class _Group(click.Group):
    def invoke(self, ctx):
        verbose = "-v" in sys.argv[1:] or "--verbose" in sys.argv[1:]
        try:
            super().invoke(ctx)
        except PipelineError as exc:
            if verbose:
                traceback.print_exc()
            click.echo(f"error: {exc}", err=True)
            _exit(exc.exit_code)
        except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM or SIGHUP (after the stage stopped)
            click.echo("interrupted: stopped; finished stages keep their outputs, the interrupted "
                       "stage's outputs were not replaced", err=True)
            _exit(interrupt_exit_code(exc))
        except click.exceptions.Exit as exc:
            _exit(exc.exit_code)
        except click.exceptions.NoSuchOption as exc:
            if re.fullmatch(r"-\.?\d[\d.eE+-]*", exc.option_name or ""):  # a negative number
                exc.message = (f"No such option '{exc.option_name}': a point is one "
                               f"comma-separated value, e.g. --start -0.8,0.8 (a negative "
                               f"number after a space reads as an option)")
            raise  # click prints it and exits 2
        except click.ClickException:
            raise  # usage errors: click prints them and exits 2
        _exit(0)


def _quiet_env() -> None:
    """Stages started from here say nothing either (progress bars, report lines)."""
    import os

    os.environ["PIPELINE_QUIET"] = "1"


@click.group(cls=_Group)
@click.version_option(package_name="lmln-pipeline", prog_name="pipeline",
                      message="%(prog)s %(version)s")
@click.option("-v", "--verbose", is_flag=True, help="Show tracebacks and debug output.")
@click.option("-q", "--quiet", is_flag=True, help="Print nothing but errors (exit codes say the rest).")
@click.pass_context
def main(ctx, verbose, quiet):
    """Reproducible RRT datasets and hierarchical midpoint networks (L-MLN)."""
    ctx.obj = {"verbose": verbose, "quiet": quiet}
    if quiet:
        _quiet_env()


def _dump(obj) -> None:
    click.echo(json.dumps(obj, indent=2, sort_keys=True, default=str))


@main.command()
@click.argument("target", default="all")
@click.option("--downstream", is_flag=True, help="Also run every stage that depends on TARGET.")
@click.option("--single", is_flag=True, help="Run TARGET alone, not its upstream stages.")
@click.option("--force", is_flag=True, help="Run even stages that are up to date.")
@click.option("--dry", is_flag=True, help="Print what would run, run nothing.")
@click.option("--no-grow", is_flag=True,
              help="all: do not grow sample.n_pairs or train.hidden_units where the networks "
                   "underfit (run.max_pairs, run.max_hidden_units).")
@click.option("-q", "--quiet", is_flag=True, help="Print nothing but errors.")
@click.pass_context
def run(ctx, target, downstream, single, force, dry, no_grow, quiet):
    """Run what is stale: 'all' (default) or one STAGE of dvc.yaml with its upstream stages.

    'all' then grows the pairs where the trained networks underfit them: it doubles
    sample.n_pairs in params.yaml, at most to run.max_pairs, and runs again; with the
    pairs at that cap, it doubles train.hidden_units, at most to run.max_hidden_units."""
    from . import dag as dagmod, runner

    if single and downstream:
        raise InputError("--single and --downstream contradict each other: --single runs the "
                         "stage alone, --downstream the stage and every stage that depends on it")

    quiet = quiet or ctx.obj["quiet"]
    if quiet:
        _quiet_env()
    echo = (lambda *a, **k: None) if quiet else click.echo
    root = Path(".")

    def go(dag=None, **how):
        return runner.run(dag or dagmod.load_dag(root), target, force=force,
                          verbose=ctx.obj["verbose"], echo=echo, **how)

    if target != "all" or dry or no_grow:
        go(downstream=downstream, single=single, dry=dry)
        return
    from . import grow
    from .errors import ParamsError

    first = dagmod.load_dag(root)  # a project to run (its errors before any lock file is made)
    with runner.workspace_lock(root):  # held from the first run to the last: no run between
        results = go(first, downstream=downstream, single=single)
        while (more := grow.decide(root, results)) is not None:
            click.echo(more.message(), err=True)  # params.yaml changes: said even with -q
            if more.blocked:
                return
            try:
                grow.apply(root / grow.PARAMS, more)
            except ParamsError as exc:  # the run itself succeeded: warn, and stop there
                click.echo(f"warning: {exc}", err=True)
                return
            results = go(downstream=downstream, single=single)


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print the status as JSON.")
@click.option("-q", "--quiet", is_flag=True, help="Print nothing; the exit code says it.")
@click.pass_context
def status(ctx, as_json, quiet):
    """Say, per stage, why it is stale, or that everything is up to date.

    Exits 0 when everything is up to date and 1 when any stage is stale (as
    `dvc status -q`), so a script or CI job can gate on it.
    """
    from . import dag as dagmod, runner
    from .params import load_params

    d = dagmod.load_dag(Path("."))
    # what `pipeline run` would refuse is no "up to date": say so first, with run's exit
    # code: a params.yaml value (4; also in sections no stage lists, e.g. run:) or a file
    # that is missing or not YAML, an environment file that does not load (3)
    load_params(d.root / dagmod.PARAMS_FILE)
    stale = [s for s in runner.status(d) if s.stale]
    if stale:  # up to date, the environment's bytes and code are those of a run that loaded
        runner.preflight(d.root)  # them; loading it (numpy: 0.1 s) is left to stale ones
    if as_json:
        _dump({"up_to_date": not stale, "stale": {s.name: s.reasons for s in stale}})
    elif quiet or ctx.obj["quiet"]:
        pass
    elif not stale:
        click.echo("Data and pipelines are up to date.")
    else:
        from .lockfile import read_lock, stage_params

        lock = read_lock(Path("."))
        for s in stale:
            click.echo(f"{s.name}:")
            for r in s.reasons:
                click.echo(f"    {r}")
            prev = (lock.get(s.name) or {}).get("outs") or []
            if runner.incremental({"params": stage_params(d, d.stages[s.name])}) and prev:
                click.echo(f"    next run: incremental, from the recorded {prev[0]['path']} "
                           f"({str(prev[0].get('md5', '?'))[:8]}); `pipeline run --force` for a "
                           f"fresh result")
    if stale:
        sys.exit(1)


@main.command()
@click.option("--mermaid", is_flag=True, help="Print the graph as a Mermaid flowchart.")
@click.option("--json", "as_json", is_flag=True, help="Print the graph as JSON.")
def dag(mermaid, as_json):
    """Show the stage graph of dvc.yaml: each stage, in order, with the stages it reads from."""
    from . import dag as dagmod

    if mermaid and as_json:
        raise InputError("--mermaid and --json: choose one format")

    d = dagmod.load_dag(Path("."))
    order = dagmod.topo_order(d)
    if as_json:
        _dump({"stages": {n: {"cmd": d.stages[n].cmd, "upstream": list(d.upstream(n)),
                              "deps": list(d.stages[n].deps), "outs": list(d.stages[n].outs)}
                          for n in order},
               "order": order, "edges": [[u, n] for n in order for u in d.upstream(n)]})
        return
    if mermaid:
        click.echo("flowchart TD")
        for n in order:
            click.echo(f"    {n}[{n}]")
        for n in order:
            for u in d.upstream(n):
                click.echo(f"    {u} --> {n}")
        return
    for n in order:
        ups = d.upstream(n)
        click.echo(f"{n}" + (f"  <- {', '.join(ups)}" if ups else ""))


@main.command()
@click.argument("file", type=click.Path(dir_okay=True))
@click.option("--json", "as_json", is_flag=True, help="Print it as JSON.")
def inspect(file, as_json):
    """Print an artefact's metadata (how it was made) and a summary of its contents."""
    from .inspect import describe, inspect_data

    if as_json:
        _dump(inspect_data(Path(file)))
        return
    click.echo(describe(Path(file)))


def _point(text: str, name: str):
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--{name} {text!r}: expected comma-separated numbers, e.g. -0.8,0.8") from None
    return vals


@main.command()
@click.option("--model", "model_dir", default="models/lmln", show_default=True,
              type=click.Path(file_okay=False), help="A trained model directory.")
@click.option("--start", required=True, help="Start point, comma-separated (e.g. -0.8,0.8).")
@click.option("--goal", required=True, help="Goal point, comma-separated.")
@click.option("--json", "as_json", is_flag=True, help="Print the path as JSON.")
@click.option("--repair", is_flag=True,
              help="If no recalled path is collision-free, plan the query with OMPL's RRT "
                   "(smoothed) instead.")
@click.option("--full-depth", is_flag=True,
              help="Run every network of the hierarchy (the paper's recall) instead of "
                   "straightening the spans whose chord keeps the environment's clearance.")
@click.option("--no-stitch", is_flag=True,
              help="Where no candidate is clear, do not split the query at a network's "
                   "midpoint and answer its halves as queries of their own.")
def recall(model_dir, start, goal, as_json, repair, full_depth, no_stitch):
    """Recall a whole path from the trained networks, in microseconds, verified exactly
    against the obstacles: prints the path, then (on stderr) whether it is collision-free.

    Recall is adaptive: a span of the path whose straight chord keeps the environment's
    inflation clear of every obstacle is left straight, and the networks below it are
    not run (--full-depth runs them all).  Where no expert's candidate (nor a mix of
    them) is clear, the query is split at an expert's midpoint and each half recalled as a
    query of its own, one level shallower (--no-stitch: not)."""
    from .recall import load_model

    model = load_model(Path(model_dir))
    s, g = _point(start, "start"), _point(goal, "goal")
    rel, now, warning = _workspace_env(model)  # params.yaml's environment, where it differs
    if warning:
        click.echo(f"recall: warning: {warning}", err=True)
    # the file as it is now (where it differs from the model's) is the world the path must be clear in
    path, verified = model.recall_checked(s, g, adaptive=not full_depth, stitch=not no_stitch,
                                          env=now, where=f"{rel} as the file is now")
    env = model.env if now is None else now
    how = "network" if verified else "none"
    if not verified and repair:
        path, how = _repair_one(model, path, env)
        verified = how != "failed"
    if as_json:
        click.echo(json.dumps({"path": path.tolist(), "verified": bool(verified), "source": how,
                               "environment_changed": warning is not None}))
    else:
        for p in path:
            click.echo(" ".join(f"{v:.6f}" for v in p))
        where = f" with {rel} as the file is now" if now is not None else ""
        click.echo("verified: collision-free" if verified else
                   f"not verified: the recalled path collides{where}; use --repair to replan it",
                   err=True)
    if not verified:
        sys.exit(1)


def _workspace_env(model):
    """(path, environment, warning) of the environment that params.yaml in the current
    folder names, where it is not the model's (an obstacle edited since the training, or
    another file): the environment where it loads with the model's dimension, else None
    (then the model's own stands and the warning says why); (None, None, None) where there
    is no workspace here, no environment in the card, or the same environment."""
    from .env import load_env
    from .params import load_params

    if model.env is None or not Path("params.yaml").is_file():
        return None, None, None
    try:
        rel = load_params(Path("params.yaml")).env
    except PipelineError:
        return None, None, None  # not a workspace recall can read: the model's stands
    theirs = f"params.yaml's environment ({rel}) is not the one this model was trained for"
    try:
        env = load_env(Path(rel))
    except PipelineError as exc:
        return rel, None, (f"{theirs}: it does not load ({exc}); the path is checked against the "
                           f"model's own environment '{model.env.name}' only")
    if env.canonical_json() == model.env.canonical_json():
        return None, None, None
    if env.dimension != model.dim:
        return rel, None, (f"{theirs}: it has {env.dimension} dimensions, the model {model.dim}; "
                           f"the path is checked against the model's own environment "
                           f"'{model.env.name}' only")
    return rel, env, (f"{theirs} ('{model.env.name}' {model.env.hash[:8]}, the file now "
                      f"{env.hash[:8]}): the path is checked against the file as it is; "
                      f"`pipeline run all` trains a model for it")


def _repair_one(model, path, env=None):
    """Plan the query of one unverified recalled path again in a worker process (OMPL), in
    ``env`` (default: the model's environment)."""
    import numpy as np

    from .params import Resources
    from .parallel import run_chunks
    from .repair import repair_chunk

    env = env if env is not None else model.env
    if env is None:
        raise InputError("--repair: the model card names no environment to plan in")
    job = {"op": repair_chunk, "env": env.canonical_json(), "seed": 1,
           "planner": {"planner": "RRT", "max_checks": 20000, "time_limit": 10.0},
           "steps": ["reduce_vertices", "partial_shortcut", "simplify_max"],
           "items": [(0, path.tolist(), [])], "chunk": "recall-repair"}
    for result in run_chunks([job], Resources(n_jobs=1, backend="local"), "recall: repair"):
        for _pid, repaired, how, _s in result:
            return np.asarray(repaired, float).reshape(-1, model.dim), how
    return path, "failed"


@main.command()
@click.argument("a", required=False)
@click.argument("b", required=False)
@click.option("--json", "as_json", is_flag=True, help="Print the differences as JSON.")
def diff(a, b, as_json):
    """Compare two versions (workspace, run:N, a git revision) or two Parquet files.

    With no argument: the run before the latest against the workspace; with one:
    that version against the workspace.
    """
    from . import dag as dagmod
    from .diff import data_diff, default_pair, diff_data, diff_files, diff_versions

    if a and b and a.endswith(".parquet") and b.endswith(".parquet"):
        if as_json:
            diff_files(Path(a), Path(b))  # the existence checks
            _dump({"a": a, "b": b, "details": data_diff(Path(a), Path(b)).splitlines()})
        else:
            click.echo(diff_files(Path(a), Path(b)))
        return
    d = dagmod.load_dag(Path("."))
    if a is None:
        a, b = default_pair(d)
    if as_json:
        _dump(diff_data(d, a, b or "workspace"))
    else:
        click.echo(diff_versions(d, a, b or "workspace"))


@main.command(name="import")
@click.argument("file", type=click.Path(dir_okay=False))
def import_(file):
    """Take a shared Parquet dataset as the output of the stage that made it."""
    from . import dag as dagmod
    from .env import load_env
    from .imports import import_dataset
    from .params import load_params

    from .runner import workspace_lock

    d = dagmod.load_dag(Path("."))
    env = load_env(load_params().env)
    with workspace_lock(Path(".")):  # no `pipeline run` may write the stage's output meanwhile
        click.echo(import_dataset(d, Path(file), env))


@main.command()
@click.argument("name")
def preset(name):
    """Replace params.yaml by the preset NAME (presets/NAME.yaml), keeping its `env:` line."""
    from .presets import apply_preset

    click.echo(apply_preset(name, Path(".")))


@main.command()
@click.argument("family", required=False)
@click.option("--dim", type=int, default=2, show_default=True, help="Dimension (>= 2).")
@click.option("--seed", type=int, default=1, show_default=True, help="Layout seed.")
@click.option("-o", "--out", "out", type=click.Path(dir_okay=False),
              help="Environment file to write (default: data/envs/FAMILY{dim}d-s{seed}.yaml).")
@click.option("--suite", "suite_dir", type=click.Path(file_okay=False),
              help="Write the whole generated suite of bench/suite.py into this folder instead.")
@click.option("--force", is_flag=True,
              help="Replace a file that holds something else (by default refused, so that a "
                   "hand-edited environment is never lost).")
def layout(family, dim, seed, out, suite_dir, force):
    """Write a generated obstacle layout as an environment file (FAMILY: rooms, walls,
    forest, pillars, block), or with --suite DIR the whole benchmark suite."""
    from . import layouts

    if suite_dir:
        for p in layouts.write_suite(Path(suite_dir), force=force):
            click.echo(p)
        return
    if not family:
        raise InputError(f"name a layout family ({', '.join(layouts.FAMILIES)}) or pass --suite DIR")
    target = Path(out) if out else Path("data/envs") / f"{family}{dim}d-s{seed}.yaml"
    click.echo(layouts.write_layout(family, dim, seed, target, force=force))


if __name__ == "__main__":
    main()
