"""Small file helpers shared by every stage: atomic writes, config dataclasses as JSON, safe paths."""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from ccrig_data.errors import CcrigError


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
    write_atomic(
        Path(path), (json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n").encode()
    )


def read_json(path: Path) -> Any:
    with open(path) as f:
        return json.load(f)


def save_config(config: Any, directory: Path, name: str = "config.json") -> Path:
    """Save a config dataclass next to the outputs it produced."""
    path = Path(directory) / name
    write_json(path, dataclasses.asdict(config))
    return path


def load_config[T](cls: type[T], path: Path) -> T:
    """Rebuild a config dataclass from JSON, ignoring keys the class no longer has."""
    raw = read_json(path)
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in raw.items() if k in names})


def safe_join(root: Path, relative: str) -> Path:
    """Join `relative` under `root`, refusing absolute paths and `..` that escape the root."""
    root = Path(root).resolve()
    candidate = (root / relative).resolve()
    if Path(relative).is_absolute() or (candidate != root and root not in candidate.parents):
        raise CcrigError(f"path {relative!r} escapes {root}; refusing it")
    return candidate
