"""The ``pipeline`` command: a thin layer over the library.

Each command turns its arguments into one library call and prints the result.
Errors are :class:`~pipeline.errors.PipelineError` subclasses, printed as one
``error: ...`` line with the exit code of their class; ``-v`` adds the traceback.
"""

from __future__ import annotations

import json
import signal
import sys
import traceback
from pathlib import Path

import click

from .errors import InputError, PipelineError


class _Group(click.Group):
    def invoke(self, ctx):
        verbose = "-v" in sys.argv[1:] or "--verbose" in sys.argv[1:]
        try:
            return super().invoke(ctx)
        except PipelineError as exc:
            if verbose:
                traceback.print_exc()
            click.echo(f"error: {exc}", err=True)
            sys.exit(exc.exit_code)
        except KeyboardInterrupt:
            click.echo("interrupted: stopped; finished stages keep their outputs, the interrupted "
                       "stage's outputs were not replaced", err=True)
            sys.exit(128 + signal.SIGINT)


@click.group(cls=_Group)
@click.option("-v", "--verbose", is_flag=True, help="Show tracebacks and debug output.")
@click.pass_context
def main(ctx, verbose):
    """Reproducible RRT datasets and hierarchical midpoint networks (L-MLN)."""
    ctx.obj = {"verbose": verbose}


@main.command()
@click.argument("target", default="all")
@click.option("--downstream", is_flag=True, help="Also run every stage that depends on TARGET.")
@click.option("--single", is_flag=True, help="Run TARGET alone, not its upstream stages.")
@click.option("--dry", is_flag=True, help="Print what would run, run nothing.")
@click.pass_context
def run(ctx, target, downstream, single, dry):
    """Run the pipeline: 'all' (default) or one STAGE of dvc.yaml with its upstream stages."""
    from . import dag as dagmod, runner

    d = dagmod.load_dag(Path("."))
    runner.run(d, target, downstream=downstream, single=single, dry=dry,
               verbose=ctx.obj["verbose"], echo=click.echo)


@main.command()
@click.option("--mermaid", is_flag=True, help="Print the graph as a Mermaid flowchart.")
def dag(mermaid):
    """Show the stage graph of dvc.yaml."""
    from . import dag as dagmod

    d = dagmod.load_dag(Path("."))
    order = dagmod.topo_order(d)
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
def inspect(file):
    """Print an artefact's metadata (how it was made) and a summary of its contents."""
    from .inspect import describe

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
def recall(model_dir, start, goal, as_json):
    """Recall a whole path from the trained networks, in microseconds."""
    from .recall import load_model

    model = load_model(Path(model_dir))
    s, g = _point(start, "start"), _point(goal, "goal")
    path = model.recall_checked(s, g)
    if as_json:
        click.echo(json.dumps({"path": path.tolist()}))
    else:
        for p in path:
            click.echo(" ".join(f"{v:.6f}" for v in p))


@main.command()
@click.argument("name")
def preset(name):
    """Replace params.yaml by the preset NAME (presets/NAME.yaml), keeping its `env:` line."""
    from .presets import apply_preset

    click.echo(apply_preset(name, Path(".")))


if __name__ == "__main__":
    main()
