"""`ccrig push` / `ccrig pull`: datasets and run directories to hub-style storage, with revisions.

Store layout, the same under an S3 prefix (`s3://BUCKET/PREFIX/...`) and a local mirror
(`file:///PATH/...`)::

    objects/<sha256>           every file's bytes, named by their sha256: a file that did not
                               change between pushes is stored once
    revisions/<revision>.json  one manifest per push (`ccrig_data.storage.manifest`) with every
                               file's path, size and sha256; <revision> is its bytes' sha256
    refs/<name>                a revision id and a newline: `main` (latest push), the dataset's
                               codebase version (e.g. `v3.0`, from meta/info.json) and --tag

A push uploads objects first (skipping any already stored at full size), then the manifest,
then the refs, so an interrupted push never appears as a revision and the next push resumes.
Revisions are never changed or deleted, so older ones stay pullable by id or by a tag that
still points at them. Incomplete multipart uploads of a killed push are invisible; a bucket
lifecycle rule (AbortIncompleteMultipartUpload) reclaims their space.

`hf://datasets/ORG/NAME` keeps the Hub's own layout instead (see `ccrig_data.storage.hf`).
"""

from __future__ import annotations

from pathlib import Path

from ccrig_data.errors import CcrigError
from ccrig_data.storage.backends import parse_url
from ccrig_data.storage.transfer import (
    PushResult,
    check_apart,
    check_destination,
    pull_revision,
    push_revision,
)

__all__ = ["PushResult", "pull", "push", "push_revision"]


def _hub(endpoint_url: str | None):  # -> the ccrig_data.storage.hf module, imported on first use
    if endpoint_url:
        raise CcrigError("--endpoint-url only applies to s3:// URLs (the Hub uses HF_ENDPOINT)")
    from ccrig_data.storage import hf

    return hf


def push(
    path: Path,
    url: str,
    tag: str | None = None,
    endpoint_url: str | None = None,
    verify: bool = False,
) -> PushResult:
    """Push a dataset or run directory to `url` (s3://, file:// or hf://) as a new revision;
    `verify` re-hashes the stored objects a push would skip and resends damaged ones (s3:// and
    file://; the Hub checks content itself on upload)."""
    check_apart(Path(path), url, "pushed folder")
    if parse_url(url).scheme == "hf":
        return _hub(endpoint_url).push_hf(Path(path), url, tag=tag)
    return push_revision(Path(path), url, tag=tag, endpoint_url=endpoint_url, verify=verify)


def pull(
    url: str,
    out: Path,
    revision: str | None = None,
    overwrite: bool = False,
    endpoint_url: str | None = None,
) -> Path:
    """Pull a revision (id, tag, or main) from `url` into `out`; every file's sha256 is checked,
    and `out` is checked (and never replaced unless `overwrite`) before anything downloads."""
    scheme = parse_url(url).scheme
    out = check_destination(Path(out), overwrite)
    check_apart(out, url, "destination")
    if scheme == "hf":
        return _hub(endpoint_url).pull_hf(url, out, revision)
    return pull_revision(url, out, revision, endpoint_url)
