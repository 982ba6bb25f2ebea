"""`ccrig merge`: join datasets through lerobot's own aggregation, keeping ccrig's metadata.

- Inputs: shards of one collection (`ccrig collect --shard I/N`) or any LeRobot v3 datasets with
  the same features, fps and robot type (ccrig collections: also env and image size); a mismatch
  is one line, and nothing is written. Shards of one collection go in shard order, so the merge
  of all N shards is the unsharded collection: the same episodes in the same order.
- `meta/ccrig_collect.json`: for all N shards of one collection, the unsharded config (so
  `ccrig collect --resume` can extend the merge); otherwise `meta/ccrig_merged_from.json` lists
  each input with its collect config. `meta/ccrig_episodes.jsonl` (on-policy records) is kept,
  its episode indices shifted by the episodes merged before each input.
- Stats are lerobot's aggregate, with the renumbered `episode_index` / `index` moments recomputed.
- The merge is written beside OUT and renamed into place: an interrupted merge leaves no OUT.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import itertools
import json
import shutil
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from ccrig_data.columns import read_columns
from ccrig_data.config import COLLECT_CONFIG, CollectConfig, parts_dir
from ccrig_data.dataset import Dataset, repo_id_for, resolve_root
from ccrig_data.errors import CcrigError
from ccrig_data.io import (
    check_not_input,
    check_out_dir,
    read_json,
    remove_dir,
    replace_output,
    write_json,
    writer_lock,
)
from ccrig_data.lerobot_compat import lerobot_speedups
from ccrig_data.schema import EPISODE_RECORDS, MERGED_FROM

# isort: split
# after ccrig_data.lerobot_compat, which quiets lerobot's import
from lerobot.datasets.aggregate import aggregate_datasets

COMPARED = ("fps", "robot_type")  # besides the features, as lerobot's aggregation demands
GLOBAL_INDEX_COLUMNS = ("episode_index", "index")  # renumbered by the merge


def _check_compatible(inputs: list[Dataset]) -> None:
    """One line naming the first input that differs from the first one, and how."""
    first, first_info = inputs[0].root, inputs[0].info
    shapes = {k: (v["dtype"], list(v["shape"])) for k, v in first_info["features"].items()}
    for root, info in ((d.root, d.info) for d in inputs[1:]):
        theirs = {k: (v["dtype"], list(v["shape"])) for k, v in info["features"].items()}
        if theirs != shapes:
            key = next(k for k in sorted({*shapes, *theirs}) if shapes.get(k) != theirs.get(k))
            raise CcrigError(
                f"cannot merge {root} with {first}: features differ ({key}: "
                f"{theirs.get(key, 'missing')} vs {shapes.get(key, 'missing')}); merge like with like"
            )
        for key in COMPARED:
            if info.get(key) != first_info.get(key):
                raise CcrigError(
                    f"cannot merge {root} with {first}: {key} {info.get(key)!r} vs "
                    f"{first_info.get(key)!r}"
                )
    collected = [(d.root, d.collection.identity()) for d in inputs if d.collection is not None]
    for root, theirs in collected[1:]:
        base, mine = collected[0]
        diff = [k for k in ("env", "image_size") if mine[k] != theirs[k]]
        if diff:
            raise CcrigError(
                f"cannot merge {root} with {base}: collected with another {diff[0]} "
                f"({theirs[diff[0]]!r} vs {mine[diff[0]]!r})"
            )


def _shard_order(inputs: list[Dataset]) -> tuple[list[int], CollectConfig | None]:
    """Input order for the merge, and the unsharded config when the inputs are exactly the N
    shards of one collection."""
    roots = [d.root for d in inputs]
    configs = [d.collection for d in inputs if d.collection is not None and d.collection.shard]
    blocks = [b for b in (c.episode_range() for c in configs) if b]
    if len(blocks) != len(inputs):  # not every input is a shard with episodes
        return list(range(len(roots))), None
    order = sorted(range(len(roots)), key=lambda i: blocks[i].start)
    for a, b in itertools.pairwise(order):
        if blocks[a].start == blocks[b].start:
            raise CcrigError(
                f"cannot merge {roots[a]} and {roots[b]}: both are shard {configs[a].shard}"
            )
    first = configs[order[0]]
    covered = [e for i in order for e in blocks[i]]
    ids = [{**configs[i].identity(), "shard": None} for i in order]
    collections = {json.dumps(i) for i in ids}
    whole = len(collections) == 1 and covered == list(range(first.episodes))
    if len(collections) > 1:  # allowed (any compatible datasets merge), but likely a slip
        mine, theirs = ids[0], next(x for x in ids if x != ids[0])
        key = next(k for k in {**mine, **theirs} if mine.get(k) != theirs.get(k))
        print(
            f"note: these shards come from different collections ({key} {mine.get(key)!r} vs "
            f"{theirs.get(key)!r}): merged as separate datasets, recorded in {MERGED_FROM}",
            file=sys.stderr,
        )
    return order, dataclasses.replace(first, shard=None) if whole else None


def _check_finished(ds: Dataset) -> None:
    """Refuse an input that is still being collected: fewer episodes than its collection (or
    shard) names, or parallel parts not yet merged into it."""
    root, info, config = ds.root, ds.info, ds.collection
    parts = parts_dir(root)
    if parts.exists() and not (parts / "merged").exists():
        raise CcrigError(
            f"{root} is an unfinished parallel collection (its parts in {parts} are not merged "
            "yet); finish it first (the same `ccrig collect` with --resume)"
        )
    if config is None:
        return
    expected = len(config.episode_range())
    if info["total_episodes"] < expected:
        shard = f" (shard {config.shard})" if config.shard else ""
        raise CcrigError(
            f"{root}{shard} holds {info['total_episodes']} of its {expected} episodes; "
            "finish it first (the same `ccrig collect` with --resume)"
        )


@contextlib.contextmanager
def _inputs(roots: list[Path]) -> Iterator[tuple[list[Dataset], CollectConfig | None]]:
    """The inputs (resolved roots) opened, checked and in `_shard_order`'s order, with its
    unsharded config or None, while holding every input's writer lock: none is being written
    now, and none starts until the merge is done."""
    with contextlib.ExitStack() as locks:
        for root in roots:
            locks.enter_context(writer_lock(root))
        opened = [Dataset.open(root) for root in roots]
        if len({d.root.resolve() for d in opened}) != len(opened):
            raise CcrigError("cannot merge a dataset with itself: each input must be given once")
        for ds in opened:
            _check_finished(ds)
        _check_compatible(opened)
        order, whole = _shard_order(opened)
        yield [opened[i] for i in order], whole


def merge(out: str | Path, inputs: Sequence[str | Path], overwrite: bool = False) -> Path:
    """Merge `inputs` into a new dataset at `out` (see the module docstring); returns its root.
    `out` may be neither an input nor inside one."""
    if len(inputs) < 2:
        raise CcrigError("ccrig merge needs at least two datasets to merge")
    out = Path(out)
    check_out_dir(out)
    roots = [resolve_root(p) for p in inputs]
    check_not_input(out, roots)
    out.parent.mkdir(parents=True, exist_ok=True)
    with writer_lock(out), _inputs(roots) as (datasets, whole):
        if out.exists():
            if not overwrite:
                raise CcrigError(f"{out} already exists; pass --overwrite to replace it")
            replace_output(out, "dataset", tuple(d.root for d in datasets))
        _build(out, datasets, whole)
    return out


def merge_into(out: Path, parts: list[Path], collection: CollectConfig) -> None:
    """`ccrig collect --workers K`: merge its K complete parts into `out` (absent; the caller
    holds its lock), recording the user's `collection` config."""
    with _inputs([resolve_root(p) for p in parts]) as (datasets, whole):
        if whole is None or whole.identity() != {**collection.identity(), "shard": None}:
            raise CcrigError(
                f"the parts of {out} are not one whole collection; rerun with --overwrite"
            )
        with contextlib.redirect_stderr(io.StringIO()):  # lerobot's progress bars
            _build(out, datasets, collection)


def _build(out: Path, datasets: list[Dataset], whole: CollectConfig | None) -> None:
    """lerobot's aggregation into a staging dir beside `out`, ccrig's metadata, then a rename."""
    roots = [d.root for d in datasets]
    staging = out.parent / f".{out.name}.ccrig-merge"
    if staging.exists() or staging.is_symlink():  # a merge killed earlier (never a link)
        remove_dir(staging)
    try:
        with lerobot_speedups():  # lerobot re-embeds every image row by row otherwise
            aggregate_datasets(
                [repo_id_for(r) for r in roots],
                repo_id_for(out),
                roots=roots,
                aggr_root=staging,
                concatenate_data=False,  # appending re-reads the growing file: quadratic
            )
        _write_metadata(staging, out, datasets, whole)
        _fix_index_stats(staging)
        staging.replace(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _fix_index_stats(root: Path) -> None:
    """lerobot's aggregation keeps each input's own stats of the global index columns, so the
    merged episode_index / index stats describe input 0's numbering; recompute their moments
    (lerobot's quantiles of index columns are per-episode approximations either way)."""
    path = root / "meta" / "stats.json"
    stats = read_json(path)
    for name, values in read_columns(root, GLOBAL_INDEX_COLUMNS).items():
        values = values.astype(np.float64).reshape(len(values), -1)
        for moment in ("min", "max", "mean", "std"):
            stats[name][moment] = getattr(values, moment)(0).tolist()
    write_json(path, stats)


def _write_metadata(
    staging: Path, out: Path, datasets: list[Dataset], whole: CollectConfig | None
) -> None:
    """The merge's collect config (one whole collection) or its inputs, and the inputs' episode
    records renumbered."""
    if whole is not None:
        write_json(staging / COLLECT_CONFIG, {**dataclasses.asdict(whole), "out": str(out)})
    else:
        sources = []
        for ds in datasets:
            collect = None if ds.collection is None else dataclasses.asdict(ds.collection)
            sources.append({"dataset": str(ds.root), "collect": collect})
        write_json(staging / MERGED_FROM, sources)
    offset, lines = 0, []
    for ds in datasets:
        for index, record in sorted(ds.records.items()):
            lines.append(json.dumps({**record, "episode_index": index + offset}))
        offset += ds.info["total_episodes"]
    if lines:
        (staging / EPISODE_RECORDS).write_text("\n".join(lines) + "\n")
