"""Collection scaling: `ccrig collect --workers K` (K part writers, merged at the end) against one.

rate(1) is one worker process stepping, rendering and writing its dataset; rate(K) is the whole
`collect --workers K` (process start, K part writers, the merge), both measured in this run.
Target (scale-out issue): rate(K) / (K x rate(1)) >= 0.9 with K = 2 here.

    .venv/bin/python bench/collect.py                     # 400 x 50 pusher, K = cores
    .venv/bin/python bench/collect.py --episodes 200      # quicker

It also prints where the writer's time goes: recorded episodes written again through
`DatasetAppender` in this process alone, with lerobot's calls timed (ms per frame; target
<= 0.3 ms in all), for each setting of lerobot's image-writer knobs (threads, processes: PNGs
written in the background; lerobot's batch_encoding_size is for video features only).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import tempfile
import time
from pathlib import Path

from ccrig_data.collect import (
    _collect_part,
    _make_env,
    collect,
    rollout_random_episode,
)
from ccrig_data.config import CollectConfig

# (threads, processes), lerobot's default first; each process runs its own `threads` threads
IMAGE_WRITER_KNOBS = [(0, 0), (1, 0), (4, 0), (1, 1), (4, 1)]


def one_worker_frames_per_second(config: CollectConfig) -> float:
    """One part worker in this process: what each of K workers does, on one core."""
    one = dataclasses.replace(config, shard="0/1", out=config.out + "-one")
    start = time.perf_counter()
    _collect_part(one, 0)
    return config.episodes * config.horizon / (time.perf_counter() - start)


def k_workers(config: CollectConfig) -> tuple[float, float]:
    """frames/s of the whole `collect --workers K`, and the seconds its merge took."""
    import ccrig_data.merge as merge_mod

    spent = [0.0]
    merge_into = merge_mod.merge_into

    def timed(*args, **kwargs):
        start = time.perf_counter()
        try:
            return merge_into(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - start

    merge_mod.merge_into = timed
    try:
        start = time.perf_counter()
        collect(config, progress=False)
        wall = time.perf_counter() - start
    finally:
        merge_mod.merge_into = merge_into
    return config.episodes * config.horizon / wall, spent[0]


def writer_breakdown(
    config: CollectConfig, episodes: int, image_writer: tuple[int, int]
) -> dict[str, float]:
    """ms per frame of the writer alone and of the lerobot calls inside it (nested: stats
    are part of save_episode), with lerobot's (image_writer_threads, image_writer_processes)."""
    import lerobot.datasets.dataset_writer as writer_mod
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from ccrig_data.appender import DatasetAppender
    from ccrig_data.schema import RANDOM_TASK, dataset_features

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
        with DatasetAppender(out, features, robot_type, image_writer=image_writer) as appender:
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
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--horizon", type=int, default=50)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="K")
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
    try:
        one = one_worker_frames_per_second(config)
        many, merge_s = k_workers(config)
    finally:
        shutil.rmtree(out.parent)
    ratio = many / (args.workers * one)
    print(f"env={args.env} episodes={args.episodes} horizon={args.horizon}")
    print(f"1 worker          {one:8.0f} frames/s")
    print(f"{args.workers} workers         {many:8.0f} frames/s  (merge {merge_s:.1f} s of it)")
    print(f"scaling ratio     {ratio:8.2f}  rate(K) / (K x rate(1)), target >= 0.9")
    if args.writer_episodes:
        print(f"writer alone, ms per frame ({args.writer_episodes} episodes, one process;"
              " target <= 0.3 in all):")  # fmt: skip
        for knobs in IMAGE_WRITER_KNOBS:
            parts = writer_breakdown(config, args.writer_episodes, knobs)
            print(f"  threads {knobs[0]} processes {knobs[1]}: "
                  + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()))  # fmt: skip


if __name__ == "__main__":
    main()
