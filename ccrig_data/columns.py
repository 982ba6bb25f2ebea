"""Bulk reads of a dataset's files: non-image columns straight from the parquet files (pyarrow,
no per-sample decoding), episode boundaries, and ccrig's per-episode records.

These read one directory as it is on disk; a stage reads through its `Dataset` handle, which
calls them once and keeps what they return.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ccrig_data.errors import CcrigError
from ccrig_data.io import RESTORE_DATASET as _RESTORE
from ccrig_data.io import typed
from ccrig_data.schema import EPISODE_RECORDS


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
