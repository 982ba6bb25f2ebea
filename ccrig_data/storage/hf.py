"""`hf://datasets/ORG/NAME`: the Hugging Face Hub, laid out so LeRobot loads it as usual.

The Hub keeps files at their own paths (not `objects/<sha256>`) and has its own revisions, so
here a revision is a Hub commit: one commit adds every file plus `.ccrig/manifest.json` (the
same manifest as on S3) and deletes files the new revision no longer has, then the codebase
version tag (as LeRobot's `push_to_hub` does) and `--tag` move to it. A commit is atomic on the
Hub, and its upload dedupes content that is already there, which is what an interrupted push
resumes from. Pull downloads the snapshot beside the destination, checks every file against
the manifest and moves only the manifest's files into place.

Tests stand in for `HfApi`/`snapshot_download` (no live Hub in CI); the manifest, verification
and install steps are the ones the S3 tests exercise.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ccrig_data.errors import CcrigError
from ccrig_data.io import safe_join
from ccrig_data.storage.backends import parse_url
from ccrig_data.storage.manifest import (
    FileEntry,
    check_content,
    decode_manifest,
    encode_manifest,
    hash_file,
)
from ccrig_data.storage.transfer import HASH_WORKERS, PushResult, install_tree, plan_push

MANIFEST_PATH = ".ccrig/manifest.json"


@contextlib.contextmanager
def _hub_errors(url: str) -> Iterator[None]:
    """One-line messages for the Hub's failures; tokens never appear in them."""
    import httpx
    from huggingface_hub import errors

    try:
        yield
    except (errors.RevisionNotFoundError, errors.RemoteEntryNotFoundError) as exc:
        raise CcrigError(f"{url}: {_first_line(exc)}; check --revision / the tag") from None
    except errors.RepositoryNotFoundError:
        raise CcrigError(
            f"no dataset {url} on the Hub, or no access to it: check the name and log in "
            "(`hf auth login` or HF_TOKEN)"
        ) from None
    except (errors.OfflineModeIsEnabled, errors.LocalEntryNotFoundError, httpx.TransportError):
        raise CcrigError(
            f"cannot reach the Hub for {url}: check the network, HF_ENDPOINT and HF_HUB_OFFLINE"
        ) from None
    except errors.HfHubHTTPError as exc:
        raise CcrigError(f"the Hub refused a request for {url}: {_first_line(exc)}") from None


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def push_hf(path: Path, url: str, tag: str | None = None) -> PushResult:
    """Push `path` as one Hub commit with its manifest; the commit id is the revision. Every
    file goes into the commit (the Hub skips content it already holds, unseen from here)."""
    import huggingface_hub as hub

    repo_id = parse_url(url).root
    files, source_kind, codebase_version, refs = plan_push(path, tag)
    with ThreadPoolExecutor(max_workers=HASH_WORKERS) as pool:
        entries = list(pool.map(lambda file: FileEntry(file[0], *hash_file(file[1])), files))
    revision, manifest = encode_manifest(entries, source_kind, codebase_version)
    adds = [(rel, str(local)) for rel, local in files] + [(MANIFEST_PATH, manifest)]
    ops: list = [hub.CommitOperationAdd(path_in_repo=rel, path_or_fileobj=src) for rel, src in adds]
    keep = {rel for rel, _ in files} | {MANIFEST_PATH, ".gitattributes"}
    api = hub.HfApi()
    with _hub_errors(url):
        api.create_repo(repo_id, repo_type="dataset", exist_ok=True)
        stale = set(api.list_repo_files(repo_id, repo_type="dataset")) - keep
        ops += [hub.CommitOperationDelete(path_in_repo=p) for p in sorted(stale)]
        message = f"ccrig push: revision {revision}"
        commit = api.create_commit(repo_id, ops, commit_message=message, repo_type="dataset")
        for name in refs[1:]:  # main moves with the commit itself
            with contextlib.suppress(hub.errors.RevisionNotFoundError):
                api.delete_tag(repo_id, tag=name, repo_type="dataset")
            api.create_tag(repo_id, tag=name, revision=commit.oid, repo_type="dataset")
    total = sum(e.size for e in entries)
    return PushResult(commit.oid, refs, len(files), len(files), 0, total, total)


def pull_hf(url: str, out: Path, revision: str | None) -> Path:
    """Download a Hub revision beside `out`, verify it against its manifest, move it into place."""
    import huggingface_hub as hub

    location = parse_url(url)

    def fill(staging: Path) -> None:
        snapshot = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.hub-"))
        try:
            with _hub_errors(location.url):
                hub.snapshot_download(
                    location.root,
                    repo_type="dataset",
                    revision=revision or "main",
                    local_dir=snapshot,
                )
            data_path = snapshot / MANIFEST_PATH
            if not data_path.is_file():
                raise CcrigError(
                    f"{location.url} has no {MANIFEST_PATH} (not pushed by `ccrig push`), so it "
                    "cannot be verified; download it with huggingface_hub instead"
                )
            data = data_path.read_bytes()
            manifest = decode_manifest(hashlib.sha256(data).hexdigest(), data, location.url)
            for entry in manifest.files:
                source = safe_join(snapshot, entry.path)
                if not source.is_file():
                    raise CcrigError(f"{entry.path} is missing from {location.url}; push again")
                check_content(entry, *hash_file(source))
                target = safe_join(staging, entry.path)
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(source, target)
        finally:
            shutil.rmtree(snapshot, ignore_errors=True)

    return install_tree(out, fill)
