"""LeRobot v3.0 datasets: the feature schema, crash-safe appending, opening and bulk column reads.

Appending goes through lerobot's `LeRobotDataset`, never into the user's dataset directly:
lerobot keeps parquet writers open until `finalize()`, so a kill -9 would leave footer-less
files that make the whole dataset unreadable. `DatasetAppender` writes into a staging copy
beside the dataset (just the metadata lerobot's `resume` reads), finalizes it every few episodes
and commits: the new files move into the dataset, `meta/info.json` last, under a journal
(`meta/ccrig_commit.json`) that `recover()` rolls forward after a crash. At any moment the
dataset directory is a finalized dataset that lerobot opens.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ccrig_data.errors import CcrigError
from ccrig_data.io import (
    RESTORE_DATASET,
    read_json,
    read_json_file,
    safe_join,
    typed,
    write_json,
    writer_lock,
)
from ccrig_data.lerobot_compat import image_write_failures_named, lerobot_speedups
from ccrig_data.storage.manifest import PENDING_JOURNAL

if TYPE_CHECKING:
    from ccrig_data.config import CollectConfig

# after ccrig_data.lerobot_compat, which quiets lerobot's import
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

import datasets  # noqa: E402

datasets.disable_progress_bars()

FPS = 10  # a new dataset's fps when its writer is given none (an env's own: `env_fps`)
IMAGE_KEY = "observation.image"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
CONTEXT_PREFIX = "context."
# True on an episode's context frame: the scene at its task start before collection moved it to
# a random start. It is the episode's s0 and never part of a transition (docs: datasets/README.md).
CONTEXT_FRAME_KEY = "context_frame"
RANDOM_TASK = "random interaction"
POLICY_TASK = "policy rollout"
CODEBASE_VERSION = "v3.0"
COMMIT_JOURNAL = PENDING_JOURNAL  # ccrig_data.storage.manifest: never pushed or pulled
EPISODE_RECORDS = "meta/ccrig_episodes.jsonl"


def _feature(dtype: str, shape: tuple, names: list[str] | None = None) -> dict:
    return {"dtype": dtype, "shape": shape, "names": names}


def dataset_features(env: Any) -> dict[str, dict]:
    """The LeRobot feature schema of a ccrig goal env's random-interaction data, after checking
    what the schema rests on: `info["context"]` holds exactly `context_names` (no context: no
    `info["context"]`, or an empty one) and `info` has every metric of `metric_names`, each a
    number or a bool."""
    h, w, c = env.observation_space["image"].shape
    actions = env.action_space.shape
    features = {
        IMAGE_KEY: _feature("image", (h, w, c), ["height", "width", "channels"]),
        STATE_KEY: _feature("float32", env.observation_space["state"].shape, list(env.state_names)),
        ACTION_KEY: _feature("float32", actions, [f"a{i}" for i in range(actions[0])]),
        CONTEXT_FRAME_KEY: _feature("bool", (1,)),
    }
    _, info = env.reset(seed=0)
    context = info.get("context") or {}
    if sorted(context) != sorted(env.context_names):
        raise CcrigError(
            f"the env's info['context'] holds {sorted(context)} but its context_names are "
            f"{sorted(env.context_names)}; they must name the same descriptors "
            "(ccrig_data/envs/protocol.py)"
        )
    bad = [
        m
        for m in env.metric_names
        if not isinstance(info.get(m), int | float | bool | np.number | np.bool_)
    ]
    if bad:
        raise CcrigError(
            f"the env's info lacks the metrics {bad} of its metric_names (each a float or a "
            "bool, from reset and step); see ccrig_data/envs/protocol.py"
        )
    for name in env.context_names:
        value = np.asarray(context[name], dtype=np.float32)
        features[CONTEXT_PREFIX + name] = _feature("float32", value.shape)
    return features


def is_lerobot_dataset(root: Path) -> bool:
    return (Path(root) / "meta" / "info.json").is_file()


_RESTORE = RESTORE_DATASET


@dataclass
class _Feature:
    """A feature of info.json as ccrig reads it (lerobot's other keys pass unchecked)."""

    dtype: str
    shape: list[int]


@dataclass
class _Info:
    """What ccrig reads of meta/info.json; the counts are checked against the files too."""

    codebase_version: str
    total_episodes: int = field(metadata={"min": 0})
    total_frames: int = field(metadata={"min": 0})
    fps: float = field(metadata={"min": 1})
    features: dict[str, _Feature]
    robot_type: str | None = None


def check_version(root: Path) -> dict:
    """Read `meta/info.json`, refusing anything but LeRobot v3.0 (saying how to convert), damaged
    metadata or parquet files, and metadata that disagrees with the files (`_check_counts`)."""
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise CcrigError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    try:
        info = read_json(info_path)
        version = info.get("codebase_version")
    except (ValueError, AttributeError) as exc:
        raise CcrigError(f"{info_path} is damaged (not a JSON object: {exc}); {_RESTORE}") from None
    if version != CODEBASE_VERSION:
        raise CcrigError(
            f"{root} is a LeRobot {version} dataset; ccrig reads {CODEBASE_VERSION}. Convert it with "
            "`python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 --repo-id=<id>` (lerobot docs)"
        )
    typed(_Info, info, str(info_path), _RESTORE, extra=True)
    stats = root / "meta" / "stats.json"
    if stats.is_file():
        typed(dict[str, dict[str, Any]], read_json_file(stats, _RESTORE), str(stats), _RESTORE)
    # every parquet must have its footer: a truncated file would fail later, deep inside pyarrow
    # or lerobot, or worse, be read as fewer rows (footers only, cheap)
    footers: dict[str, dict[Path, Any]] = {}
    for pattern in ("data/*/*.parquet", "meta/episodes/*/*.parquet", "meta/*.parquet"):
        footers[pattern] = {}
        for path in sorted(root.glob(pattern)):
            try:
                footers[pattern][path] = pq.read_metadata(path)
            except (OSError, ValueError) as exc:
                why = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                raise CcrigError(f"{path} is damaged ({why}); {_RESTORE}") from None
    if not (root / COMMIT_JOURNAL).exists():  # else a live writer is committing: files first
        _check_counts(root, info, footers["data/*/*.parquet"], footers["meta/episodes/*/*.parquet"])
    return info


def _check_counts(root: Path, info: dict, data: dict[Path, Any], episodes: dict[Path, Any]) -> None:
    """The data files hold every column info.json lists (but videos) and as many frames as it
    says, and meta/episodes as many episodes, whose lengths add up to those frames (`data` and
    `episodes`: each file's parquet footer)."""
    stored = [k for k, f in info["features"].items() if f["dtype"] != "video"]
    for path, meta in data.items():
        missing = [k for k in stored if k not in meta.schema.to_arrow_schema().names]
        if missing:
            raise CcrigError(
                f"{path} lacks the column {missing[0]!r} that meta/info.json lists; {_RESTORE}"
            )
    lengths = 0
    for path, meta in episodes.items():
        if "length" not in meta.schema.to_arrow_schema().names:
            raise CcrigError(f"{path} lacks the column 'length' of lerobot's format; {_RESTORE}")
        lengths += int(pc.sum(pq.read_table(path, columns=["length"])["length"]).as_py() or 0)
    frames = sum(m.num_rows for m in data.values())
    listed = sum(m.num_rows for m in episodes.values())
    for what, found, said in (
        ("frames in its data files", frames, info["total_frames"]),
        ("episodes in meta/episodes", listed, info["total_episodes"]),
        ("frames in meta/episodes' lengths", lengths, info["total_frames"]),
    ):
        if found != said:
            raise CcrigError(
                f"{root} has {found} {what} but meta/info.json says {said}; the metadata "
                f"disagrees with the data: {_RESTORE}"
            )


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
    staging = _staging_dir(root)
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
    use and kept. It is os.PathLike. A handle describes the dataset as it was opened.
    """

    def __init__(self, root: Path, info: dict) -> None:
        self.root, self.info = Path(root), info
        self._columns: dict[str, np.ndarray] = {}

    @classmethod
    def open(cls, dataset: Dataset | str | Path) -> Dataset:
        if isinstance(dataset, Dataset):
            return dataset
        root = resolve_root(dataset)
        recover(root)
        return cls(root, check_version(root))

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
        from ccrig_data.config import read_collect_config

        return read_collect_config(self.root)

    @property
    def horizon(self) -> int | None:
        """The steps per episode of the collection (collect records it; the merge of shards of
        one collection too, and a merge of collections that share one), else None."""
        if self.collection is not None:
            return self.collection.horizon
        from ccrig_data.merge import MERGED_FROM, MergedFrom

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
        for name, where in non_finite(self.root, cols).items():
            raise CcrigError(
                f"{self.root}: column {name!r} has {where['count']} frames with NaN/inf values, "
                f"the first at episode {where['first_episode']} frame {where['first_frame']}; "
                "repair or drop those episodes (`ccrig info` lists every such column)"
            )
        return cols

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


def data_files(root: Path) -> list[Path]:
    """The dataset's data parquet files in frame order (lerobot's own order)."""
    files = sorted((Path(root) / "data").glob("*/*.parquet"))
    if not files:
        raise CcrigError(f"{root} has no data parquet files; is the dataset empty?")
    return files


def read_columns(root: Path, columns: Iterable[str]) -> dict[str, np.ndarray]:
    """Read non-image columns of every frame in bulk (pyarrow, no per-sample decoding)."""
    columns = list(columns)
    parts: dict[str, list[np.ndarray]] = {c: [] for c in columns}
    for path in data_files(root):
        table = pq.read_table(path, columns=columns)
        for c in columns:
            col = table.column(c).combine_chunks()
            if pa.types.is_fixed_size_list(col.type):  # vector features
                values = col.flatten().to_numpy().reshape(len(col), col.type.list_size)
            else:
                values = col.to_numpy(zero_copy_only=False)
            parts[c].append(values)
    return {c: np.concatenate(v) for c, v in parts.items()}


def non_finite(root: Path, cols: dict[str, np.ndarray]) -> dict[str, dict[str, int]]:
    """Per float column with NaN / inf values: how many frames, and the first one's place."""
    floats = {name: v for name, v in cols.items() if np.issubdtype(v.dtype, np.floating)}
    bad_rows = {name: ~np.isfinite(v.reshape(len(v), -1)).all(axis=1) for name, v in floats.items()}
    bad_rows = {name: bad for name, bad in bad_rows.items() if bad.any()}
    if not bad_rows:
        return {}
    index = read_columns(root, ["episode_index", "frame_index"])
    out = {}
    for name, bad in bad_rows.items():
        first = int(np.argmax(bad))
        episode, frame = (int(index[c][first]) for c in ("episode_index", "frame_index"))
        out[name] = {"count": int(bad.sum()), "first_episode": episode, "first_frame": frame}
    return out


def episode_spans(episode_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first row, length) of each run of equal episode indices, for rows sorted by episode:
    the one place episode boundaries are computed."""
    episode_index = np.asarray(episode_index).reshape(-1)
    starts = np.r_[0, np.flatnonzero(np.diff(episode_index)) + 1] if len(episode_index) else []
    starts = np.asarray(starts, np.int64)
    return starts, np.diff(np.r_[starts, len(episode_index)]).astype(np.int64)


@dataclass
class _EpisodeRecord:
    """What every line of EPISODE_RECORDS holds, beside the stage's own keys."""

    episode_index: int = field(metadata={"min": 0})


def read_episode_records(root: Path) -> dict[int, dict]:
    """Per-episode records (e.g. rollout goals) by episode index; empty for random data."""
    path = Path(root) / EPISODE_RECORDS
    if not path.is_file():
        return {}
    records = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path} line {number}"
        try:
            record = json.loads(line)
        except ValueError as exc:
            raise CcrigError(f"{where} is not valid JSON ({exc}); {_RESTORE}") from None
        records[typed(_EpisodeRecord, record, where, _RESTORE, extra=True).episode_index] = record
    return records


def _staging_dir(root: Path) -> Path:
    return root.parent / f".{root.name}.ccrig-staging"


def _stage_metadata(root: Path, staging: Path) -> None:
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


class DatasetAppender:
    """Append episodes to a LeRobot v3 dataset so that a crash loses only uncommitted episodes.

    A context manager; `add_episode` writes through lerobot into the staging copy and commits
    every `flush_episodes` episodes or `flush_seconds` seconds, whichever comes first (`math.inf`
    for both: only on `flush()`, e.g. beside a training checkpoint). `metadata` maps a relative
    path to a JSON object written into a newly created dataset (e.g. the collection config).
    `image_writer` is lerobot's (threads, processes) writing PNGs in the background ((0, 0): in
    `add_frame`; bench/collect.py measures both). `fps` is a new dataset's (the env's own; lerobot
    writes timestamps frame_index / fps); an existing dataset keeps its own. `background=True`
    writes each episode in one writer thread while the caller goes on (finetune: its TD3 updates
    run meanwhile); `flush()` and closing wait for every queued episode first, and an episode's
    failure is raised by the next call. The caller must not change `frames` once handed over.
    """

    def __init__(
        self,
        root: Path,
        features: dict[str, dict] | None = None,
        robot_type: str | None = None,
        flush_episodes: float = 10,
        flush_seconds: float = 30.0,
        metadata: dict[str, Any] | None = None,
        image_writer: tuple[int, int] = (0, 0),
        fps: int = FPS,
        background: bool = False,
    ) -> None:
        if image_writer[1] and not image_writer[0]:  # its processes would start no thread
            raise CcrigError("lerobot's image-writer processes need at least one thread each")
        self.root, self.image_writer = Path(root), image_writer
        self.staging = _staging_dir(self.root)
        self.features, self.robot_type = features, robot_type
        self.flush_episodes, self.flush_seconds = flush_episodes, flush_seconds
        self.metadata, self.fps = metadata or {}, int(fps)
        self._writer: LeRobotDataset | None = None
        self._pending, self._last_flush = 0, time.monotonic()
        self._thread = ThreadPoolExecutor(1, "ccrig-writer") if background else None
        self._queued: list[Future] = []
        self._lock = writer_lock(self.root)  # held until the appender closes
        self._lock.__enter__()
        try:
            if self.root.exists():
                recover(self.root)
                check_version(self.root)
            elif features is None:
                raise CcrigError(f"{self.root} does not exist and no features were given")
        except BaseException:
            self._lock.__exit__(None, None, None)
            raise

    def __enter__(self) -> DatasetAppender:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        try:
            self.flush()  # episodes saved before an error or Ctrl-C are complete: keep them
        finally:
            self._close()

    def _open_writer(self) -> LeRobotDataset:
        if self.staging.exists():
            shutil.rmtree(self.staging)
        threads, processes = self.image_writer
        knobs = {"image_writer_threads": threads, "image_writer_processes": processes}
        if not self.root.exists():
            writer = LeRobotDataset.create(
                repo_id_for(self.root),
                self.fps,
                self.features,
                root=self.staging,
                robot_type=self.robot_type,
                use_videos=False,
                **knobs,
            )
            for rel, obj in self.metadata.items():
                write_json(self.staging / rel, obj)
            return writer
        _stage_metadata(self.root, self.staging)
        return LeRobotDataset.resume(repo_id_for(self.root), root=self.staging, **knobs)

    def add_episode(
        self, frames: dict[str, np.ndarray], task: str, record: dict[str, Any] | None = None
    ) -> None:
        """Write one episode: `frames` maps feature name -> array with one row per frame.

        `record` (JSON-able, e.g. the goal an on-policy rollout pursued) is appended with the
        episode's index to `meta/ccrig_episodes.jsonl` and committed together with the episode.
        """
        if self._thread is None:
            self._write_episode(frames, task, record)
        else:
            self._collect(wait=False)  # an earlier episode's failure surfaces here, not silently
            self._queued.append(self._thread.submit(self._write_episode, frames, task, record))
        self._pending += 1
        elapsed = time.monotonic() - self._last_flush
        if self._pending >= self.flush_episodes or elapsed >= self.flush_seconds:
            self.flush()

    def _write_episode(
        self, frames: dict[str, np.ndarray], task: str, record: dict[str, Any] | None
    ) -> None:
        if self._writer is None:
            self._writer = self._open_writer()
        if record is not None:
            index = self._writer.meta.total_episodes
            with open(self.staging / EPISODE_RECORDS, "a") as f:
                f.write(json.dumps({"episode_index": index, **record}) + "\n")
        if CONTEXT_FRAME_KEY in frames and CONTEXT_FRAME_KEY not in self._writer.meta.features:
            keep = ~frames[CONTEXT_FRAME_KEY].reshape(-1)  # a dataset from before the column:
            frames = {k: v[keep] for k, v in frames.items() if k != CONTEXT_FRAME_KEY}  # drop s0
        length = len(next(iter(frames.values())))
        with lerobot_speedups(), image_write_failures_named(self.staging):
            for i in range(length):
                self._writer.add_frame({k: v[i] for k, v in frames.items()} | {"task": task})
            self._writer.save_episode()

    def _collect(self, wait: bool) -> None:
        """Forget the written episodes (all of them, after waiting, if `wait`); raise the first
        failure among them."""
        done = [f for f in self._queued if wait or f.done()]
        self._queued = [f for f in self._queued if f not in done]
        for future in done:
            future.result()

    def flush(self) -> None:
        """Finalize the staging copy and move its new files into the dataset."""
        self._collect(wait=True)
        if self._writer is None or self._pending == 0:
            return
        with lerobot_speedups():
            self._writer.finalize()
        self._writer = None
        shutil.rmtree(self.staging / "images", ignore_errors=True)  # lerobot's temporary PNGs
        if not self.root.exists():
            os.replace(self.staging, self.root)  # first commit: the whole directory at once
        else:
            self._journal_commit()
            recover(self.root)
            shutil.rmtree(self.staging)
        self._pending, self._last_flush = 0, time.monotonic()

    def _journal_commit(self) -> None:
        """List the staging files that are new or changed, in commit order, in the journal."""
        changed = []
        for dirpath, _, filenames in os.walk(self.staging):
            for name in filenames:
                rel = Path(dirpath, name).relative_to(self.staging)
                target = self.root / rel
                if not target.exists() or not os.path.samefile(self.staging / rel, target):
                    changed.append(str(rel))
        # parquet payloads first, info.json (the episode count readers trust) last
        changed.sort(key=lambda r: (r == "meta/info.json", not r.startswith("data/"), r))
        write_json(self.root / COMMIT_JOURNAL, {"files": changed})

    def _close(self) -> None:
        try:
            if self._thread is not None:
                self._thread.shutdown(wait=True, cancel_futures=True)
            if self._writer is not None:
                self._writer.finalize()
                self._writer = None
            if self.staging.exists():
                shutil.rmtree(self.staging)
        finally:
            self._lock.__exit__(None, None, None)
