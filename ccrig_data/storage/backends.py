"""Object stores behind `s3://` and `file://` URLs, with one small interface and plain errors.

Both hold the same layout (see `ccrig_data.storage`), under '/'-separated keys relative to the
store's root; missing objects read as None. A store only needs whole-object writes that appear
atomically (S3 PUT and multipart complete do; the local store writes a temp file and renames
it), so a killed push never leaves a partial object under a final key.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import threading
from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol
from urllib.parse import unquote, urlparse

from ccrig_data.errors import CcrigError
from ccrig_data.io import safe_join, write_atomic

# Fail fast on a dead endpoint: a short connect timeout and few retries, instead of botocore's
# and s3fs's defaults that add up to tens of seconds before the user hears anything.
CONNECT_TIMEOUT_S = 3
READ_TIMEOUT_S = 120
RETRIES = 2
# Objects at least twice PART_SIZE go up as multipart, PART_CONCURRENCY parts at a time; smaller
# ones in one PUT, which s3fs reads whole. With S3_BATCH transfers in flight that bounds the
# memory a push holds to about S3_BATCH * 2 * PART_SIZE (16 * 32 MiB), whatever the file sizes.
# Downloads stream in CHUNK_BYTES reads (hashed as they arrive), so more can be in flight.
PART_SIZE = 16 * 2**20
PART_CONCURRENCY = 4
S3_BATCH = 16
S3_GET_BATCH = 128
CHUNK_BYTES = 2**20
LOCAL_WORKERS = 4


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


class LocalStore:
    """A directory with the store layout: a mounted share, a USB disk, a test fixture."""

    def __init__(self, location: Location) -> None:
        self.url = location.url
        self.root = Path(location.root)

    def check(self) -> None:
        if self.root.exists() and not self.root.is_dir():
            raise CcrigError(f"{self.root} is a file, not a store directory; pick another path")

    def sizes(self, folder: str) -> dict[str, int]:
        path = safe_join(self.root, folder)
        if not path.is_dir():
            return {}
        files = [p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")]
        return {p.name: p.stat().st_size for p in files}

    def put_files(self, pairs: Iterable[tuple[Path, str]]) -> None:
        """Copy the pairs as they arrive (e.g. as they are hashed), LOCAL_WORKERS at a time."""
        with ThreadPoolExecutor(LOCAL_WORKERS) as pool:
            list(pool.map(lambda pair: self._put_file(*pair), pairs))

    def _put_file(self, local: Path, key: str) -> None:
        target = safe_join(self.root, key)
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
        write_atomic(safe_join(self.root, key), data)

    def get_bytes(self, key: str) -> bytes | None:
        path = safe_join(self.root, key)
        return path.read_bytes() if path.is_file() else None

    def get_files(self, pairs: list[tuple[str, Path]]) -> list[tuple[int, str]]:
        """Copy each object to its path; returns each copy's (size, sha256)."""
        with ThreadPoolExecutor(LOCAL_WORKERS) as pool:
            return list(pool.map(lambda pair: self._get_file(*pair), pairs))

    def _get_file(self, key: str, local: Path) -> tuple[int, str]:
        source = safe_join(self.root, key)
        if not source.is_file():
            raise CcrigError(f"object {key} is missing from {self.url}; push the revision again")
        digest, size = hashlib.sha256(), 0  # hashed as copied: one read of each file
        with open(source, "rb") as src, open(local, "wb") as dst:
            while chunk := src.read(CHUNK_BYTES):
                digest.update(chunk)
                dst.write(chunk)
                size += len(chunk)
        return size, digest.hexdigest()


class S3Store:
    """An S3-compatible bucket via s3fs; endpoint and credentials come the standard AWS ways."""

    def __init__(self, location: Location, endpoint_url: str | None = None) -> None:
        self.url = location.url
        self.bucket = location.root
        self.prefix = location.prefix
        from_env = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
        self.endpoint = endpoint_url or from_env or "the default AWS endpoint"
        self.fs = _client(endpoint_url)

    def _full(self, key: str) -> str:
        return "/".join(p for p in (self.bucket, self.prefix, key) if p)

    @contextlib.contextmanager
    def _errors(self) -> Iterator[None]:
        """Turn s3fs/botocore failures into one-line messages that name the fix (never a secret)."""
        from botocore import exceptions as boto
        from fsspec.exceptions import FSTimeoutError

        try:
            yield
        except (boto.NoCredentialsError, boto.PartialCredentialsError):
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
        except (boto.ConnectionError, boto.HTTPClientError, FSTimeoutError) as exc:
            raise CcrigError(
                f"cannot reach S3 endpoint {self.endpoint} ({_one_line(exc)}): check "
                "AWS_ENDPOINT_URL / --endpoint-url and that the server is up"
            ) from None
        except (boto.BotoCoreError, boto.ClientError) as exc:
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

    def sizes(self, folder: str) -> dict[str, int]:
        """One paginated listing instead of a HEAD per object: cheap to resume and to dedupe."""
        with self._errors():
            try:
                found = self.fs.ls(self._full(folder), detail=True, refresh=True)
            except FileNotFoundError:
                return {}
        return {i["name"].rsplit("/", 1)[-1]: int(i["size"]) for i in found if i["type"] == "file"}

    def put_files(self, pairs: Iterable[tuple[Path, str]]) -> None:
        """Upload the pairs as they arrive (e.g. as they are hashed), S3_BATCH in flight, on
        s3fs's event loop: no file waits for a slower one. The first failure is raised."""
        multipart = {"chunksize": PART_SIZE, "max_concurrency": PART_CONCURRENCY}
        pending: set[Future] = set()
        with self._errors():
            try:
                for local, key in pairs:
                    timeout = None if len(pending) >= S3_BATCH else 0  # block only when full
                    done, pending = wait(pending, timeout, return_when=FIRST_COMPLETED)
                    for future in done:
                        future.result()  # raises the first failure
                    # fsspec's async API: `_put_file` is the coroutine behind `put_file`
                    upload = self.fs._put_file(str(local), self._full(key), **multipart)
                    pending.add(asyncio.run_coroutine_threadsafe(upload, self.fs.loop))
                for future in pending:
                    future.result()
            finally:
                for future in pending:
                    future.cancel()

    def put_bytes(self, key: str, data: bytes) -> None:
        with self._errors():
            self.fs.pipe_file(self._full(key), data)

    def get_bytes(self, key: str) -> bytes | None:
        with self._errors():
            try:
                return self.fs.cat_file(self._full(key))
            except FileNotFoundError:
                return None

    def get_files(self, pairs: list[tuple[str, Path]]) -> list[tuple[int, str]]:
        """Download with up to S3_GET_BATCH in flight; returns each file's (size, sha256), taken
        from the bytes as they arrive: no second read of the files, no wait after the last byte."""
        from fsspec.asyn import sync

        async def every() -> list[tuple[int, str]]:
            gate = asyncio.Semaphore(S3_GET_BATCH)
            jobs = (self._get_hashed(gate, self._full(key), local) for key, local in pairs)
            results = await asyncio.gather(*jobs, return_exceptions=True)  # all end, then raise
            if failed := [r for r in results if isinstance(r, BaseException)]:
                raise failed[0]
            return [r for r in results if not isinstance(r, BaseException)]  # every one

        with self._errors():
            try:
                return sync(self.fs.loop, every)
            except FileNotFoundError as exc:
                raise CcrigError(
                    f"an object is missing from {self.url} ({_one_line(exc)}); "
                    "push the revision again"
                ) from None

    async def _get_hashed(self, gate: asyncio.Semaphore, path: str, local: Path) -> tuple[int, str]:
        """Once `gate` lets it, stream one object to `local`, hashing it; a dropped connection
        resumes at its offset (as s3fs's own `_get_file` does), up to RETRIES times."""
        from botocore.exceptions import ClientError
        from s3fs.core import S3_RETRYABLE_ERRORS
        from s3fs.errors import translate_boto_error

        async with gate:
            bucket, key, _ = self.fs.split_path(path)
            client = await self.fs.set_session()  # s3fs's own aiobotocore client, created once
            digest, size, failures = hashlib.sha256(), 0, 0
            with open(local, "wb") as f:
                while True:
                    extra = {"Range": f"bytes={size}-"} if size else {}
                    try:
                        resp = await client.get_object(Bucket=bucket, Key=key, **extra)
                    except ClientError as exc:
                        raise translate_boto_error(exc) from None
                    body = resp["Body"]
                    try:
                        while chunk := await body.read(CHUNK_BYTES):
                            digest.update(chunk)
                            f.write(chunk)
                            size += len(chunk)
                        return size, digest.hexdigest()
                    except S3_RETRYABLE_ERRORS:
                        failures += 1
                        if failures > RETRIES:
                            raise
                        await asyncio.sleep(min(1.7**failures * 0.1, 15))
                    finally:
                        body.close()


_CLIENTS: dict[str, object] = {}
_CLIENTS_LOCK = threading.Lock()


def _client(endpoint_url: str | None):  # -> s3fs.S3FileSystem, imported lazily
    """One s3fs client (~0.1 s to build) per endpoint and set of AWS credential variables, kept
    for the process, so repeated API calls (a training loop syncing runs) reuse it while a wrong
    secret is never masked by a client made with the right one."""
    import s3fs  # imported here: the CLI should start fast when no S3 URL is involved

    names = """AWS_ACCESS_KEY_ID AWS_SECRET_ACCESS_KEY AWS_SESSION_TOKEN AWS_PROFILE AWS_ENDPOINT_URL
        AWS_ENDPOINT_URL_S3 AWS_CONFIG_FILE AWS_SHARED_CREDENTIALS_FILE""".split()
    identity = json.dumps([endpoint_url, *(os.environ.get(n) for n in names)])
    cache_key = hashlib.sha256(identity.encode()).hexdigest()  # no secret kept in the clear
    with _CLIENTS_LOCK:
        if cache_key not in _CLIENTS:
            fs = _CLIENTS[cache_key] = s3fs.S3FileSystem(
                endpoint_url=endpoint_url,
                skip_instance_cache=True,  # fsspec's cache ignores credentials from the env
                config_kwargs={
                    "connect_timeout": CONNECT_TIMEOUT_S,
                    "read_timeout": READ_TIMEOUT_S,
                    "retries": {"max_attempts": RETRIES, "mode": "standard"},
                },
            )
            fs.retries = RETRIES
        return _CLIENTS[cache_key]


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


class Store(Protocol):
    """What every backend offers (keys and layout: the module docstring)."""

    url: str

    def check(self) -> None: ...
    def sizes(self, folder: str) -> dict[str, int]: ...
    def put_files(self, pairs: Iterable[tuple[Path, str]]) -> None: ...
    def put_bytes(self, key: str, data: bytes) -> None: ...
    def get_bytes(self, key: str) -> bytes | None: ...
    def get_files(self, pairs: list[tuple[str, Path]]) -> list[tuple[int, str]]: ...


def open_store(location: Location, endpoint_url: str | None = None) -> Store:
    """The store for an s3:// or file:// location (hf:// has its own module)."""
    if endpoint_url and location.scheme != "s3":
        raise CcrigError("--endpoint-url only applies to s3:// URLs")
    if location.scheme == "s3":
        return S3Store(location, endpoint_url)
    if location.scheme == "file":
        return LocalStore(location)
    raise CcrigError(f"{location.url} is not an object store URL")
