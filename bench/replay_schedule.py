"""Replay a reproduction's measured stage times through two orders of reproduce's pool.

    python bench/replay_schedule.py results/pusher-explore10/results.json [--jobs 2] [--scale-finetunes 1.0]

A list-scheduling simulation of `jobs.in_processes` (the ready call earliest in priority order
takes a free process), fed the `stages` wall times that results.json records: one call per
method and seed (offline-rl, eval, finetune, eval; reproduce before 23493dc) against one call
per stage (offline runs, then finetunes, then evaluations; reproduce now), beside the bound of
every stage's time spread over the processes. A replay, not a measurement: it assumes a stage
takes what it took in that sitting whatever runs beside it. Needs one finetune per run.
"""

from __future__ import annotations

import argparse
import json
import re

START_S = 6.0  # per call: the pool's hand-off and the stage's own start-up


def makespan(calls: list[tuple[float, set[int]]], jobs: int) -> float:
    """calls: (seconds, needs) in priority order; when a process frees, the earliest ready call
    takes it (jobs.py's rule)."""
    done: dict[int, float] = {}
    running: dict[int, float] = {}
    clock = 0.0
    while len(done) < len(calls):
        for i, (seconds, needs) in enumerate(calls):
            if len(running) < jobs and i not in done and i not in running and needs <= done.keys():
                running[i] = clock + seconds + START_S
        i = min(running, key=running.__getitem__)
        clock = done[i] = running.pop(i)
    return clock


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--scale-finetunes", type=float, default=1.0)
    args = parser.parse_args()
    times: dict[tuple[str, str, str], float] = {}
    vaes: dict[str, float] = {}
    collect = 0.0
    for stage in json.load(open(args.results))["stages"]:
        name, wall = stage["stage"], stage["wall_s"]
        if name.startswith("collect"):
            collect = wall
        elif name.startswith("train-vae"):
            vaes[name.split()[1].rstrip(":")] = wall
        elif m := re.match(r"offline-rl (\w+) seed (\d+)", name):
            times["off", *m.groups()] = wall
        elif m := re.match(r"finetune rl-(\w+)-s(\d+):", name):
            times["ft", *m.groups()] = wall * args.scale_finetunes
        elif m := re.match(r"eval rl-(\w+)-s(\d+)(-ft)?:", name):
            times["eft" if m.group(3) else "eoff", m.group(1), m.group(2)] = wall
    units = sorted(
        {(m, s) for _, m, s in times}, key=lambda u: (["ccrig", "rig", "oracle"].index(u[0]), u[1])
    )
    vae_of = {"ccrig": 0, "rig": 1}
    base: list[tuple[float, set[int]]] = [(vaes["ccvae"], set()), (vaes["vae"], set())]
    whole = base + [
        (
            sum(times[k, m, s] for k in ("off", "eoff", "ft", "eft")),
            {vae_of[m]} if m in vae_of else set(),
        )
        for m, s in units
    ]
    split = list(base)
    index: dict[tuple[str, str, str], int] = {}
    for kind, after in (("off", None), ("ft", "off"), ("eoff", "off"), ("eft", "ft")):
        for m, s in units:
            needs = {index[after, m, s]} if after else ({vae_of[m]} if m in vae_of else set())
            index[kind, m, s] = len(split)
            split.append((times[kind, m, s], needs))
    bound = (sum(t for t, _ in split) + START_S * len(split)) / args.jobs
    print(f"one call per method and seed: {collect + makespan(whole, args.jobs):,.0f} s")
    print(f"one call per stage (now):     {collect + makespan(split, args.jobs):,.0f} s")
    print(f"bound (all stages / {args.jobs}):       {collect + bound:,.0f} s")


if __name__ == "__main__":
    main()
