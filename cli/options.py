"""CLI options generated from the config dataclasses: each setting is written once, in its config.

`config_command(name, Config)` makes every field of `Config` a typer option (nested configs
flattened behind their `prefix`): the flag is the field name with dashes (or its `flag` metadata),
default and help come from the field, a `Literal` is a fixed choice, and lists and tuples are
written comma-separated (`--hidden 400,300`). `--config RUN/config.json` starts from a saved
config and the flags given replace single fields of it, so a saved config reruns its stage exactly.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import typing
from collections.abc import Callable
from dataclasses import MISSING
from inspect import Parameter
from pathlib import Path
from typing import Any

import typer
from typer.models import ArgumentInfo

from ccrig_data.errors import CcrigError
from ccrig_data.io import read_json_file, typed, with_saved_defaults
from cli.app import command

CONFIG_OPTION = "config_file"
CONFIG_HELP = "start from a saved config.json (flags given here replace its fields)"
KEYWORD_ONLY = Parameter.KEYWORD_ONLY


@dataclasses.dataclass(frozen=True)
class _Option:
    name: str  # the Python parameter name (flag with underscores)
    flag: str  # how the command line spells it
    path: tuple[str, ...]  # where the value goes in the (nested) config
    sequence: type | None  # list / tuple element type when the field is a sequence
    required: bool
    parameter: Parameter  # the typer option


def _options(cls: type, prefix: str = "", path: tuple[str, ...] = ()) -> list[_Option]:
    """One option per field of `cls` and of its nested configs, each with its typer parameter."""
    hints = typing.get_type_hints(cls)
    found: list[_Option] = []
    for f in dataclasses.fields(cls):
        if f.metadata.get("cli") is False:
            continue
        kind = hints[f.name]
        if isinstance(kind, type) and dataclasses.is_dataclass(kind):
            found += _options(kind, prefix + f.metadata.get("prefix", ""), (*path, f.name))
            continue
        args = typing.get_args(kind)
        if type(None) in args:  # `X | None` is an option of type X
            kind = next(a for a in args if a is not type(None))
        sequence = typing.get_args(kind)[0] if typing.get_origin(kind) in (list, tuple) else None
        default = f.default if f.default_factory is MISSING else f.default_factory()
        required = f.metadata.get("required", False) or default is MISSING
        default = None if default is MISSING else default
        if sequence is not None:  # written comma-separated
            annotation: Any = str | None
            default = ",".join(str(v) for v in default) if default is not None else None
        else:
            annotation = kind | None if default is None and kind is not bool else kind
        name = (prefix + f.metadata.get("flag", f.name)).replace("-", "_")
        help_text = f.metadata.get("help", "") + (" (required)" if required else "")
        option = typer.Option(default, help=help_text, show_default=default is not None)
        parameter = Parameter(name, KEYWORD_ONLY, default=option, annotation=annotation)
        flag = "--" + name.replace("_", "-")
        found.append(_Option(name, flag, (*path, f.name), sequence, required, parameter))
    return found


def _parse(opt: _Option, value: Any) -> Any:
    if opt.sequence is None or not isinstance(value, str):
        return value
    try:
        return [opt.sequence(part) for part in value.split(",") if part.strip()]
    except ValueError:
        raise CcrigError(
            f"{opt.flag} takes comma-separated {opt.sequence.__name__} values, got {value!r}"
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
        if dataclasses.is_dataclass(hints[f.name]):  # an object: `typed` checked it
            out.update(_flatten(hints[f.name], raw[f.name], (*path, f.name)))
        else:
            out[(*path, f.name)] = raw[f.name]
    return out


def load_saved(cls: type, path: Path) -> dict[tuple[str, ...], Any]:
    """A saved config.json as flat field values, each checked against its field's type (an
    unknown key, a wrong type or a null nested config is one line naming it), and the run kind
    it names (`io.save_config`) against the command's."""
    fix = "fix that key in the file, or pass the setting as a flag"
    raw = read_json_file(path, "pass a config.json that ccrig saved")
    if isinstance(raw, dict) and "kind" in raw:
        raw = with_saved_defaults(cls, raw)
        kind, wanted = raw.pop("kind"), getattr(cls, "run_kind", None)
        if kind != wanted:
            raise CcrigError(
                f"--config {path} is the config of a {kind}, not of a {wanted or 'run'}; pass the "
                "config.json of a run of this command"
            )
    typed(cls, raw, f"--config {path}", fix)
    return _flatten(cls, raw)


def config_command(name: str, cls: type) -> Callable:
    """Register `fn(config, **own)` as a command whose options are `cls`'s fields plus `fn`'s own
    parameters (arguments, `--resume`, ...) and `--config`."""
    options = _options(cls)
    config_names = {opt.name for opt in options}

    def decorate(fn: Callable) -> Callable:
        params = inspect.signature(fn).parameters.values()
        own = [p.replace(kind=KEYWORD_ONLY) for p in params if p.name != "config"]
        own_names = {p.name for p in own}  # an own argument may set a field (e.g. RUN)
        arguments = [p for p in own if isinstance(p.default, ArgumentInfo)]
        from_file = typer.Option(None, "--config", help=CONFIG_HELP)

        @functools.wraps(fn)
        def wrapper(ctx: typer.Context, **values: Any) -> Any:
            saved_path = values.pop(CONFIG_OPTION)
            flat = load_saved(cls, saved_path) if saved_path else {}
            for opt in options:  # a default leaves the saved value, else the field's default
                source = ctx.get_parameter_source(opt.name)
                if source is not None and source.name != "DEFAULT":
                    flat[opt.path] = _parse(opt, values[opt.name])
            missing = [o.flag for o in options if o.required and o.path not in flat]
            if missing:
                raise CcrigError(f"missing {', '.join(missing)} (or pass --config RUN/config.json)")
            config = _build(cls, flat)
            return fn(config, **{p.name: values[p.name] for p in own if p.name not in config_names})

        wrapper.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
            [
                Parameter("ctx", Parameter.POSITIONAL_OR_KEYWORD, annotation=typer.Context),
                *arguments,
                *[opt.parameter for opt in options if opt.name not in own_names],
                *[p for p in own if p not in arguments],
                Parameter(CONFIG_OPTION, KEYWORD_ONLY, default=from_file, annotation=Path | None),
            ]
        )
        return command(name)(wrapper)

    return decorate
