"""Collection throughput: `ccrig collect` frames/s against raw step+render with the same processes.

The reference is the same random-policy episode loop (`rollout_random_episode`) in the same
number of processes with nothing written, measured in the same run, so the ratio says what the
dataset writer costs on this machine. Targets (issue 2): ratio >= 0.9, and a 1000 x 100 pusher
collection in <= 3 minutes on the 2-core machine.

    .venv/bin/python bench/collect.py                      # 1000 x 100 pusher, workers = cores
    .venv/bin/python bench/collect.py --episodes 200       # quicker

It also prints where the writer's time goes: recorded episodes written again through
`DatasetAppender` in this process alone, with lerobot's calls timed (ms per frame).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from pathlib import Path

from ccrig_data.collect import (
    CollectConfig,
    _init_worker,
    _make_env,
    _worker_rollout,
    collect,
    rollout_random_episode,
)


def raw_frames_per_second(config: CollectConfig, workers: int, episodes: int) -> float:
    """Step+render+policy in `workers` spawned processes, results discarded."""
    with mp.get_context("spawn").Pool(workers, _init_worker, (config,)) as pool:
        pool.map(_worker_rollout, range(workers), chunksize=1)  # warm up: imports, GL contexts
        start = time.perf_counter()
        for _ in pool.imap(_worker_rollout, range(episodes), chunksize=1):
            pass
        elapsed = time.perf_counter() - start
    return episodes * config.horizon / elapsed


def writer_breakdown(config: CollectConfig, episodes: int) -> dict[str, float]:
    """ms per frame of the writer alone and of the lerobot calls inside it (nested: stats
    are part of save_episode)."""
    import lerobot.datasets.dataset_writer as writer_mod
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from ccrig_data.dataset import RANDOM_TASK, DatasetAppender, dataset_features

    env = _make_env(config)
    recorded = [rollout_random_episode(env, i, config) for i in range(min(episodes, 10))]
    features, robot_type = dataset_features(env.unwrapped), env.unwrapped.robot_type
    env.close()
    spent = {"add_frame": 0.0, "save_episode": 0.0, "episode stats": 0.0, "resume": 0.0}
    timed = [
        (LeRobotDataset, "add_frame", "add_frame"),
        (LeRobotDataset, "save_episode", "save_episode"),
        (writer_mod, "compute_episode_stats", "episode stats"),
        (LeRobotDataset, "resume", "resume"),
    ]
    originals = [(owner, name, getattr(owner, name)) for owner, name, _ in timed]

    def timer(fn, key):
        def wrapped(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[key] += time.perf_counter() - start

        return wrapped

    for (owner, name, key), (_, _, fn) in zip(timed, originals, strict=True):
        setattr(
            owner,
            name,
            classmethod(timer(fn.__func__, key)) if name == "resume" else timer(fn, key),
        )
    out = Path(tempfile.mkdtemp(prefix="ccrig-bench-writer-")) / "ds"
    try:
        start = time.perf_counter()
        with DatasetAppender(out, features, robot_type) as appender:
            for i in range(episodes):
                appender.add_episode(recorded[i % len(recorded)], RANDOM_TASK)
        spent = {"writer in all": time.perf_counter() - start, **spent}
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)
        shutil.rmtree(out.parent)
    frames = episodes * config.horizon
    return {k: v / frames * 1e3 for k, v in spent.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="pusher")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--raw-episodes", type=int, default=100)
    parser.add_argument("--writer-episodes", type=int, default=100, help="0: no breakdown")
    args = parser.parse_args()

    out = Path(tempfile.mkdtemp(prefix="ccrig-bench-collect-")) / "ds"
    config = CollectConfig(
        env=args.env,
        episodes=args.episodes,
        horizon=args.horizon,
        out=str(out),
        workers=args.workers,
    )
    raw = raw_frames_per_second(config, args.workers, args.raw_episodes)
    start = time.perf_counter()
    collect(config, progress=False)
    wall = time.perf_counter() - start
    ours = args.episodes * args.horizon / wall
    shutil.rmtree(out.parent)

    print(f"env={args.env} episodes={args.episodes} horizon={args.horizon} workers={args.workers}")
    print(f"raw step+render   {raw:8.0f} frames/s")
    print(f"ccrig collect     {ours:8.0f} frames/s  (wall {wall:.1f} s, process start included)")
    print(f"ratio collect/raw {ours / raw:8.2f}  (target >= 0.9)")
    if (args.env, args.episodes, args.horizon) == ("pusher", 1000, 100):
        print(f"1000 x 100 pusher wall time {wall:.0f} s (target <= 180 s)")
    if args.writer_episodes:
        parts = writer_breakdown(config, args.writer_episodes)
        print(f"writer alone, ms per frame ({args.writer_episodes} episodes, one process):")
        print("  " + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()))


if __name__ == "__main__":
    main()
