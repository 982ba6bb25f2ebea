"""Scale: a large dataset built with `ccrig merge`, and what train-vae and offline-rl need to load it.

Copies of a collected dataset (hard links: the merge only reads them) are merged into one of at
least `--frames` frames; the merge's own time is printed. Then `train-vae` and `offline-rl`
(CC-RIG, on a trained CC-VAE run) each run one update on the merged dataset in a fresh process,
from cold caches and again from warm ones: wall time to the first update (decoding every frame
into the memory-mapped cache; encoding every frame into latents) and peak RSS. Target (issue 14):
peak RSS <= 3 GB at 1M frames; the frames stay on disk (memmap), only batches are in memory.

    .venv/bin/python bench/scale.py --source data/pusher --vae runs/ccvae --frames 1000000
    .venv/bin/python bench/scale.py --source data/pusher --vae runs/ccvae --frames 100000  # quicker

Run it alone: a second job halves everything here.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

STAGE = """
import json, resource, sys, time
t0 = time.perf_counter()
from cli.main import main
sys.argv = ["ccrig", *json.loads(sys.argv[1])]
try:
    main()
except SystemExit as exc:
    if exc.code:
        raise
print(json.dumps({"seconds": time.perf_counter() - t0,
                  "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}))
"""


def run_stage(args: list[str], env: dict) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", STAGE, json.dumps(args)], capture_output=True, text=True, env=env
    )
    if done.returncode:
        raise SystemExit(f"ccrig {' '.join(args)} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--source", required=True, help="a collected dataset to copy")
    parser.add_argument("--vae", required=True, help="a CC-VAE run trained on such data")
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--work", default="/tmp/ccrig-bench-scale")
    args = parser.parse_args()

    from ccrig_data.dataset import Dataset
    from ccrig_data.merge import merge

    source = Dataset.open(args.source)
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    copies = max(2, math.ceil(args.frames / source.info["total_frames"]))
    for i in range(copies):
        shutil.copytree(source.root, work / f"copy-{i}", copy_function=os.link)
    t0 = time.perf_counter()
    merged = merge(work / "merged", [work / f"copy-{i}" for i in range(copies)])
    merge_s = time.perf_counter() - t0
    frames = Dataset.open(merged).info["total_frames"]
    print(f"merge: {copies} copies -> {frames} frames in {merge_s:.1f} s")

    env = {**os.environ, "CCRIG_CACHE": str(work / "cache"), "OMP_NUM_THREADS": "1"}
    common = ["--dataset", str(merged), "--steps", "1", "--device", "cpu", "--threads", "1"]
    stages = {
        "train-vae": ["train-vae", *common, "--batch-size", "128", "--val-pairs", "256"],
        "offline-rl": ["offline-rl", *common, "--vae", args.vae, "--method", "ccrig"],
    }
    print(f"{'stage':<12}{'cache':<7}{'to first update (s)':>21}{'peak RSS (GB)':>15}")
    for name, stage_args in stages.items():
        for cache in ("cold", "warm"):
            out = work / f"{name}-{cache}"
            result = run_stage([*stage_args, "--out", str(out), "--quiet"], env)
            ok = "" if result["peak_rss_gb"] <= 3.0 else "  > 3 GB target"
            print(
                f"{name:<12}{cache:<7}{result['seconds']:>21.1f}{result['peak_rss_gb']:>15.2f}{ok}"
            )
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
