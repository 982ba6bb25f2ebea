"""Everything ccrig knows about lerobot's internals, in one place: lerobot 0.6.1 exactly.

ccrig writes and merges LeRobot v3.0 datasets through lerobot's own `LeRobotDataset` and
`aggregate_datasets`. Five lerobot functions (eight attributes: `embed_images` is bound in two
modules, `load_episodes` in three) are slow enough to dominate collection, merging or a
finetune's dataset commits, so `lerobot_speedups()`
swaps in replacements that write what lerobot writes (each difference below is named), only
while ccrig's writer (`DatasetAppender`) or `ccrig merge` runs, and only on the lerobot release
they were verified on, `SPEEDUPS_VERIFIED_FOR` = 0.6.1 (pyproject pins `lerobot[dataset]==0.6.1`);
on any other release lerobot's own code runs. Each replacement, and why it exists:

- `_embed_images_batched` for `dataset_writer.embed_images` and `io_utils.embed_images`:
  lerobot maps `embed_table_storage` one row at a time (~1.8 ms per frame, the largest cost of
  collection); batched, ~0.25 ms.
- `_to_parquet_with_hf_images_arrow` for `aggregate.to_parquet_with_hf_images`: the same table
  built in arrow instead of `datasets` encoding each row in Python (a merge ran ~300 frames/s);
  the same data pages, without the random `datasets` fingerprint lerobot's footer carries.
- `_aggregate_metadata_one_file_per_input` for `aggregate.aggregate_metadata`: lerobot rewrites
  one growing `meta/episodes` file per input file (quadratic: a 1M-frame merge took 2,057 s);
  the same rows, each input's in a file of its own that their indices name.
- `_load_episodes_in_memory` for `load_episodes` (in `io_utils`, `dataset_metadata` and
  `dataset_writer`): lerobot reads `meta/episodes` through `datasets.Dataset.from_parquet`,
  which first converts the files into an arrow cache under ~/.cache/huggingface/datasets, anew
  whenever they changed: each commit of an appender (every few finetune episodes) left one
  there (10,916 entries, 981 MB on the machine of 2026-12-25). The same rows, columns and
  features, read with pyarrow into memory, and only the columns lerobot keeps.
- `_stats_update_by_pixel_value` for `compute_stats.RunningQuantileStats.update`: a uint8
  image's stats from per-channel value counts instead of `np.histogram` on 5000 edges (~30 ms
  of an episode's ~50 ms of stats), with exact float64 mean and std.

tests/test_lerobot_compat.py compares each against lerobot's own output on the installed
lerobot (the speedups forced on), and docs/lerobot-upgrade.md is the procedure for moving to
another lerobot release. Besides the swaps, this module quiets lerobot's import (it must be
imported before lerobot) and `datasets`' progress bars, and `image_write_failures_named` names a
full disk that lerobot's image-writer threads would only log.
"""

from __future__ import annotations

import contextlib
import errno
import importlib.metadata
import logging
import os
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

# lerobot logs a long torchcodec traceback at import when FFmpeg libs are absent; image
# datasets never decode video, so keep that out of users' terminals.
logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)

import lerobot.datasets.aggregate as _lerobot_aggregate  # noqa: E402
import lerobot.datasets.compute_stats as _lerobot_stats  # noqa: E402
import lerobot.datasets.dataset_metadata as _lerobot_meta  # noqa: E402
import lerobot.datasets.dataset_writer as _lerobot_writer  # noqa: E402
import lerobot.datasets.io_utils as _lerobot_io  # noqa: E402
from datasets.fingerprint import generate_random_fingerprint  # noqa: E402
from datasets.table import InMemoryTable, embed_table_storage, table_cast  # noqa: E402

import datasets  # noqa: E402

datasets.disable_progress_bars()  # ccrig shows its own (see also ccrig_data/__init__.py)

# The replacements below were verified (byte-identical tables, identical statistics; tests in
# tests/test_lerobot_compat.py) against this lerobot release; any other runs lerobot's own code.
SPEEDUPS_VERIFIED_FOR = "0.6.1"


def _embed_images_batched(dataset: datasets.Dataset) -> datasets.Dataset:
    """lerobot's `embed_images` with `batched=True`: the same table, far less per-row overhead.

    lerobot 0.6.1 maps `embed_table_storage` one row at a time, ~1.8 ms per frame (cProfile) and
    the largest cost of collection; batched, ~0.25 ms. The result's fingerprint is a random one:
    `datasets` would otherwise hash the mapped function's module with dill for each episode
    (~14% of a finetune's dataset writing) to name a cache that an in-memory map never writes."""
    fmt = dataset.format
    dataset = dataset.with_format("arrow").map(
        embed_table_storage,
        batched=True,
        batch_size=1000,
        new_fingerprint=generate_random_fingerprint(),
    )
    return dataset.with_format(**fmt)


def _to_parquet_with_hf_images_arrow(
    df: Any, path: Path, features: datasets.Features | None = None
) -> None:
    """lerobot's `to_parquet_with_hf_images` for aggregation, built in arrow: the same table and
    features (its frames already hold their PNG bytes), without `datasets` encoding each row in
    Python, which merged ~300 frames/s. One row group per episode, as lerobot writes."""
    schema = features.arrow_schema if features is not None else None
    table = pa.Table.from_pandas(df, schema=schema, preserve_index=False)
    if schema is not None:
        table = table.replace_schema_metadata(schema.metadata)
    _lerobot_io.write_table_one_row_group_per_episode(table, path)


def _aggregate_metadata_one_file_per_input(
    src_meta: Any, dst_meta: Any, meta_idx: dict, data_idx: dict, videos_idx: dict
) -> dict:
    """lerobot's `aggregate_metadata` writing each input's episode rows to a file of its own.

    lerobot 0.6.1 appends every input file's rows to one growing parquet file, re-reading and
    rewriting it each time until it reaches 100 MB: quadratic (a 1M-frame merge of 20 copies took
    2,057 s, each copy slower than the last). Here each input is read once and written once, the
    same rows in the same order, and their `meta/episodes/*` indices name the file that holds them
    (lerobot's name the input's file index shifted, which need not exist in the output).
    """

    def episodes_path(root: Path, chunk: int, file: int) -> Path:
        template = _lerobot_aggregate.DEFAULT_EPISODES_PATH
        return root / template.format(chunk_index=chunk, file_index=file)

    where = src_meta.episodes
    files = zip(where["meta/episodes/chunk_index"], where["meta/episodes/file_index"], strict=True)
    inputs = [pd.read_parquet(episodes_path(src_meta.root, *cf)) for cf in sorted(set(files))]
    df = pd.concat(inputs).reset_index(drop=True)
    df = _lerobot_aggregate.update_meta_data(df, dst_meta, meta_idx, data_idx, videos_idx)
    if episodes_path(dst_meta.root, meta_idx["chunk"], meta_idx["file"]).exists():
        meta_idx["chunk"], meta_idx["file"] = _lerobot_aggregate.update_chunk_file_indices(
            meta_idx["chunk"], meta_idx["file"], _lerobot_aggregate.DEFAULT_CHUNK_SIZE
        )
    df["meta/episodes/chunk_index"] = meta_idx["chunk"]
    df["meta/episodes/file_index"] = meta_idx["file"]
    path = episodes_path(dst_meta.root, meta_idx["chunk"], meta_idx["file"])
    path.parent.mkdir(parents=True, exist_ok=True)
    df.to_parquet(path)
    for video in videos_idx.values():
        video["latest_duration"] += video["episode_duration"]
    return meta_idx


def _load_episodes_in_memory(local_dir: Path) -> datasets.Dataset:
    """lerobot's `load_episodes` read with pyarrow: the same rows, columns and features.

    lerobot 0.6.1 loads the episode metadata with `datasets.Dataset.from_parquet`, whose builder
    converts the files into an arrow cache first (~0.2 s a commit at 1,000 episodes) and a new cache
    directory each time the files changed, i.e. at every appender commit. As that builder does,
    the features are the first file's and every file's table is cast to them; unlike it, only
    the columns lerobot keeps are read (it drops `stats/*`), into memory, with a random
    fingerprint (what `datasets` gives a dataset it does not cache)."""
    directory = Path(local_dir) / _lerobot_io.EPISODES_DIR
    paths = sorted(directory.glob("*/*.parquet"))
    if not paths:
        raise FileNotFoundError(
            f"Provided directory does not contain any parquet file: {directory}"
        )
    first = datasets.Features.from_arrow_schema(pq.read_schema(paths[0]))
    features = datasets.Features({k: v for k, v in first.items() if not k.startswith("stats/")})
    schema = features.arrow_schema
    tables = [table_cast(pq.read_table(p, columns=list(features)), schema) for p in paths]
    return datasets.Dataset(
        InMemoryTable(pa.concat_tables(tables)),
        info=datasets.DatasetInfo(features=features),
        fingerprint=generate_random_fingerprint(),
    )


_lerobot_stats_update = _lerobot_stats.RunningQuantileStats.update


def _stats_update_by_pixel_value(self: Any, batch: np.ndarray) -> None:
    """lerobot's first stats update of a uint8 image batch, from per-channel value counts.

    lerobot 0.6.1 bins every pixel with `np.histogram` against 5000 explicit edges (a sort per
    channel): ~30 ms of a 100-frame 48x48 episode's ~50 ms of stats. A uint8 channel holds at
    most 256 values, so one `bincount` per channel gives min, max and the histogram exactly (the
    values binned against lerobot's own edges, weighted by their counts), and the mean / mean of
    squares summed exactly in float64 (lerobot's float32 sums drift: on a narrow channel its std
    can be ~20% off). Any other batch takes lerobot's path.
    """
    flat = batch.reshape(-1, batch.shape[-1])
    if self._count or flat.dtype != np.uint8 or len(flat) < 2:
        _lerobot_stats_update(self, batch)
        return
    counts = np.stack([np.bincount(flat[:, i], minlength=256) for i in range(flat.shape[1])])
    values = np.arange(256, dtype=np.float64)
    present = counts > 0
    self._count = len(flat)
    self._mean = (counts @ values / len(flat)).astype(np.float32)
    self._mean_of_squares = (counts @ values**2 / len(flat)).astype(np.float32)
    self._min = np.argmax(present, axis=1).astype(np.float32)
    self._max = (255 - np.argmax(present[:, ::-1], axis=1)).astype(np.float32)
    self._bin_edges = [
        np.linspace(lo - 1e-10, hi + 1e-10, self._num_quantile_bins + 1)
        for lo, hi in zip(self._min, self._max, strict=True)
    ]
    self._histograms = []
    for channel, edges in zip(counts, self._bin_edges, strict=True):
        seen = np.flatnonzero(channel)
        hist, _ = np.histogram(seen.astype(np.float32), bins=edges, weights=channel[seen])
        self._histograms.append(hist.astype(np.float64))  # lerobot's dtype


# (owner, attribute, replacement): what `lerobot_speedups()` swaps in.
_SWAPS = (
    (_lerobot_writer, "embed_images", _embed_images_batched),
    (_lerobot_io, "embed_images", _embed_images_batched),
    (_lerobot_aggregate, "to_parquet_with_hf_images", _to_parquet_with_hf_images_arrow),
    (_lerobot_aggregate, "aggregate_metadata", _aggregate_metadata_one_file_per_input),
    (_lerobot_stats.RunningQuantileStats, "update", _stats_update_by_pixel_value),
    (_lerobot_io, "load_episodes", _load_episodes_in_memory),
    (_lerobot_meta, "load_episodes", _load_episodes_in_memory),
    (_lerobot_writer, "load_episodes", _load_episodes_in_memory),
)
# Guards _swap_depth and _swapped_out together. Held only around the swaps, never across the
# `yield`, so a plain Lock: no thread ever re-acquires it while holding it.
_swap_lock = threading.Lock()
_swap_depth = 0  # how many `lerobot_speedups()` contexts are open, in every thread
_swapped_out: list[Any] = []  # lerobot's originals while _swap_depth > 0


@contextlib.contextmanager
def lerobot_speedups() -> Iterator[bool]:
    """Swap in the faster lerobot functions above while ccrig writes or merges: only inside this
    context and only on the verified lerobot version. Yields whether they are active.

    Re-entrant and thread-safe: under one lock, the first context to open (depth 0 -> 1) saves
    lerobot's originals and swaps, and the last to close (1 -> 0) restores them, whichever
    thread each runs in (`DatasetAppender(background=True)` writes from a thread of its own).
    The swaps are module attributes, so they are process-global: while any thread is inside,
    every caller of lerobot in the process runs the replacements; when none is, none does."""
    global _swap_depth
    if importlib.metadata.version("lerobot") != SPEEDUPS_VERIFIED_FOR:
        yield False
        return
    with _swap_lock:
        if _swap_depth == 0:
            _swapped_out[:] = [getattr(owner, name) for owner, name, _ in _SWAPS]
            for owner, name, faster in _SWAPS:
                setattr(owner, name, faster)
        _swap_depth += 1
    try:
        yield True
    finally:
        with _swap_lock:
            _swap_depth -= 1
            if _swap_depth == 0:
                for (owner, name, _), original in zip(_SWAPS, _swapped_out, strict=True):
                    setattr(owner, name, original)
                _swapped_out.clear()


DISK_FULL_BYTES = 2**21  # less free space than this after a failed write: the disk filled


@contextlib.contextmanager
def image_write_failures_named(staging: Path) -> Iterator[None]:
    """lerobot's image-writer threads log a failed PNG write (ENOSPC) and go on, so a full disk
    surfaces later as the episode's stats failing on a truncated PNG: hold the writer's log
    lines back and raise that failure as what it is, one line."""
    logger = logging.getLogger("lerobot.datasets.image_writer")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    except Exception as exc:
        enospc = isinstance(exc, OSError) and exc.errno == errno.ENOSPC
        if not enospc and shutil.disk_usage(staging).free < DISK_FULL_BYTES:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) from exc
        raise
    finally:
        logger.setLevel(level)
