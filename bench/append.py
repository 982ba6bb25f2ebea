"""A finetune's dataset writing: episodes appended to a grown dataset, committed every 5.

`ccrig finetune` appends each on-policy episode through `DatasetAppender` and commits at every
checkpoint (`--save-every 5`), so each commit reopens lerobot's writer on the grown dataset. This
appends the same recorded episodes to copies of one collected dataset twice in this run: with
ccrig's lerobot speedups (`ccrig_data.lerobot_compat`) and with lerobot's own functions, and
prints CPU ms per episode of each, their ratio, and what each wrote to `datasets`' cache.

    .venv/bin/python bench/append.py                      # nav2d: 1000 x 20 collected, 100 appended
    .venv/bin/python bench/append.py --env pusher --horizon 100 --episodes 200
"""

from __future__ import annotations

import argparse
import math
import shutil
import tempfile
import time
from pathlib import Path

import datasets
from ccrig_data import lerobot_compat
from ccrig_data.appender import DatasetAppender
from ccrig_data.collect import _make_env, collect, rollout_random_episode
from ccrig_data.config import CollectConfig
from ccrig_data.schema import RANDOM_TASK


def append_cpu_ms(source: Path, recorded: list[dict], appended: int, every: int) -> float:
    """CPU ms per episode to append `appended` episodes to a copy of `source`, committing every
    `every` (the appender's writer thread off: all of it is this thread's CPU)."""
    copy = source.parent / "copy"
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(source, copy)
    start = time.process_time()
    with DatasetAppender(copy, flush_episodes=math.inf, flush_seconds=math.inf) as appender:
        for i in range(appended):
            appender.add_episode(recorded[i % len(recorded)], RANDOM_TASK)
            if (i + 1) % every == 0:
                appender.flush()
    return (time.process_time() - start) / appended * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="nav2d")
    parser.add_argument("--episodes", type=int, default=1000, help="the dataset's, collected")
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--appended", type=int, default=100)
    parser.add_argument("--save-every", type=int, default=5, help="episodes between commits")
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="ccrig-bench-append-"))
    cache = work / "hf-datasets-cache"
    datasets.config.HF_DATASETS_CACHE = cache  # read at each call: where lerobot's own caches
    try:
        config = CollectConfig(
            env=args.env, episodes=args.episodes, horizon=args.horizon, out=str(work / "ds")
        )
        source = collect(config, progress=False)
        env = _make_env(config)
        recorded = [rollout_random_episode(env, i, config) for i in range(10)]
        env.close()
        verified = lerobot_compat.SPEEDUPS_VERIFIED_FOR
        ms, cached = {}, {}
        for name in ("lerobot's own", "ccrig's speedups"):
            lerobot_compat.SPEEDUPS_VERIFIED_FOR = verified if "ccrig" in name else "none"
            shutil.rmtree(cache, ignore_errors=True)
            ms[name] = append_cpu_ms(source, recorded, args.appended, args.save_every)
            cached[name] = sum(1 for p in cache.rglob("*.arrow")) if cache.exists() else 0
        lerobot_compat.SPEEDUPS_VERIFIED_FOR = verified
        print(
            f"{args.env}: {args.appended} episodes x {args.horizon} frames appended to "
            f"{args.episodes}, a commit every {args.save_every}"
        )
        for name in ms:
            print(f"  {name}: {ms[name]:.1f} ms CPU per episode, {cached[name]} cache files")
        ratio = ms["ccrig's speedups"] / ms["lerobot's own"]
        print(f"  ccrig / lerobot's own: {ratio:.2f}")
    finally:
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
