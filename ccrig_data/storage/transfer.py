"""Push a directory as a new revision, pull a revision into a directory.

First what every backend shares (the push plan, the destination check, the staged install), then
the s3:// and file:// push (objects, manifest, refs) and pull (every sha256 verified in a staging
folder beside the destination before it is renamed into place).
"""

from __future__ import annotations

import glob
import os
import secrets
import shutil
import tempfile
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ccrig_data.errors import CcrigError
from ccrig_data.io import check_out_dir, safe_join, writer_lock
from ccrig_data.storage.backends import Store, open_store, parse_url
from ccrig_data.storage.manifest import (
    FileEntry,
    check_content,
    check_ref,
    decode_manifest,
    describe_tree,
    encode_manifest,
    hash_file,
    scan_tree,
)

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


def plan_push(
    path: Path, tag: str | None
) -> tuple[list[tuple[str, Path]], str, str | None, tuple[str, ...]]:
    """A push's files (`scan_tree`), source kind, codebase version and the refs it moves: main,
    the codebase version (v3.0) and the user's tag, checked before anything is sent."""
    files = scan_tree(path)
    source_kind, codebase_version = describe_tree(path)
    refs = ["main"]
    for name in (codebase_version, tag):
        if name and name not in refs:
            refs.append(check_ref(name))
    return files, source_kind, codebase_version, tuple(refs)


def check_apart(folder: Path, url: str, what: str) -> None:
    """Refuse a file:// store that lies inside `folder` or holds it: a push would carry the
    store into its next revision, and a pull with --overwrite would replace the store itself."""
    location = parse_url(url)
    if location.scheme != "file":
        return
    store, folder = Path(location.root).resolve(), folder.resolve()
    if store.is_relative_to(folder):
        overlap = f"the store {store} is inside the {what} {folder}"
    elif folder.is_relative_to(store):
        overlap = f"the {what} {folder} is inside the store {store}"
    else:
        return
    raise CcrigError(f"{overlap}; choose a file:// store and a {what} that hold neither the other")


def check_destination(out: Path, overwrite: bool) -> Path:
    """Refuse a non-empty destination unless asked, before anything is downloaded."""
    out = out.absolute()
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


def install_tree(out: Path, fill: Callable[[Path], None]) -> Path:
    """Fill a staging folder beside `out`, then swap it into place; on failure leave `out` be.
    Under `out`'s writer lock no live pull owns the staging a killed one left, so it goes first.
    The staging folder becomes `out`, so it is made like any folder (the user's umask), not
    with mkdtemp's private 0700."""
    with writer_lock(out):
        for kind in ("pull", "old", "hub"):  # the hidden folders a pull makes beside `out`
            for stale in out.parent.glob(f".{glob.escape(out.name)}.{kind}-*"):
                shutil.rmtree(stale, ignore_errors=True)
        staging = out.parent / f".{out.name}.pull-{secrets.token_hex(8)}"
        staging.mkdir()
        try:
            fill(staging)
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
            if out.exists() or out.is_symlink():
                os.replace(out, old / "previous")
            os.replace(staging, out)
            shutil.rmtree(old, ignore_errors=True)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        return out


def push_revision(
    path: Path,
    url: str,
    tag: str | None = None,
    endpoint_url: str | None = None,
    verify: bool = False,
) -> PushResult:
    """Push `path` to an s3:// or file:// store as a new revision; see `push` for hf://. An
    object already stored at full size is skipped; `verify` first re-hashes it and resends it
    if damaged (the repair for an object damaged in place, which sizes alone cannot see)."""
    files, source_kind, codebase_version, refs = plan_push(Path(path), tag)
    store = open_store(parse_url(url), endpoint_url)
    store.check()
    stored = store.sizes("objects")

    entries: list[FileEntry] = []
    queued: set[str] = set()  # every distinct content of this push: sent or already stored
    sent: list[tuple[str, Path, os.stat_result, int]] = []

    def uploads() -> Iterator[tuple[Path, str]]:
        """Objects to send, in hash order; duplicates and stored objects are left out."""
        for rel, local, before, (size, digest) in hasher.map(_stat_and_hash, files):
            entries.append(FileEntry(rel, size, digest))
            if digest in queued:  # same content as another file of this push
                continue
            queued.add(digest)
            if stored.get(digest) != size or (verify and not _intact(store, digest)):
                sent.append((rel, local, before, size))
                yield local, f"objects/{digest}"

    with ThreadPoolExecutor(max_workers=HASH_WORKERS) as hasher:
        store.put_files(uploads())
    for rel, local, before, _ in sent:
        after = local.stat()
        if (after.st_size, after.st_mtime_ns) != (before.st_size, before.st_mtime_ns):
            raise CcrigError(f"{rel} changed while it was pushed; push again when it is done")
    revision, manifest = encode_manifest(entries, source_kind, codebase_version)
    store.put_bytes(f"revisions/{revision}.json", manifest)
    for name in refs:
        store.put_bytes(f"refs/{name}", (revision + "\n").encode())
    total, uploaded = sum(e.size for e in entries), sum(size for *_, size in sent)
    skipped = len(queued) - len(sent)
    return PushResult(revision, refs, len(files), len(sent), skipped, uploaded, total)


def _intact(store: Store, digest: str) -> bool:
    """Whether the stored object `objects/<digest>` still hashes to its name."""
    with tempfile.TemporaryDirectory(prefix="ccrig-verify-") as tmp:
        [(_, actual)] = store.get_files([(f"objects/{digest}", Path(tmp) / "object")])
    return actual == digest


def _stat_and_hash(item: tuple[str, Path]) -> tuple[str, Path, os.stat_result, tuple[int, str]]:
    rel, local = item
    return rel, local, local.stat(), hash_file(local)


def pull_revision(
    url: str, out: Path, revision: str | None = None, endpoint_url: str | None = None
) -> Path:
    """Pull a revision (ref, tag or id; default: main) from an s3:// or file:// store into `out`
    (already checked by `check_destination`), verifying its manifest and every file's sha256."""
    store = open_store(parse_url(url), endpoint_url)
    name = revision or "main"
    ref = store.get_bytes(f"refs/{check_ref(name, 'revision')}")
    revision_id = ref.decode().strip() if ref is not None else name
    data = store.get_bytes(f"revisions/{revision_id}.json") if len(revision_id) == 64 else None
    if data is None:
        store.check()  # a missing bucket or no access explains it better than "no revision"
        known = ", ".join(sorted(store.sizes("refs"))) or "none"
        raise CcrigError(
            f"no revision or tag {name!r} at {store.url} (tags: {known}); "
            "pass --revision with one of them or a full revision id"
        )
    manifest = decode_manifest(revision_id, data, store.url)
    if not manifest.files:  # ccrig never pushes one (push refuses an empty folder)
        raise CcrigError(
            f"revision {revision_id[:12]} at {store.url} lists no files; nothing was pulled"
        )

    def download(staging: Path) -> None:
        targets = [safe_join(staging, entry.path) for entry in manifest.files]
        for target in targets:
            target.parent.mkdir(parents=True, exist_ok=True)
        keys = [f"objects/{entry.sha256}" for entry in manifest.files]
        contents = store.get_files(list(zip(keys, targets, strict=True)))
        for entry, (size, digest) in zip(manifest.files, contents, strict=True):
            check_content(entry, size, digest)

    return install_tree(out, download)
