"""Hostile input: whatever a file or a path inside a dataset says, ccrig acts only inside its root."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

import cli.data  # noqa: F401  (registers info)
import cli.hub  # noqa: F401  (registers push and pull)
from ccrig_data import storage
from ccrig_data.dataset import COMMIT_JOURNAL, _staging_dir
from ccrig_data.errors import CcrigError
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
    staging = _staging_dir(victim)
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
    staging = _staging_dir(victim)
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
    staging = _staging_dir(victim)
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
