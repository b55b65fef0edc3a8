"""Entry point of the ``doughlab`` command: one sub-command group per stage; the project's errors are one line
(:mod:`doughlab.cli.errors`)."""

import os

import typer

from doughlab.cli import bench, budget, demos, evaluation, policies, rl, tasks
from doughlab.cli.errors import ErrorHandlingGroup

app = typer.Typer(help="doughlab: differentiable dough simulation and learning from demonstration.",
                  no_args_is_help=True, pretty_exceptions_show_locals=False, cls=ErrorHandlingGroup)


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="show the traceback of an error (also: DOUGHLAB_DEBUG=1)"),
          segment_memory: float = typer.Option(
              None, "--segment-memory", min=0, metavar="MB",
              help="MB each simulator may spend keeping an episode's segments for its gradient instead of re-running "
                   "them (same numbers, faster; default 2048, at most a quarter of the free memory; 0: never; also "
                   "DOUGHLAB_SEGMENT_MEMORY_MB)")) -> None:
    """doughlab: differentiable dough simulation and learning from demonstration."""
    if segment_memory is not None:  # the environment carries it to the worker processes
        os.environ["DOUGHLAB_SEGMENT_MEMORY_MB"] = repr(float(segment_memory))


app.add_typer(bench.app, name="bench")
app.add_typer(demos.app, name="demos")
tasks.register(app)  # configs ..., render
policies.register(app)  # train ..., toy ...
rl.register(app)  # train sac (joins the train group)
app.command("evaluate")(evaluation.evaluate_cmd)
app.command("reproduce")(evaluation.reproduce_cmd)
app.command("compare")(evaluation.compare_cmd)
app.command("publish")(evaluation.publish_cmd)
app.command("merge")(evaluation.merge_cmd)
app.command("convergence")(evaluation.convergence_cmd)
app.command("rollout-stats")(evaluation.rollout_stats_cmd)
app.command("calibrate")(evaluation.calibrate_cmd)
app.command("ordering")(evaluation.ordering_cmd)
app.command("budget")(budget.budget_cmd)

if __name__ == "__main__":
    app()
