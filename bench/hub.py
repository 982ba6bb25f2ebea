"""Push/pull throughput of `ccrig push`/`ccrig pull` against raw s3fs transfers of the same files.

Starts its own SeaweedFS on 127.0.0.1 (the launcher the tests use), writes a dataset-like tree
(a few big "parquet" files and many small ones), then in the same run and against the same
server times raw `fs.put`/`fs.get` and ccrig's push/pull (which also hash, check existing
objects, write a manifest and refs, and verify every sha256). Each runs `--rounds` times on
fresh prefixes and the best time is kept. Target: ccrig >= 0.8x raw.

    .venv/bin/python bench/hub.py [--big 2] [--big-mb 48] [--small 128] [--small-kb 128]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # the SeaweedFS launcher the tests use

from seaweed import SeaweedServer  # noqa: E402

from ccrig_data import storage  # noqa: E402


def make_tree(root: Path, big: int, big_mb: int, small: int, small_kb: int) -> int:
    """Write the benchmark files; returns their total size in bytes."""
    total = 0
    for i in range(big):
        path = root / "data" / "chunk-000" / f"file-{i:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(os.urandom(big_mb * 2**20))
        total += big_mb * 2**20
    for i in range(small):
        path = root / "meta" / "episodes" / f"episode-{i:04d}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(os.urandom(small_kb * 2**10))
        total += small_kb * 2**10
    return total


def timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--big", type=int, default=2)
    parser.add_argument("--big-mb", type=int, default=48)
    parser.add_argument("--small", type=int, default=128)
    parser.add_argument("--small-kb", type=int, default=128)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="ccrig-bench-hub-"))
    try:
        src = work / "src"
        total = make_tree(src, args.big, args.big_mb, args.small, args.small_kb)
        files = sorted(p for p in src.rglob("*") if p.is_file())
        rel = [p.relative_to(src).as_posix() for p in files]
        print(f"{len(files)} files, {total / 1e6:.1f} MB; {args.rounds} rounds, best kept")
        with SeaweedServer(bucket="ccrig-bench") as server:
            os.environ.update(server.env())
            fs = server.filesystem()
            # Untimed warm-up: a fresh SeaweedFS can stall for tens of seconds on its first burst
            # of highly concurrent uploads while it grows volumes.
            fs.put(
                [str(p) for p in files], [f"{server.bucket}/warm-up/{k}" for k in rel], batch_size=8
            )
            best: dict[str, float] = {}
            for r in range(args.rounds):
                raw = [f"{server.bucket}/raw-{r}/{k}" for k in rel]
                url = f"s3://{server.bucket}/ccrig-{r}"
                raw_out, ccrig_out = work / f"raw-{r}", work / f"ccrig-{r}"
                # Both sides reuse a warm client after round 1 (ccrig keeps one per endpoint and
                # credentials); a one-shot CLI run also pays ~0.1 s to build it.
                runs: dict[str, Callable[[], object]] = {
                    "raw push": partial(fs.put, [str(p) for p in files], raw),
                    "ccrig push": partial(storage.push, src, url),
                    "raw pull": partial(fs.get, raw, [str(raw_out / k) for k in rel]),
                    "ccrig pull": partial(storage.pull, url, ccrig_out),
                }
                for name, fn in runs.items():
                    seconds = timed(fn)
                    best[name] = min(best.get(name, float("inf")), seconds)
                    print(f"  round {r + 1} {name}: {seconds:.2f} s", flush=True)
                shutil.rmtree(raw_out)
                shutil.rmtree(ccrig_out)
        rate = {name: total / 1e6 / seconds for name, seconds in best.items()}
        for op in ("push", "pull"):
            ratio = rate[f"ccrig {op}"] / rate[f"raw {op}"]
            ours, theirs = rate[f"ccrig {op}"], rate[f"raw {op}"]
            verdict = "ok" if ratio >= 0.8 else "below"
            print(
                f"{op}: ccrig {ours:7.1f} MB/s  raw s3fs {theirs:7.1f} MB/s  "
                f"ratio {ratio:.2f} ({verdict}, target 0.8)"
            )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
