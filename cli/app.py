"""The typer app and the `command` decorator that turns user errors into one-line messages."""

from __future__ import annotations

import errno
import functools
import sys
from collections.abc import Callable
from typing import Any

import typer
from typer.core import TyperGroup

from ccrig_data.errors import CcrigError

try:  # newer typer runs its own copy of click
    from typer._click.exceptions import UsageError
except ImportError:  # an older typer's click: the same class, so one name for both
    from click.exceptions import UsageError  # type: ignore[assignment]

# `ccrig --help` lists the commands in the order a user runs them, not in import order.
PIPELINE = (
    "collect", "merge", "info", "train-vae", "vae-report", "offline-rl", "eval", "finetune",
    "push", "pull", "reproduce", "demo",
)  # fmt: skip
DEVICE_HELP = "where to run: auto (CUDA when available), cpu or cuda"


class _CcrigGroup(TyperGroup):
    """Commands in pipeline order; a usage error (unknown option, a value outside the choices)
    is one `error: ...` line and exit code 2, like every other refusal."""

    def list_commands(self, ctx: Any) -> list[str]:
        names = super().list_commands(ctx)
        return sorted(names, key=lambda n: PIPELINE.index(n) if n in PIPELINE else len(PIPELINE))

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        try:
            code = super().main(*args, **{**kwargs, "standalone_mode": False})
        except UsageError as exc:
            where = f" {exc.ctx.info_name}" if exc.ctx is not None and exc.ctx.parent else ""
            typer.echo(f"error: {exc.format_message()} (see `ccrig{where} --help`)", err=True)
            code = 2
        except typer.Abort:
            code = 130
        if not standalone_mode:
            return code
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    cls=_CcrigGroup,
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
            code = 2
            try:
                return fn(*a, **k)
            except CcrigError as exc:
                message = f"error: {exc}"
            except OSError as exc:
                if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                    raise
                where = f" ({exc.filename})" if exc.filename else ""
                message = (
                    f"error: the disk is full{where}; results committed before it are kept: free "
                    "space, then rerun with --resume"
                )
            except KeyboardInterrupt:
                message = "interrupted: results written so far are kept; rerun with --resume"
                code = 130
            typer.echo(message, err=True)
            raise typer.Exit(code)

        return app.command(*args, **kwargs)(wrapper)

    return decorate
