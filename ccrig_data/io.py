"""Small file helpers shared by every stage: atomic writes, config dataclasses as JSON, safe paths,
the one-writer lock, and what `--overwrite` may replace."""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
import shutil
import tempfile
import types
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

from ccrig_data.errors import CcrigError


def cache_dir(kind: str) -> Path:
    """Where derived data of one kind (`frames`, `latents`) is cached: $CCRIG_CACHE/<kind>, else
    ~/.cache/ccrig/<kind>. Caches are named by the content they derive from, so any is safe."""
    root = os.environ.get("CCRIG_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "ccrig") / kind


def write_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that a crash leaves either the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, obj: Any) -> None:
    text = json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n"
    write_atomic(path, text.encode())


def read_json(path: Path) -> Any:
    with open(path) as f:
        return json.load(f)


def save_config(config: Any, directory: Path) -> None:
    """Save a config dataclass as config.json next to the outputs it produced, with the kind of
    run it makes (its class's `run_kind`), which `output_kind` reads back."""
    saved = dataclasses.asdict(config)
    kind = getattr(config, "run_kind", None)
    write_json(Path(directory) / "config.json", saved if kind is None else {"kind": kind, **saved})


RESTORE_DATASET = "restore it from a copy (`ccrig pull`) or recollect"  # a dataset's damaged file
_DAMAGED_RUN = "the run's config.json is damaged: restore it or start a new run"


def load_config[T](cls: type[T], source: Path | dict, fix: str = _DAMAGED_RUN) -> T:
    """Rebuild a config dataclass (nested ones too) from its saved JSON, every value checked by
    `typed` (keys it no longer has are ignored: runs of other ccrig versions load, and so does
    the `kind` that `save_config` adds); a damaged file is refused naming `fix`."""
    where = "a saved config" if isinstance(source, dict) else str(source)
    raw = source if isinstance(source, dict) else read_json_file(source, fix)
    return typed(cls, with_saved_defaults(cls, raw), where, fix, extra=True)


def with_saved_defaults(cls: type, raw: Any) -> Any:
    """A config.json that ccrig saved (it names its `kind`) with the fields it predates set to
    what its run ran with (the class's `saved_without`), not to today's defaults: an old run
    resumes and reruns as it started."""
    if not isinstance(raw, dict) or "kind" not in raw:
        return raw
    return {**getattr(cls, "saved_without", {}), **raw}


def read_json_file(path: Path, fix: str) -> Any:
    """`read_json`, with a file that is not JSON refused in one line naming it and `fix`."""
    try:
        return read_json(path)
    except ValueError as exc:
        raise CcrigError(f"{path} is not valid JSON ({exc}); {fix}") from None
    except OSError as exc:
        raise CcrigError(f"cannot read {path} ({exc.strerror or exc}); {fix}") from None


def _show(value: Any) -> str:
    """A value as the JSON the user wrote, cut short (a 400-digit number is not a message)."""
    text = json.dumps(value, default=str)
    return text if len(text) <= 40 else text[:37] + "..."


_SCALARS = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def typed(kind: Any, raw: Any, where: str, fix: str, extra: bool = False) -> Any:
    """`raw` (parsed JSON) checked against the type `kind`, the one place ccrig checks what it
    reads: a dataclass is built from an object (missing fields take their defaults, a field's
    `min` metadata is its lowest value, keys it lacks are refused unless `extra`), and lists,
    tuples, `dict[str, X]`, `Literal`, `X | None`, paths and scalars are checked as such (an
    integer is never a bool or 2.5; a number may be an integer). Anything else is one line
    naming `where`, the key and `fix`."""

    def refuse(key: str, why: str) -> CcrigError:
        return CcrigError(f"{where}: {key or 'the file'} {why}; {fix}")

    def check(kind: Any, value: Any, key: str) -> Any:
        origin, args = typing.get_origin(kind), typing.get_args(kind)
        if kind is Any:
            return value
        if isinstance(kind, type) and dataclasses.is_dataclass(kind):
            if not isinstance(value, dict):
                raise refuse(key, f"must be an object of settings, got {_show(value)}")
            hints, fields = typing.get_type_hints(kind), dataclasses.fields(kind)
            unknown = sorted(set(value) - {f.name for f in fields})
            if unknown and not extra:
                raise refuse(f"{key}{'.' if key else ''}{unknown[0]}", "is not a known key")
            built = {}
            for f in fields:
                name = f"{key}{'.' if key else ''}{f.name}"
                if f.name in value:
                    built[f.name] = check(hints[f.name], value[f.name], name)
                    low = f.metadata.get("min")
                    if low is not None and built[f.name] < low:
                        raise refuse(name, f"must be at least {low}, got {_show(value[f.name])}")
                elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise refuse(name, "is missing")
            return kind(**built)
        if origin in (typing.Union, types.UnionType):
            if value is None and type(None) in args:
                return None
            (inner,) = (a for a in args if a is not type(None))  # ccrig's unions are X | None
            return check(inner, value, key)
        if origin is Literal:
            if isinstance(value, str) and value in args:
                return value
            raise refuse(key, f"must be one of {', '.join(map(repr, args))}, got {_show(value)}")
        if origin in (list, tuple):
            sized = origin is tuple and Ellipsis not in args
            if not isinstance(value, list) or (sized and len(value) != len(args)):
                size = f" of {len(args)}" if sized else ""
                raise refuse(key, f"must be a list{size}, got {_show(value)}")
            items = [
                check(args[i] if sized else args[0], v, f"{key}[{i}]") for i, v in enumerate(value)
            ]
            return tuple(items) if origin is tuple else items
        if origin is dict or kind is dict:
            if not isinstance(value, dict):
                raise refuse(key, f"must be an object, got {_show(value)}")
            inner = args[1] if args else Any
            return {k: check(inner, v, f"{key}[{k!r}]") for k, v in value.items()}
        if kind is Path:
            return Path(check(str, value, key))
        if kind not in _SCALARS:
            raise TypeError(f"typed() cannot check {kind!r}")  # a new field type: add it here
        wanted = (int, float) if kind is float else kind
        if not isinstance(value, wanted) or (isinstance(value, bool) and kind is not bool):
            raise refuse(key, f"must be {_SCALARS[kind]}, got {_show(value)}")
        return float(value) if kind is float else value

    return check(kind, raw, "")


def safe_join(root: Path, relative: str) -> Path:
    """Join `relative` under `root`, refusing absolute paths and `..` that escape the root."""
    root = Path(root).resolve()
    candidate = (root / relative).resolve()
    if Path(relative).is_absolute() or (candidate != root and root not in candidate.parents):
        raise CcrigError(f"path {relative!r} escapes {root}; refusing it")
    return candidate


def output_kind(path: Path) -> str | None:
    """`dataset`, `vae-run`, `rl-run`, `finetune-run`, or None for anything else: the `kind` its
    config.json names (`save_config`), told from the config's keys for a run saved before."""
    path = Path(path)
    if (path / "meta" / "info.json").is_file():
        return "dataset"
    try:
        config = read_json(path / "config.json")
    except (OSError, ValueError):
        return None
    if not isinstance(config, dict):
        return None
    if isinstance(config.get("kind"), str):
        return config["kind"]
    if "model" in config and "z_dim" in config:
        return "vae-run"
    if "run" in config and "env" in config:
        return "finetune-run"
    if "method" in config and "td3" in config:
        return "rl-run"
    return None


def check_not_input(out: Path, inputs: tuple[Path, ...] | list[Path]) -> None:
    """Refuse an output that is one of this command's inputs, holds one, or lies inside one
    (real paths): ccrig never writes, or deletes, inside its input."""
    out = Path(out)
    real = out.resolve()
    for given in inputs:
        given = Path(given).resolve()
        if given == real or real in given.parents or given in real.parents:
            raise CcrigError(
                f"the output {out} is (or holds, or is inside) this command's input {given}; "
                "ccrig never writes into or deletes an input: choose another output path"
            )


def replace_output(out: Path, kind: str, inputs: tuple[Path, ...] = ()) -> None:
    """Delete `out` for `--overwrite`, only if it is an output of the same `kind` as the one about
    to be written, and neither one of this command's inputs nor a folder holding one."""
    out = Path(out)
    check_not_input(out, inputs)
    found = output_kind(out)
    if found != kind:
        what = f"a {found}" if found else "not a ccrig output"
        raise CcrigError(
            f"refusing to --overwrite {out}: it is {what}, and this command writes a {kind}; "
            "choose another --out or delete it yourself"
        )
    remove_dir(out)


# A batch may exceed the data (sampling is with replacement) up to this many rows; past that a
# batch only repeats rows, and its memory grows without bound (a typo like 10000000 took 8+ GB).
MIN_BATCH_CAP = 4096


def check_batch_size(batch_size: int, rows: int, what: str) -> None:
    """Refuse a batch size that is not positive or far larger than the data it samples from."""
    cap = max(rows, MIN_BATCH_CAP)
    if not 0 < batch_size <= cap:
        raise CcrigError(
            f"--batch-size {batch_size} does not fit the data ({rows} {what}); "
            f"use a value from 1 to {cap}"
        )


def check_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise CcrigError(f"--out {out} is a file, not a directory; choose a directory path")


def check_deletable(path: Path) -> None:
    """Refuse to delete anything at `path` but a real directory (a link there is never
    followed, nor deleted in place of what it points to)."""
    if path.is_symlink() or not path.is_dir():
        what = "a symbolic link" if path.is_symlink() else "not a directory"
        raise CcrigError(f"{path} is {what}; ccrig never deletes through it: remove it yourself")


def remove_dir(path: Path, last: str | None = None) -> None:
    """Delete the directory `path` (never through a link), its entry named `last` after all the
    others: a marker that says the rest may go survives a crash midway through."""
    path = Path(path)
    check_deletable(path)
    for child in path.iterdir():
        if child.name != last:
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    shutil.rmtree(path)  # only `last` is left


def prepare_run_dir(
    out: str | Path,
    config: Any,
    resume: bool,
    overwrite: bool,
    resumable: frozenset[str] = frozenset(),
    inputs: tuple[Path, ...] = (),
    resolve: Callable[[Any], Any] | None = None,
    keep_saved: bool = False,
) -> Path:
    """Make a stage's run directory, never clobbering earlier results unless asked; every stage's
    run goes through here. The run's kind is its config class's `run_kind`.

    `--resume` needs the run's config.json, of a run of the same kind, and the same settings
    (except `resumable` ones, such as the step count): the saved config is read with `load_config`
    and its unset defaults filled by `resolve` (the stage's own), so a run saved before a default
    was written out (`null`) resumes with the command that started it. With `keep_saved` (train-
    vae) the run goes on with its saved settings instead, whatever else the command says, and
    --resume of an empty or absent directory starts the run. A non-empty directory is replaced
    only with `overwrite`, and only when it is a run of the same kind that is none of `inputs`
    (`replace_output`).
    """
    out, kind = Path(out), type(config).run_kind
    check_out_dir(out)
    if resume and (out / "config.json").is_file():
        found = output_kind(out)
        if found != kind:
            what = f"a {found}" if found else "not a ccrig run"
            raise CcrigError(
                f"cannot --resume {out}: it is {what}, and this command writes a {kind}"
            )
        saved = load_config(type(config), out / "config.json")  # a damaged one is refused
        if not keep_saved:
            saved = dataclasses.asdict(resolve(saved) if resolve is not None else saved)
            mine = dataclasses.asdict(config)
            diff = sorted(k for k in mine if k not in resumable and saved[k] != mine[k])
            if diff:
                raise CcrigError(f"--resume with different settings ({', '.join(diff)}) than {out}")
        return out
    if resume and not keep_saved:
        raise CcrigError(f"nothing to resume in {out} (no config.json); drop --resume")
    if out.exists() and any(out.iterdir()):
        if resume:
            raise CcrigError(f"{out} has no config.json; it is not a {kind} to --resume")
        if not overwrite:
            raise CcrigError(f"{out} exists and is not empty; pass --resume or --overwrite")
        replace_output(out, kind, inputs)
    out.mkdir(parents=True, exist_ok=True)
    return out


_held_locks: dict[Path, int] = {}  # writer locks this process holds (re-entrant), by lock path


@contextlib.contextmanager
def writer_lock(root: Path, wait: bool = False) -> Iterator[bool]:
    """Hold the one-writer lock of a dataset or pull destination (collect, finetune, pull).

    An `fcntl.flock` on `.<name>.ccrig-lock` beside the real directory of `root` (inside it,
    push would carry it; the real path, so a dataset reached through a link has the same lock):
    the kernel drops it when the process ends, kill -9 included; the holder deletes the file when
    done. The file is opened without following a link and must be a plain file of its own (never
    someone else's file truncated); anything else there is a one-line refusal. Re-entrant within
    a process. A second writer gets a one-line error naming the holder's pid; with `wait=True`
    nothing is raised and the context yields whether it got the lock.
    """
    where = Path(root).resolve()
    path = where.parent / f".{where.name}.ccrig-lock"
    if path in _held_locks:
        _held_locks[path] += 1
        try:
            yield True
        finally:
            _held_locks[path] -= 1
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = _open_lock_file(path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            if wait:
                yield False
                return
            raise CcrigError(
                f"{root} is being written by another ccrig process (pid {pid}); "
                "wait for it to finish and run this command again (or use another dataset)"
            ) from None
        # the file we locked must still be the one at `path` (its holder deletes it)
        if _is_file_at(fd, path):
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _held_locks[path] = 1
        try:
            yield True
        finally:
            del _held_locks[path]
            if _is_file_at(fd, path):  # only our own lock file, never what replaced it
                path.unlink(missing_ok=True)  # still holding it: no one else can have it now
    finally:
        os.close(fd)  # releases the flock


def _open_lock_file(path: Path) -> int:
    """Open (or create) the lock file at `path` without following a link; refuse anything but a
    plain file with one name (a link, a directory, a hard link to another file, no permission)."""
    import stat

    def refuse(why: str) -> CcrigError:
        return CcrigError(
            f"cannot use the lock file {path} ({why}); ccrig never writes through it: "
            "remove it (it holds only a pid) and run the command again"
        )

    try:
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK  # a FIFO
        fd = os.open(path, flags, 0o644)
    except OSError as exc:
        if os.path.islink(path):
            raise refuse("it is a symbolic link") from None
        raise refuse(exc.strerror or type(exc).__name__) from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
        os.close(fd)
        raise refuse("not a plain file" if not stat.S_ISREG(st.st_mode) else "it has other names")
    return fd


def _is_file_at(fd: int, path: Path) -> bool:
    """Whether the file open at `fd` is the one named `path` (not a link or another file)."""
    try:
        st = os.stat(path, follow_symlinks=False)
    except FileNotFoundError:
        return False
    mine = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino)
