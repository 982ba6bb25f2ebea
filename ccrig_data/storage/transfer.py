"""Push a directory as a new revision, pull a revision into a directory (s3:// and file://).

Push order is what makes it safe: every object first, then the manifest, then the refs. Until
the refs move nothing points at the new revision, so a killed push is invisible, and the next
push skips every object that is already stored at full size under its hash. Pull checks the
destination before touching the network, downloads into a staging folder next to it, verifies
every sha256, and only then renames the staging folder into place.
"""

from __future__ import annotations

import glob
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ccrig_data.errors import CcrigError
from ccrig_data.io import check_out_dir, safe_join, writer_lock
from ccrig_data.storage.backends import Store, open_store, parse_url
from ccrig_data.storage.manifest import (
    FileEntry,
    Manifest,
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
# Test hook: the push stalls once this many objects are uploaded, so a test can kill it mid-way.
PAUSE_ENV = "CCRIG_TEST_PUSH_PAUSE_AFTER"


@dataclass(frozen=True)
class PushResult:
    revision: str
    refs: tuple[str, ...]
    files: int
    uploaded: int  # objects sent this time
    skipped: int  # objects already in the store (an earlier or interrupted push)
    bytes_uploaded: int
    total_bytes: int


def object_key(sha256: str) -> str:
    return f"objects/{sha256}"


def revision_key(revision: str) -> str:
    return f"revisions/{revision}.json"


def ref_key(name: str) -> str:
    return f"refs/{name}"


def push_refs(tag: str | None, codebase_version: str | None) -> tuple[str, ...]:
    """Refs a push moves: main, the codebase version (v3.0) and the user's tag, checked first."""
    names = ["main"]
    for name in (codebase_version, tag):
        if name and name not in names:
            names.append(check_ref(name))
    return tuple(names)


def push_revision(
    path: Path,
    url: str,
    tag: str | None = None,
    endpoint_url: str | None = None,
    verify: bool = False,
) -> PushResult:
    """Push `path` to an s3:// or file:// store as a new revision; see `push` for hf://.

    An object already stored at full size is skipped; with `verify` it is first downloaded and
    re-hashed, and sent again unless its bytes hash to its name (the repair for a store whose
    object was damaged in place, which sizes alone cannot see).
    """
    root = Path(path)
    files = scan_tree(root)
    source_kind, codebase_version = describe_tree(root)
    refs = push_refs(tag, codebase_version)
    store = open_store(parse_url(url), endpoint_url)
    store.check()
    stored = store.sizes("objects")
    pause_after = int(os.environ.get(PAUSE_ENV, "0") or 0)

    entries: list[FileEntry] = []
    queued: set[str] = set()
    sent: list[tuple[str, Path, os.stat_result, FileEntry]] = []
    skipped = 0

    def uploads() -> Iterator[tuple[Path, str]]:
        """Objects to send, in hash order; duplicates and stored objects are left out."""
        nonlocal skipped
        for rel, local, before, (size, digest) in hasher.map(_stat_and_hash, files):
            entry = FileEntry(rel, size, digest)
            entries.append(entry)
            if digest in queued:  # same content as another file of this push
                continue
            queued.add(digest)
            if stored.get(digest) == size and (not verify or _intact(store, digest)):
                skipped += 1
                continue
            sent.append((rel, local, before, entry))
            yield local, object_key(digest)
            if pause_after and len(sent) >= pause_after:
                return

    with ThreadPoolExecutor(max_workers=HASH_WORKERS) as hasher:
        store.put_files(uploads())
    for rel, local, before, _ in sent:
        after = local.stat()
        if (after.st_size, after.st_mtime_ns) != (before.st_size, before.st_mtime_ns):
            raise CcrigError(f"{rel} changed while it was pushed; push again when it is done")
    if pause_after and len(sent) >= pause_after:
        print(f"ccrig: {PAUSE_ENV}={pause_after} reached; pausing", file=sys.stderr, flush=True)
        time.sleep(3600)

    revision, manifest = encode_manifest(entries, source_kind, codebase_version)
    store.put_bytes(revision_key(revision), manifest)
    for name in refs:
        store.put_bytes(ref_key(name), (revision + "\n").encode())
    return PushResult(
        revision=revision,
        refs=refs,
        files=len(files),
        uploaded=len(sent),
        skipped=skipped,
        bytes_uploaded=sum(entry.size for *_, entry in sent),
        total_bytes=sum(e.size for e in entries),
    )


def _intact(store: Store, digest: str) -> bool:
    """Whether the stored object `objects/<digest>` still hashes to its name."""
    with tempfile.TemporaryDirectory(prefix="ccrig-verify-") as tmp:
        [(_, actual)] = store.get_files([(object_key(digest), Path(tmp) / "object")])
    return actual == digest


def _stat_and_hash(item: tuple[str, Path]) -> tuple[str, Path, os.stat_result, tuple[int, str]]:
    rel, local = item
    return rel, local, local.stat(), hash_file(local)


def push(
    path: Path,
    url: str,
    tag: str | None = None,
    endpoint_url: str | None = None,
    verify: bool = False,
) -> str:
    """Push a dataset or run directory to `url` (s3://, file:// or hf://); returns the revision.

    `verify` re-hashes the objects a push would skip (s3:// and file://; the Hub checks content
    itself on upload)."""
    if parse_url(url).scheme == "hf":
        from ccrig_data.storage.hf import push_hf

        if endpoint_url:
            raise CcrigError("--endpoint-url only applies to s3:// URLs (the Hub uses HF_ENDPOINT)")
        return push_hf(Path(path), url, tag=tag)
    return push_revision(path, url, tag=tag, endpoint_url=endpoint_url, verify=verify).revision


def resolve(store: Store, revision: str | None) -> Manifest:
    """The manifest for a ref/tag name or a revision id (default: main), verified."""
    name = revision or "main"
    ref = store.get_bytes(ref_key(check_ref(name, "revision")))
    revision_id = ref.decode().strip() if ref is not None else name
    data = store.get_bytes(revision_key(revision_id)) if len(revision_id) == 64 else None
    if data is None:
        store.check()  # a missing bucket or no access explains it better than "no revision"
        known = ", ".join(store.list("refs")) or "none"
        raise CcrigError(
            f"no revision or tag {name!r} at {store.url} (tags: {known}); "
            "pass --revision with one of them or a full revision id"
        )
    return decode_manifest(revision_id, data, store.url)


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


def download(store: Store, manifest: Manifest, staging: Path) -> None:
    """Fetch every file of `manifest` under `staging`, checking each one's size and sha256."""
    targets = [safe_join(staging, entry.path) for entry in manifest.files]
    for target in targets:
        target.parent.mkdir(parents=True, exist_ok=True)
    keys = [object_key(entry.sha256) for entry in manifest.files]
    contents = store.get_files(list(zip(keys, targets, strict=True)))
    for entry, (size, digest) in zip(manifest.files, contents, strict=True):
        check_content(entry, size, digest)


def pull(
    url: str,
    out: Path,
    revision: str | None = None,
    overwrite: bool = False,
    endpoint_url: str | None = None,
) -> Path:
    """Pull a revision (id, tag, or main) from `url` into `out`; every file's sha256 is checked."""
    location = parse_url(url)
    out = check_destination(Path(out), overwrite)
    if location.scheme == "hf":
        from ccrig_data.storage.hf import pull_hf

        if endpoint_url:
            raise CcrigError("--endpoint-url only applies to s3:// URLs (the Hub uses HF_ENDPOINT)")
        return pull_hf(location, out, revision)
    store = open_store(location, endpoint_url)
    manifest = resolve(store, revision)
    return install_tree(out, lambda staging: download(store, manifest, staging))
