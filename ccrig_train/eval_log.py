"""Evaluation during training: the rows of its CSV, kept across --resume, and the curves.

`PeriodicEval` runs `rollouts.evaluate_env` every `eval_every` (offline eval.csv, finetune
curve.csv), with the baselines computed once; `plot_curves` draws those CSVs, one label's runs
as their mean and min-max band, beside the baselines.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from ccrig_data.errors import CcrigError
from ccrig_train.configs import BASELINES
from ccrig_train.policy import GoalReachingPolicy
from ccrig_train.rollouts import evaluate_env


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class EvalLog:
    """Appends periodic evaluation rows to a CSV (offline eval.csv, finetune curve.csv), kept
    across --resume: rows after `start` (evaluated after the checkpoint a resume starts from) are
    dropped, and all of them for a run that starts again from step 0 (it evaluates step 0 again)."""

    def __init__(self, path: Path, start: int) -> None:
        self.path = path
        if path.is_file():
            rows = [r for r in _read_csv(path) if start and int(r["step"]) <= start]
            path.unlink()
            for r in rows:
                self._append(r)

    def _append(self, row: dict[str, Any]) -> None:
        """One row, under the file's own header when it has one (a resumed run's baselines come
        from the cache with their keys in another order than the first run wrote)."""
        new = not self.path.is_file()
        if not new:
            with open(self.path, newline="") as f:
                fields = next(csv.reader(f), None) or list(row)
        with open(self.path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row) if new else fields)
            if new:
                writer.writeheader()
            writer.writerow(row)

    def write(
        self, step: int, result: dict[str, Any], extra: dict[str, Any] | None = None
    ) -> dict[str, float]:
        row = {"step": step, **(extra or {})}
        for who in ("policy", *BASELINES):
            row.update({f"{who}/{k}": v["mean"] for k, v in result[who].items()})
        self._append(row)
        return row


class PeriodicEval:
    """`evaluate_env` during training (at the policy's horizon): the baselines once (they never
    change), every row kept in a CSV (`EvalLog`); returns the row's policy and baseline means."""

    def __init__(
        self,
        policy: GoalReachingPolicy,
        env: str | None,  # None: never called (offline-rl without --eval-env)
        episodes: int,
        seed: int,
        csv: Path,
        start: int,
        horizon: int | None = None,
    ) -> None:
        self.policy, self.env, self.episodes, self.seed = policy, env, episodes, seed
        self.horizon = horizon  # None: the policy's
        self.log = EvalLog(csv, start)
        self.baselines: dict[str, Any] | None = None

    def __call__(self, step: int, extra: dict[str, Any] | None = None) -> dict[str, float]:
        if self.env is None:
            raise CcrigError("periodic evaluation needs an env (--eval-env)")
        first = self.baselines is None
        result = evaluate_env(
            self.policy, self.env, self.episodes, self.seed, self.horizon, baseline=first
        )
        if self.baselines is None:
            self.baselines = {b: result[b] for b in BASELINES}
        row = self.log.write(step, {**result, **self.baselines}, extra)
        return {k: v for k, v in row.items() if k.split("/")[0] in ("policy", *BASELINES)}


def plot_curves(
    runs: dict[str, list[Path]], csv_name: str, path: Path, x: str, names: list[str] | None = None
) -> dict[str, Any]:
    """Evaluation curves (`csv_name` of each run: offline eval.csv, finetune curve.csv) against
    `x`: per label the mean over its runs, the min-max band shaded, beside the baselines (random
    dashed, still dotted). `names`: the metrics (default: every policy metric of the CSV).
    Returns the numbers it drew: per label the steps and each metric's values, one list per run
    (cut to the label's shortest run), and the baselines, so that a results file can hold the
    figure's numbers."""
    import matplotlib  # only for a plot: a run without curves never loads it (~1 s)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after use("Agg"): no display needed

    tables = {label: [_read_csv(run / csv_name) for run in rs] for label, rs in runs.items()}
    first = next(iter(tables.values()))[0][0]
    names = names or [k.split("/", 1)[1] for k in first if k.startswith("policy/")]
    # constrained layout makes room outside the axes for the shared legend and x label
    fig, axes = plt.subplots(
        1, len(names), figsize=(4 * len(names) + 2, 3), squeeze=False, layout="constrained"
    )
    drawn: dict[str, dict[str, list]] = {}
    for label, label_tables in tables.items():
        n = min(len(t) for t in label_tables)
        steps = [int(float(r["step"])) for r in label_tables[0][:n]]
        drawn[label] = {"step": steps}
        for ax, name in zip(axes[0], names, strict=True):
            values = np.array([[float(r[f"policy/{name}"]) for r in t[:n]] for t in label_tables])
            ax.plot(steps, values.mean(0), marker=".", label=label)
            ax.fill_between(steps, values.min(0), values.max(0), alpha=0.2)
            drawn[label][name] = values.tolist()
    baselines: dict[str, dict[str, float]] = {}
    for ax, name in zip(axes[0], names, strict=True):
        for baseline, style in zip(BASELINES, ("--", ":"), strict=True):
            if first.get(f"{baseline}/{name}"):
                value = float(first[f"{baseline}/{name}"])
                ax.axhline(value, ls=style, c="grey", label=baseline)
                baselines.setdefault(baseline, {})[name] = value
        ax.set_title(f"final {name}")
    fig.supxlabel(x, fontsize="medium")
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="outside right upper")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return {"x": x, "runs": drawn, "baselines": baselines}
