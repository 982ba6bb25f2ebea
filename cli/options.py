"""CLI options generated from the config dataclasses: each setting is written once, in its config.

`config_command(name, Config)` turns every field of `Config` (nested config dataclasses too,
flattened, with the field's `prefix`) into a typer option: its flag is the field name with dashes
(or its `flag` metadata), its default the field's, its help the field's `help` metadata, and a
`Literal` becomes a fixed choice. Lists and tuples are written comma-separated (`--hidden
400,300`). `--config RUN/config.json` starts from a saved config (what a run wrote beside its
outputs) and the flags given on the command line replace single fields of it, so a saved config
reruns its stage exactly. The decorated function receives the config and its own parameters.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer
from typer.models import ArgumentInfo

from ccrig_data.errors import CcrigError
from cli.app import command

CONFIG_OPTION = "config_file"


@dataclasses.dataclass(frozen=True)
class _Option:
    name: str  # the Python parameter name (flag with underscores)
    path: tuple[str, ...]  # where the value goes in the (nested) config
    kind: Any  # the field's type, Optional removed
    sequence: type | None  # list / tuple element type when the field is a sequence
    default: Any
    required: bool
    help: str


def _options(cls: type, prefix: str = "", path: tuple[str, ...] = ()) -> list[_Option]:
    hints = typing.get_type_hints(cls)
    found: list[_Option] = []
    for f in dataclasses.fields(cls):
        if f.metadata.get("cli") is False:
            continue
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            found += _options(kind, prefix + f.metadata.get("prefix", ""), (*path, f.name))
            continue
        args = typing.get_args(kind)
        if typing.get_origin(kind) in (typing.Union, types.UnionType) and type(None) in args:
            kind = next(a for a in args if a is not type(None))
        sequence = None
        if typing.get_origin(kind) in (list, tuple):
            sequence = typing.get_args(kind)[0]
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        found.append(
            _Option(
                name=(prefix + f.metadata.get("flag", f.name)).replace("-", "_"),
                path=(*path, f.name),
                kind=kind,
                sequence=sequence,
                default=default,
                required=f.metadata.get("required", False)
                or (f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING),
                help=f.metadata.get("help", ""),
            )
        )
    return found


def _parameter(opt: _Option) -> inspect.Parameter:
    if opt.sequence is not None:
        annotation: Any = str | None
        shown = ",".join(str(v) for v in opt.default) if opt.default is not None else None
    elif opt.kind is bool:
        annotation, shown = bool, opt.default
    else:
        annotation, shown = opt.kind | None if opt.default is None else opt.kind, opt.default
    help_text = opt.help + (" (required)" if opt.required else "")
    return inspect.Parameter(
        opt.name,
        inspect.Parameter.KEYWORD_ONLY,
        default=typer.Option(shown, help=help_text, show_default=shown is not None),
        annotation=annotation,
    )


def _parse(opt: _Option, value: Any) -> Any:
    if opt.sequence is None or value is None or not isinstance(value, str):
        return value
    try:
        return [opt.sequence(part) for part in value.split(",") if part.strip()]
    except ValueError:
        raise CcrigError(
            f"--{opt.name.replace('_', '-')} takes comma-separated {opt.sequence.__name__} "
            f"values, got {value!r}"
        ) from None


def _build(cls: type, flat: dict[tuple[str, ...], Any], path: tuple[str, ...] = ()) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        key = (*path, f.name)
        if dataclasses.is_dataclass(hints[f.name]):
            kwargs[f.name] = _build(hints[f.name], flat, key)
        elif key in flat:
            value = flat[key]
            kinds = (hints[f.name], *typing.get_args(hints[f.name]))
            if isinstance(value, list) and any(typing.get_origin(k) is tuple for k in kinds):
                value = tuple(value)
            kwargs[f.name] = value
    return cls(**kwargs)


def _flatten(cls: type, raw: dict[str, Any], path: tuple[str, ...] = ()) -> dict:
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if f.name not in raw:
            continue
        if dataclasses.is_dataclass(hints[f.name]) and isinstance(raw[f.name], dict):
            out.update(_flatten(hints[f.name], raw[f.name], (*path, f.name)))
        else:
            out[(*path, f.name)] = raw[f.name]
    return out


def load_saved(cls: type, path: Path) -> dict[tuple[str, ...], Any]:
    """A saved config.json as flat field values (keys the class no longer has are ignored)."""
    from ccrig_data.io import read_json

    try:
        raw = read_json(path)
    except (OSError, ValueError) as exc:
        raise CcrigError(f"cannot read --config {path}: {exc}") from None
    if not isinstance(raw, dict):
        raise CcrigError(f"--config {path} is not a saved ccrig config (not a JSON object)")
    return _flatten(cls, raw)


def _is_argument(param: inspect.Parameter) -> bool:
    return isinstance(param.default, ArgumentInfo)


def config_command(name: str, cls: type, **command_kwargs: Any) -> Callable:
    """Register `fn(config, **own)` as a command whose options are `cls`'s fields plus `fn`'s own
    parameters (arguments, `--resume`, ...) and `--config`."""
    options = _options(cls)

    def decorate(fn: Callable) -> Callable:
        own = [p for p in inspect.signature(fn).parameters.values() if p.name != "config"]
        own_names = {p.name for p in own}  # an own argument may set a field (e.g. RUN)
        config_names = {opt.name for opt in options}
        generated = [opt for opt in options if opt.name not in own_names]

        @functools.wraps(fn)
        def wrapper(ctx: typer.Context, **values: Any) -> Any:
            saved_path = values.pop(CONFIG_OPTION)
            flat = load_saved(cls, saved_path) if saved_path else {}
            for opt in options:  # a default leaves the saved value, else the field's default
                source = ctx.get_parameter_source(opt.name)
                if source is not None and source.name != "DEFAULT":
                    flat[opt.path] = _parse(opt, values[opt.name])
            missing = [
                f"--{o.name.replace('_', '-')}"
                for o in options
                if o.required and o.path not in flat
            ]
            if missing:
                raise CcrigError(f"missing {', '.join(missing)} (or pass --config RUN/config.json)")
            config = _build(cls, flat)
            return fn(config, **{p.name: values[p.name] for p in own if p.name not in config_names})

        params = [
            inspect.Parameter(
                "ctx", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=typer.Context
            ),
            *[p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own if _is_argument(p)],
            *[_parameter(opt) for opt in generated],
            *[p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own if not _is_argument(p)],
            inspect.Parameter(
                CONFIG_OPTION,
                inspect.Parameter.KEYWORD_ONLY,
                default=typer.Option(
                    None,
                    "--config",
                    help="start from a saved config.json (flags given here replace its fields)",
                ),
                annotation=Path | None,
            ),
        ]
        wrapper.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        return command(name, **command_kwargs)(wrapper)

    return decorate
