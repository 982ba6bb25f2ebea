"""The dataset handle: one `Dataset` per command, opened at its entry point and passed down.

Opening resolves the root (a directory, or a repo id in lerobot's cache), rolls an interrupted
commit forward (`journal.recover`), checks the version and files (`schema.check_version`) and
reads info.json; a stage reads columns, episode records and the fingerprint through the handle,
which reads each once. Beside it: lerobot's own view of the same dataset (`open_dataset`) and
the record of which dataset a training run trains on (`record_run_dataset`).

Reading needs pyarrow alone, so lerobot is imported only where it is used (`open_dataset`, a
repo id): its `lerobot.datasets` pulls in torchvision and torch's compiler, ~2 s of every
command that only reads (`info`, `train-vae`, `offline-rl`, `eval`).
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterable, Iterator
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ccrig_data.columns import read_columns, read_episode_records
from ccrig_data.config import CollectConfig, read_collect_config
from ccrig_data.errors import CcrigError
from ccrig_data.io import RESTORE_DATASET as _RESTORE
from ccrig_data.io import read_json, read_json_file, typed, write_json, writer_lock
from ccrig_data.journal import recover
from ccrig_data.schema import (
    IMAGE_KEY,
    MERGED_FROM,
    MergedFrom,
    check_version,
    is_lerobot_dataset,
)

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

INDEX_COLUMNS = ("episode_index", "frame_index")  # where a frame is, for messages


def resolve_root(path_or_repo_id: str | Path) -> Path:
    """A local dataset directory, or a repo id in lerobot's cache (`HF_LEROBOT_HOME`)."""
    candidate = Path(path_or_repo_id).expanduser()
    if is_lerobot_dataset(candidate):
        return candidate
    from lerobot.utils.constants import HF_LEROBOT_HOME

    cached = Path(HF_LEROBOT_HOME) / str(path_or_repo_id)
    if is_lerobot_dataset(cached):
        return cached
    raise CcrigError(
        f"no LeRobot dataset at {path_or_repo_id!r} (looked for meta/info.json there and in "
        f"{HF_LEROBOT_HOME}); pass a dataset directory, or `ccrig pull` it first"
    )


def repo_id_for(root: Path) -> str:
    return f"local/{Path(root).resolve().name}"


def open_dataset(path_or_repo_id: str | Path, **kwargs: Any) -> LeRobotDataset:
    """Open a v3.0 dataset for reading with lerobot, finishing an interrupted commit first."""
    import ccrig_data.lerobot_compat  # noqa: F401  (before lerobot: it quiets lerobot's import)

    # isort: split
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Dataset.open(path_or_repo_id).root
    return LeRobotDataset(repo_id_for(root), root=root, **kwargs)


def dataset_fingerprint(root: Path) -> str:
    """A short hash of info.json and the names, sizes and mtimes of the data and video files:
    appending episodes rewrites info.json and adds or grows files, so the cache is invalidated."""
    root = Path(root)
    h = hashlib.sha256((root / "meta" / "info.json").read_bytes())
    files = sorted(p for sub in ("data", "videos") for p in (root / sub).rglob("*") if p.is_file())
    for path in files:
        st = path.stat()
        h.update(f"{path.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


class Dataset:
    """One dataset as every stage sees it, opened once per command (`Dataset.open`).

    Opening resolves the root (a directory, or a repo id in lerobot's cache), rolls an
    interrupted commit forward, checks the version and files and reads info.json; columns,
    episode records and the fingerprint (the key of frame and latent caches) are read on first
    use and kept. It is os.PathLike. A handle describes the dataset as it was opened: a command
    that appends to it (finetune) opens it with `open_locked` and reads it before appending.
    """

    def __init__(self, root: Path, info: dict) -> None:
        self.root, self.info = Path(root), info
        self.locked = False  # inside `open_locked`: this process alone writes the dataset
        self._columns: dict[str, np.ndarray] = {}

    @classmethod
    def open(cls, dataset: Dataset | str | Path) -> Dataset:
        """The handle of `dataset` (a directory or a repo id); a handle is returned as it is, so
        a stage given one never opens the dataset again."""
        if isinstance(dataset, Dataset):
            return dataset
        root = resolve_root(dataset)
        recover(root)
        return cls(root, check_version(root))

    @classmethod
    @contextlib.contextmanager
    def open_locked(cls, dataset: str | Path) -> Iterator[Dataset]:
        """`open` holding the dataset's one-writer lock until the block ends: no other process
        writes it meanwhile, so a `DatasetAppender` given this handle appends without checking
        the dataset again (finetune)."""
        root = resolve_root(dataset)
        with writer_lock(root):  # before opening: a concurrent collect or finetune is refused
            ds = cls.open(root)
            ds.locked = True
            try:
                yield ds
            finally:
                ds.locked = False

    def __fspath__(self) -> str:
        return str(self.root)

    __str__ = __fspath__

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @cached_property
    def collection(self) -> CollectConfig | None:
        """What `ccrig collect` recorded (meta/ccrig_collect.json), None for other datasets."""
        return read_collect_config(self.root)

    @property
    def horizon(self) -> int | None:
        """The steps per episode of the collection (collect records it; the merge of shards of
        one collection too, and a merge of collections that share one), else None."""
        if self.collection is not None:
            return self.collection.horizon
        path = self.root / MERGED_FROM
        raw = read_json_file(path, _RESTORE) if path.is_file() else []
        sources = typed(list[MergedFrom], raw, str(path), _RESTORE, extra=True)
        horizons = {s.collect.horizon if s.collect else None for s in sources}
        return horizons.pop() if len(horizons) == 1 else None

    @property
    def image_size(self) -> int | None:
        """The (square) observation image size, which envs render at for its policies."""
        shape = self.features.get(IMAGE_KEY, {}).get("shape")
        return int(shape[0]) if shape else None

    def columns(self, names: Iterable[str]) -> dict[str, np.ndarray]:
        """Non-image columns of every frame, in dataset order (read once, then kept)."""
        names = list(names)
        missing = [n for n in names if n not in self._columns]
        if missing:
            self._columns.update(read_columns(self.root, missing))
        return {n: self._columns[n] for n in names}

    def checked_columns(self, names: Iterable[str]) -> dict[str, np.ndarray]:
        """`columns`, refusing NaN / inf before they reach training (they poison every weight)."""
        cols = self.columns(names)
        for name, where in self.non_finite(names).items():
            raise CcrigError(
                f"{self.root}: column {name!r} has {where['count']} frames with NaN/inf values, "
                f"the first at episode {where['first_episode']} frame {where['first_frame']}; "
                "repair or drop those episodes (`ccrig info` lists every such column)"
            )
        return cols

    def non_finite(self, names: Iterable[str]) -> dict[str, dict[str, int]]:
        """Per float column of `names` with NaN / inf values: how many frames, and the first
        one's place (`ccrig info` lists them, `checked_columns` refuses them)."""
        cols = self.columns(names)
        floats = {name: v for name, v in cols.items() if np.issubdtype(v.dtype, np.floating)}
        bad_rows = {n: ~np.isfinite(v.reshape(len(v), -1)).all(axis=1) for n, v in floats.items()}
        bad_rows = {name: bad for name, bad in bad_rows.items() if bad.any()}
        if not bad_rows:
            return {}
        index = self.columns(INDEX_COLUMNS)
        out = {}
        for name, bad in bad_rows.items():
            first = int(np.argmax(bad))
            episode, frame = (int(index[c][first]) for c in INDEX_COLUMNS)
            out[name] = {"count": int(bad.sum()), "first_episode": episode, "first_frame": frame}
        return out

    @cached_property
    def records(self) -> dict[int, dict]:
        return read_episode_records(self.root)

    @cached_property
    def fingerprint(self) -> str:
        return dataset_fingerprint(self.root)

    @property
    def identity(self) -> dict[str, Any]:
        """Which dataset this is, and in what state: its real path, size and fingerprint."""
        return {
            "dataset": str(self.root.resolve()),
            "episodes": self.info["total_episodes"],
            "frames": self.info["total_frames"],
            "fingerprint": self.fingerprint,
        }


RUN_DATASET = "dataset.json"  # in a run directory: the `Dataset.identity` it trains on


def check_run_dataset(run_dir: Path, ds: Dataset, resume: bool) -> None:
    """A run trains on one dataset, unchanged (`record_run_dataset`): --resume refuses another or
    a changed one (a grown one would move episodes into the held-out split), naming both. A run
    from before the record resumes unchecked, and is recorded from then on."""
    path = Path(run_dir) / RUN_DATASET
    if not (resume and path.is_file()):
        return
    started, mine = read_json(path), ds.identity
    if started != mine:

        def name(d: dict) -> str:
            return (
                f"{d.get('dataset')} ({d.get('episodes')} episodes, {d.get('frames')} frames, "
                f"fingerprint {d.get('fingerprint')})"
            )

        raise CcrigError(
            f"cannot --resume {run_dir} on {name(mine)}: it started on {name(started)}; "
            "resume on that dataset as it was, or start a new run (another --out)"
        )


def record_run_dataset(run_dir: Path, ds: Dataset) -> None:
    """Record beside a run's config.json which dataset it trains on (`check_run_dataset`)."""
    write_json(Path(run_dir) / RUN_DATASET, ds.identity)
