"""Revision manifests: what a push records and what a pull checks, for every backend.

A manifest is canonical JSON (sorted keys, no spaces; fields: `encode_manifest`) whose revision
id is the sha256 of those exact bytes, so a manifest read back from a store proves itself: a pull
recomputes the id before trusting any path or hash in it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path, PurePosixPath

from ccrig_data.errors import CcrigError
from ccrig_data.io import safe_join
from ccrig_data.journal import COMMIT_JOURNAL  # a dataset's: never pushed, never pulled

FORMAT = "ccrig-revision/1"
_SHA256 = re.compile(r"[0-9a-f]{64}")
_REF = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


@dataclass(frozen=True)
class FileEntry:
    path: str  # relative POSIX path inside the pushed directory
    size: int
    sha256: str


@dataclass(frozen=True)
class Manifest:
    revision: str
    created: str
    source_kind: str
    codebase_version: str | None
    files: tuple[FileEntry, ...]


def hash_file(path: Path) -> tuple[int, str]:
    """(size, sha256 hex) of a file, streamed so big parquet/video files never sit in memory."""
    with open(path, "rb") as f:
        return os.fstat(f.fileno()).st_size, hashlib.file_digest(f, "sha256").hexdigest()


def check_content(entry: FileEntry, size: int, digest: str) -> None:
    """Refuse downloaded content (its size and sha256) that differs from the manifest's entry."""
    if size != entry.size or digest != entry.sha256:
        raise CcrigError(
            f"{entry.path}: downloaded content does not match the manifest "
            f"(sha256 {digest[:12]}..., {size} bytes; expected {entry.sha256[:12]}..., "
            f"{entry.size} bytes): the store is corrupted; repair it from the original with "
            "`ccrig push --verify PATH URL`"
        )


def scan_tree(root: Path) -> list[tuple[str, Path]]:
    """Every regular file under `root` as (relative POSIX path, absolute path), sorted by path."""
    if not root.is_dir():
        raise CcrigError(f"{root} is not a directory; push takes a dataset or run directory")
    if (root / COMMIT_JOURNAL).exists():
        raise CcrigError(
            f"{root} has an unfinished commit ({COMMIT_JOURNAL}): open it once "
            f"(`ccrig info {root}`) to finish the commit, then push"
        )
    real_root = root.resolve()
    found = []
    for dirpath, dirs, names in os.walk(root):
        for name in names + [d for d in dirs if (Path(dirpath) / d).is_symlink()]:
            full = Path(dirpath) / name
            rel = full.relative_to(root).as_posix()
            if full.is_symlink() and not full.resolve().is_relative_to(real_root):
                raise CcrigError(
                    f"{rel} in {root} is a link to {full.resolve()}, outside the directory; "
                    "push only reads inside it (copy the files in, e.g. `cp -rL`)"
                )
            if full.is_file():
                found.append((rel, full))
    if not found:
        raise CcrigError(f"{root} has no files to push")
    return sorted(found)


def describe_tree(root: Path) -> tuple[str, str | None]:
    """(source kind, codebase_version): a LeRobot dataset has meta/info.json, a run config.json."""
    info = root / "meta" / "info.json"
    if info.is_file():
        try:
            version = json.loads(info.read_text()).get("codebase_version")
        except (OSError, ValueError, AttributeError) as exc:
            raise CcrigError(f"{info} is not valid JSON ({exc}); fix or remove it") from None
        return "lerobot-dataset", str(version) if version else None
    return ("run" if (root / "config.json").is_file() else "directory"), None


def encode_manifest(
    files: list[FileEntry], source_kind: str, codebase_version: str | None
) -> tuple[str, bytes]:
    """(revision id, manifest bytes) for these files; the id is the sha256 of the bytes."""
    body = {
        "format": FORMAT,
        "created": datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "source_kind": source_kind,
        "codebase_version": codebase_version,
        "total_size": sum(f.size for f in files),
        "files": [asdict(f) for f in sorted(files, key=lambda f: f.path)],
    }
    data = json.dumps(body, sort_keys=True, separators=(",", ":")).encode() + b"\n"
    return hashlib.sha256(data).hexdigest(), data


def decode_manifest(revision: str, data: bytes, where: str) -> Manifest:
    """Parse and check a manifest read from `where`: its hash, its schema, every path and hash."""
    if hashlib.sha256(data).hexdigest() != revision:
        raise CcrigError(f"manifest of revision {revision} at {where} is corrupted; push again")
    try:
        body = json.loads(data)
        if body.get("format") != FORMAT:
            raise ValueError(f"unknown format {body.get('format')!r}")
        files = tuple(
            FileEntry(str(f["path"]), int(f["size"]), str(f["sha256"])) for f in body["files"]
        )
        header = str(body["created"]), str(body["source_kind"]), body.get("codebase_version")
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CcrigError(
            f"revision {revision} at {where} has an unreadable manifest: {exc}"
        ) from None
    return Manifest(revision, *header, _deliverable(files, revision, where))


NAME_MAX, PATH_MAX = 255, 1024  # bytes: Linux's name limit; paths well under its 4096


def _deliverable(files: tuple[FileEntry, ...], revision: str, where: str) -> tuple[FileEntry, ...]:
    """The files a pull delivers. Refuses paths that escape the destination, collide, or name a
    file and a folder at once; drops a commit journal (an older ccrig could push one), since a
    pulled dataset is a committed one and opening a dataset acts on it."""
    probe = Path("/ccrig-destination")
    seen: dict[str, FileEntry] = {}  # normalised path -> entry, in manifest order
    for entry in files:
        if not _SHA256.fullmatch(entry.sha256) or entry.size < 0:
            raise CcrigError(f"revision {revision} at {where}: bad entry {entry}")
        longest = max(len(part.encode()) for part in entry.path.split("/"))
        if longest > NAME_MAX or len(entry.path.encode()) > PATH_MAX:
            raise CcrigError(
                f"path {entry.path[:40]!r}... in revision {revision} is longer than a filesystem "
                f"stores ({NAME_MAX} bytes a name, {PATH_MAX} in all); it cannot be pulled"
            )
        plain = "\0" not in entry.path and "\\" not in entry.path
        target = safe_join(probe, entry.path) if plain else probe
        if target == probe:
            raise CcrigError(f"path {entry.path!r} in revision {revision} is not a file path")
        seen_as = target.relative_to(probe).as_posix()
        if seen_as in seen:
            raise CcrigError(f"path {entry.path!r} appears twice in revision {revision}")
        seen[seen_as] = entry
    for name in seen:
        for parent in PurePosixPath(name).parents:
            if str(parent) in seen:
                raise CcrigError(f"{parent} is both a file and a folder in revision {revision}")
    if COMMIT_JOURNAL in seen:
        print(
            f"ccrig: revision {revision} at {where} holds a pending commit journal "
            f"({COMMIT_JOURNAL}); not delivering it",
            file=sys.stderr,
        )
    return tuple(entry for name, entry in seen.items() if name != COMMIT_JOURNAL)


def check_ref(name: str, what: str = "tag") -> str:
    """Ref and tag names become object keys, so keep them to a safe, portable alphabet."""
    if not _REF.fullmatch(name):
        raise CcrigError(
            f"{what} {name!r} is not allowed: use letters, digits, '.', '_' or '-' "
            "(starting with a letter or digit, at most 128 characters)"
        )
    return name
