"""README's Ray recipe: one collection as N shards in Ray tasks, then `ccrig merge` into OUT.

    python scripts/ray_collect.py data/pusher --shards 16 --cpus-per-shard 4 -- \\
        --env pusher --episodes 16000 --horizon 50 --seed 0

Everything after `--` goes to every shard's `ccrig collect`. Each task runs `ccrig collect
--shard i/N --workers C --out OUT.shards/i --resume`, the command of `scripts/slurm_collect.sh`,
so a retried task continues its shard; the shards must land where the merge can read them (on a
cluster, a shared filesystem). `ray.init()` joins the cluster that `RAY_ADDRESS` (or
`ray start`) names, else starts a local one; `--num-cpus` starts a local one of that size.
`tests/test_scale_out.py` runs this file.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

import ray


@ray.remote
def collect_shard(collect_args: list[str], i: int, n: int, workers: int, out: str) -> str:
    shard = ["--shard", f"{i}/{n}", "--workers", str(workers), "--out", out]
    subprocess.run(["ccrig", "collect", *collect_args, *shard, "--resume", "--quiet"], check=True)
    return out


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    cut = argv.index("--") if "--" in argv else len(argv)
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], usage="%(prog)s OUT [options] -- COLLECT_OPTIONS"
    )
    parser.add_argument("out", help="the merged dataset; the shards go to OUT.shards/")
    parser.add_argument("--shards", type=int, default=16)
    parser.add_argument("--cpus-per-shard", type=int, default=4, help="also its --workers")
    parser.add_argument("--num-cpus", type=int, help="start a local Ray runtime of this size")
    args = parser.parse_args(argv[:cut])
    collect_args = argv[cut + 1 :]
    if args.num_cpus is not None and args.cpus_per_shard > args.num_cpus:  # Ray would wait forever
        parser.error(f"--cpus-per-shard {args.cpus_per_shard} > --num-cpus {args.num_cpus}")
    ray.init(num_cpus=args.num_cpus)
    task = collect_shard.options(num_cpus=args.cpus_per_shard)
    n, workers = args.shards, args.cpus_per_shard
    futures = [task.remote(collect_args, i, n, workers, f"{args.out}.shards/{i}") for i in range(n)]
    outs = ray.get(futures)
    subprocess.run(["ccrig", "merge", args.out, *outs], check=True)


if __name__ == "__main__":
    main()
