"""The one run skeleton of train-vae, offline-rl and finetune: a stage supplies only its step.

`TrainingLoop.fit(step, save, evaluate)` runs steps `start+1 .. total` and owns everything
around them, in one order for every stage (LeRobot's `train()` around `update_policy()`):

1. `step(i)` does one unit of work (a VAE update, a TD3 update, one finetune episode) and
   returns its scalars (tensors stay on the device; they are summed there);
2. every `log_every` steps (and at the last) the means go to TensorBoard as `train/*`, with
   `train/<unit>s_per_s` and the progress bar's postfix; a non-finite mean stops the run with a
   one-line error before anything is saved, so the last checkpoint stays good;
3. every `eval_every` steps (and as `eval_at_start` / `eval_at_end` ask) `evaluate(i)` returns
   scalars logged as `eval/*`;
4. every `save_every` steps (and at the last) `save(i)` checkpoints. Evaluation comes first, so
   a kill between the two re-evaluates after resume instead of leaving a hole in the curve.

Ctrl-C saves the last completed step before it propagates; on resume TensorBoard's `purge_step`
drops only the events after the checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from ccrig_data.errors import CcrigError


@contextlib.contextmanager
def interrupts_held() -> Iterator[list[int]]:
    """Hold Ctrl-C and SIGTERM until the block ends, then deliver the first to the handler that
    was in place: a block that must finish whole (an episode joining the dataset and the updates
    on it) is not cut in half. The list holds the signals held so far; off the main thread, where
    handlers cannot be set, nothing is held."""
    if threading.current_thread() is not threading.main_thread():
        yield []
        return
    held: list[int] = []
    signals = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.signal(s, lambda signum, frame: held.append(signum)) for s in signals}
    try:
        yield held
    finally:
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        if held:
            signal.raise_signal(held[0])


Scalars = Mapping[str, "torch.Tensor | float"]
_NON_FINITE_FIX = "lower the learning rate or check the data (`ccrig info`), then --resume"


def check_finite(values: Mapping[str, float], when: str, kept: int | None, fix: str) -> None:
    """The one NaN / inf check of every stage: a non-finite value stops the run in one line that
    names it, `when`, the checkpoint `kept` (the last good one: nothing is saved after it; None
    or 0 for none yet) and `fix`."""
    bad = sorted(k for k, v in values.items() if not math.isfinite(v))
    if bad:
        kept_text = f"checkpoint {kept} kept (the last before it)" if kept else "no checkpoint yet"
        raise CcrigError(f"{', '.join(bad)} became {values[bad[0]]} {when}; {kept_text}; {fix}")


@dataclass
class Cadence:
    """How often the loop logs, evaluates (0: never, except as `eval_at_start`) and saves."""

    log_every: int
    save_every: int
    eval_every: int = 0
    eval_at_start: bool = False
    eval_at_end: bool = False


class TrainingLoop:
    """Progress bar, TensorBoard, cadence and interrupt handling around a stage's step."""

    def __init__(
        self,
        out: Path,
        config: Any,  # a dataclass, shown in TensorBoard
        total: int,
        start: int,
        cadence: Cadence,
        unit: str,
        desc: str,
        progress: bool,
        x_axis: Callable[[], int] | None = None,
        writes: bool = True,
    ) -> None:
        """`x_axis` gives the TensorBoard step (default: the loop's step; finetune: env steps).
        `writes=False` (every process of a group but rank 0) steps and checks, and writes
        nothing: no TensorBoard, progress bar, evaluation or checkpoint."""
        # here, not at the top: heavy (~1 s) and only for a process that writes; `ccrig eval` and a
        # user's policy import this module (policy -> encoder -> vae_train) and never write one
        from torch.utils.tensorboard import SummaryWriter

        self.total, self.start, self.cadence, self.unit = total, start, cadence, unit
        self.step, self.writes = start, writes
        self.x = x_axis or (lambda: self.step)
        self.quiet, self.desc = not (progress and writes), desc  # quiet: no progress bar
        self.tb = None
        if writes:
            purge = self.x() + 1 if start else None
            self.tb = SummaryWriter(str(Path(out) / "tb"), purge_step=purge)
            if not start:
                text = json.dumps(dataclasses.asdict(config), indent=2, default=str)
                self.tb.add_text("config", f"```\n{text}\n```", 0)

    def log(self, prefix: str, scalars: Mapping[str, float]) -> None:
        if self.tb is None:
            return
        for key, value in scalars.items():
            self.tb.add_scalar(f"{prefix}/{key}", value, self.x())

    def fit(
        self,
        step: Callable[[int], Scalars],
        save: Callable[[int], object],  # what it returns (a checkpoint's path) goes unused
        evaluate: Callable[[int], Mapping[str, float]] | None = None,
        postfix: tuple[str, ...] = (),
    ) -> None:
        c, start = self.cadence, self.start
        if not self.writes:
            save, evaluate = (lambda _: None), None
        sums: dict[str, Any] = {}
        counts: dict[str, int] = {}
        saved, t0 = start, time.perf_counter()
        bar = tqdm(
            total=self.total, initial=start, unit=self.unit, disable=self.quiet, desc=self.desc
        )
        try:
            if evaluate is not None and c.eval_at_start and start == 0:
                self.log("eval", evaluate(0))
            for i in range(start + 1, self.total + 1):
                for key, value in step(i).items():
                    sums[key] = sums[key] + value if key in sums else value
                    counts[key] = counts.get(key, 0) + 1
                self.step = i
                last = i == self.total
                log_due, saving = i % c.log_every == 0 or last, i % c.save_every == 0 or last
                if log_due or saving:
                    means = {k: float(v) / counts[k] for k, v in sums.items()}
                    check_finite(means, f"by {self.unit} {i}", saved, _NON_FINITE_FIX)
                    if log_due:
                        rate = (i - start) / max(time.perf_counter() - t0, 1e-9)
                        self.log("train", {**means, f"{self.unit}s_per_s": rate})
                        bar.set_postfix({k: f"{means[k]:.3g}" for k in postfix if k in means})
                        sums, counts = {}, {}
                due = c.eval_every and i % c.eval_every == 0
                if evaluate is not None and (due or (last and c.eval_at_end)):
                    self.log("eval", evaluate(i))
                if saving:
                    save(i)
                    saved = i
                bar.update(1)
        except KeyboardInterrupt:
            if self.step > saved:
                save(self.step)  # finished work is kept; --resume continues from here
            raise
        finally:
            bar.close()
            if self.tb is not None:
                self.tb.close()
