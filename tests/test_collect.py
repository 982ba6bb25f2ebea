"""`ccrig collect` / `ccrig info`: real LeRobot datasets, determinism, crash safety, bad input."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import ccrig_cli, collect_small

from ccrig_data.appender import DatasetAppender
from ccrig_data.collect import rollout_random_episode
from ccrig_data.columns import read_columns
from ccrig_data.config import CollectConfig
from ccrig_data.dataset import open_dataset
from ccrig_data.envs import make_env
from ccrig_data.info import dataset_summary
from ccrig_data.journal import write_journal

CCRIG = [sys.executable, "-c", "from cli.main import main; main()"]


def image_bytes(root: Path) -> list[bytes]:
    out = []
    for path in sorted((root / "data").glob("*/*.parquet")):
        out += [img["bytes"] for img in pq.read_table(path).column("observation.image").to_pylist()]
    return out


def test_dataset_opens_in_lerobot_with_the_frames_written(nav2d_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/nav2d", root=nav2d_dataset)
    assert ds.num_episodes == 24 and ds.num_frames == 24 * (1 + 10) and ds.fps == 10  # s0 + 10
    assert ds.meta.robot_type == "ccrig_point_robot"
    assert set(ds.meta.tasks.index) == {"random interaction"}
    env = make_env("nav2d", horizon=10)
    expected = rollout_random_episode(env, 3, CollectConfig(env="nav2d", horizon=10, seed=0))
    for t in (0, 1, 10):  # s0, the first and the last trajectory frame
        item = ds[3 * 11 + t]
        assert int(item["episode_index"]) == 3 and int(item["frame_index"]) == t
        image = (item["observation.image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        np.testing.assert_array_equal(image, expected["observation.image"][t])  # lossless
        np.testing.assert_allclose(
            item["observation.state"].numpy(), expected["observation.state"][t]
        )
        np.testing.assert_allclose(item["action"].numpy(), expected["action"][t])
        np.testing.assert_allclose(item["context.color"].numpy(), expected["context.color"][t])


def test_context_is_constant_within_episodes_and_differs_across(nav2d_dataset):
    cols = read_columns(nav2d_dataset, ["episode_index", "context.color", "context.walls"])
    colours = []
    for ep in range(24):
        rows = cols["context.color"][cols["episode_index"] == ep]
        assert np.all(rows == rows[0])
        colours.append(rows[0])
    assert len(np.unique(np.round(colours, 5), axis=0)) == 24
    assert len(np.unique(cols["context.walls"])) > 3


def test_actions_are_uniform_plus_ou_and_clipped(pusher_dataset):
    cols = read_columns(pusher_dataset, ["action", "context_frame"])
    actions = cols["action"][~cols["context_frame"].reshape(-1)]
    assert actions.shape == (120, 2) and actions.dtype == np.float32
    assert actions.min() >= -1 and actions.max() <= 1 and actions.std() > 0.3


def test_a_pusher_episode_starts_with_its_context_frame_the_task_start(pusher_dataset):
    """s0 is the scene at the task start (what evaluation's s0 shows), not the random start;
    RL never sees a transition out of it."""
    from ccrig_data.envs.pusher import HAND_START, PUCK_START
    from ccrig_train.latents import dataset_latents

    names = ["episode_index", "frame_index", "context_frame", "observation.state", "action"]
    cols = read_columns(pusher_dataset, names)
    is_context = cols["context_frame"].reshape(-1)
    np.testing.assert_array_equal(is_context, cols["frame_index"].reshape(-1) == 0)
    np.testing.assert_allclose(
        cols["observation.state"][is_context],
        np.tile([*HAND_START, *PUCK_START], (12, 1)),
        atol=1e-6,
    )
    assert not cols["action"][is_context].any()
    env = make_env("pusher", horizon=10)
    episode = rollout_random_episode(env, 5, CollectConfig(env="pusher", horizon=10, seed=0))
    env_seed = int(np.random.SeedSequence([0, 5]).generate_state(2)[0])
    task_start, _ = env.reset(seed=env_seed)  # evaluation's reset with the same seed
    np.testing.assert_array_equal(episode["observation.image"][0], task_start["image"])
    assert not np.array_equal(episode["observation.image"][1], task_start["image"])
    latents = dataset_latents(pusher_dataset, "oracle")
    assert len(latents.obs) == 120 and latents.frame_index.min() == 1


def test_same_seed_same_dataset_and_other_seed_differs(tmp_path, nav2d_dataset):
    again = collect_small(tmp_path / "again", "nav2d", 24, 10)
    other = collect_small(tmp_path / "other", "nav2d", 24, 10, seed=1)
    assert image_bytes(again) == image_bytes(nav2d_dataset)
    assert image_bytes(other) != image_bytes(nav2d_dataset)


def test_resume_equals_uninterrupted_and_commits_every_flush(tmp_path, nav2d_dataset):
    root = tmp_path / "resumed"
    collect_small(root, "nav2d", 7, 10, flush_episodes=3)
    assert open_dataset(root).num_episodes == 7
    from ccrig_data.collect import collect

    collect(
        CollectConfig(
            env="nav2d", episodes=24, horizon=10, out=str(root), workers=1, flush_episodes=5
        ),
        resume=True,
        progress=False,
    )
    assert image_bytes(root) == image_bytes(nav2d_dataset)
    a = read_columns(root, ["index", "episode_index", "frame_index", "observation.state"])
    b = read_columns(nav2d_dataset, ["index", "episode_index", "frame_index", "observation.state"])
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not (tmp_path / ".resumed.ccrig-staging").exists()
    recorded = json.loads((root / "meta" / "ccrig_collect.json").read_text())
    assert recorded["episodes"] == 24 and recorded["flush_episodes"] == 5  # not the first 7's


@pytest.mark.slow  # two worker processes, each importing lerobot (~17 s of CPU of test-fast's
# ~235); test_merge's slow three-worker collection checks the same pixel for pixel
def test_worker_processes_write_the_same_dataset(tmp_path, nav2d_dataset):
    from ccrig_data.collect import collect

    root = tmp_path / "parallel"
    collect(
        CollectConfig(env="nav2d", episodes=24, horizon=10, out=str(root), workers=2),
        progress=False,
    )
    assert image_bytes(root) == image_bytes(nav2d_dataset)


@pytest.mark.slow
def test_the_progress_of_parallel_parts_shows_before_any_commit_and_the_merge(tmp_path):
    """Each part writes its first episode, then its env holds at the next reset until the test
    opens the gate: nothing is committed yet (a part commits every 50 episodes or, here, hour),
    so a bar that counted commits would stay at 0/4 until the merge; it counts written episodes."""
    gate, out = tmp_path / "gate", tmp_path / "gated"
    env = {**os.environ, "CCRIG_TEST_GATE": str(gate)}
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), env.get("PYTHONPATH", "")])
    args = ["collect", "--env", "goal_envs:ccrig_test/GatedDot-v0", "--episodes", "4",
            "--horizon", "3", "--workers", "2", "--flush-seconds", "3600", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(
        [*CCRIG, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env
    )
    seen = bytearray()
    os.set_blocking(proc.stdout.fileno(), False)
    deadline = time.monotonic() + 240
    try:
        while not re.search(rb"\b[1-4]/4\b", seen) and proc.poll() is None:
            assert time.monotonic() < deadline, f"no progress shown: {seen.decode()!r}"
            seen += proc.stdout.read() or b""
            time.sleep(0.1)
        assert proc.poll() is None, f"finished with its env held: {seen.decode()!r}"
        assert not (tmp_path / ".gated.ccrig-parts/shard-0-of-2").exists()  # nothing committed
        gate.touch()
        os.set_blocking(proc.stdout.fileno(), True)
        seen += proc.stdout.read()
        assert proc.wait(timeout=240) == 0, seen.decode()
    finally:
        proc.kill()
        proc.wait()
    assert b"merged 2 parts" in seen and open_dataset(out).num_episodes == 4


def test_workers_run_at_most_a_few_episodes_ahead_of_the_writer(monkeypatch):
    from concurrent.futures import ProcessPoolExecutor

    from ccrig_data import collect as collect_mod

    submitted = []
    real = ProcessPoolExecutor.submit

    def counting(self, fn, /, *args, **kwargs):
        submitted.append(args[0])
        return real(self, fn, *args, **kwargs)

    monkeypatch.setattr(ProcessPoolExecutor, "submit", counting)
    config = CollectConfig(env="nav2d", episodes=8, horizon=5, out="unused", workers=1)
    here = collect_mod._make_env(config)
    episodes = collect_mod._episodes(config, range(8), workers=1)
    for taken in range(1, 9):
        episode = next(episodes)  # the writer takes one; the pool may refill, not race ahead
        assert len(submitted) <= taken + collect_mod.IN_FLIGHT_PER_WORKER
        expected = rollout_random_episode(here, taken - 1, config)
        np.testing.assert_array_equal(episode["action"], expected["action"])
    assert submitted == list(range(8))


@pytest.mark.slow
def test_kill_minus_9_keeps_committed_episodes_readable_then_resume_completes(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "killed"

    def args(episodes: int) -> list[str]:
        return ["collect", "--env", "nav2d", "--episodes", str(episodes), "--horizon", "10",
                "--out", str(root), "--workers", "1", "--quiet"]  # fmt: skip

    proc = subprocess.Popen([*CCRIG, *args(400)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    info = root / "meta" / "info.json"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if info.exists() and json.loads(info.read_text())["total_episodes"] >= 20:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "collection finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ds = LeRobotDataset("local/killed", root=root)  # lerobot itself opens it, no repair step
    committed = ds.num_episodes
    assert committed >= 20 and committed % 10 == 0 and ds.num_frames == 11 * committed
    assert len(ds.hf_dataset) == ds.num_frames
    before = image_bytes(root)
    target = committed + 5
    resumed = ccrig_cli(*args(target), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    ds = LeRobotDataset("local/killed", root=root)
    assert ds.num_episodes == target
    assert image_bytes(root)[: len(before)] == before  # earlier episodes untouched
    fresh = collect_small(tmp_path / "fresh", "nav2d", target, 10)
    assert image_bytes(root) == image_bytes(fresh)


def test_interrupted_commit_is_rolled_forward(tmp_path, nav2d_dataset):
    root = tmp_path / "torn"
    collect_small(root, "nav2d", 4, 10)
    env = make_env("nav2d", horizon=10)
    episode = rollout_random_episode(env, 4, CollectConfig(env="nav2d", horizon=10))
    appender = DatasetAppender(root)
    appender.add_episode(episode, "random interaction")
    appender._writer.finalize()
    appender._writer = None
    write_journal(root, appender.staging)
    journal = json.loads((root / "meta/ccrig_commit.json").read_text())
    first = journal["files"][0]
    os.replace(appender.staging / first, root / first)  # crash after moving one file
    ds = open_dataset(root)
    assert ds.num_episodes == 5 and ds.num_frames == 5 * 11
    assert not (root / "meta/ccrig_commit.json").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env", "cartpole"], "unknown env"),
        (["--episodes", "0"], "--episodes must be positive"),
        (["--horizon", "1"], "--horizon must be at least 2"),
        (["--workers", "-1"], "--workers must be >= 0"),
    ],
)
def test_bad_arguments_fail_with_one_line_and_touch_nothing(tmp_path, args, message):
    out = tmp_path / "ds"
    result = ccrig_cli("collect", "--out", str(out), "--env", "nav2d", *args)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and message in result.stderr
    assert not out.exists()


@pytest.mark.slow
def test_existing_output_is_never_overwritten_without_asking(tmp_path, nav2d_dataset):
    root = tmp_path / "mine"
    collect_small(root, "nav2d", 3, 10)
    before = image_bytes(root)
    result = ccrig_cli(
        "collect", "--env", "nav2d", "--episodes", "3", "--horizon", "10", "--out", str(root)
    )
    assert result.returncode == 2 and "--resume" in result.stderr and "--overwrite" in result.stderr
    result = ccrig_cli(
        "collect",
        "--env",
        "nav2d",
        "--episodes",
        "5",
        "--horizon",
        "10",
        "--seed",
        "9",
        "--out",
        str(root),
        "--resume",
    )
    assert result.returncode == 2 and "seed" in result.stderr
    assert image_bytes(root) == before
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    result = ccrig_cli(
        "collect", "--env", "nav2d", "--episodes", "3", "--out", str(precious), "--overwrite"
    )
    assert result.returncode == 2 and "not a LeRobot dataset" in result.stderr
    assert (precious / "notes.txt").read_text() == "keep me"
    result = ccrig_cli(
        "collect",
        "--env",
        "nav2d",
        "--episodes",
        "2",
        "--horizon",
        "10",
        "--seed",
        "4",
        "--out",
        str(root),
        "--overwrite",
        "--quiet",
    )
    assert result.returncode == 0 and open_dataset(root).num_episodes == 2


def test_info_summarises_ours_and_plain_lerobot_datasets(tmp_path, nav2d_dataset):
    summary = dataset_summary(nav2d_dataset)
    assert summary["episodes"] == 24 and summary["frames"] == 24 * 11 and summary["fps"] == 10
    assert summary["tasks"] == {"random interaction": 24}
    assert summary["features"]["observation.image"] == {"dtype": "image", "shape": [48, 48, 3]}
    assert summary["contexts"]["context.color"]["distinct_per_episode"] == 24
    result = ccrig_cli("info", str(nav2d_dataset))
    assert result.returncode == 0 and "context.walls" in result.stdout and "24" in result.stdout

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    plain = LeRobotDataset.create(
        "someone/arm",
        30,
        {"action": {"dtype": "float32", "shape": (3,), "names": None}},
        root=tmp_path / "plain",
        use_videos=False,
    )
    for _ in range(4):
        plain.add_frame({"action": np.zeros(3, np.float32), "task": "wave"})
    plain.save_episode()
    plain.finalize()
    summary = dataset_summary(tmp_path / "plain")
    assert (
        summary["episodes"] == 1 and summary["tasks"] == {"wave": 1} and summary["contexts"] == {}
    )
    result = ccrig_cli("info", str(tmp_path / "nothing"))
    assert result.returncode == 2 and "no LeRobot dataset" in result.stderr


def test_old_lerobot_versions_are_refused_with_conversion_advice(tmp_path, nav2d_dataset):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(nav2d_dataset, old)
    info = json.loads((old / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (old / "meta/info.json").write_text(json.dumps(info))
    result = ccrig_cli("info", str(old))
    assert result.returncode == 2 and "v2.1" in result.stderr and "convert" in result.stderr


def test_lerobots_image_writer_threads_write_the_same_dataset(tmp_path):
    """bench/collect.py measures lerobot's image-writer knobs; each writes the same bytes."""
    from ccrig_data.errors import CcrigError
    from ccrig_data.schema import dataset_features

    env = make_env("nav2d", horizon=10)
    config = CollectConfig(env="nav2d", horizon=10)
    episodes = [rollout_random_episode(env, i, config) for i in range(2)]
    features, robot = dataset_features(env.unwrapped), env.unwrapped.robot_type
    env.close()
    written = []
    for knobs in ((0, 0), (2, 0)):
        root = tmp_path / f"threads-{knobs[0]}"
        with DatasetAppender(root, features, robot, image_writer=knobs) as appender:
            for episode in episodes:
                appender.add_episode(episode, "random interaction")
        written.append(image_bytes(root))
    assert written[0] == written[1] and len(written[0]) == 2 * 11
    with pytest.raises(CcrigError, match="at least one thread"):
        DatasetAppender(tmp_path / "none", features, robot, image_writer=(0, 1))
    assert not (tmp_path / "none").exists()


def test_a_background_writer_writes_the_same_dataset_and_raises_an_episodes_failure(tmp_path):
    """finetune's writer thread: the same bytes as writing in the caller's thread; an episode
    that fails there raises at the next call and commits nothing of itself."""
    from ccrig_data.schema import dataset_features

    env = make_env("nav2d", horizon=10)
    config = CollectConfig(env="nav2d", horizon=10)
    episodes = [rollout_random_episode(env, i, config) for i in range(3)]
    features, robot = dataset_features(env.unwrapped), env.unwrapped.robot_type
    env.close()
    written = []
    for background in (False, True):
        root = tmp_path / f"background-{background}"
        with DatasetAppender(root, features, robot, background=background) as appender:
            for episode in episodes[:2]:
                appender.add_episode(episode, "random interaction", {"n": 1})
        written.append((image_bytes(root), (root / "meta/ccrig_episodes.jsonl").read_text()))
    assert written[0] == written[1] and len(written[0][0]) == 2 * 11
    bad = {k: v for k, v in episodes[2].items() if k != "action"}
    with pytest.raises(ValueError, match="action"):
        with DatasetAppender(root, background=True) as appender:
            appender.add_episode(bad, "random interaction")  # returns before it is written
            appender.add_episode(episodes[2], "random interaction")
    # raised at the second call or at the flush: either way nothing after the failure commits
    assert image_bytes(root) == written[0][0] and open_dataset(root).num_episodes == 2


def test_task_start_fraction_keeps_the_puck_at_the_task_start(tmp_path):
    """--task-start-fraction f: every 1/f-th episode starts the puck where tasks do (hand random),
    the others anywhere; the other episodes' data are those of f = 0 (no extra random draw)."""
    from conftest import collect_small

    from ccrig_data.envs.pusher import PUCK_START

    half = collect_small(tmp_path / "half", "pusher", 4, 3, task_start_fraction=0.5)
    none = collect_small(tmp_path / "none", "pusher", 4, 3)
    keys = ["episode_index", "frame_index", "observation.state"]
    cols_half, cols_none = read_columns(half, keys), read_columns(none, keys)
    first = cols_half["frame_index"] == 1  # frame 0 is the context frame (the task start)
    puck = cols_half["observation.state"][first][:, 2:]
    at_start = np.linalg.norm(puck - PUCK_START, axis=1) < 1e-3
    assert at_start.tolist() == [False, True, False, True]
    hand = cols_half["observation.state"][first][:, :2]
    assert np.ptp(hand[at_start], axis=0).min() > 0  # the hand still starts at random
    odd = np.isin(cols_half["episode_index"], [0, 2])
    np.testing.assert_array_equal(
        cols_half["observation.state"][odd], cols_none["observation.state"][odd]
    )
