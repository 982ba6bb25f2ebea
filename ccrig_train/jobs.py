"""Stages in parallel processes, each started as soon as the stages it needs are done.

Its own module, importing nothing but the standard library: a pool worker unpickles its task
runner from here, so a worker costs what its stages import, not all of reproduce's (torch and
lerobot, ~5 s of CPU per process).
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from typing import Any

_stopping = False  # set by the first SIGTERM: a worker then exits after its call, however it ended


def _interrupt(signum: int, frame: Any) -> None:
    global _stopping
    _stopping = True
    raise KeyboardInterrupt  # a stage checkpoints on Ctrl-C; `kill` gets the same treatment


def _call_then_stop(fn: Any, *args: Any) -> Any:
    """A pool worker's call. Pool.terminate signals each worker once, then waits for it: a stage
    that made an error of the interrupt (or finished as it came) would go back to the task
    queue, which terminate holds locked, and block it forever. So a stopped worker exits."""
    try:
        return fn(*args)
    finally:
        if _stopping:
            raise KeyboardInterrupt  # not an Exception: the pool's worker loop lets it end it


def in_processes(
    jobs: int, calls: list[tuple[Any, ...]], needs: list[set[int]] | None = None
) -> list[Any]:
    """`fn(*args)` for each `(fn, *args)`, in a pool of `jobs` fresh processes (inline for 1).

    `needs[i]`: the indices of the calls that must finish before call i starts (anywhere in
    `calls`, without a cycle); a call starts as soon as they have and a process is free, so
    stages that need nothing (the oracle's) fill the cores while others wait (the VAEs train).
    When a process frees, the ready call earliest in `calls` takes it: `calls` is in priority
    order, which need not be the order the needs impose (inline too, one call at a time).
    SIGTERM (`kill`) acts as Ctrl-C here and in the workers, and leaving the pool terminates
    them: stopping reproduce stops its stages (each checkpoints first) instead of leaving
    orphans that hold their datasets' writer locks against the next run.
    """
    needs = needs or [set() for _ in calls]
    _check_needs(needs, len(calls))
    if jobs == 1 or len(calls) == 1:
        ran: dict[int, Any] = {}
        while len(ran) < len(calls):
            i = next(i for i in range(len(calls)) if i not in ran and needs[i] <= ran.keys())
            fn, *args = calls[i]
            ran[i] = fn(*args)
        return [ran[i] for i in range(len(calls))]
    # A SIGTERM while the pool starts its workers is held until the pool exists: raised inside
    # Pool() it would leave the workers started so far running with nobody to terminate them.
    held: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: held.append(signum))
    try:
        with mp.get_context("spawn").Pool(
            min(jobs, len(calls)), signal.signal, (signal.SIGTERM, _interrupt)
        ) as pool:
            signal.signal(signal.SIGTERM, _interrupt)
            if held:
                raise KeyboardInterrupt
            results = _run_in_order(pool, calls, needs, jobs)
            pool.close()  # done: let the workers exit on their own (terminate is for errors)
            pool.join()
            return results
    finally:
        signal.signal(signal.SIGTERM, previous)


def _check_needs(needs: list[set[int]], calls: int) -> None:
    """One set of needs per call, each naming a call, and some order runs them all (no call
    waits on a cycle)."""
    if len(needs) != calls:
        raise ValueError(f"{len(needs)} sets of needs for {calls} calls")
    if any(not 0 <= j < calls for after in needs for j in after):
        raise ValueError(f"a call needs one that does not exist (calls 0-{calls - 1})")
    done: set[int] = set()
    while len(done) < calls:
        ready = {i for i, after in enumerate(needs) if i not in done and after <= done}
        if not ready:
            raise ValueError(f"calls {sorted(set(range(calls)) - done)} wait on a cycle")
        done |= ready


def _run_in_order(
    pool: Any, calls: list[tuple[Any, ...]], needs: list[set[int]], jobs: int
) -> list[Any]:
    """Start the earliest ready call whenever fewer than `jobs` run (none waits in the pool's
    queue, where a call that became ready later could not pass it); their results in call order
    (the first failure is raised as soon as it is seen)."""
    results: dict[int, Any] = {}
    running: dict[int, Any] = {}
    while len(results) < len(calls):
        for i, (fn, *args) in enumerate(calls):
            if len(running) == jobs:
                break
            if i not in results and i not in running and needs[i] <= results.keys():
                running[i] = pool.apply_async(_call_then_stop, (fn, *args))
        finished = [i for i, job in running.items() if job.ready()]
        for i in finished:
            results[i] = running.pop(i).get()  # a failed call raises here
        if not finished:
            next(iter(running.values())).wait(0.2)
    return [results[i] for i in range(len(calls))]
