"""The typer app and the `command` decorator that turns user errors into one-line messages."""

from __future__ import annotations

import errno
import functools
from collections.abc import Callable
from typing import Any

import typer

from ccrig_data.errors import CcrigError

app = typer.Typer(
    name="ccrig",
    help="CC-RIG: datasets and offline goal-conditioned RL from images.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def command(*args: Any, **kwargs: Any) -> Callable:
    """Register a CLI command; CcrigError (and a full disk) become one `error: ...` line on
    stderr and exit code 2."""

    def decorate(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def wrapper(*a: Any, **k: Any) -> Any:
            try:
                return fn(*a, **k)
            except CcrigError as exc:
                typer.echo(f"error: {exc}", err=True)
                raise typer.Exit(2) from None
            except OSError as exc:
                if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                    raise
                where = f" ({exc.filename})" if exc.filename else ""
                typer.echo(
                    f"error: the disk is full{where}; results committed before it are kept: free "
                    "space, then rerun with --resume",
                    err=True,
                )
                raise typer.Exit(2) from None
            except KeyboardInterrupt:
                typer.echo(
                    "interrupted: results written so far are kept; rerun with --resume", err=True
                )
                raise typer.Exit(130) from None

        return app.command(*args, **kwargs)(wrapper)

    return decorate
