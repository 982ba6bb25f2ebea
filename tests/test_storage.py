"""`ccrig push` / `ccrig pull` against a real SeaweedFS S3 server on 127.0.0.1 (and file://)."""

from __future__ import annotations

import hashlib
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from seaweed import SeaweedServer, port_free
from typer.testing import CliRunner

import cli.hub  # noqa: F401  (registers push and pull)
from ccrig_data import storage
from ccrig_data.errors import CcrigError
from ccrig_data.storage.manifest import FileEntry, encode_manifest
from cli.app import app

CLI = [sys.executable, "-c", "from cli.app import app; import cli.hub; app()"]
REPO_ID = "ccrig/storage-test"


@pytest.fixture(scope="module")
def server():
    with SeaweedServer() as s:
        yield s


@pytest.fixture
def s3(server, monkeypatch):
    """The server's credentials and endpoint in the standard AWS variables; a fresh prefix."""
    for key, value in server.env().items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    prefix = f"t-{uuid.uuid4().hex[:8]}"
    return server, f"s3://{server.bucket}/{prefix}", f"{server.bucket}/{prefix}"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """A small real LeRobot v3 dataset: 2 episodes of 48x48 images, state and action."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("ds") / "dataset"
    features = {
        "observation.image": {
            "dtype": "image",
            "shape": (48, 48, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create(REPO_ID, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(2):
        for _ in range(5):
            ds.add_frame(
                {
                    "observation.image": rng.integers(0, 256, (48, 48, 3), dtype=np.uint8),
                    "observation.state": rng.random(4, dtype=np.float32),
                    "action": rng.random(2, dtype=np.float32),
                    "task": "random interaction",
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


def make_run(root: Path, files: int = 4, size: int = 2000) -> Path:
    root.mkdir(parents=True)
    (root / "config.json").write_text(json.dumps({"lr": 3e-4}))
    (root / "ckpt").mkdir()
    for i in range(files):
        (root / "ckpt" / f"part{i}.bin").write_bytes(os.urandom(size))
    return root


def tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def cli(*args: str):
    return CliRunner().invoke(app, list(args))


def test_dataset_round_trip_opens_in_lerobot(s3, dataset, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    server, url, key = s3
    revision = storage.push(dataset, url).revision
    fs = server.filesystem()
    info = json.loads((dataset / "meta" / "info.json").read_text())
    for ref in ("main", info["codebase_version"]):
        assert fs.cat(f"{key}/refs/{ref}").decode().strip() == revision
    manifest = json.loads(fs.cat(f"{key}/revisions/{revision}.json"))
    assert hashlib.sha256(fs.cat(f"{key}/revisions/{revision}.json")).hexdigest() == revision
    assert manifest["source_kind"] == "lerobot-dataset"
    assert {f["path"] for f in manifest["files"]} == set(tree(dataset))

    out = storage.pull(url, tmp_path / "pulled")
    assert tree(out) == tree(dataset)
    pulled = LeRobotDataset(REPO_ID, root=out)
    original = LeRobotDataset(REPO_ID, root=dataset)
    assert pulled.num_episodes == 2 and len(pulled) == 10
    for name in ("observation.image", "observation.state", "action"):
        assert (pulled[7][name] == original[7][name]).all()


def test_run_dir_revisions_and_tags(s3, tmp_path):
    _, url, _ = s3
    run = make_run(tmp_path / "run")
    first = storage.push_revision(run, url, tag="first")
    assert (first.uploaded, first.skipped, first.refs) == (5, 0, ("main", "first"))
    (run / "ckpt" / "part0.bin").write_bytes(b"new weights")
    second = storage.push_revision(run, url, tag="second")
    assert (second.uploaded, second.skipped) == (1, 4)  # unchanged files are not sent again
    assert second.revision != first.revision

    latest = storage.pull(url, tmp_path / "latest")
    assert (latest / "ckpt" / "part0.bin").read_bytes() == b"new weights"
    by_tag = storage.pull(url, tmp_path / "by-tag", revision="first")
    by_id = storage.pull(url, tmp_path / "by-id", revision=first.revision)
    assert tree(by_tag) == tree(by_id) != tree(latest)
    assert (by_tag / "ckpt" / "part0.bin").read_bytes() != b"new weights"

    result = cli("pull", url, "--out", str(tmp_path / "nope"), "--revision", "no-such-tag")
    assert result.exit_code == 2
    assert (
        "no revision or tag 'no-such-tag'" in result.stderr
        and "first, main, second" in result.stderr
    )
    assert not (tmp_path / "nope").exists()


def _wait_for_line(proc: subprocess.Popen, needle: str, timeout: float) -> str:
    seen = ""
    deadline = time.monotonic() + timeout
    while needle not in seen:
        left = deadline - time.monotonic()
        if left <= 0 or proc.poll() is not None:
            raise AssertionError(f"push never paused; stderr so far: {seen!r}")
        ready, _, _ = select.select([proc.stderr], [], [], left)
        if ready:
            seen += proc.stderr.readline().decode()
    return seen


# `ccrig push` whose store stops after 3 objects and waits there, so the test can kill -9 it with
# part of the objects stored (the upload path itself is the real one).
PAUSING_PUSH = """
import itertools, sys, time
from ccrig_data.storage import backends
real = backends.S3Store.put_files
def put_three_then_wait(self, pairs):
    real(self, itertools.islice(pairs, 3))
    print("pausing", file=sys.stderr, flush=True)
    time.sleep(3600)
backends.S3Store.put_files = put_three_then_wait
sys.argv[0] = "ccrig"
from cli.main import main
main()
"""


def test_interrupted_push_is_invisible_and_resumes(s3, tmp_path):
    server, url, key = s3
    run = make_run(tmp_path / "run", files=15)  # 16 objects with config.json
    fs = server.filesystem()
    proc = subprocess.Popen(
        [sys.executable, "-c", PAUSING_PUSH, "push", str(run), url], stderr=subprocess.PIPE
    )
    try:
        _wait_for_line(proc, "pausing", timeout=60)
        time.sleep(0.3)  # let uploads already in flight land, as they would on a real kill
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL

    stored = fs.ls(f"{key}/objects", refresh=True)
    assert 3 <= len(stored) < 16
    assert not fs.exists(f"{key}/revisions") and not fs.exists(f"{key}/refs")
    result = cli("pull", url, "--out", str(tmp_path / "out"))
    assert result.exit_code == 2 and "no revision or tag 'main'" in result.stderr

    resumed = storage.push_revision(run, url)
    assert (resumed.skipped, resumed.uploaded) == (len(stored), 16 - len(stored))
    assert tree(storage.pull(url, tmp_path / "out")) == tree(run)


def test_corrupted_object_is_detected_and_nothing_lands(s3, tmp_path):
    server, url, key = s3
    run = make_run(tmp_path / "run")
    storage.push(run, url)
    victim = hashlib.sha256((run / "ckpt" / "part2.bin").read_bytes()).hexdigest()
    server.filesystem().pipe(f"{key}/objects/{victim}", os.urandom(2000))

    (tmp_path / "dest").mkdir()
    result = cli("pull", url, "--out", str(tmp_path / "dest" / "run"))
    assert result.exit_code == 2
    assert result.stderr.startswith("error: ckpt/part2.bin: downloaded content does not match")
    assert result.stderr.count("\n") == 1 and "ccrig push --verify" in result.stderr
    assert list((tmp_path / "dest").iterdir()) == []

    again = storage.push_revision(run, url)  # sizes match: a plain push cannot see the damage
    assert again.uploaded == 0
    repaired = storage.push_revision(run, url, verify=True)
    assert (repaired.uploaded, repaired.skipped) == (1, again.skipped - 1)
    assert tree(storage.pull(url, tmp_path / "dest" / "run")) == tree(run)


def test_wrong_secret_is_refused_in_one_line(s3, tmp_path, monkeypatch):
    _, url, _ = s3
    run = make_run(tmp_path / "run")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "definitely-wrong-secret")
    for args in (("push", str(run), url), ("pull", url, "--out", str(tmp_path / "out"))):
        result = cli(*args)
        assert result.exit_code == 2
        assert result.stderr.startswith("error: access to s3://") and "denied" in result.stderr
        assert result.stderr.count("\n") == 1 and "definitely-wrong-secret" not in result.output
    assert not (tmp_path / "out").exists() and leftovers(tmp_path) == []


def test_missing_bucket_unreachable_endpoint_and_bad_scheme(s3, tmp_path):
    server, _, _ = s3
    out = tmp_path / "out"
    result = cli("pull", "s3://no-such-bucket/x", "--out", str(out))
    assert result.exit_code == 2 and "bucket 'no-such-bucket' does not exist" in result.stderr

    port = next(p for p in range(41000, 42000) if port_free(p))
    start = time.monotonic()
    dead = f"http://127.0.0.1:{port}"
    result = cli("pull", f"s3://{server.bucket}/x", "--out", str(out), "--endpoint-url", dead)
    assert result.exit_code == 2 and f"cannot reach S3 endpoint {dead}" in result.stderr
    assert time.monotonic() - start < 20

    result = cli("push", str(make_run(tmp_path / "run")), "gs://bucket/x")
    assert result.exit_code == 2 and "unsupported URL 'gs://bucket/x'" in result.stderr
    assert not out.exists() and leftovers(tmp_path) == []


def test_manifest_path_escape_is_refused(s3, tmp_path):
    server, url, key = s3
    payload = b"should never be written"
    digest = hashlib.sha256(payload).hexdigest()
    revision, manifest = encode_manifest(
        [FileEntry("../escaped.txt", len(payload), digest)], "directory", None
    )
    fs = server.filesystem()
    fs.pipe(f"{key}/objects/{digest}", payload)
    fs.pipe(f"{key}/revisions/{revision}.json", manifest)
    fs.pipe(f"{key}/refs/evil", (revision + "\n").encode())

    (tmp_path / "dest").mkdir()
    with pytest.raises(CcrigError, match="escapes"):
        storage.pull(url, tmp_path / "dest" / "out", revision="evil")
    assert list((tmp_path / "dest").iterdir()) == []
    assert not (tmp_path / "escaped.txt").exists()


def test_a_revision_with_no_files_is_refused_and_writes_nothing(tmp_path):
    """ccrig's push refuses an empty folder; a store another tool wrote may still list none."""
    store = tmp_path / "store"
    revision, manifest = encode_manifest([], "directory", None)
    (store / "revisions").mkdir(parents=True)
    (store / "refs").mkdir()
    (store / "revisions" / f"{revision}.json").write_bytes(manifest)
    (store / "refs" / "main").write_text(revision + "\n")
    result = cli("pull", f"file://{store}", "--out", str(tmp_path / "out"))
    assert result.exit_code == 2 and "lists no files; nothing was pulled" in result.stderr
    assert not (tmp_path / "out").exists() and leftovers(tmp_path) == []


def test_non_empty_destination_needs_overwrite(s3, tmp_path):
    _, url, _ = s3
    run = make_run(tmp_path / "run")
    storage.push(run, url)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    result = cli("pull", url, "--out", str(out))
    assert result.exit_code == 2 and "pass --overwrite" in result.stderr
    assert tree(out) == {"keep.txt": b"mine"}

    result = cli("pull", url, "--out", str(out), "--overwrite")  # not a dataset or a run
    assert result.exit_code == 2 and "neither a dataset nor a ccrig run" in result.stderr
    assert tree(out) == {"keep.txt": b"mine"}

    pulled = storage.pull(url, tmp_path / "pulled")
    (pulled / "ckpt" / "part0.bin").write_bytes(b"changed since")
    result = cli("pull", url, "--out", str(pulled), "--overwrite")  # an earlier pulled run
    assert result.exit_code == 0, result.output
    assert tree(pulled) == tree(run) and leftovers(tmp_path) == []


def test_file_url_round_trip(dataset, tmp_path):
    mirror = tmp_path / "mirror"
    url = f"file://{mirror}"
    result = cli("push", str(dataset), url, "--tag", "release-1")
    assert result.exit_code == 0, result.output
    revision = (mirror / "refs" / "release-1").read_text().strip()
    assert (mirror / "refs" / "main").read_text().strip() == revision
    assert (mirror / "revisions" / f"{revision}.json").is_file()
    for obj in (mirror / "objects").iterdir():
        assert hashlib.sha256(obj.read_bytes()).hexdigest() == obj.name

    out = storage.pull(url, tmp_path / "out", revision="release-1")
    assert tree(out) == tree(dataset)


def test_pulled_folders_get_the_users_mode_not_a_private_one(dataset, tmp_path):
    url = f"file://{tmp_path / 'mirror'}"
    assert cli("push", str(dataset), url).exit_code == 0
    out = storage.pull(url, tmp_path / "out")
    (tmp_path / "plain").mkdir()  # what the user's umask gives any new folder
    want = (tmp_path / "plain").stat().st_mode & 0o777
    assert {p.stat().st_mode & 0o777 for p in [out, *out.rglob("*")] if p.is_dir()} == {want}


def test_a_file_store_inside_the_folder_or_holding_it_is_refused(dataset, tmp_path):
    data = Path(shutil.copytree(dataset, tmp_path / "data"))
    before = tree(data)
    inside = cli("push", str(data), f"file://{data / 'store'}")
    assert inside.exit_code == 2 and inside.output.count("\n") == 1
    assert "is inside the pushed folder" in inside.output and tree(data) == before
    holder = Path(shutil.copytree(dataset, tmp_path / "holder"))  # a dataset holding a store
    mirror = holder / "store"
    assert cli("push", str(data), f"file://{mirror}").exit_code == 0
    kept = tree(holder)
    for out, says in ((holder, "is inside the destination"), (mirror / "copy", "inside the store")):
        refused = cli("pull", f"file://{mirror}", "--out", str(out), "--overwrite")
        assert refused.exit_code == 2 and says in refused.output, refused.output
        assert tree(holder) == kept


class FakeHub:
    """Stands in for `HfApi` + `snapshot_download` (no live Hub is reachable from here)."""

    def __init__(self) -> None:
        self.commits: list[dict[str, bytes]] = []
        self.tags: dict[str, str] = {}

    def create_repo(self, repo_id, repo_type, exist_ok):
        assert (repo_id, repo_type, exist_ok) == (REPO_ID, "dataset", True)

    def list_repo_files(self, repo_id, repo_type):
        return sorted(self.commits[-1]) if self.commits else []

    def create_commit(self, repo_id, operations, commit_message, repo_type):
        files = dict(self.commits[-1]) if self.commits else {}
        for op in operations:
            if hasattr(op, "path_or_fileobj"):
                src = op.path_or_fileobj
                files[op.path_in_repo] = src if isinstance(src, bytes) else Path(src).read_bytes()
            else:
                files.pop(op.path_in_repo)
        self.commits.append(files)
        return type("CommitInfo", (), {"oid": f"{len(self.commits):040x}"})()

    def delete_tag(self, repo_id, tag, repo_type):
        self.tags.pop(tag, None)

    def create_tag(self, repo_id, tag, revision, repo_type):
        self.tags[tag] = revision

    def snapshot_download(self, repo_id, repo_type, revision, local_dir):
        oid = self.tags.get(revision, revision)
        files = self.commits[-1 if oid == "main" else int(oid, 16) - 1]
        for path, data in files.items():
            (Path(local_dir) / path).parent.mkdir(parents=True, exist_ok=True)
            (Path(local_dir) / path).write_bytes(data)


def test_hf_path_shares_manifest_and_verification(dataset, tmp_path, monkeypatch):
    import huggingface_hub

    hub = FakeHub()
    monkeypatch.setattr(huggingface_hub, "HfApi", lambda: hub)
    monkeypatch.setattr(huggingface_hub, "snapshot_download", hub.snapshot_download)
    url = f"hf://datasets/{REPO_ID}"
    commit = storage.push(dataset, url, tag="first").revision
    version = json.loads((dataset / "meta" / "info.json").read_text())["codebase_version"]
    assert hub.tags == {version: commit, "first": commit}
    assert ".ccrig/manifest.json" in hub.commits[-1]
    assert tree(storage.pull(url, tmp_path / "out", revision=version)) == tree(dataset)

    parquet = next(p for p in hub.commits[-1] if p.endswith(".parquet"))
    hub.commits[-1][parquet] = b"not parquet"
    with pytest.raises(CcrigError, match=f"{parquet}: downloaded content does not match"):
        storage.pull(url, tmp_path / "bad")
    assert not (tmp_path / "bad").exists() and leftovers(tmp_path) == []
