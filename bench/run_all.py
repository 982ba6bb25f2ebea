"""Run every bench script and print one table of their ratios (each measured against its own
reference in the same run, since these machines are noisy).

    .venv/bin/python bench/run_all.py            # collect bench on 200 x 100 pusher episodes
    .venv/bin/python bench/run_all.py --full     # the issue's 1000 x 100 pusher collection
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RATIO = re.compile(r"ratio[^0-9]*([0-9]+\.[0-9]+)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="1000 x 100 collection (minutes)")
    args = parser.parse_args()
    benches = [
        (
            "collect vs raw step+render",
            ["collect.py", "--episodes", "1000" if args.full else "200"],
        ),
        ("VAE train / bulk load", ["vae.py"]),
        ("TD3 vs CleanRL-style", ["td3.py"]),
        ("push/pull vs raw s3fs", ["hub.py"]),
    ]
    rows = []
    for name, cmd in benches:
        start = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, str(HERE / cmd[0]), *cmd[1:]], capture_output=True, text=True
        )
        seconds = time.perf_counter() - start
        print(
            f"== {name} ({cmd[0]}, {seconds:.0f} s)\n{proc.stdout}{proc.stderr[-2000:]}", flush=True
        )
        lines = [line.strip() for line in proc.stdout.splitlines() if RATIO.search(line)]
        rows += [(name, line) for line in lines] or [(name, f"failed (exit {proc.returncode})")]
    print("\n| bench | ratio line (target in brackets) |\n|---|---|")
    for name, line in rows:
        print(f"| {name} | {line} |")


if __name__ == "__main__":
    main()
