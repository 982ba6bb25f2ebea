"""ccrig_data.lerobot_compat against the lerobot that is installed.

Each replacement is compared with the lerobot function it replaces, on this lerobot, with the
speedups forced on where a test needs them active: after a lerobot upgrade these are the tests
that fail when upstream changed what a replaced function does (docs/lerobot-upgrade.md).
"""

from __future__ import annotations

import importlib.metadata
import json
import threading
from pathlib import Path

import cv2
import lerobot.datasets.aggregate as aggregate
import lerobot.datasets.compute_stats as cs
import lerobot.datasets.dataset_metadata as meta
import lerobot.datasets.dataset_writer as writer
import lerobot.datasets.io_utils as io_utils
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from conftest import collect_small
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.feature_utils import get_hf_features_from_features

import datasets
from ccrig_data import lerobot_compat as compat
from ccrig_data.dataset import repo_id_for

# lerobot's own functions, as imported before any test swapped anything
LEROBOTS = {
    "embed_images": io_utils.embed_images,
    "to_parquet_with_hf_images": aggregate.to_parquet_with_hf_images,
    "aggregate_metadata": aggregate.aggregate_metadata,
    "update": cs.RunningQuantileStats.update,
    "load_episodes": io_utils.load_episodes,
}


def lerobots_own_in_place() -> bool:
    return (
        writer.embed_images is LEROBOTS["embed_images"]
        and io_utils.embed_images is LEROBOTS["embed_images"]
        and aggregate.to_parquet_with_hf_images is LEROBOTS["to_parquet_with_hf_images"]
        and aggregate.aggregate_metadata is LEROBOTS["aggregate_metadata"]
        and cs.RunningQuantileStats.update is LEROBOTS["update"]
        and all(m.load_episodes is LEROBOTS["load_episodes"] for m in (io_utils, meta, writer))
    )


def replacements_in_place() -> bool:
    return (
        writer.embed_images is compat._embed_images_batched
        and io_utils.embed_images is compat._embed_images_batched
        and aggregate.to_parquet_with_hf_images is compat._to_parquet_with_hf_images_arrow
        and aggregate.aggregate_metadata is compat._aggregate_metadata_one_file_per_input
        and cs.RunningQuantileStats.update is compat._stats_update_by_pixel_value
        and all(
            m.load_episodes is compat._load_episodes_in_memory for m in (io_utils, meta, writer)
        )
    )


@pytest.fixture
def forced(monkeypatch):
    """The speedups active on whatever lerobot is installed, as on the verified release."""
    monkeypatch.setattr(compat, "SPEEDUPS_VERIFIED_FOR", importlib.metadata.version("lerobot"))


@pytest.fixture(scope="module")
def two_inputs(tmp_path_factory) -> list[Path]:
    """Two tiny nav2d datasets: one with an episodes file per episode, one with one in all."""
    root = tmp_path_factory.mktemp("compat")
    a = collect_small(root / "a", "nav2d", 3, 5, flush_episodes=1)
    b = collect_small(root / "b", "nav2d", 2, 5, seed=1)
    return [a, b]


def test_batched_image_embedding_matches_lerobots_own(tmp_path):
    png = tmp_path / "a.png"
    cv2.imwrite(str(png), np.arange(48 * 48 * 3, dtype=np.uint8).reshape(48, 48, 3))
    features = datasets.Features({"img": datasets.Image(), "x": datasets.Value("int64")})
    ds = datasets.Dataset.from_dict({"img": [str(png)] * 3, "x": [1, 2, 3]}, features=features)
    ours = compat._embed_images_batched(ds).with_format("arrow")[:]
    theirs = io_utils.embed_images(ds).with_format("arrow")[:]
    assert ours.equals(theirs)


def parquet_pages(path: Path) -> bytes:
    """A parquet file's bytes before its footer: every data page."""
    data = path.read_bytes()
    assert data[-4:] == b"PAR1"
    return data[: len(data) - 8 - int.from_bytes(data[-8:-4], "little")]


def footer(path: Path) -> tuple:
    """A parquet file's footer, less the random `datasets` fingerprint that lerobot's own
    writer leaves in its features metadata (two runs of lerobot's differ there)."""
    f = pq.ParquetFile(path)
    meta = dict(f.schema_arrow.metadata)
    hf = json.loads(meta.pop(b"huggingface"))
    hf.pop("fingerprint", None)
    chunks = [
        f.metadata.row_group(i).column(c).to_dict()
        for i in range(f.metadata.num_row_groups)
        for c in range(f.metadata.num_columns)
    ]
    return f.schema_arrow.remove_metadata(), meta, hf, f.metadata.num_row_groups, chunks


def test_arrow_parquet_writer_matches_lerobots_own(tmp_path, two_inputs):
    """An input's data file, read as lerobot's aggregation reads it, written by each: the same
    data pages byte for byte, and the same footer (schema, features metadata, one row group per
    episode, each column chunk's offsets and statistics) but for lerobot's fingerprint."""
    root = two_inputs[0]
    meta = LeRobotDatasetMetadata(repo_id_for(root), root=root)
    features = get_hf_features_from_features(meta.features)
    sources = sorted((root / "data").rglob("*.parquet"))
    assert sources
    for i, src in enumerate(sources):
        df = datasets.Dataset.from_parquet(str(src)).to_pandas()  # as aggregate_data reads it
        ours, theirs = tmp_path / f"ours-{i}.parquet", tmp_path / f"theirs-{i}.parquet"
        compat._to_parquet_with_hf_images_arrow(df, ours, features=features)
        io_utils.to_parquet_with_hf_images(df, theirs, features=features)
        assert parquet_pages(ours) == parquet_pages(theirs), src
        assert footer(ours) == footer(theirs), src
        assert pq.read_table(ours).equals(pq.read_table(theirs))


def test_episodes_metadata_one_file_per_input_matches_lerobots_own(
    tmp_path, two_inputs, monkeypatch
):
    """lerobot's aggregation with only `aggregate_metadata` replaced writes every other file
    byte for byte as lerobot alone does, and lerobot's episode rows, each input in a file of its
    own whose name its `meta/episodes/*` indices give."""
    ids = [repo_id_for(r) for r in two_inputs]

    def aggregated(name: str) -> Path:
        out = tmp_path / name
        aggregate.aggregate_datasets(
            ids, f"local/{name}", roots=two_inputs, aggr_root=out, concatenate_data=False
        )
        return out

    theirs = aggregated("theirs")
    with monkeypatch.context() as m:
        m.setattr(aggregate, "aggregate_metadata", compat._aggregate_metadata_one_file_per_input)
        ours = aggregated("ours")

    def files(root: Path) -> dict[str, bytes]:
        return {
            str(p.relative_to(root)): p.read_bytes()
            for p in sorted(root.rglob("*"))
            if p.is_file() and "meta/episodes" not in str(p.relative_to(root))
        }

    mine, lerobots = files(ours), files(theirs)
    assert "meta/info.json" in mine and "meta/stats.json" in mine
    assert mine.keys() == lerobots.keys()
    for rel in mine:
        assert mine[rel] == lerobots[rel], rel

    def episodes(root: Path) -> list[tuple[Path, pd.DataFrame]]:
        return [(p, pq.read_table(p).to_pandas()) for p in sorted(root.glob("meta/episodes/*/*"))]

    mine, lerobots = episodes(ours), episodes(theirs)
    assert [len(df) for _, df in mine] == [3, 2] and [len(df) for _, df in lerobots] == [5]
    for path, df in mine:
        chunk, file = (int(part.split("-")[1]) for part in (path.parent.name, path.stem))
        assert (df["meta/episodes/chunk_index"] == chunk).all()
        assert (df["meta/episodes/file_index"] == file).all()
    where = ["meta/episodes/chunk_index", "meta/episodes/file_index"]
    rows = pd.concat([df for _, df in mine], ignore_index=True).drop(columns=where)
    assert rows.to_json() == lerobots[0][1].drop(columns=where).to_json()
    info = json.loads((ours / "meta/info.json").read_text())
    assert info["total_episodes"] == 5


@pytest.fixture
def hf_cache(tmp_path, monkeypatch) -> Path:
    """`datasets`' cache directory, empty, where this test can see what is written to it."""
    cache = tmp_path / "hf-datasets-cache"
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", cache)
    return cache


def test_episodes_read_in_memory_match_lerobots_own(two_inputs, hf_cache):
    """The episode metadata of a dataset with a file per episode and of one with one file: the
    same features, columns and rows as lerobot's `load_episodes`, with nothing cached."""
    ours = [compat._load_episodes_in_memory(root) for root in two_inputs]
    assert not hf_cache.exists()
    for mine, root in zip(ours, two_inputs, strict=True):
        theirs = LEROBOTS["load_episodes"](root)
        assert mine.features == theirs.features and mine.column_names == theirs.column_names
        assert mine.data.table.equals(theirs.data.table) and len(mine) == len(theirs) > 1
        assert mine[-1] == theirs[-1]
    assert hf_cache.exists()  # lerobot's own read went through the cache
    assert len(list((two_inputs[0] / "meta/episodes").glob("*/*.parquet"))) > 1


def test_a_growing_dataset_leaves_the_datasets_cache_alone(tmp_path, hf_cache, forced):
    """Every commit after the first resumes lerobot's writer on the grown dataset (as each
    finetune checkpoint does): none writes to ~/.cache/huggingface/datasets."""
    collect_small(tmp_path / "grown", "nav2d", 3, 5, flush_episodes=1)
    assert not hf_cache.exists()


def test_image_stats_match_lerobots_own(forced):
    """Stats from per-channel pixel counts equal lerobot's: min, max, count and the histogram
    quantiles exactly. Mean and std are exact float64 sums, checked against numpy in float64;
    lerobot's float32 running sums are not compared: on a narrow channel of 230k pixels its
    std is ~19% off (mean of squares minus squared mean, in float32)."""
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (100, 3, 48, 48), dtype=np.uint8)
    images[:, 1] = rng.integers(90, 101, (100, 48, 48))  # a narrow channel: edges inside
    images[::7, 2] = 255
    fractional = rng.normal(size=(5000, 2)).astype(np.float32)  # not pixels: lerobot's path
    cases = [(images, (0, 2, 3), True), (images[:1], (0, 2, 3), True), (fractional, 0, False)]
    with compat.lerobot_speedups() as active:  # as ccrig's writer runs it
        assert active
        ours = [cs.get_feature_stats(a, axis=ax, keepdims=k) for a, ax, k in cases]
    theirs = [cs.get_feature_stats(a, axis=ax, keepdims=k) for a, ax, k in cases]
    exact = images.astype(np.float64)
    for key, value in (("mean", exact.mean((0, 2, 3))), ("std", exact.std((0, 2, 3)))):
        np.testing.assert_allclose(ours[0][key].reshape(-1), value, rtol=1e-5, err_msg=key)
    for mine, ref in zip(ours, theirs, strict=True):
        assert mine.keys() == ref.keys()
        for key in ref:
            assert mine[key].shape == ref[key].shape and mine[key].dtype == ref[key].dtype, key
            if key not in ("mean", "std") or mine is not ours[0]:
                np.testing.assert_array_equal(mine[key], ref[key], err_msg=key)


def test_lerobot_speedups_apply_only_inside_ccrigs_writer():
    """Outside ccrig's writer, every caller of lerobot in the process runs lerobot's own code.
    Not forced: the installed lerobot must be the verified one (what pyproject pins)."""
    assert LEROBOTS["embed_images"] is not compat._embed_images_batched
    assert LEROBOTS["update"] is compat._lerobot_stats_update
    assert lerobots_own_in_place()
    with compat.lerobot_speedups() as active, compat.lerobot_speedups():
        assert active, f"lerobot {importlib.metadata.version('lerobot')} is not verified"
        assert replacements_in_place()
    assert lerobots_own_in_place()
    assert aggregate.to_parquet_with_hf_images is io_utils.to_parquet_with_hf_images
    assert aggregate.aggregate_metadata.__module__ == aggregate.__name__


def test_lerobot_speedups_stand_down_on_another_lerobot(monkeypatch):
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.7.0")
    with compat.lerobot_speedups() as active:
        assert not active and writer.embed_images is io_utils.embed_images
        assert lerobots_own_in_place()


@pytest.mark.parametrize("first_out", ["first in", "last in"])
def test_lerobot_speedups_two_threads_interleaved(forced, first_out):
    """Two threads enter one after the other and leave in either order: the replacements are
    in place while either is inside, lerobot's own exactly when the last one has left."""
    steps = {t: {e: threading.Event() for e in ("in", "leave", "out")} for t in ("a", "b")}
    seen: dict[str, bool] = {}

    def inside(name: str) -> None:
        with compat.lerobot_speedups() as active:
            seen[name] = active and replacements_in_place()
            steps[name]["in"].set()
            assert steps[name]["leave"].wait(30)
        steps[name]["out"].set()

    threads = {t: threading.Thread(target=inside, args=(t,)) for t in ("a", "b")}
    try:
        threads["a"].start()
        assert steps["a"]["in"].wait(30) and replacements_in_place()
        threads["b"].start()
        assert steps["b"]["in"].wait(30) and replacements_in_place()
        leaving = ["a", "b"] if first_out == "first in" else ["b", "a"]
        steps[leaving[0]]["leave"].set()
        assert steps[leaving[0]]["out"].wait(30)
        assert replacements_in_place()  # the other is still inside
        steps[leaving[1]]["leave"].set()
        assert steps[leaving[1]]["out"].wait(30)
        assert lerobots_own_in_place()
        assert seen == {"a": True, "b": True}
    finally:
        for t in ("a", "b"):
            steps[t]["leave"].set()
            threads[t].join(30)
    assert compat._swap_depth == 0


def test_lerobot_speedups_many_threads_racing(forced):
    """Four threads entering and leaving at once, many times over: each sees the replacements
    while inside, and lerobot's own are back when all have left."""
    start = threading.Barrier(4)
    failures: list[str] = []

    def churn() -> None:
        start.wait(30)
        for _ in range(50):
            with compat.lerobot_speedups(), compat.lerobot_speedups():
                if not replacements_in_place():
                    failures.append("a thread inside saw lerobot's own")

    threads = [threading.Thread(target=churn) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not failures and lerobots_own_in_place() and compat._swap_depth == 0
