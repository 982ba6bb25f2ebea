"""What a ccrig dataset is: its feature names and schema, ccrig's own metadata files, and the
checks that a directory is a LeRobot v3.0 dataset whose metadata agrees with its files.

The checks run on every open (`Dataset.open`) and before every append, so that damaged or
mismatched metadata is one line naming the file, never a traceback deep inside pyarrow or lerobot.
The layout itself is documented in datasets/README.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ccrig_data.config import CollectConfig
from ccrig_data.errors import CcrigError
from ccrig_data.io import RESTORE_DATASET as _RESTORE
from ccrig_data.io import read_json, read_json_file, typed
from ccrig_data.journal import COMMIT_JOURNAL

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
EPISODE_RECORDS = "meta/ccrig_episodes.jsonl"  # per-episode records: `read_episode_records`
MERGED_FROM = "meta/ccrig_merged_from.json"  # the inputs of a merge that is not one collection


@dataclass
class MergedFrom:
    """One input of a merge, as MERGED_FROM lists it."""

    dataset: str
    collect: CollectConfig | None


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
