"""The commit journal: how a writer's new files reach the dataset, crash or no crash.

A writer (`DatasetAppender`) works in a staging copy beside the dataset (`staging_dir`), given
just the metadata lerobot's `resume` reads (`stage_metadata`). A commit lists the staging files
that are new or changed in `meta/ccrig_commit.json`, parquet payloads first and `meta/info.json`
last (`write_journal`), then moves them in (`recover`). After a crash the next open rolls the
commit forward from the journal, so at any moment the dataset directory is a finalized dataset
that lerobot opens.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from ccrig_data.errors import CcrigError
from ccrig_data.io import read_json, safe_join, write_json, writer_lock

COMMIT_JOURNAL = "meta/ccrig_commit.json"  # never pushed or pulled (ccrig_data.storage.manifest)


def staging_dir(root: Path) -> Path:
    """The dataset's own staging copy, beside it (a journal never names another)."""
    root = Path(root)
    return root.parent / f".{root.name}.ccrig-staging"


def stage_metadata(root: Path, staging: Path) -> None:
    """Give lerobot's `resume` what it reads, nothing more: copies of the small metadata files
    (lerobot rewrites info.json in place, so never a link) and a hard link of the newest
    episodes-metadata file (for the next episode's indices; lerobot never rewrites it).
    Data files stay out, so the cost of a commit does not grow with the dataset."""
    meta = root / "meta"
    (staging / "meta").mkdir(parents=True)
    for path in meta.iterdir():  # info.json, stats.json, tasks.parquet, ccrig's own records
        if path.is_file() and path.name != Path(COMMIT_JOURNAL).name:
            shutil.copy2(path, staging / "meta" / path.name)
    newest = sorted((meta / "episodes").glob("*/*.parquet"))[-1]
    target = staging / newest.relative_to(root)
    target.parent.mkdir(parents=True)
    try:
        os.link(newest, target)
    except OSError:
        shutil.copy2(newest, target)


def write_journal(root: Path, staging: Path) -> None:
    """List the staging files that are new or changed, in commit order, in the journal."""
    changed = []
    for dirpath, _, filenames in os.walk(staging):
        for name in filenames:
            rel = Path(dirpath, name).relative_to(staging)
            target = root / rel
            if not target.exists() or not os.path.samefile(staging / rel, target):
                changed.append(str(rel))
    # parquet payloads first, info.json (the episode count readers trust) last
    changed.sort(key=lambda r: (r == "meta/info.json", not r.startswith("data/"), r))
    write_json(root / COMMIT_JOURNAL, {"files": changed})


def recover(root: Path) -> None:
    """Finish a commit that a crash interrupted (roll forward from the staging copy).

    The journal arrives with anything that copies the dataset (push / pull, rsync, a download),
    so it is trusted for nothing: the staging directory is always this dataset's own, and every
    listed path must be a plain relative path inside both it and the root. Anything else is
    refused before a single file moves.
    """
    root = Path(root)
    journal_path = root / COMMIT_JOURNAL
    if not journal_path.is_file():
        return
    staging = staging_dir(root)
    _journal_moves(root, staging, journal_path)  # a foreign journal is refused before any lock
    with writer_lock(root, wait=True) as mine:
        if not mine or not journal_path.is_file():
            return  # a live writer is committing: it finishes its own commit; readers see info.json
        for src, dst in _journal_moves(root, staging, journal_path):
            if src.exists():
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
        journal_path.unlink()


def _journal_moves(root: Path, staging: Path, journal_path: Path) -> list[tuple[Path, Path]]:
    """The (staging file, dataset file) pairs a journal asks for, each checked; see `recover`."""

    def refuse(why: str) -> CcrigError:
        return CcrigError(
            f"{journal_path} is not a commit journal ccrig wrote ({why}); nothing was moved. "
            f"If this dataset came from elsewhere, delete that file and open the dataset again"
        )

    try:
        journal = read_json(journal_path)
    except (OSError, ValueError) as exc:
        raise refuse(f"unreadable: {exc}") from None
    if not isinstance(journal, dict) or not isinstance(journal.get("files"), list):
        raise refuse("no list of files")
    named = journal.get("staging")  # written by earlier versions; never used, only checked
    if named is not None and Path(str(named).replace("\0", "")).resolve() != staging.resolve():
        raise refuse(f"it names staging {str(named)!r}, not this dataset's {staging}")
    if staging.is_symlink():
        raise refuse(f"{staging} is a symbolic link")
    moves = []
    for rel in journal["files"]:
        bad = not isinstance(rel, str) or not rel or "\0" in rel or "\\" in rel
        if bad or Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise refuse(f"bad path {rel!r}")
        try:
            moves.append((safe_join(staging, rel), safe_join(root, rel)))
        except CcrigError:
            raise refuse(f"path {rel!r} leaves the dataset") from None
    return moves
