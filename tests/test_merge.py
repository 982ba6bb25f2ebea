"""Sharded collection (`collect --shard I/N`), `ccrig merge`, and goal envs from outside ccrig.

The shards are written by separate `ccrig collect` calls, as the cluster recipe in README runs them."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ccrig_cli, collect_small, wait_until_gone

from ccrig_data.appender import DatasetAppender
from ccrig_data.columns import read_columns, read_episode_records
from ccrig_data.errors import CcrigError
from ccrig_data.merge import merge

CCRIG = [sys.executable, "-c", "from cli.main import main; main()"]
COLUMNS = ["episode_index", "frame_index", "observation.state", "action", "context.color"]


def collect_args(out: Path, *extra: str) -> list[str]:
    return ["collect", "--env", "pusher", "--episodes", "7", "--horizon", "5", "--workers", "1",
            "--out", str(out), "--quiet", *extra]  # fmt: skip


def frames(root: Path) -> dict[str, np.ndarray]:
    from ccrig_data.frames import load_frames

    cols = read_columns(root, COLUMNS)
    cols["image"] = np.asarray(load_frames(root, cache_dir=root.parent / "cache").images)
    return cols


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> tuple[Path, list[Path]]:
    """The unsharded collection and its 3 shards, each written by its own `ccrig collect` call."""
    root = tmp_path_factory.mktemp("shards")
    for i in range(3):
        done = ccrig_cli(*collect_args(root / f"shard{i}", "--shard", f"{i}/3"))
        assert done.returncode == 0, done.stderr
    done = ccrig_cli(*collect_args(root / "whole"))
    assert done.returncode == 0, done.stderr
    return root / "whole", [root / f"shard{i}" for i in range(3)]


def test_the_merge_of_three_shards_is_the_unsharded_collection(shards, tmp_path):
    whole, parts = shards
    assert [json.loads((p / "meta/info.json").read_text())["total_episodes"] for p in parts] == [
        2,
        2,
        3,
    ]
    done = ccrig_cli("merge", str(tmp_path / "merged"), *map(str, [parts[2], parts[0], parts[1]]))
    assert done.returncode == 0, done.stderr
    merged = tmp_path / "merged"
    want, got = frames(whole), frames(merged)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)  # pixel for pixel
    stats = json.loads((merged / "meta/stats.json").read_text())
    expected = json.loads((whole / "meta/stats.json").read_text())
    for feature, values in expected.items():
        for stat in ("mean", "std", "min", "max", "count"):
            np.testing.assert_allclose(
                stats[feature][stat], values[stat], rtol=1e-5, atol=1e-6, err_msg=feature
            )
    config = json.loads((merged / "meta/ccrig_collect.json").read_text())
    unsharded = json.loads((whole / "meta/ccrig_collect.json").read_text())
    assert {**config, "out": None} == {**unsharded, "out": None} and config["shard"] is None
    grown = ccrig_cli("collect", "--env", "pusher", "--episodes", "8", "--horizon", "5",
                  "--workers", "1", "--out", str(merged), "--quiet", "--resume")  # fmt: skip
    assert grown.returncode == 0, grown.stderr  # the merged collection continues like any other
    assert json.loads((merged / "meta/info.json").read_text())["total_episodes"] == 8


@pytest.mark.slow
def test_collect_with_workers_writes_parts_and_merges_them_into_the_same_collection(
    shards, tmp_path
):
    whole, _ = shards
    out = tmp_path / "parallel"
    done = ccrig_cli(*collect_args(out)[:-3], "--workers", "3", "--out", str(out), "--quiet")
    assert done.returncode == 0, done.stderr
    want, got = frames(whole), frames(out)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)  # pixel for pixel
    config = json.loads((out / "meta/ccrig_collect.json").read_text())
    assert config["workers"] == 3 and config["shard"] is None and config["out"] == str(out)
    assert not list(tmp_path.glob(".parallel*"))  # parts, staging and lock are gone


@pytest.mark.slow
def test_kill_minus_9_of_a_parallel_collection_then_resume_equals_an_uninterrupted_one(tmp_path):
    out = tmp_path / "killed"
    # commits every 5 episodes, so each part has committed some long before its 50 are done
    args = ["collect", "--env", "nav2d", "--episodes", "100", "--horizon", "10", "--out", str(out),
            "--workers", "2", "--flush-episodes", "5", "--quiet"]  # fmt: skip
    token = f"{os.getpid()}-{time.monotonic_ns()}"
    env = os.environ | {"CCRIG_TEST_MARK": token}
    proc = subprocess.Popen(
        [*CCRIG, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )
    infos = [tmp_path / ".killed.ccrig-parts" / f"shard-{i}-of-2/meta/info.json" for i in (0, 1)]

    def committed() -> list[int]:
        return [json.loads(p.read_text())["total_episodes"] if p.exists() else 0 for p in infos]

    deadline = time.monotonic() + 120
    # kill once a part has committed: waiting for both let a fast part finish all 50 while a
    # loaded machine was still starting the other
    while time.monotonic() < deadline and proc.poll() is None and max(committed()) < 5:
        time.sleep(0.02)
    assert proc.poll() is None, "collection finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)  # the parent only: its part workers must die with it
    proc.wait()
    at_kill = committed()
    assert min(at_kill) <= 40, f"both parts were near done when killed: {at_kill}"
    # the kernel's SIGKILL ends them within moments (5 s: a loaded machine tears a ~1 GB
    # process down slowly), not by finishing their parts: at most the commit in flight lands
    assert not wait_until_gone(token, 5.0), "a part worker outlived its parent"
    after = committed()
    assert all(a <= k + 5 for a, k in zip(after, at_kill, strict=True)), (
        f"a part worker went on after its parent died: {at_kill} -> {after}"
    )
    assert not out.exists()
    again = ccrig_cli(*args)
    assert again.returncode == 2 and "pass --resume to continue it" in again.stderr
    resumed = ccrig_cli(*args, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    fresh = collect_small(tmp_path / "fresh", "nav2d", 100, 10)
    want, got = read_columns(fresh, COLUMNS), read_columns(out, COLUMNS)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    from test_collect import image_bytes

    assert image_bytes(out) == image_bytes(fresh)
    assert not (tmp_path / ".killed.ccrig-parts").exists()


def test_a_mismatched_or_unfinished_merge_is_one_line_and_writes_nothing(shards, tmp_path):
    whole, parts = shards
    nav2d = collect_small(tmp_path / "nav2d", "nav2d", 2, 5)
    out = tmp_path / "out"
    done = ccrig_cli("merge", str(out), str(parts[0]), str(nav2d))
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "features differ" in done.stderr
    assert not out.exists() and not list(tmp_path.glob(".out*"))
    again = Path(shutil.copytree(parts[1], tmp_path / "again"))
    with pytest.raises(CcrigError, match="both are shard 1/3"):
        merge(out, [parts[1], again])
    unfinished = collect_small(tmp_path / "unfinished", "pusher", 9, 5, shard="2/3")
    config = json.loads((unfinished / "meta/ccrig_collect.json").read_text())
    config["episodes"] = 12  # its block is now episodes 8..11, and it holds 3 of them
    (unfinished / "meta/ccrig_collect.json").write_text(json.dumps(config))
    with pytest.raises(CcrigError, match="holds 3 of its 4 episodes"):
        merge(out, [parts[0], unfinished])
    assert not out.exists()


def test_shards_of_different_collections_merge_with_a_note_saying_which_setting_differs(
    shards, tmp_path
):
    """Shard 0/3 of one seed with shards 1-2/3 of another: compatible datasets, so the merge is
    made, but it is not one collection, and a note says why (a likely slip, e.g. a forgotten
    --seed); the merged dataset records its inputs."""
    _, parts = shards
    other = tmp_path / "seed1"
    done = ccrig_cli(*collect_args(other, "--shard", "0/3", "--seed", "1"))
    assert done.returncode == 0, done.stderr
    out = tmp_path / "out"
    merged = ccrig_cli("merge", str(out), str(other), str(parts[1]), str(parts[2]))
    assert merged.returncode == 0, merged.stderr
    assert "shards come from different collections (seed 1 vs 0)" in merged.stderr
    assert (out / "meta/ccrig_merged_from.json").is_file()
    assert not (out / "meta/ccrig_collect.json").exists()
    quiet = ccrig_cli("merge", str(tmp_path / "same"), *map(str, parts))
    assert quiet.returncode == 0 and "different collections" not in quiet.stderr


@pytest.mark.slow  # a kill -9 of a merge in a process of its own, like the other kill tests
def test_an_interrupted_merge_leaves_no_output_and_the_next_one_completes(shards, tmp_path):
    _, parts = shards
    out = tmp_path / "merged"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    proc = subprocess.Popen([*CCRIG, "merge", str(out), *map(str, parts)], env=env)
    staging = tmp_path / ".merged.ccrig-merge"
    deadline = time.monotonic() + 120
    while not staging.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists()
    assert staging.exists(), "the merge finished before it could be killed"
    done = ccrig_cli("merge", str(out), *map(str, parts))
    assert done.returncode == 0, done.stderr
    assert not staging.exists()
    assert json.loads((out / "meta/info.json").read_text())["total_episodes"] == 7


def test_on_policy_records_keep_their_episodes_through_a_merge(tmp_path):
    from ccrig_data.collect import rollout_random_episode
    from ccrig_data.config import CollectConfig
    from ccrig_data.envs import make_env

    a = collect_small(tmp_path / "a", "nav2d", 3, 5)
    b = collect_small(tmp_path / "b", "nav2d", 2, 5, seed=1)
    episode = rollout_random_episode(make_env("nav2d", horizon=5), 0, CollectConfig(horizon=5))
    with DatasetAppender(b) as appender:
        appender.add_episode(episode, "reach", record={"goal_state": [1.0, 2.0]})
    merged = merge(tmp_path / "merged", [a, b])
    assert read_episode_records(merged) == {
        5: {"episode_index": 5, "goal_state": [1.0, 2.0]}
    }  # index 2 of b, after a's 3 episodes
    sources = json.loads((merged / "meta/ccrig_merged_from.json").read_text())
    assert [s["collect"]["seed"] for s in sources] == [0, 1]
    assert not (merged / "meta/ccrig_collect.json").exists()  # not one collection


def test_collect_from_a_goal_env_defined_outside_ccrig(tmp_path):
    out = tmp_path / "dot"
    done = ccrig_cli("collect", "--env", "goal_envs:ccrig_test/Dot-v0", "--episodes", "3", "--image-size", "16",
                 "--workers", "1", "--out", str(out), "--quiet")  # fmt: skip
    assert done.returncode == 0, done.stderr
    info = json.loads((out / "meta/info.json").read_text())
    assert info["robot_type"] == "ccrig_test_dot" and info["total_frames"] == 3 * 8
    assert info["features"]["observation.image"]["shape"] == [16, 16, 3]
    assert info["features"]["observation.state"]["names"] == ["x", "y"]
    cols = read_columns(out, ["context.color", "context_frame"])
    assert cols["context.color"].shape == (24, 3) and not cols["context_frame"].any()
    broken = ccrig_cli("collect", "--env", "goal_envs:ccrig_test/NoGoals-v0", "--episodes", "1",
                   "--out", str(tmp_path / "broken"))  # fmt: skip
    assert broken.returncode == 2 and broken.stderr.count("\n") == 1
    assert "set_goal, render_goal" in broken.stderr and "protocol.py" in broken.stderr
    assert not (tmp_path / "broken").exists()


def test_the_fast_merge_writes_what_lerobots_own_aggregation_writes(tmp_path):
    """merge's scoped arrow writer against lerobot's `aggregate_datasets` run unpatched."""
    import pyarrow.parquet as pq
    from lerobot.datasets.aggregate import aggregate_datasets

    from ccrig_data.dataset import repo_id_for

    a = collect_small(tmp_path / "a", "pusher", 3, 5, flush_episodes=1)  # 3 episodes files
    b = collect_small(tmp_path / "b", "pusher", 2, 5, seed=1)
    ours = merge(tmp_path / "ours", [a, b])
    theirs = tmp_path / "theirs"
    ids = [repo_id_for(a), repo_id_for(b)]
    aggregate_datasets(ids, "local/theirs", roots=[a, b], aggr_root=theirs, concatenate_data=False)
    files = sorted(p.relative_to(theirs) for p in (theirs / "data").rglob("*.parquet"))
    assert files == sorted(p.relative_to(ours) for p in (ours / "data").rglob("*.parquet"))
    for rel in files:
        mine, lerobots = pq.ParquetFile(ours / rel), pq.ParquetFile(theirs / rel)
        assert mine.read().equals(lerobots.read())
        assert mine.metadata.num_row_groups == lerobots.metadata.num_row_groups  # per episode
        info = [
            json.loads(f.schema_arrow.metadata[b"huggingface"])["info"] for f in (mine, lerobots)
        ]
        assert info[0] == info[1]

    # meta/episodes: lerobot's rows (but each input in a file of its own, not appended to one
    # growing file), their meta/episodes indices naming the file that holds them
    def episodes(root: Path) -> list:
        return [(p, pq.read_table(p).to_pandas()) for p in sorted(root.glob("meta/episodes/*/*"))]

    mine, lerobots = episodes(ours), episodes(theirs)
    assert [len(df) for _, df in mine] == [3, 2] and [len(df) for _, df in lerobots] == [5]
    import pandas as pd

    for path, df in mine:
        assert (df["meta/episodes/file_index"] == int(path.stem.split("-")[1])).all()
    where = ["meta/episodes/chunk_index", "meta/episodes/file_index"]
    rows = pd.concat([df for _, df in mine], ignore_index=True).drop(columns=where)
    assert rows.to_json() == lerobots[0][1].drop(columns=where).to_json()
    again = merge(tmp_path / "again", [ours, a])  # a merged dataset merges again
    total = [json.loads((r / "meta/info.json").read_text())["total_frames"] for r in (ours, a)]
    assert len(read_columns(again, ["index"])["index"]) == sum(total) == 48
