"""What both kinds of store share: the push result, the refs a push moves, and how a pull checks
its destination and swaps a verified tree into place."""

from __future__ import annotations

import glob
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ccrig_data.errors import CcrigError
from ccrig_data.io import check_out_dir, writer_lock
from ccrig_data.storage.manifest import check_ref, describe_tree

# A push hashes in HASH_WORKERS threads and streams each file to the store as soon as its hash
# is known, so hashing overlaps the transfer; every object stored is one a resume can skip.
HASH_WORKERS = 2


@dataclass(frozen=True)
class PushResult:
    revision: str
    refs: tuple[str, ...]
    files: int
    uploaded: int  # objects sent this time
    skipped: int  # objects already in the store (an earlier or interrupted push)
    bytes_uploaded: int
    total_bytes: int


def push_refs(tag: str | None, codebase_version: str | None) -> tuple[str, ...]:
    """Refs a push moves: main, the codebase version (v3.0) and the user's tag, checked first."""
    names = ["main"]
    for name in (codebase_version, tag):
        if name and name not in names:
            names.append(check_ref(name))
    return tuple(names)


def check_destination(out: Path, overwrite: bool) -> Path:
    """Refuse a non-empty destination unless asked, before anything is downloaded."""
    out = Path(out).absolute()
    check_out_dir(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise CcrigError(f"{out} exists and is not empty; pass --overwrite or choose --out")
        if describe_tree(out)[0] == "directory":  # a pull replaces only a dataset or a run
            raise CcrigError(
                f"refusing to --overwrite {out}: it is neither a dataset nor a ccrig run; "
                "choose another --out or delete it yourself"
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


STAGING_KINDS = ("pull", "old", "hub")  # the hidden folders a pull makes beside --out


def install_tree(out: Path, fill: Callable[[Path], None]) -> Path:
    """Fill a staging folder beside `out`, then swap it into place; on failure leave `out` be.

    Runs under `out`'s writer lock, so the staging folders a killed pull left beside it (this
    process holds the lock, so no live pull owns them) are removed first."""
    with writer_lock(out):
        for kind in STAGING_KINDS:
            for stale in out.parent.glob(f".{glob.escape(out.name)}.{kind}-*"):
                shutil.rmtree(stale, ignore_errors=True)
        return _install(out, fill)


def _install(out: Path, fill: Callable[[Path], None]) -> Path:
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.pull-"))
    try:
        fill(staging)
        if out.exists() or out.is_symlink():
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
            os.replace(out, old / "previous")
            os.replace(staging, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out
