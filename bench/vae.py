"""VAE data-path benchmark: is training compute-bound, and is bulk decoding worth it?

1. Training images/s of the CC-VAE (default widths, batch 128) through the real data path
   (`sample_batch` on the memmap) against the same model on in-memory random tensors, in
   alternating blocks of the same run (target ratio >= 0.9).
2. Bulk image loading (`load_frames`, cold cache) frames/s against a `LeRobotDataset` + torch
   `DataLoader` reading the same frames (target >= 10x).

Run: `.venv/bin/python bench/vae.py [--threads 1]` (about a minute on 2 cores; a 200 x 50 pusher
dataset, so per-frame costs dominate, not set-up).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def bench_training(frames, threads: int, blocks: int, steps: int) -> tuple[float, float]:
    from ccrig_data.frames import pair_rows
    from ccrig_train.models import build_model
    from ccrig_train.vae_train import sample_batch, vae_loss

    torch.set_num_threads(threads)
    device, batch = torch.device("cpu"), 128
    model = build_model("ccvae", 48, z_dim=6, context_dim=4)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    rows = pair_rows(frames, np.unique(frames.episode_index))
    rng = np.random.default_rng(0)
    fake = (torch.rand(batch, 3, 48, 48), torch.rand(batch, 3, 48, 48))

    def step(s_t: torch.Tensor, s0: torch.Tensor) -> None:
        terms = vae_loss(model(s_t, s0), s_t, s0, beta=1.0, context_weight=1.0)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()

    for _ in range(3):  # warm-up
        step(*sample_batch(frames, rows, rng, batch, device, "ccvae")[:2])
    real = random = 0.0
    for _ in range(blocks):  # alternate so a noisy neighbour hits both sides alike
        t = time.perf_counter()
        for _ in range(steps):
            step(*sample_batch(frames, rows, rng, batch, device, "ccvae")[:2])
        real += time.perf_counter() - t
        t = time.perf_counter()
        for _ in range(steps):
            step(*fake)
        random += time.perf_counter() - t
    n = blocks * steps * batch
    return n / real, n / random


def bench_loading(root: Path, cache: Path, rounds: int) -> tuple[float, float, float]:
    """Best-of-`rounds` frames/s: cold bulk decode, cached epochs, and a LeRobotDataset loader.

    The rounds alternate cold decodes (each into an empty cache) with loader passes, so load
    from other processes hits both alike.
    """
    import pyarrow.parquet  # noqa: F401  (imports are not decoding: keep them out of the timing)
    import tqdm  # noqa: F401

    from ccrig_data.dataset import open_dataset
    from ccrig_data.frames import load_frames

    bulk = loader_rate = 0.0
    for i in range(rounds):
        t = time.perf_counter()
        frames = load_frames(root, cache_dir=cache / str(i))
        bulk = max(bulk, len(frames) / (time.perf_counter() - t))
        t = time.perf_counter()  # both sides include opening the dataset
        loader = torch.utils.data.DataLoader(open_dataset(root), batch_size=64, num_workers=0)
        n = sum(len(b["observation.image"]) for b in loader)
        loader_rate = max(loader_rate, n / (time.perf_counter() - t))
    t = time.perf_counter()  # every later epoch: a cache hit and random-order gathers
    cached = load_frames(root, cache_dir=cache / "0")
    order = np.random.default_rng(0).permutation(len(cached))
    n = sum(len(cached.images[order[i : i + 128]]) for i in range(0, len(order), 128))
    return bulk, n / (time.perf_counter() - t), loader_rate


def main() -> None:
    from ccrig_data.collect import collect
    from ccrig_data.config import CollectConfig
    from ccrig_data.frames import load_frames

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument(
        "--horizon", type=int, default=50, help="10k frames: per-frame costs, not set-up"
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (1: fair on a busy box)"
    )
    parser.add_argument("--blocks", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=3, help="loading rounds (best is kept)")
    parser.add_argument("--steps", type=int, default=5, help="steps per block")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "pusher"
        collect(
            CollectConfig(
                env="pusher",
                episodes=args.episodes,
                horizon=args.horizon,
                out=str(root),
                seed=0,
                workers=2,
            ),
            progress=False,
        )
        bulk, hit, loader = bench_loading(root, Path(tmp) / "cache", args.rounds)
        print(
            f"loading: bulk decode {bulk:,.0f} frames/s, LeRobotDataset DataLoader "
            f"{loader:,.0f} frames/s, ratio {bulk / loader:.1f}x (target >= 10x); cached epochs "
            f"{hit:,.0f} frames/s, ratio {hit / loader:.0f}x"
        )
        frames = load_frames(root, cache_dir=Path(tmp) / "cache" / "0")
        real, random = bench_training(frames, args.threads, args.blocks, args.steps)
        print(
            f"training (CC-VAE, batch 128, {args.threads} thread(s)): real data path "
            f"{real:,.0f} images/s, random tensors {random:,.0f} images/s, ratio "
            f"{real / random:.2f} (target >= 0.9)"
        )


if __name__ == "__main__":
    main()
