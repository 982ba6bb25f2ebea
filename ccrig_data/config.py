"""Config fields that carry their own CLI help (cli/options.py makes the options), and the
collection's config (light: merge and the CLI read it without importing the collector)."""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ccrig_data.errors import CcrigError, check_range
from ccrig_data.io import RESTORE_DATASET, load_config

COLLECT_CONFIG = "meta/ccrig_collect.json"
Device = Literal["auto", "cpu", "cuda"]


def parts_dir(root: Path) -> Path:
    """Where the workers of a parallel collection write their parts (hidden, beside `root`);
    it holds `merged` once their merge into `root` has committed."""
    return root.parent / f".{root.name}.ccrig-parts"


def option(default: Any = dataclasses.MISSING, help: str = "", **metadata: Any) -> Any:  # noqa: A002
    """A config field with its help text; metadata `flag` renames its option, `prefix` prefixes
    a nested config's options, `required=True` makes the option required on the command line
    even where Python callers get a default, `cli=False` keeps a field off the command line."""
    meta = {"help": help, **metadata}
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclass
class CollectConfig:
    """What `ccrig collect` writes; saved in the dataset as meta/ccrig_collect.json."""

    env: str = option(
        "pusher", "pusher, nav2d, or your goal env as a gymnasium id (my_pkg.module:MyEnv-v0)"
    )
    episodes: int = option(100, "total episodes of the collection (all shards together)")
    horizon: int | None = option(
        None, "steps per episode (default: the env's, pusher 100, nav2d 20)"
    )
    out: str = option("datasets/pusher", "dataset directory to write", required=True)
    seed: int = option(0, "seed of the collection (episode i is seeded from (seed, i))")
    workers: int = option(
        0, "worker processes (0: one per CPU core); 2+ write a part each, merged at the end"
    )
    image_size: int | None = option(
        None, "rendered image size in pixels, square (default: the env's, 48 for ours)"
    )
    ou_theta: float = option(0.15, "Ornstein-Uhlenbeck noise: mean reversion (authors: 0.15)")
    ou_sigma: float = option(0.3, "Ornstein-Uhlenbeck noise: scale (authors: 0.3)")
    task_start_fraction: float = option(
        0.0,
        "share of episodes whose objects start where tasks start (pusher: puck at (0, 0.6), "
        "hand random); the rest start anywhere",
    )
    flush_episodes: int = option(50, "commit the dataset every N episodes")
    flush_seconds: float = option(30.0, "... or every N seconds, whichever comes first")
    shard: str | None = option(
        None, "I/N: write only shard I (0-based) of N, a contiguous block of the episodes"
    )
    # what the env is, recorded by collect beside the settings (not options): the goal's size
    # (--method oracle needs goals that are the whole state) and the action box (offline-rl's
    # actor bounds when no --eval-env gives them)
    goal_dim: int | None = option(None, "the env's goal size (desired_goal)", cli=False)
    action_low: list[float] | None = option(None, "the env's action box, low", cli=False)
    action_high: list[float] | None = option(None, "the env's action box, high", cli=False)

    def validate(self) -> None:
        check_range("--episodes", self.episodes, 1, 10_000_000)
        self.episode_range()
        if self.image_size is not None:
            check_range("--image-size", self.image_size, 8, 1024)
        check_range("--seed", self.seed, 0, 2**32 - 1)
        check_range("flush_episodes", self.flush_episodes, 1, 1_000_000)
        check_range("--task-start-fraction", self.task_start_fraction, 0.0, 1.0)
        for flag in ("ou_theta", "ou_sigma"):
            check_range(f"--{flag.replace('_', '-')}", getattr(self, flag), 0.0, 100.0)
        if self.horizon is not None:  # 2: one transition
            check_range("--horizon", self.horizon, 2, 100_000)
        if self.workers < 0:
            raise CcrigError(f"--workers must be >= 0 (0 = one per core), got {self.workers}")

    def identity(self) -> dict:
        """The settings that must match for --resume to continue the same collection (a shard's
        block depends on --episodes too; a whole collection may grow)."""
        keys: tuple[str, ...] = (
            "env", "horizon", "seed", "image_size", "ou_theta", "ou_sigma", "shard",
        )  # fmt: skip
        keys += ("episodes",) if self.shard else ()
        keys += ("task_start_fraction",) if self.task_start_fraction else ()  # older datasets
        return {k: getattr(self, k) for k in keys}

    def task_start(self, index: int) -> bool:
        """Whether episode `index` starts its objects at the task start: every 1/f-th episode,
        spread evenly (no random draw, so the other episodes' data stay as they were)."""
        f = self.task_start_fraction
        return int((index + 1) * f) > int(index * f)

    def episode_range(self) -> range:
        """The global episode indices this dataset holds: shard I of N is the I-th of N contiguous
        blocks (sizes differ by at most one), so shards merged in order are the collection."""
        if self.shard is None:
            return range(self.episodes)
        plain = re.fullmatch(r"(0|[1-9][0-9]*)/([1-9][0-9]*)", self.shard)  # ASCII, no 00/2
        if not (plain and int(plain[1]) < int(plain[2])):
            raise CcrigError(f"--shard must be I/N with 0 <= I < N (e.g. 0/4), got {self.shard!r}")
        i, n = int(plain[1]), int(plain[2])
        if n > self.episodes:
            raise CcrigError(f"--shard {self.shard}: more shards than the {self.episodes} episodes")
        return range(i * self.episodes // n, (i + 1) * self.episodes // n)


def read_collect_config(root: Path) -> CollectConfig | None:
    """What `ccrig collect` recorded in a dataset (COLLECT_CONFIG), checked; None for others."""
    path = Path(root) / COLLECT_CONFIG
    return load_config(CollectConfig, path, RESTORE_DATASET) if path.is_file() else None
