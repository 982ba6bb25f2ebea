"""Object stores behind `s3://` and `file://` URLs, with one small interface and plain errors.

Both hold the same layout (see `ccrig_data.storage`); a store only needs whole-object writes
that appear atomically (S3 PUT and multipart complete do; the local store writes a temp file
and renames it), so a killed push never leaves a partial object under a final key.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import unquote, urlparse

from ccrig_data.errors import CcrigError
from ccrig_data.io import safe_join, write_atomic

# Fail fast on a dead endpoint: a short connect timeout and few retries, instead of botocore's
# and s3fs's defaults that add up to tens of seconds before the user hears anything.
CONNECT_TIMEOUT_S = 3
READ_TIMEOUT_S = 120
RETRIES = 2
# Objects at least twice this size go up as multipart in parts of this size; smaller ones in one
# PUT. Bounds memory per upload (s3fs reads a single-PUT object whole).
PART_SIZE = 16 * 2**20


@dataclass(frozen=True)
class Location:
    scheme: str  # "s3", "file" or "hf"
    root: str  # s3: "bucket", file: absolute directory, hf: "org/name"
    prefix: str  # s3: key prefix without slashes at the ends ("" for the bucket root)
    url: str


def parse_url(url: str) -> Location:
    """Split a store URL; anything but s3://, file:// and hf://datasets/ is a user error."""
    parsed = urlparse(url)
    if parsed.scheme == "s3":
        if not parsed.netloc:
            raise CcrigError(f"{url!r} names no bucket; use s3://BUCKET/PREFIX")
        return Location("s3", parsed.netloc, parsed.path.strip("/"), url)
    if parsed.scheme == "file":
        if parsed.netloc not in ("", "localhost") or not parsed.path.startswith("/"):
            raise CcrigError(f"{url!r} is not an absolute local URL; use file:///ABSOLUTE/PATH")
        return Location("file", unquote(parsed.path), "", url)
    if parsed.scheme == "hf":
        parts = [p for p in (parsed.netloc + parsed.path).split("/") if p]
        if len(parts) != 3 or parts[0] != "datasets":
            raise CcrigError(f"{url!r} is not a Hub dataset URL; use hf://datasets/ORG/NAME")
        return Location("hf", f"{parts[1]}/{parts[2]}", "", url)
    raise CcrigError(
        f"unsupported URL {url!r}: use s3://BUCKET/PREFIX, file:///PATH or hf://datasets/ORG/NAME"
    )


class Store(Protocol):
    """Keys are '/'-separated, relative to the store's root; missing objects read as None."""

    url: str

    def check(self) -> None: ...
    def size(self, key: str) -> int | None: ...
    def put_file(self, local: Path, key: str) -> None: ...
    def put_bytes(self, key: str, data: bytes) -> None: ...
    def get_bytes(self, key: str) -> bytes | None: ...
    def get_file(self, key: str, local: Path) -> None: ...
    def list(self, prefix: str) -> list[str]: ...


class LocalStore:
    """A directory with the store layout: a mounted share, a USB disk, a test fixture."""

    def __init__(self, location: Location) -> None:
        self.url = location.url
        self.root = Path(location.root)

    def _path(self, key: str) -> Path:
        return safe_join(self.root, key)

    def check(self) -> None:
        if self.root.exists() and not self.root.is_dir():
            raise CcrigError(f"{self.root} is a file, not a store directory; pick another path")

    def size(self, key: str) -> int | None:
        path = self._path(key)
        return path.stat().st_size if path.is_file() else None

    def put_file(self, local: Path, key: str) -> None:
        target = self._path(key)
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
        os.close(fd)
        try:
            shutil.copyfile(local, tmp)
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def put_bytes(self, key: str, data: bytes) -> None:
        write_atomic(self._path(key), data)

    def get_bytes(self, key: str) -> bytes | None:
        path = self._path(key)
        return path.read_bytes() if path.is_file() else None

    def get_file(self, key: str, local: Path) -> None:
        source = self._path(key)
        if not source.is_file():
            raise CcrigError(f"object {key} is missing from {self.url}; push the revision again")
        shutil.copyfile(source, local)

    def list(self, prefix: str) -> list[str]:
        folder = self._path(prefix)
        if not folder.is_dir():
            return []
        return sorted(
            p.name for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
        )


class S3Store:
    """An S3-compatible bucket via s3fs; endpoint and credentials come the standard AWS ways."""

    def __init__(self, location: Location, endpoint_url: str | None = None) -> None:
        import s3fs  # imported here: the CLI should start fast when no S3 URL is involved

        self.url = location.url
        self.bucket = location.root
        self.prefix = location.prefix
        self.endpoint = (
            endpoint_url
            or os.environ.get("AWS_ENDPOINT_URL_S3")
            or os.environ.get("AWS_ENDPOINT_URL")
            or "the default AWS endpoint"
        )
        self.fs = s3fs.S3FileSystem(
            endpoint_url=endpoint_url,
            skip_instance_cache=True,  # never reuse a client made with other credentials
            config_kwargs={
                "connect_timeout": CONNECT_TIMEOUT_S,
                "read_timeout": READ_TIMEOUT_S,
                "retries": {"max_attempts": RETRIES, "mode": "standard"},
            },
        )
        self.fs.retries = RETRIES

    def _full(self, key: str) -> str:
        return "/".join(p for p in (self.bucket, self.prefix, key) if p)

    @contextlib.contextmanager
    def _errors(self) -> Iterator[None]:
        """Turn s3fs/botocore failures into one-line messages that name the fix (never a secret)."""
        from botocore.exceptions import (
            BotoCoreError,
            ClientError,
            ConnectionError,
            HTTPClientError,
            NoCredentialsError,
            PartialCredentialsError,
        )
        from fsspec.exceptions import FSTimeoutError

        try:
            yield
        except CcrigError:
            raise
        except (NoCredentialsError, PartialCredentialsError):
            raise CcrigError(
                f"no AWS credentials for {self.url}: set AWS_ACCESS_KEY_ID and "
                "AWS_SECRET_ACCESS_KEY, or AWS_PROFILE"
            ) from None
        except PermissionError:
            raise CcrigError(
                f"access to s3://{self.bucket} denied by {self.endpoint}: check AWS_ACCESS_KEY_ID/"
                "AWS_SECRET_ACCESS_KEY (or AWS_PROFILE) and the bucket's permissions"
            ) from None
        except FileNotFoundError as exc:
            raise CcrigError(f"{self.url}: {_one_line(exc)}; check the bucket and prefix") from None
        except (ConnectionError, HTTPClientError, FSTimeoutError) as exc:
            raise CcrigError(
                f"cannot reach S3 endpoint {self.endpoint} ({_one_line(exc)}): check "
                "AWS_ENDPOINT_URL / --endpoint-url and that the server is up"
            ) from None
        except (BotoCoreError, ClientError) as exc:
            raise CcrigError(f"S3 request to {self.endpoint} failed: {_one_line(exc)}") from None

    def check(self) -> None:
        with self._errors():
            try:
                self.fs.call_s3("head_bucket", Bucket=self.bucket)
            except FileNotFoundError:
                raise CcrigError(
                    f"bucket {self.bucket!r} does not exist at {self.endpoint}: create it "
                    "(e.g. `aws s3 mb s3://BUCKET`) or fix the URL"
                ) from None

    def size(self, key: str) -> int | None:
        with self._errors():
            try:
                info: dict[str, Any] = self.fs.info(self._full(key))
            except FileNotFoundError:
                return None
            return int(info["size"]) if info.get("type") == "file" else None

    def put_file(self, local: Path, key: str) -> None:
        with self._errors():
            self.fs.put_file(str(local), self._full(key), chunksize=PART_SIZE)

    def put_bytes(self, key: str, data: bytes) -> None:
        with self._errors():
            self.fs.pipe_file(self._full(key), data)

    def get_bytes(self, key: str) -> bytes | None:
        with self._errors():
            try:
                return self.fs.cat_file(self._full(key))
            except FileNotFoundError:
                return None

    def get_file(self, key: str, local: Path) -> None:
        with self._errors():
            try:
                self.fs.get_file(self._full(key), str(local))
            except FileNotFoundError:
                raise CcrigError(
                    f"object {key} is missing from {self.url}; push the revision again"
                ) from None

    def list(self, prefix: str) -> list[str]:
        with self._errors():
            try:
                return sorted(
                    p.rsplit("/", 1)[-1]
                    for p in self.fs.ls(self._full(prefix), detail=False, refresh=True)
                )
            except FileNotFoundError:
                return []


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def open_store(location: Location, endpoint_url: str | None = None) -> Store:
    """The store for an s3:// or file:// location (hf:// has its own module)."""
    if endpoint_url and location.scheme != "s3":
        raise CcrigError("--endpoint-url only applies to s3:// URLs")
    if location.scheme == "s3":
        return S3Store(location, endpoint_url)
    if location.scheme == "file":
        return LocalStore(location)
    raise CcrigError(f"{location.url} is not an object store URL")
