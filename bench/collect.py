"""Collection throughput: `ccrig collect` frames/s against raw step+render with the same processes.

The reference is the same random-policy episode loop (`rollout_random_episode`) in the same
number of processes with nothing written, measured in the same run, so the ratio says what the
dataset writer costs on this machine. Targets (issue 2): ratio >= 0.9, and a 1000 x 100 pusher
collection in <= 3 minutes on the 2-core machine.

    .venv/bin/python bench/collect.py                      # 1000 x 100 pusher, workers = cores
    .venv/bin/python bench/collect.py --episodes 200       # quicker
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from pathlib import Path

from ccrig_data.collect import CollectConfig, _init_worker, _worker_rollout, collect


def raw_frames_per_second(config: CollectConfig, workers: int, episodes: int) -> float:
    """Step+render+policy in `workers` spawned processes, results discarded."""
    with mp.get_context("spawn").Pool(workers, _init_worker, (config,)) as pool:
        pool.map(_worker_rollout, range(workers), chunksize=1)  # warm up: imports, GL contexts
        start = time.perf_counter()
        for _ in pool.imap(_worker_rollout, range(episodes), chunksize=1):
            pass
        elapsed = time.perf_counter() - start
    return episodes * config.horizon / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="pusher")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--raw-episodes", type=int, default=100)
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


if __name__ == "__main__":
    main()
