"""Config dataclass fields that carry their own CLI help (cli/options.py makes the options)."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

Device = Literal["auto", "cpu", "cuda"]


def option(default: Any = dataclasses.MISSING, help: str = "", **metadata: Any) -> Any:  # noqa: A002
    """A config field with its help text; metadata `flag` renames its option, `prefix` prefixes
    a nested config's options, `required=True` makes the option required on the command line
    even where Python callers get a default, `cli=False` keeps a field off the command line."""
    meta = {"help": help, **metadata}
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)
