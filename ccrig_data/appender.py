"""Appending episodes to a LeRobot v3 dataset so that a crash loses only uncommitted episodes.

Appending goes through lerobot's `LeRobotDataset`, never into the user's dataset directly:
lerobot keeps parquet writers open until `finalize()`, so a kill -9 would leave footer-less
files that make the whole dataset unreadable. `DatasetAppender` writes into a staging copy
beside the dataset, finalizes it every few episodes and commits it through the journal
(`ccrig_data.journal`): at any moment the dataset directory is a finalized dataset that lerobot
opens.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ccrig_data.dataset import Dataset, repo_id_for
from ccrig_data.errors import CcrigError
from ccrig_data.io import write_json, writer_lock
from ccrig_data.journal import recover, stage_metadata, staging_dir, write_journal
from ccrig_data.lerobot_compat import image_write_failures_named, lerobot_speedups
from ccrig_data.schema import CONTEXT_FRAME_KEY, EPISODE_RECORDS, check_version

# isort: split
# after ccrig_data.lerobot_compat, which quiets lerobot's import
from lerobot.datasets.lerobot_dataset import LeRobotDataset

FPS = 10  # a new dataset's fps when its writer is given none (an env's own: `env_fps`)


class DatasetAppender:
    """Append episodes to a LeRobot v3 dataset so that a crash loses only uncommitted episodes.

    A context manager; `add_episode` writes through lerobot into the staging copy and commits
    every `flush_episodes` episodes or `flush_seconds` seconds, whichever comes first (`math.inf`
    for both: only on `flush()`, e.g. beside a training checkpoint). `root` is the dataset's
    directory (created by the first commit when absent) or a handle opened with
    `Dataset.open_locked`, checked under the lock this process still holds (not checked again).
    `metadata` maps a relative path to a JSON object written into the dataset with each commit
    (e.g. the collection config, which `collect --resume` may have grown).
    `image_writer` is lerobot's (threads, processes) writing PNGs in the background ((0, 0): in
    `add_frame`; bench/collect.py measures both). `fps` is a new dataset's (the env's own; lerobot
    writes timestamps frame_index / fps); an existing dataset keeps its own. `background=True`
    writes each episode in one writer thread while the caller goes on (finetune: its TD3 updates
    run meanwhile); `flush()` and closing wait for every queued episode first, and an episode's
    failure is raised by the next call. The caller must not change `frames` once handed over.
    """

    def __init__(
        self,
        root: Path | Dataset,
        features: dict[str, dict] | None = None,
        robot_type: str | None = None,
        flush_episodes: float = 10,
        flush_seconds: float = 30.0,
        metadata: dict[str, Any] | None = None,
        image_writer: tuple[int, int] = (0, 0),
        fps: int = FPS,
        background: bool = False,
    ) -> None:
        if image_writer[1] and not image_writer[0]:  # its processes would start no thread
            raise CcrigError("lerobot's image-writer processes need at least one thread each")
        handle = isinstance(root, Dataset)
        if isinstance(root, Dataset) and not root.locked:
            raise ValueError("append through a handle only inside `Dataset.open_locked`")
        self.root, self.image_writer = Path(root), image_writer
        self.staging = staging_dir(self.root)
        self.features, self.robot_type = features, robot_type
        self.flush_episodes, self.flush_seconds = flush_episodes, flush_seconds
        self.metadata, self.fps = metadata or {}, int(fps)
        self._writer: LeRobotDataset | None = None
        self._pending, self._last_flush = 0, time.monotonic()
        self._thread = ThreadPoolExecutor(1, "ccrig-writer") if background else None
        self._queued: list[Future] = []
        self._lock = writer_lock(self.root)  # held until the appender closes
        self._lock.__enter__()
        try:
            if handle:
                pass  # opened, recovered and checked under the lock this process holds
            elif self.root.exists():
                recover(self.root)
                check_version(self.root)
            elif features is None:
                raise CcrigError(f"{self.root} does not exist and no features were given")
        except BaseException:
            self._lock.__exit__(None, None, None)
            raise

    def __enter__(self) -> DatasetAppender:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        try:
            self.flush()  # episodes saved before an error or Ctrl-C are complete: keep them
        finally:
            self._close()

    def _open_writer(self) -> LeRobotDataset:
        if self.staging.exists():
            shutil.rmtree(self.staging)
        threads, processes = self.image_writer
        knobs = {"image_writer_threads": threads, "image_writer_processes": processes}
        if not self.root.exists():
            writer = LeRobotDataset.create(
                repo_id_for(self.root),
                self.fps,
                self.features,
                root=self.staging,
                robot_type=self.robot_type,
                use_videos=False,
                **knobs,
            )
        else:
            stage_metadata(self.root, self.staging)
            with lerobot_speedups():  # its episode metadata read without datasets' cache
                writer = LeRobotDataset.resume(repo_id_for(self.root), root=self.staging, **knobs)
        for rel, obj in self.metadata.items():  # a grown collection records its new size
            write_json(self.staging / rel, obj)
        return writer

    def add_episode(
        self, frames: dict[str, np.ndarray], task: str, record: dict[str, Any] | None = None
    ) -> None:
        """Write one episode: `frames` maps feature name -> array with one row per frame.

        `record` (JSON-able, e.g. the goal an on-policy rollout pursued) is appended with the
        episode's index to `meta/ccrig_episodes.jsonl` and committed together with the episode.
        """
        if self._thread is None:
            self._write_episode(frames, task, record)
        else:
            self._collect(wait=False)  # an earlier episode's failure surfaces here, not silently
            self._queued.append(self._thread.submit(self._write_episode, frames, task, record))
        self._pending += 1
        elapsed = time.monotonic() - self._last_flush
        if self._pending >= self.flush_episodes or elapsed >= self.flush_seconds:
            self.flush()

    def _write_episode(
        self, frames: dict[str, np.ndarray], task: str, record: dict[str, Any] | None
    ) -> None:
        if self._writer is None:
            self._writer = self._open_writer()
        if record is not None:
            index = self._writer.meta.total_episodes
            with open(self.staging / EPISODE_RECORDS, "a") as f:
                f.write(json.dumps({"episode_index": index, **record}) + "\n")
        if CONTEXT_FRAME_KEY in frames and CONTEXT_FRAME_KEY not in self._writer.meta.features:
            keep = ~frames[CONTEXT_FRAME_KEY].reshape(-1)  # a dataset from before the column:
            frames = {k: v[keep] for k, v in frames.items() if k != CONTEXT_FRAME_KEY}  # drop s0
        length = len(next(iter(frames.values())))
        with lerobot_speedups(), image_write_failures_named(self.staging):
            for i in range(length):
                self._writer.add_frame({k: v[i] for k, v in frames.items()} | {"task": task})
            self._writer.save_episode()

    def _collect(self, wait: bool) -> None:
        """Forget the written episodes (all of them, after waiting, if `wait`); raise the first
        failure among them."""
        done = [f for f in self._queued if wait or f.done()]
        self._queued = [f for f in self._queued if f not in done]
        for future in done:
            future.result()

    def flush(self) -> None:
        """Finalize the staging copy and move its new files into the dataset."""
        self._collect(wait=True)
        if self._writer is None or self._pending == 0:
            return
        with lerobot_speedups():
            self._writer.finalize()
        self._writer = None
        shutil.rmtree(self.staging / "images", ignore_errors=True)  # lerobot's temporary PNGs
        if not self.root.exists():
            os.replace(self.staging, self.root)  # first commit: the whole directory at once
        else:
            write_journal(self.root, self.staging)
            recover(self.root)
            shutil.rmtree(self.staging)
        self._pending, self._last_flush = 0, time.monotonic()

    def _close(self) -> None:
        try:
            if self._thread is not None:
                self._thread.shutdown(wait=True, cancel_futures=True)
            if self._writer is not None:
                self._writer.finalize()
                self._writer = None
            if self.staging.exists():
                shutil.rmtree(self.staging)
        finally:
            self._lock.__exit__(None, None, None)
