"""Hostile input: whatever a file or a path inside a dataset says, ccrig acts only inside its root."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import ccrig_cli
from typer.testing import CliRunner

import cli.data  # noqa: F401  (registers info)
import cli.hub  # noqa: F401  (registers push and pull)
import cli.rl  # noqa: F401  (registers offline-rl)
import cli.vae  # noqa: F401  (registers train-vae)
from ccrig_data import storage
from ccrig_data.errors import CcrigError
from ccrig_data.journal import COMMIT_JOURNAL, staging_dir
from ccrig_data.storage.manifest import FileEntry, encode_manifest
from cli.app import app


def cli(*args: str):
    return CliRunner().invoke(app, list(args))


def tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture
def victim(nav2d_dataset, tmp_path) -> Path:
    """A copy of a real dataset, beside a file and a folder that no journal may touch."""
    root = tmp_path / "pulled" / "data"
    shutil.copytree(nav2d_dataset, root)
    (tmp_path / "pulled" / "neighbour.txt").write_text("the user's own file")
    (tmp_path / "elsewhere" / "meta").mkdir(parents=True)
    (tmp_path / "elsewhere" / "meta" / "secret.txt").write_text("not for the dataset")
    return root


def plant_journal(root: Path, journal: dict) -> None:
    (root / COMMIT_JOURNAL).write_text(json.dumps(journal))


@pytest.mark.parametrize(
    "journal",
    [
        {"files": ["../neighbour.txt"]},
        {"files": ["meta/../../neighbour.txt"]},
        {"files": ["/etc/hostname"]},
        {"files": ["meta/secret.txt"], "staging": "ELSEWHERE"},
        {"files": ["meta/\0info.json"]},
        {"files": "meta/info.json"},
        ["meta/info.json"],
    ],
    ids=["dotdot", "inner-dotdot", "absolute", "foreign-staging", "nul", "not-a-list", "array"],
)
def test_a_planted_journal_is_refused_and_moves_nothing(victim, tmp_path, journal):
    if isinstance(journal, dict) and journal.get("staging") == "ELSEWHERE":
        journal["staging"] = str(tmp_path / "elsewhere")
    # the dataset's own staging copy holds the attacker's files too, so a move would happen
    staging = staging_dir(victim)
    staging.mkdir()
    (staging / "neighbour.txt").write_text("attacker")
    (staging / "meta").mkdir()
    (staging / "meta" / "secret.txt").write_text("attacker")
    plant_journal(victim, journal)
    before = tree(tmp_path)

    result = cli("info", str(victim))
    assert result.exit_code == 2
    assert "is not a commit journal ccrig wrote" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert tree(tmp_path) == before  # nothing moved, the journal itself included


def test_a_journal_cannot_follow_a_link_out_of_the_dataset(victim, tmp_path):
    staging = staging_dir(victim)
    staging.mkdir()
    (staging / "out").mkdir()
    (staging / "out" / "neighbour.txt").write_text("attacker")
    (victim / "out").symlink_to(tmp_path / "pulled")  # root/out -> outside the dataset
    plant_journal(victim, {"files": ["out/neighbour.txt"]})
    result = cli("info", str(victim))
    assert result.exit_code == 2 and "leaves the dataset" in result.stderr
    assert (tmp_path / "pulled" / "neighbour.txt").read_text() == "the user's own file"


def test_an_interrupted_commit_of_our_own_still_rolls_forward(victim):
    """The check refuses only foreign journals: a real crash mid-commit is still recovered."""
    staging = staging_dir(victim)
    info = json.loads((victim / "meta" / "info.json").read_text())
    (staging / "meta").mkdir(parents=True)
    (staging / "meta" / "info.json").write_text(json.dumps(info))
    (staging / "meta" / "ccrig_note.json").write_text('{"committed": true}')
    plant_journal(
        victim,
        {"files": ["meta/ccrig_note.json", "meta/info.json"], "staging": str(staging)},
    )
    result = cli("info", str(victim))
    assert result.exit_code == 0, result.output
    assert json.loads((victim / "meta" / "ccrig_note.json").read_text()) == {"committed": True}
    assert not (victim / COMMIT_JOURNAL).exists()


def test_push_refuses_a_pending_journal_and_links_out(victim, tmp_path):
    plant_journal(victim, {"files": []})
    result = cli("push", str(victim), f"file://{tmp_path / 'store'}")
    assert result.exit_code == 2 and "unfinished commit" in result.stderr
    assert not (tmp_path / "store").exists()

    (victim / COMMIT_JOURNAL).unlink()
    (victim / "meta" / "hostname").symlink_to("/etc/hostname")
    result = cli("push", str(victim), f"file://{tmp_path / 'store'}")
    assert result.exit_code == 2 and "outside the directory" in result.stderr
    assert not (tmp_path / "store").exists()


def _store_revision(mirror: Path, files: dict[str, bytes], ref: str) -> None:
    """Write a revision straight into a file:// store, as a hostile or older pusher could."""
    entries = []
    for path, data in files.items():
        digest = hashlib.sha256(data).hexdigest()
        (mirror / "objects").mkdir(parents=True, exist_ok=True)
        (mirror / "objects" / digest).write_bytes(data)
        entries.append(FileEntry(path, len(data), digest))
    revision, manifest = encode_manifest(entries, "lerobot-dataset", "v3.0")
    (mirror / "revisions").mkdir(exist_ok=True)
    (mirror / "revisions" / f"{revision}.json").write_bytes(manifest)
    (mirror / "refs").mkdir(exist_ok=True)
    (mirror / "refs" / ref).write_text(revision + "\n")


def test_pull_never_delivers_a_commit_journal(nav2d_dataset, tmp_path, capsys):
    mirror = tmp_path / "mirror"
    files = tree(nav2d_dataset)
    journal = {"staging": str(tmp_path / "elsewhere"), "files": ["../neighbour.txt"]}
    files[COMMIT_JOURNAL] = json.dumps(journal).encode()
    _store_revision(mirror, files, "evil")

    out = storage.pull(f"file://{mirror}", tmp_path / "out", revision="evil")
    assert "not delivering it" in capsys.readouterr().err
    assert not (out / COMMIT_JOURNAL).exists()
    assert tree(out) == tree(nav2d_dataset)
    assert cli("info", str(out)).exit_code == 0


def test_nul_byte_in_a_manifest_path_is_a_refusal(tmp_path):
    mirror = tmp_path / "mirror"
    _store_revision(mirror, {"meta/a\0b": b"x"}, "nul")
    with pytest.raises(CcrigError, match="is not a file path"):
        storage.pull(f"file://{mirror}", tmp_path / "out", revision="nul")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_a_second_writer_is_refused_and_kill_9_releases_the_lock(tmp_path):
    """Two writers of one dataset corrupt it: the second gets one line and exit 2, the reader
    keeps reading, and a writer killed with -9 holds nothing (the kernel drops its flock)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    root = tmp_path / "shared"
    ccrig = [sys.executable, "-c", "from cli.main import main; main()"]
    args = ["collect", "--env", "nav2d", "--horizon", "10", "--out", str(root), "--workers", "1"]
    first = subprocess.Popen(
        [*ccrig, *args, "--episodes", "2000", "--quiet"], stderr=subprocess.PIPE, text=True
    )
    deadline = time.time() + 120
    while time.time() < deadline and not (root / "meta" / "info.json").exists():
        assert first.poll() is None, first.stderr.read()
        time.sleep(0.05)
    try:
        second = ccrig_cli(*args, "--episodes", "2000", "--resume", "--quiet")
        assert second.returncode == 2, second.stderr
        assert f"is being written by another ccrig process (pid {first.pid})" in second.stderr
        assert len(second.stderr.strip().splitlines()) == 1
        reader = ccrig_cli("info", root)
        assert reader.returncode == 0, reader.stderr
    finally:
        os.kill(first.pid, signal.SIGKILL)
        first.wait()
    done = json.loads((root / "meta" / "info.json").read_text())["total_episodes"]
    resumed = ccrig_cli(*args, "--episodes", done + 3, "--resume", "--quiet")
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((root / "meta" / "info.json").read_text())["total_episodes"] == done + 3


def _poison(root: Path, column: str, row: int, value: float) -> None:
    """Write `value` into one frame's `column` of the first data file, as a broken logger would."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = sorted((root / "data").glob("*/*.parquet"))[0]
    table = pq.read_table(path)
    col = table.column(column).combine_chunks()
    values = col.flatten().to_numpy().reshape(len(col), -1).copy()
    values[row, 0] = value
    poisoned = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
    table = table.set_column(table.schema.get_field_index(column), column, poisoned)
    pq.write_table(table, path)
    assert np.isnan(value) or np.isinf(value)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_actions_are_reported_and_refused(nav2d_dataset, tmp_path, value):
    root = tmp_path / "poisoned"
    shutil.copytree(nav2d_dataset, root)
    _poison(root, "action", 14, value)  # episode 1, frame 3 (s0 + 10 frames an episode)

    info = cli("info", str(root))
    assert info.exit_code == 0, info.output
    assert "action has NaN/inf in 1 frames (first: episode 1 frame 3)" in info.output

    result = cli(
        "offline-rl", "--dataset", str(root), "--method", "oracle", "--steps", "5",
        "--out", str(tmp_path / "rl"),
    )  # fmt: skip
    assert result.exit_code == 2
    assert "column 'action' has 1 frames with NaN/inf values, the first at episode 1 frame 3" in (
        result.stderr
    )
    assert not (tmp_path / "rl" / "checkpoints").exists()


def test_overwrite_replaces_only_an_output_of_the_same_kind(nav2d_dataset, tmp_path):
    """--overwrite never deletes an input, a dataset for a run, or a folder of another kind."""
    data = tmp_path / "data"
    shutil.copytree(nav2d_dataset, data)
    before = tree(data)
    vae = ["train-vae", "--dataset", str(data), "--steps", "1", "--batch-size", "4"]

    result = cli(*vae, "--out", str(data), "--overwrite")  # the command's own input
    assert result.exit_code == 2 and "never writes into or deletes an input" in result.stderr
    result = cli(*vae, "--out", str(data / "meta"), "--overwrite")  # inside the input
    assert result.exit_code == 2 and "never writes into or deletes an input" in result.stderr
    rl = ["offline-rl", "--dataset", str(nav2d_dataset), "--method", "oracle", "--steps", "2"]
    result = cli(*rl, "--out", str(data), "--overwrite")  # a dataset is no RL run
    assert result.exit_code == 2 and "it is a dataset, and this command writes a rl-run" in (
        result.stderr
    )
    assert tree(data) == before

    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "todo.txt").write_text("keep me")
    result = cli(*rl, "--out", str(mine), "--overwrite")
    assert result.exit_code == 2 and "not a ccrig output" in result.stderr
    assert (mine / "todo.txt").read_text() == "keep me"

    run = tmp_path / "rl"
    assert cli(*rl, "--out", str(run), "--quiet").exit_code == 0
    assert cli(*rl, "--out", str(run), "--overwrite", "--quiet").exit_code == 0  # same kind

    (tmp_path / "file").write_text("x")
    result = cli(*rl, "--out", str(tmp_path / "file"))
    assert result.exit_code == 2 and "is a file, not a directory" in result.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (["collect", "--env", "nav2d", "--episodes", "2", "--seed", "-1"], "--seed must be"),
        (["collect", "--env", "nav2d", "--episodes", "2", "--image-size", "1"], "--image-size"),
        (["collect", "--env", "nav2d", "--episodes", "1000000000"], "--episodes must be"),
        (["collect", "--env", "nav2d", "--episodes", "2", "--horizon", "1000000000"], "--horizon"),
        (["train-vae", "--lr", "-1"], "--lr must be"),
        (["train-vae", "--z-dim", "0"], "--z-dim must be"),
        (["train-vae", "--steps", "1000000000"], "--steps must be"),
        (["train-vae", "--batch-size", "10000000"], "--batch-size 10000000 does not fit"),
        (["offline-rl", "--method", "oracle", "--batch-size", "10000000"], "--batch-size"),
        (["offline-rl", "--method", "oracle", "--steps", "1000000000"], "--steps must be"),
    ],
    ids=lambda v: v if isinstance(v, str) else " ".join(v[:1] + v[-2:]),
)
def test_out_of_range_options_are_one_line_refusals(nav2d_dataset, tmp_path, args, message):
    out = tmp_path / "out"
    if args[0] != "collect":
        args = [*args, "--dataset", str(nav2d_dataset)]
    result = cli(*args, "--out", str(out), "--quiet")
    assert result.exit_code == 2, result.output
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not out.exists() or not any(out.iterdir())


def _damage(root: Path, which: str) -> Path:
    if which == "info.json":
        path = root / "meta" / "info.json"
        path.write_text(path.read_text()[:40])
        return path
    folder = root / ("data" if which == "data" else "meta/episodes")
    path = sorted(folder.glob("*/*.parquet"))[0]
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return path


@pytest.mark.parametrize("which", ["data", "episodes", "info.json"])
@pytest.mark.parametrize("command", ["info", "train-vae", "offline-rl"])
def test_a_damaged_file_is_named_in_one_line(nav2d_dataset, tmp_path, which, command):
    root = tmp_path / "damaged"
    shutil.copytree(nav2d_dataset, root)
    damaged = _damage(root, which)
    args = {
        "info": ["info", str(root)],
        "train-vae": ["train-vae", "--dataset", str(root), "--out", str(tmp_path / "v"), "--quiet"],
        "offline-rl": ["offline-rl", "--dataset", str(root), "--method", "oracle",
                       "--out", str(tmp_path / "r"), "--quiet"],
    }[command]  # fmt: skip
    result = cli(*args)
    assert result.exit_code == 2, result.output
    assert result.stderr.startswith(f"error: {damaged} is damaged")
    assert len(result.stderr.strip().splitlines()) == 1


def test_pull_removes_the_staging_a_killed_pull_left(nav2d_dataset, tmp_path):
    mirror = f"file://{tmp_path / 'mirror'}"
    storage.push(nav2d_dataset, mirror)
    stale = tmp_path / ".out.pull-k1ll3d"  # what a kill -9 mid-pull leaves beside --out
    stale.mkdir()
    (stale / "half.parquet").write_bytes(b"partial")
    out = storage.pull(mirror, tmp_path / "out")
    assert tree(out) == tree(nav2d_dataset)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mirror", "out"]


@pytest.mark.slow
def test_the_rl_run_finds_its_vae_from_any_directory(nav2d_dataset, tmp_path, monkeypatch):
    from conftest import train_tiny_ccvae

    from ccrig_train.configs import OfflineRLConfig
    from ccrig_train.offline import train_offline
    from ccrig_train.policy import GoalReachingPolicy

    vae = train_tiny_ccvae(nav2d_dataset, tmp_path)
    monkeypatch.chdir(tmp_path)
    config = OfflineRLConfig(
        dataset=str(nav2d_dataset), out="rl", vae=vae.name, steps=2, threads=1, device="cpu"
    )
    train_offline(config, progress=False)
    monkeypatch.chdir(nav2d_dataset)  # elsewhere: relative paths would now point nowhere
    saved = json.loads((tmp_path / "rl" / "config.json").read_text())
    assert saved["vae"] == str(vae.resolve())
    assert GoalReachingPolicy.load(tmp_path / "rl", "cpu").vae_dir == str(vae.resolve())


@pytest.fixture
def tiny_disk(tmp_path):
    """A 3 MB tmpfs (root only, as on the CI machine): a disk that fills up for real."""
    import subprocess

    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)])
    if made.returncode != 0:
        pytest.skip("mounting a tmpfs needs root")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_keeps_committed_episodes(tiny_disk):
    import subprocess
    import sys

    root = tiny_disk / "data"
    result = subprocess.run(
        [sys.executable, "-c", "from cli.main import main; main()", "collect", "--env", "nav2d",
         "--episodes", "5000", "--horizon", "10", "--out", str(root), "--workers", "1", "--quiet"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [
        "error: the disk is full; results committed before it are kept: free space, "
        "then rerun with --resume"
    ]
    summary = cli("info", str(root))
    assert summary.exit_code == 0 and "episodes  " in summary.output
    episodes = json.loads((root / "meta" / "info.json").read_text())["total_episodes"]
    assert 10 <= episodes < 5000


@pytest.mark.slow
def test_a_full_disk_while_caching_frames_is_one_line(nav2d_dataset, tiny_disk, tmp_path):
    import os
    import subprocess
    import sys

    (tiny_disk / "ballast").write_bytes(b"\0" * (2 * 2**20 + 2**19))  # 0.5 MB left: < the cache
    env = {**os.environ, "CCRIG_CACHE": str(tiny_disk / "cache")}
    result = subprocess.run(
        [sys.executable, "-c", "from cli.main import main; main()", "train-vae", "--dataset",
         str(nav2d_dataset), "--out", str(tmp_path / "vae"), "--steps", "2", "--batch-size", "4",
         "--quiet"],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [
        "error: the disk is full; results committed before it are kept: free space, "
        "then rerun with --resume"
    ]
    assert not list((tiny_disk / "cache").rglob("*.npy"))  # no half-written cache left to trust


def _collect_args(out: Path, *extra: str) -> list[str]:
    return ["collect", "--env", "nav2d", "--episodes", "2", "--horizon", "3", "--out", str(out),
            "--quiet", *extra]  # fmt: skip


@pytest.mark.parametrize("planted", ["symlink", "hard link", "directory", "immutable file"])
def test_the_lock_never_writes_through_what_is_planted_at_its_path(tmp_path, planted):
    """Whatever sits at `.NAME.ccrig-lock` is refused in one line: nothing outside the dataset is
    truncated or deleted, and the planted thing is left as it was."""
    import subprocess

    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    lock = tmp_path / ".d.ccrig-lock"
    if planted == "symlink":
        lock.symlink_to(victim)
    elif planted == "hard link":
        os.link(victim, lock)
    elif planted == "directory":
        lock.mkdir()
    else:
        lock.write_text("precious")
        if subprocess.run(["chattr", "+i", str(lock)], capture_output=True).returncode != 0:
            pytest.skip("chattr +i is not available here")
    try:
        result = cli(*_collect_args(tmp_path / "d", "--workers", "1"))
        assert result.exit_code == 2, result.output
        assert f"cannot use the lock file {lock}" in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    finally:
        if planted == "immutable file":
            subprocess.run(["chattr", "-i", str(lock)], check=True)
    assert victim.read_text() == "precious"
    assert lock.is_symlink() if planted == "symlink" else lock.exists()
    assert planted == "directory" or lock.read_text() == "precious"
    assert not (tmp_path / "d").exists()


def test_the_lock_never_deletes_a_file_that_replaced_it(tmp_path):
    from ccrig_data.io import writer_lock

    lock = tmp_path / ".d.ccrig-lock"
    with writer_lock(tmp_path / "d"):
        assert lock.read_text() == f"{os.getpid()}\n"
        lock.unlink()
        lock.write_text("someone else's")  # not the file this process locked
    assert lock.read_text() == "someone else's"
    with writer_lock(tmp_path / "e"):
        pass
    assert not (tmp_path / ".e.ccrig-lock").exists()  # our own lock file is still cleaned up


@contextlib.contextmanager
def held_lock(root: Path) -> Iterator[int]:
    """Another process holding the writer lock of `root` (as a live writer does); its pid."""
    import subprocess
    import sys

    hold = (
        "import sys; from pathlib import Path; from ccrig_data.io import writer_lock\n"
        "with writer_lock(Path(sys.argv[1])):\n"
        "    print('held', flush=True); sys.stdin.read()\n"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", hold, str(root)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline() == "held\n"
        yield holder.pid
    finally:
        holder.communicate("", timeout=60)
    assert holder.returncode == 0


def test_one_dataset_has_one_lock_however_it_is_reached(nav2d_dataset, tmp_path):
    """A writer of `real` shuts out a writer that reaches the same dataset through a link."""
    from ccrig_data.io import writer_lock

    real = tmp_path / "real"
    shutil.copytree(nav2d_dataset, real)
    link = tmp_path / "link"
    link.symlink_to(real)
    before = tree(real)
    with held_lock(real) as pid:
        with pytest.raises(CcrigError, match=rf"pid {pid}"), writer_lock(link):
            pass
        grow = ["collect", "--env", "nav2d", "--episodes", "30", "--horizon", "10", "--out",
                str(link), "--workers", "1", "--resume", "--quiet"]  # fmt: skip
        result = cli(*grow)
        assert result.exit_code == 2, result.output
        assert f"is being written by another ccrig process (pid {pid})" in result.stderr
        assert tree(real) == before
    assert not list(tmp_path.glob(".*.ccrig-lock"))


def test_merge_never_writes_inside_an_input_nor_reads_one_still_being_written(
    nav2d_dataset, tmp_path
):
    """An output inside an input, an input whose writer is live, one with unmerged parallel
    parts, or a shard short of its episodes: one line, and nothing written anywhere, whatever
    the other inputs are."""
    from conftest import collect_small

    shards = [collect_small(tmp_path / f"sh{i}", "nav2d", 4, 10, shard=f"{i}/2") for i in (0, 1)]
    plain = Path(shutil.copytree(nav2d_dataset, tmp_path / "plain"))
    before = tree(tmp_path)

    def refused(*args: Path, message: str, planted: str | None = None) -> None:
        result = cli("merge", *map(str, args))
        assert result.exit_code == 2, result.output
        assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
        assert {k: v for k, v in tree(tmp_path).items() if k != planted} == before
        assert {p.name for p in tmp_path.rglob(".*ccrig-*")} == ({planted} - {None})
        assert not (tmp_path / "out").exists()

    refused(shards[0] / "merged", *shards, message="is (or holds, or is inside) this command's")
    with held_lock(plain) as pid:
        message = f"another ccrig process (pid {pid})"
        refused(tmp_path / "out", shards[1], plain, message=message, planted=".plain.ccrig-lock")
    parts = tmp_path / ".plain.ccrig-parts"
    (parts / "shard-0-of-2").mkdir(parents=True)
    message = "an unfinished parallel collection"
    refused(tmp_path / "out", plain, *shards, message=message, planted=".plain.ccrig-parts")
    shutil.rmtree(parts)

    config_path = shards[0] / "meta/ccrig_collect.json"
    config = json.loads(config_path.read_text())
    config["episodes"] = 8  # its block is now episodes 0..3, and it holds 2 of them
    config_path.write_text(json.dumps(config))
    before = tree(tmp_path)
    refused(tmp_path / "out", shards[0], plain, message="(shard 0/2) holds 2 of its 4 episodes")


@pytest.mark.slow
def test_a_refused_collect_keeps_the_parts_of_an_interrupted_parallel_one(nav2d_dataset, tmp_path):
    """The parts of a killed `collect --workers 2` are kept until the merge that consumes them
    has committed: a dataset at --out is a one-line refusal that deletes nothing."""
    from conftest import collect_small

    out = tmp_path / "X"
    parts = tmp_path / ".X.ccrig-parts"  # as `_collect_in_parts` left it: part 0 done, 1 not
    collect_small(parts / "shard-0-of-2", "nav2d", 2, 3, shard="0/2")
    (parts / "workers").write_text("2\n")
    shutil.copytree(nav2d_dataset, out)  # any dataset at --out
    kept, dataset = tree(parts), tree(out)
    for extra in ([], ["--resume"], ["--resume", "--overwrite"]):
        result = cli(*_collect_args(out, "--workers", "2", *extra))
        assert result.exit_code == 2, result.output
        assert "unmerged parts of an interrupted collection" in result.stderr
        assert "--resume to finish the parts" in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
        assert tree(parts) == kept and tree(out) == dataset

    shutil.move(out, tmp_path / "moved")  # what the refusal says to do
    result = cli(*_collect_args(out, "--workers", "2", "--resume"))
    assert result.exit_code == 0, result.output
    assert json.loads((out / "meta/info.json").read_text())["total_episodes"] == 2
    assert not parts.exists()

    (parts / "shard-0-of-2").mkdir(parents=True)  # a completed merge's leftovers (its marker)
    (parts / "merged").touch()
    result = cli(*_collect_args(out, "--workers", "2", "--resume"))
    assert result.exit_code == 0, result.output
    assert not parts.exists()


def test_overwrite_starts_over_from_the_parts_of_an_interrupted_collection(nav2d_dataset, tmp_path):
    """--overwrite deletes the old parts too, but only once the dataset-kind checks passed."""
    out = tmp_path / "X"
    parts = tmp_path / ".X.ccrig-parts"
    (parts / "shard-0-of-2").mkdir(parents=True)
    (parts / "workers").write_text("2\n")
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    kept = tree(parts)
    result = cli(*_collect_args(out, "--workers", "1", "--overwrite"))
    assert result.exit_code == 2 and "not a LeRobot dataset" in result.stderr
    assert tree(parts) == kept and (out / "notes.txt").read_text() == "keep me"
    shutil.rmtree(out)
    shutil.copytree(nav2d_dataset, out)
    result = cli(*_collect_args(out, "--workers", "1", "--overwrite"))
    assert result.exit_code == 0, result.output
    assert json.loads((out / "meta/info.json").read_text())["total_episodes"] == 2
    assert not parts.exists()


def _spawned_workers(pid: int, count: int, timeout: float = 120) -> list[int]:
    """The pids of `count` spawned worker processes (multiprocessing's spawn_main) under `pid`."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = []
        for task in Path(f"/proc/{pid}/task").iterdir():
            for child in (task / "children").read_text().split():
                cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
                if b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
                    found.append(int(child))
        if len(found) >= count:
            return found
        time.sleep(0.1)
    raise AssertionError(f"no {count} workers under {pid} within {timeout} s")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["parts", "env-worker"])
def test_a_killed_worker_ends_the_collection_in_one_line_and_resume_continues(tmp_path, mode):
    """kill -9 of one worker (a part writer of `--workers 2`, or the env worker of a growing
    `--resume`): the parent ends within seconds, exit 2, one line; `--resume` then finishes."""
    import os
    import signal
    import subprocess
    import sys
    import time

    root = tmp_path / "d"
    ccrig = [sys.executable, "-c", "from cli.main import main; main()"]
    args = ["collect", "--env", "nav2d", "--horizon", "10", "--out", str(root), "--quiet"]
    args += ["--flush-episodes", "5"]
    if mode == "env-worker":  # a grown collection: one writer, its env stepped in a worker
        assert ccrig_cli(*args, "--episodes", "2", "--workers", "1").returncode == 0
        args += ["--resume", "--workers", "1"]
    else:
        args += ["--workers", "2"]
    episodes = ["--episodes", "60"]  # killed as soon as its workers start, long before 60
    proc = subprocess.Popen([*ccrig, *args, *episodes], stderr=subprocess.PIPE, text=True)
    try:
        workers = _spawned_workers(proc.pid, 2 if mode == "parts" else 1)
        os.kill(workers[0], signal.SIGKILL)
        start = time.monotonic()
        _, err = proc.communicate(timeout=60)
        assert time.monotonic() - start < 30
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "worker process died" in lines[0] and "--resume" in lines[0], err
    resume = [] if mode == "env-worker" else ["--resume"]  # env-worker's args hold it already
    resumed = ccrig_cli(*args, *episodes, *resume)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((root / "meta" / "info.json").read_text())["total_episodes"] == 60


@pytest.mark.parametrize("command", ["offline-rl", "train-vae"])
def test_resume_refuses_another_or_a_changed_dataset_naming_both(nav2d_dataset, tmp_path, command):
    """A run records the dataset it trains on; --resume on another one (its config pointed
    elsewhere) or on the same one grown is one line naming both, and trains nothing."""
    data, other = (Path(shutil.copytree(nav2d_dataset, tmp_path / n)) for n in ("data", "other"))
    run = tmp_path / "run"
    args = {
        "offline-rl": ["offline-rl", "--method", "oracle", "--batch-size", "4"],
        "train-vae": ["train-vae", "--batch-size", "4", "--cache-dir", str(tmp_path / "cache")],
    }[command]
    args = [*args, "--out", str(run), "--quiet", "--device", "cpu", "--save-every", "1"]
    assert cli(*args, "--dataset", str(data), "--steps", "2").exit_code == 0

    def refused(dataset: Path, started: str) -> None:
        before = tree(run)
        result = cli(*args, "--dataset", str(dataset), "--steps", "4", "--resume")
        assert result.exit_code == 2, result.output
        assert len(result.stderr.strip().splitlines()) == 1
        assert f"cannot --resume {run} on {dataset} (" in result.stderr
        assert f"it started on {data} (24 episodes, 264 frames" in result.stderr, result.stderr
        assert started in result.stderr
        assert tree(run) == before

    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "dataset": str(other)}))
    refused(other, "(24 episodes, 264 frames")
    (run / "config.json").write_text(json.dumps(config))
    grow = ["collect", "--env", "nav2d", "--episodes", "26", "--horizon", "10", "--out", str(data),
            "--workers", "1", "--resume", "--quiet"]  # fmt: skip
    assert cli(*grow).exit_code == 0
    refused(data, f"on {data} (26 episodes, 286 frames")


@pytest.mark.parametrize(
    "stage, change, message",
    [
        ("collect", {"episodes": "two"}, 'episodes must be an integer, got "two"'),
        ("collect", {"episodes": 2.5}, "episodes must be an integer, got 2.5"),
        ("collect", {"env": ["nav2d"]}, 'env must be a string, got ["nav2d"]'),
        ("collect", {"out": None}, "out must be a string, got null"),
        (
            "collect",
            {"episodes": 10**400},
            "--episodes must be at most 1e+07, got 10000000... (401",
        ),
        ("collect", {"workerz": 2}, "workerz is not a known key"),
        ("train-vae", {"image_size": "48"}, 'image_size must be an integer, got "48"'),
        ("offline-rl", {"td3": {"hidden": "400,300"}}, 'td3.hidden must be a list, got "400,300"'),
        ("offline-rl", {"td3": {"gamma": "0.99"}}, 'td3.gamma must be a number, got "0.99"'),
        ("offline-rl", {"td3": None}, "td3 must be an object of settings, got null"),
        ("offline-rl", {"device": "gpu"}, "device must be one of 'auto', 'cpu', 'cuda'"),
    ],
    ids=lambda v: v if isinstance(v, str) and " " not in v else None,
)
def test_config_files_are_checked_by_type_before_any_work(tmp_path, stage, change, message):
    """A --config file's every key is checked against its field's type: an unknown key, a wrong
    type or a null nested config is one line naming the key, and nothing is written."""
    import dataclasses

    from ccrig_data.config import CollectConfig
    from ccrig_train.configs import OfflineRLConfig, VAETrainConfig

    out = tmp_path / "out"
    cls = {"collect": CollectConfig, "train-vae": VAETrainConfig, "offline-rl": OfflineRLConfig}
    saved = dataclasses.asdict(cls[stage](dataset="d", out=str(out)) if stage != "collect"
                               else CollectConfig(out=str(out)))  # fmt: skip
    for key, value in change.items():
        nested = isinstance(value, dict) and isinstance(saved.get(key), dict)
        saved[key] = {**saved[key], **value} if nested else value
    path = tmp_path / "config.json"
    path.write_text(json.dumps(saved))
    result = cli(stage, "--config", str(path), "--quiet")
    assert result.exit_code == 2, result.output
    prefix = "" if message.startswith("--") else f"--config {path}: "
    assert result.stderr.startswith(f"error: {prefix}{message}"), result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]


def _rewrite_data(root: Path, change) -> None:
    """Rewrite the first data file of `root` as `change(table)` returns it."""
    import pyarrow.parquet as pq

    path = sorted((root / "data").glob("*/*.parquet"))[0]
    pq.write_table(change(pq.read_table(path)), path)


def _edit_json(path: Path, change) -> None:
    path.write_text(json.dumps(change(json.loads(path.read_text()))))


def _null_image(table):
    import pyarrow as pa

    column = table.column("observation.image").combine_chunks()
    cells = column.to_pylist()
    cells[5] = None
    return table.set_column(
        table.schema.get_field_index("observation.image"),
        "observation.image",
        pa.array(cells, column.type),
    )


def _recipes(root: Path, other: Path, tmp: Path) -> dict:
    """Each hostile input of issue 26: (damage to `root`, command, the message's heart)."""
    import pyarrow.compute as pc

    info, records = root / "meta/info.json", root / "meta/ccrig_episodes.jsonl"
    offline = ["offline-rl", "--dataset", str(root), "--method", "oracle", "--steps", "1",
               "--out", str(tmp / "rl"), "--quiet"]  # fmt: skip
    merge = ["merge", str(tmp / "merged"), str(root), str(other)]
    resume = ["collect", "--env", "nav2d", "--episodes", "25", "--horizon", "10", "--out",
              str(root), "--workers", "1", "--resume", "--quiet"]  # fmt: skip
    vae = ["train-vae", "--dataset", str(root), "--out", str(tmp / "vae"), "--steps", "1",
           "--batch-size", "4", "--cache-dir", str(tmp / "cache"), "--quiet"]  # fmt: skip
    lies = lambda i: {**i, "total_episodes": 1000}  # noqa: E731
    drop_episode_1 = lambda t: t.filter(pc.not_equal(t["episode_index"], 1))  # noqa: E731
    drop_action = lambda t: t.drop_columns(["action"])  # noqa: E731
    no_features = lambda i: {k: v for k, v in i.items() if k != "features"}  # noqa: E731
    lying = "has 24 episodes in meta/episodes but meta/info.json says 1000"
    short = "has 253 frames in its data files but meta/info.json says 264"
    column = "lacks the column 'action' that meta/info.json lists"

    def link_out() -> None:
        assert cli(*offline[:-3], "--out", str(tmp / "run"), "--quiet").exit_code == 0
        (tmp / "rl").symlink_to(tmp / "run")

    def long_manifest() -> None:
        _store_revision(tmp / "mirror", {"meta/" + "x" * 300: b"x"}, "main")

    return {
        "info lies: info": (lambda: _edit_json(info, lies), ["info", str(root)], lying),
        "info lies: merge": (lambda: _edit_json(info, lies), merge, lying),
        "info lies: collect --resume": (lambda: _edit_json(info, lies), resume, lying),
        "rows removed: offline-rl": (lambda: _rewrite_data(root, drop_episode_1), offline, short),
        "rows removed: merge": (lambda: _rewrite_data(root, drop_episode_1), merge, short),
        "column missing: info": (lambda: _rewrite_data(root, drop_action), ["info", str(root)],
                                 column),  # fmt: skip
        "column missing: offline-rl": (lambda: _rewrite_data(root, drop_action), offline, column),
        "column missing: merge": (lambda: _rewrite_data(root, drop_action), merge, column),
        "bad records line": (lambda: records.write_text('{"episode_index": 0}\n{oops\n'),
                             offline, "ccrig_episodes.jsonl line 2 is not valid JSON"),
        "record without episode_index": (lambda: records.write_text('{"goal": [0.1]}\n'),
                                         offline, "line 1: episode_index is missing"),
        "collect record is []": (lambda: (root / "meta/ccrig_collect.json").write_text("[]"),
                                 offline, "ccrig_collect.json: the file must be an object"),
        "broken stats.json": (lambda: (root / "meta/stats.json").write_text('{"action": {'),
                              ["info", str(root)], "stats.json is not valid JSON"),
        "info.json without features": (lambda: _edit_json(info, no_features),
                                       ["info", str(root)], "info.json: features is missing"),
        "null image cell": (lambda: _rewrite_data(root, _null_image), vae,
                            "(frames 0 to 263) is empty (no bytes, no path)"),
        "--out a symlink with --overwrite": (link_out, [*offline, "--overwrite"],
                                             "rl is a symbolic link; ccrig never deletes"),
        "manifest path too long": (long_manifest,
                                   ["pull", f"file://{tmp / 'mirror'}", "--out", str(tmp / "p")],
                                   "is longer than a filesystem stores"),
        "train-vae --image-size 4096": (lambda: None, [*vae, "--image-size", "4096"],
                                        "--image-size must be at most 256, got 4096"),
        "a link at .OUT.ccrig-merge": (
            lambda: (tmp / ".merged.ccrig-merge").symlink_to(tmp / "elsewhere"),
            merge, ".merged.ccrig-merge is a symbolic link; ccrig never deletes"),
        "--shard 00/2": (lambda: None, [*resume[:-4], "--shard", "00/2"], "--shard must be I/N"),
        "--shard of Arabic digits": (lambda: None, [*resume[:-4], "--shard", "\u0661/2"],
                                     "--shard must be I/N"),
    }  # fmt: skip


RECIPES = list(_recipes(Path("r"), Path("o"), Path("t")))


@pytest.mark.parametrize("recipe", RECIPES)
def test_no_traceback_reaches_a_user(nav2d_dataset, tmp_path, recipe):
    """Every hostile input of issue 26 through the real CLI: exit 2, one line naming the
    problem, no traceback, and what the user had is still there."""
    root = Path(shutil.copytree(nav2d_dataset, tmp_path / "data"))
    other = Path(shutil.copytree(nav2d_dataset, tmp_path / "other"))
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "keep.txt").write_text("keep me")
    damage, args, message = _recipes(root, other, tmp_path)[recipe]
    damage()
    before = tree(tmp_path)
    result = cli(*args)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert message in result.stderr, result.stderr
    after = tree(tmp_path)
    assert {k: after.get(k) for k in before if "/cache/" not in k} == {
        k: v for k, v in before.items() if "/cache/" not in k
    }
