"""Errors as a user meets them: an error of the project's own types (bad input, a missing or corrupt file, an
unknown name) is one line ``error: <message>`` on stderr and exit status 2; ``--debug`` or ``DOUGHLAB_DEBUG=1``
lets it through with its traceback. Anything else is a bug and keeps its traceback."""

from __future__ import annotations

import os
import sys
from typing import Any

import click
import typer
from typer.core import TyperGroup

from doughlab.errors import DoughlabError

USER_ERRORS = (
    ("doughlab.tasks.configs", "ConfigError"),
    ("doughlab.sim.config", "SimConfigError"),
    ("doughlab.sim.engine", "SimulationError"),
    ("doughlab.data.generate", "GenerationError"),
    ("doughlab.policies.base", "CheckpointError"),
    ("doughlab.policies.base", "ObservationError"),
    ("doughlab.policies.train", "TrainDataError"),
    ("doughlab.rl.buffer", "BufferTooLargeError"),
    ("doughlab.rl.train", "RunConfigError"),
    ("doughlab.evaluation.agents", "AgentError"),
)
"""The project's error types that do not (yet) derive from :class:`DoughlabError`, by module and name. A type
whose module was never imported cannot have been raised, so none of these modules is imported here."""


def user_error_types() -> tuple[type[BaseException], ...]:
    """:class:`DoughlabError` and the :data:`USER_ERRORS` of the modules imported so far."""
    found: list[type[BaseException]] = [DoughlabError]
    for module, name in USER_ERRORS:
        cls = getattr(sys.modules.get(module), name, None)
        if isinstance(cls, type) and issubclass(cls, BaseException):
            found.append(cls)
    return tuple(found)


def debug_enabled(ctx: click.Context) -> bool:
    """``--debug`` on the command line or ``DOUGHLAB_DEBUG`` set to something other than ``0``/empty."""
    return bool(ctx.find_root().params.get("debug")) or os.environ.get("DOUGHLAB_DEBUG", "0") not in ("", "0")


def one_line(error: BaseException) -> str:
    """The error's message on one line."""
    return " ".join(str(error).split()) or type(error).__name__


class ErrorHandlingGroup(TyperGroup):
    """The root command group: turns the project's errors into ``error: <message>`` and exit status 2."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except user_error_types() as e:
            if debug_enabled(ctx):
                raise
            typer.echo(f"error: {one_line(e)}", err=True)
            ctx.exit(2)
