"""`ccrig push` / `ccrig pull`: datasets and run directories to hub-style storage, with revisions.

Store layout, the same under an S3 prefix (`s3://BUCKET/PREFIX/...`) and a local mirror
(`file:///PATH/...`)::

    objects/<sha256>           every file's bytes, named by their sha256 (content-addressed:
                               a file that did not change between pushes is stored once)
    revisions/<revision>.json  one manifest per push: format, created (UTC), source_kind
                               (lerobot-dataset | run | directory), codebase_version,
                               total_size, and every file's relative path, size and sha256;
                               <revision> is the sha256 of the manifest's exact bytes
    refs/<name>                a revision id and a newline: `main` (latest push), the dataset's
                               codebase version (e.g. `v3.0`, from meta/info.json) and --tag

A push uploads objects first (skipping any already stored at full size), then the manifest,
then the refs, so an interrupted push never appears as a revision and the next push resumes.
Revisions are never changed or deleted, so older ones stay pullable by id or by a tag that
still points at them. Incomplete multipart uploads of a killed push are invisible; a bucket
lifecycle rule (AbortIncompleteMultipartUpload) reclaims their space.

`hf://datasets/ORG/NAME` keeps the Hub's own layout instead (see `ccrig_data.storage.hf`).
"""

from ccrig_data.storage.transfer import PushResult, pull, push, push_revision

__all__ = ["PushResult", "pull", "push", "push_revision"]
