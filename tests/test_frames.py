"""Bulk frame decoding: correctness against lerobot, the memmap cache, video features, pairs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import collect_small

from ccrig_data import frames as frames_mod
from ccrig_data.collect import collect
from ccrig_data.config import CollectConfig
from ccrig_data.dataset import dataset_fingerprint
from ccrig_data.errors import CcrigError
from ccrig_data.frames import (
    EpisodeOrder,
    load_frames,
    pair_rows,
    pick_image_key,
    read_rows,
    split_episodes,
)


@pytest.fixture(scope="module")
def nav2d(tmp_path_factory):
    return collect_small(tmp_path_factory.mktemp("data") / "nav2d", "nav2d", 12, 10)


@pytest.fixture(scope="module")
def video_dataset(tmp_path_factory):
    """Episodes of 5, 1 and 4 frames of 32x40 images stored as an mp4 video feature."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("video") / "vid"
    features = {
        "cam": {"dtype": "video", "shape": (32, 40, 3), "names": ["height", "width", "channels"]}
    }
    ds = LeRobotDataset.create("local/vid", 10, features, root=root, use_videos=True)
    rng = np.random.default_rng(0)
    originals = []
    for length in (5, 1, 4):
        base = rng.integers(40, 215, 3)
        for t in range(length):
            im = np.zeros((32, 40, 3), np.uint8) + base.astype(np.uint8)
            im[8:24, 4 + 6 * t : 14 + 6 * t] = 255 - base  # a block that moves with t
            originals.append(im)
            ds.add_frame({"cam": im, "task": "x"})
        ds.save_episode()
    ds.finalize()
    return root, np.stack(originals)


def test_images_match_lerobot_and_pairs_index(nav2d, tmp_path):
    from ccrig_data.dataset import open_dataset

    f = load_frames(nav2d, cache_dir=tmp_path)
    assert f.images.shape == (12 * 11, 48, 48, 3) and f.images.dtype == np.uint8
    assert isinstance(f.images, np.memmap)
    ds = open_dataset(nav2d)
    for i in range(len(ds)):  # every frame, across both data files
        ref = (ds[i]["observation.image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        np.testing.assert_array_equal(f.images[i], ref)
    assert (f.episode_index[f.first_frame] == f.episode_index).all()
    assert (f.frame_index[f.first_frame] == 0).all()


def test_parallel_tasks_place_every_row(nav2d, tmp_path, monkeypatch):
    """Small tasks (several per file, decoded in any order) still land every row in place."""
    from ccrig_data.columns import data_files, read_columns

    whole = load_frames(nav2d, cache_dir=tmp_path / "whole")
    monkeypatch.setattr(frames_mod, "CHUNK", 7)  # tasks of 1-2 episodes, files split up
    tasks, total = frames_mod._row_group_tasks(data_files(nav2d))
    assert total == 12 * 11 and len(tasks) > len(data_files(nav2d))
    small = load_frames(nav2d, cache_dir=tmp_path / "small")
    np.testing.assert_array_equal(small.images, whole.images)
    cols = read_columns(nav2d, ["episode_index", "frame_index"])
    np.testing.assert_array_equal(small.episode_index, cols["episode_index"].reshape(-1))
    np.testing.assert_array_equal(small.frame_index, cols["frame_index"].reshape(-1))


def test_png_rows_stored_as_paths_are_read_from_disk(tmp_path):
    import cv2
    import pyarrow as pa

    ims = [np.full((4, 4, 3), v, np.uint8) for v in (10, 200)]
    pngs = [cv2.imencode(".png", im)[1].tobytes() for im in ims]
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "b.png").write_bytes(pngs[1])
    col = pa.StructArray.from_arrays(
        [pa.array([pngs[0], None], pa.binary()), pa.array([None, "images/b.png"])],
        ["bytes", "path"],
    )
    data, offsets = frames_mod._png_buffer(col, tmp_path, "the test column")
    out = np.zeros((2, 4, 4, 3), np.uint8)
    frames_mod._decode_into(data, offsets, out, "the test images")
    np.testing.assert_array_equal(out, np.stack(ims))


def test_pairs_never_cross_episodes_and_split_by_episode(nav2d, tmp_path):
    f = load_frames(nav2d, cache_dir=tmp_path)
    train, val = split_episodes(f.episode_index, 0.25, seed=0)
    assert len(val) == 3 and not set(train) & set(val) and len(train) + len(val) == 12
    rows = pair_rows(f, train)
    assert set(f.episode_index[rows]) == set(train)
    assert (f.episode_index[f.first_frame[rows]] == f.episode_index[rows]).all()


def test_episode_order_finds_neighbours_and_draws_within_each_episode():
    episode_index = np.array([1, 0, 1, 0, 0, 2, 1])  # stored out of order
    frame_index = np.array([2, 1, 0, 0, 2, 0, 1])
    images = np.zeros((7, 1, 1, 3), np.uint8)
    f = frames_mod.Frames(Path("."), "x", images, episode_index, frame_index, np.zeros(7, int))
    episodes = EpisodeOrder.of(f)
    # episode 0: rows 3, 1, 4; episode 1: rows 2, 6, 0; episode 2: row 5 alone
    assert list(episodes.neighbour(np.arange(7))) == [6, 4, 6, 1, 1, 5, 0]
    rows = np.repeat(np.arange(7), 200)
    drawn = episodes.same_episode(rows, np.random.default_rng(0))
    assert (episode_index[drawn] == episode_index[rows]).all()
    assert {int(d) for d in drawn[rows == 0]} == {0, 2, 6}  # every frame of episode 1, itself too


def test_cache_reused_and_invalidated_on_append(nav2d, tmp_path, monkeypatch):
    root = tmp_path / "nav"
    shutil.copytree(nav2d, root)
    load_frames(root, cache_dir=tmp_path / "cache")
    (cached,) = (tmp_path / "cache").glob("*.npy")

    def fail(*args, **kwargs):
        raise AssertionError("decoded again although the cache is valid")

    monkeypatch.setattr(frames_mod, "_decode_image_feature", fail)
    assert len(load_frames(root, cache_dir=tmp_path / "cache")) == 12 * 11
    monkeypatch.undo()
    before = dataset_fingerprint(root)
    config = CollectConfig(env="nav2d", episodes=13, horizon=10, out=str(root), workers=1)
    collect(config, resume=True, progress=False)
    assert dataset_fingerprint(root) != before
    f = load_frames(root, cache_dir=tmp_path / "cache")
    assert len(f) == 13 * 11 and len(list((tmp_path / "cache").glob("*.npy"))) == 2
    np.testing.assert_array_equal(f.images[: 12 * 11], np.load(cached))


def test_interrupted_decode_leaves_no_cache(nav2d, tmp_path, monkeypatch):
    real = frames_mod._write_all

    def interrupted(fd, data, offset):
        real(fd, data, offset)  # some frames are in the file, then Ctrl-C
        raise KeyboardInterrupt

    monkeypatch.setattr(frames_mod, "_write_all", interrupted)
    with pytest.raises(KeyboardInterrupt):
        load_frames(nav2d, cache_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_undecodable_image_is_a_clear_error(tmp_path):
    data = np.frombuffer(b"\x89PNG not really", np.uint8)
    with pytest.raises(CcrigError, match="an image of f.parquet .frames 7 to 7. could not be"):
        where = "f.parquet (frames 7 to 7)"
        frames_mod._decode_into(
            data, np.array([0, len(data)]), np.zeros((1, 4, 4, 3), np.uint8), where
        )


def test_resize_to_64(nav2d, tmp_path):
    native = load_frames(nav2d, cache_dir=tmp_path)
    resized = load_frames(nav2d, image_size=64, cache_dir=tmp_path)
    assert resized.images.shape == (12 * 11, 64, 64, 3)
    np.testing.assert_array_equal(resized.images, frames_mod.resize_images(native.images, 64))


def test_decoder_reads_what_cv2_reads_at_any_size():
    """PNG (RGB, grey, 16-bit) and JPEG bytes, some at other sizes, in one batch: each frame
    equals cv2's decode, resized like the encoder resizes."""
    import cv2

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 8, 8, 3), dtype=np.uint8)
    blobs = [
        cv2.imencode(".png", rgb[0])[1],
        cv2.imencode(".png", rgb[1][:, :, 0])[1],  # grey
        cv2.imencode(".png", rgb[2].astype(np.uint16) * 256 + 7)[1],  # 16-bit
        cv2.imencode(".jpg", rgb[3])[1],
        cv2.imencode(".png", cv2.resize(rgb[4], (12, 10)))[1],  # another size, mid-batch
        cv2.imencode(".png", rgb[5])[1],
    ]
    data = np.concatenate(blobs)
    offsets = np.r_[0, np.cumsum([len(b) for b in blobs])]
    out = np.zeros((6, 8, 8, 3), np.uint8)
    frames_mod._decode_into(data, offsets, out, "the test images")
    for i, blob in enumerate(blobs):
        expected = frames_mod.resize_images(cv2.imdecode(blob, cv2.IMREAD_COLOR_RGB)[None], 8)
        tolerance = 1 if i == 3 else 0  # JPEG decoders may round differently
        assert np.abs(out[i].astype(int) - expected[0]).max() <= tolerance, i


def test_video_feature_loads_resized(video_dataset, tmp_path):
    root, originals = video_dataset
    f = load_frames(root, cache_dir=tmp_path)
    assert f.image_key == "cam" and f.images.shape == (10, 48, 48, 3)
    expected = frames_mod.resize_images(originals, 48).astype(int)
    assert np.abs(f.images.astype(int) - expected).mean() < 8  # lossy video codec
    assert list(f.episode_index) == [0] * 5 + [1] + [2] * 4
    rows = pair_rows(f, np.array([0, 1, 2]))
    assert 1 not in set(f.episode_index[rows])  # the one-frame episode has no pair


def test_image_key_choice_and_errors():
    img = {"dtype": "image"}
    assert pick_image_key({"a": img, "s": {"dtype": "float32"}}, None) == "a"
    with pytest.raises(CcrigError, match="several.*a, b"):
        pick_image_key({"a": img, "b": {"dtype": "video"}}, None)
    with pytest.raises(CcrigError, match="no image"):
        pick_image_key({"s": {"dtype": "float32"}}, None)
    with pytest.raises(CcrigError, match="candidates: a"):
        pick_image_key({"a": img}, "nope")


def test_non_v3_dataset_gets_conversion_advice(nav2d, tmp_path):
    root = tmp_path / "old"
    shutil.copytree(nav2d / "meta", root / "meta")
    info = json.loads((root / "meta" / "info.json").read_text())
    info["codebase_version"] = "v2.1"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(CcrigError, match="convert_dataset_v21_to_v30"):
        load_frames(root, cache_dir=tmp_path)


def test_read_rows_reads_the_cache_without_keeping_it_resident(tmp_path):
    """encode_frames walks the whole frame cache; through the map, all of it would stay resident."""

    def resident_file_mb() -> float:
        status = open("/proc/self/status").read()
        return int(status.split("RssFile:")[1].split()[0]) / 1024

    path = tmp_path / "cache.npy"
    images = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=(1024, 64, 64, 16))
    images[:] = (np.arange(1024) % 251).astype(np.uint8)[:, None, None, None]  # 64 MiB
    del images
    images = np.load(path, mmap_mode="r")
    before = resident_file_mb()
    chunks = [read_rows(images, slice(s, min(s + 100, 1024))) for s in range(0, 1024, 100)]
    firsts = np.repeat(np.arange(0, 1024, 8), 3)  # a few rows per "episode", repeated
    picked = read_rows(images, firsts)
    assert resident_file_mb() - before < 16
    np.testing.assert_array_equal(picked, images[firsts])
    np.testing.assert_array_equal(np.concatenate(chunks), images)  # reads through the map
    assert resident_file_mb() - before > 48  # which the measure above would have seen
    np.testing.assert_array_equal(read_rows(np.asarray(images), slice(3, 5)), images[3:5])
