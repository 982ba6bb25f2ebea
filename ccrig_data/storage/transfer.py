"""Push a directory as a new revision, pull a revision into a directory (s3:// and file://).

Push order is what makes it safe: every object first, then the manifest, then the refs. Until
the refs move nothing points at the new revision, so a killed push is invisible, and the next
push skips every object that is already stored at full size under its hash. Pull checks the
destination before touching the network, downloads into a staging folder next to it, verifies
every sha256, and only then renames the staging folder into place.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ccrig_data.errors import CcrigError
from ccrig_data.io import safe_join
from ccrig_data.storage.backends import Store, open_store, parse_url
from ccrig_data.storage.install import HASH_WORKERS, PushResult, install_tree, push_refs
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


def object_key(sha256: str) -> str:
    return f"objects/{sha256}"


def revision_key(revision: str) -> str:
    return f"revisions/{revision}.json"


def ref_key(name: str) -> str:
    return f"refs/{name}"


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

    with ThreadPoolExecutor(max_workers=HASH_WORKERS) as hasher:
        store.put_files(uploads())
    for rel, local, before, _ in sent:
        after = local.stat()
        if (after.st_size, after.st_mtime_ns) != (before.st_size, before.st_mtime_ns):
            raise CcrigError(f"{rel} changed while it was pushed; push again when it is done")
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


def download(store: Store, manifest: Manifest, staging: Path) -> None:
    """Fetch every file of `manifest` under `staging`, checking each one's size and sha256."""
    targets = [safe_join(staging, entry.path) for entry in manifest.files]
    for target in targets:
        target.parent.mkdir(parents=True, exist_ok=True)
    keys = [object_key(entry.sha256) for entry in manifest.files]
    contents = store.get_files(list(zip(keys, targets, strict=True)))
    for entry, (size, digest) in zip(manifest.files, contents, strict=True):
        check_content(entry, size, digest)


def pull_revision(
    url: str, out: Path, revision: str | None = None, endpoint_url: str | None = None
) -> Path:
    """Pull a revision (id, tag, or main) from an s3:// or file:// store into `out` (checked by
    `check_destination` first); every file's sha256 is verified before it lands."""
    store = open_store(parse_url(url), endpoint_url)
    manifest = resolve(store, revision)
    return install_tree(out, lambda staging: download(store, manifest, staging))
