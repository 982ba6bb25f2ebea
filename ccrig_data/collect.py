"""`ccrig collect`: random-interaction episodes (uniform + OU noise) written as a LeRobot dataset.

Episode i is generated from `SeedSequence([seed, i])` alone, so a resumed collection equals an
uninterrupted one, and `--shard I/N` (a contiguous block of the episodes, a dataset of its own)
can run anywhere: `ccrig merge` joins the N shards into the unsharded collection.

A new collection with `--workers K` (K >= 2) has K processes each write shard i/K into
`.<out>.ccrig-parts/` beside the output, then merges them (`ccrig merge`'s code): no single
writer, as on a cluster. Otherwise (one worker, a `--shard`, or growing a dataset) `workers` env
processes step the episodes and this process is the single writer (`DatasetAppender`), which
keeps the dataset readable at every moment.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import multiprocessing as mp
import os
import signal
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import FIRST_EXCEPTION, Executor, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ccrig_data.config import COLLECT_CONFIG, CollectConfig, parts_dir, read_collect_config
from ccrig_data.envs import GoalEnv, env_fps, env_spec, goal_dim, make_env
from ccrig_data.errors import CcrigError
from ccrig_data.io import (
    check_deletable,
    check_out_dir,
    read_json,
    remove_dir,
    write_json,
    writer_lock,
)
from ccrig_data.journal import recover

# ccrig_data.schema (pyarrow: ~40 MB), ccrig_data.appender and ccrig_data.merge (lerobot: seconds
# and ~0.9 GB to import) are imported inside the functions that write: the env worker processes
# (spawned) import this module to step episodes and never need them, and a bad config is refused
# before lerobot loads.

IN_FLIGHT_PER_WORKER = 2  # episodes submitted ahead of the writer, per worker process


def episode_frames(
    observations: list[dict],
    actions: list[np.ndarray],
    context: dict[str, np.ndarray],
    reset_observation: dict | None = None,
) -> dict[str, np.ndarray]:
    """The dataset columns of one episode: observation t with the action taken at t, and the
    context descriptors on every frame (schema: `dataset_features`). `reset_observation` (the
    task start, before a random start moved it) becomes frame 0, the context frame: zero action,
    `context_frame` True, no transition out of it."""
    observations, actions = observations[: len(actions)], list(actions)
    if reset_observation is not None:
        observations = [reset_observation, *observations]
        actions = [np.zeros_like(actions[0]), *actions]
    n = len(actions)
    is_context = np.zeros((n, 1), bool)
    is_context[0] = reset_observation is not None
    episode = {
        "observation.image": np.stack([o["image"] for o in observations]),
        "observation.state": np.stack([o["state"] for o in observations]).astype(np.float32),
        "action": np.stack(actions).astype(np.float32),
        "context_frame": is_context,
    }
    for name, value in context.items():
        episode["context." + name] = np.repeat(np.asarray(value, np.float32)[None], n, axis=0)
    return episode


def rollout_random_episode(
    env: GoalEnv, index: int, config: CollectConfig
) -> dict[str, np.ndarray]:
    """One random-interaction episode seeded from (seed, index): `env.horizon` frames, after a
    context frame when the env returns the task start it moved from (`reset_observation`)."""
    env_seed, policy_seed = np.random.SeedSequence([config.seed, index]).generate_state(2)
    rng = np.random.default_rng(policy_seed)
    low, high = env.action_space.low, env.action_space.high
    noise = np.zeros_like(low)
    start = "agent" if config.task_start(index) else True
    obs, info = env.reset(seed=int(env_seed), options={"random_start": start})
    observations, actions = [obs], []
    for _ in range(env.unwrapped.horizon):
        # a uniform random action plus Ornstein-Uhlenbeck noise, clipped to the box (rlkit's OU)
        step_noise = config.ou_sigma * rng.standard_normal(noise.shape)
        noise = noise + config.ou_theta * -noise + step_noise
        uniform = rng.uniform(low.astype(np.float64), high.astype(np.float64))  # as it draws
        action = np.clip(uniform + noise, low, high).astype(np.float32)
        actions.append(action)
        observations.append(env.step(action)[0])
    context = info.get("context") or {}  # an env without context may leave it out
    return episode_frames(observations, actions, context, info.get("reset_observation"))


_worker: dict = {}  # an env worker process's env and config, set by _init_worker


def _make_env(config: CollectConfig):
    return make_env(config.env, image_size=config.image_size, horizon=config.horizon)


def _init_worker(config: CollectConfig) -> None:
    _die_with_parent()
    _worker.update(env=_make_env(config), config=config)


def _worker_rollout(index: int) -> dict[str, np.ndarray]:
    return rollout_random_episode(_worker["env"], index, _worker["config"])


def _episodes(config: CollectConfig, todo: range, workers: int) -> Iterator[dict[str, np.ndarray]]:
    """The episodes of `todo` (global indices) in order, stepped and rendered in `workers`
    processes (0: in this one, as a part worker does: it has one core, not two). Even one worker
    is its own process, so stepping overlaps the writer (in one process they take turns: 300
    against 437 frames/s for pusher here). At most `IN_FLIGHT_PER_WORKER` episodes per worker are
    ahead of the writer, so a slow writer holds a few episodes in memory, not the collection."""
    if workers == 0:
        with contextlib.closing(_make_env(config)) as env:
            yield from (rollout_random_episode(env, i, config) for i in todo)
        return
    with _worker_pool(workers, _init_worker, (config,)) as pool:
        ahead: deque[Future[dict[str, np.ndarray]]] = deque()
        for i in todo:
            ahead.append(pool.submit(_worker_rollout, i))
            if len(ahead) > IN_FLIGHT_PER_WORKER * workers:
                yield ahead.popleft().result()
        while ahead:
            yield ahead.popleft().result()


@contextlib.contextmanager
def _worker_pool(workers: int, initializer: Any, initargs: tuple = ()) -> Iterator[Executor]:
    """`workers` fresh (spawned: no inherited GL context or torch threads) processes that die
    with this one. A worker that dies (kill -9, out of memory) breaks the pool at once, and that
    is a one-line error instead of waiting forever for its task; leaving the block early (an
    error, Ctrl-C) stops the workers instead of waiting for their tasks."""
    ctx = mp.get_context("spawn")
    pool = ProcessPoolExecutor(workers, ctx, initializer=initializer, initargs=initargs)
    try:
        yield pool
    except BrokenProcessPool:
        raise CcrigError(
            "a collection worker process died (killed, or out of memory); the episodes already "
            "committed are kept: run the same command with --resume to continue"
        ) from None
    except BaseException:
        for process in list(pool._processes.values()):  # no public way before Python 3.14
            process.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _prepare_out(config: CollectConfig, features: dict, resume: bool, overwrite: bool) -> int:
    """Check the output path and return the number of episodes already collected. Nothing is
    deleted before every check has passed, and the parts of an interrupted parallel collection
    only go once their merge has committed (`merged`) or with --overwrite."""
    from ccrig_data.schema import check_version, is_lerobot_dataset  # pyarrow: see above

    root = Path(config.out)
    check_out_dir(root)
    parts = parts_dir(root)
    merged = parts / "merged"  # written by `_collect_in_parts` once its merge has committed
    if parts.exists() and not root.exists():  # a parallel collection stopped before its merge
        if overwrite:
            remove_dir(parts, last="merged")
        elif not resume:
            raise CcrigError(
                f"{root} has the parts of an interrupted collection ({parts}); pass --resume to"
                " continue it or --overwrite to start over"
            )
    if not root.exists():
        return 0
    spent = merged.exists()  # a completed merge's leftovers
    if parts.exists() and not spent and (resume or not overwrite):  # --resume continues root
        raise CcrigError(
            f"{root} already exists beside the unmerged parts of an interrupted collection"
            f" ({parts}); move {root} away and pass --resume to finish the parts, or pass"
            " --overwrite to start over"
        )
    if resume:
        stored = read_collect_config(root)
        if stored is None:
            raise CcrigError(f"{root} was not written by `ccrig collect`; cannot --resume it")
        recover(root)
        info = check_version(root)
        stored_features = info["features"]
        if any(stored_features.get(k, {}).get("dtype") != v["dtype"] for k, v in features.items()):
            raise CcrigError(
                f"{root} was collected with other features ({', '.join(sorted(stored_features))});"
                f" this ccrig writes {', '.join(sorted(features))}: collect a new dataset (or"
                " --overwrite)"
            )
        known = {k: getattr(stored, k) for k in config.identity()}
        diff = {k: (known[k], v) for k, v in config.identity().items() if known[k] != v}
        if diff:
            detail = ", ".join(f"{k}: stored {a!r} vs given {b!r}" for k, (a, b) in diff.items())
            raise CcrigError(f"--resume with different settings ({detail}); use the stored ones")
        if spent:
            remove_dir(parts, last="merged")
        return info["total_episodes"]
    empty = not any(root.iterdir())  # a directory: check_out_dir refused a file
    if not (overwrite or empty):
        raise CcrigError(
            f"{root} already exists; pass --resume to continue it or --overwrite to replace it"
        )
    if not (empty or is_lerobot_dataset(root)):
        raise CcrigError(f"refusing to --overwrite {root}: it is not a LeRobot dataset")
    check_deletable(root)  # before the parts go: nothing is deleted, then refused
    if parts.exists():  # spent, or --overwrite: the user asked to start over
        remove_dir(parts, last="merged")
    remove_dir(root)
    return 0


def collect(
    config: CollectConfig, resume: bool = False, overwrite: bool = False, progress: bool = True
) -> Path:
    """Collect the random episodes of `config.episode_range()` into `config.out` (all of
    them, or one shard's block); returns the dataset root."""
    return _collect(config, resume, overwrite, progress, part_worker=False)


def _init_part_worker(episodes_done: Any) -> None:
    """Pool initializer of a parallel collection's part workers: `episodes_done` (shared memory,
    one slot a part) is where each part tells the parent's progress bar how far it is."""
    _die_with_parent()
    _worker["episodes_done"] = episodes_done


def _collect_part(config: CollectConfig, part: int) -> None:
    """A part worker of a parallel collection: its shard, stepped and written in this process,
    its episode count in `episodes_done[part]` after every episode (commits are far apart)."""
    _worker["part"] = part
    _collect(config, resume=True, overwrite=False, progress=False, part_worker=True)


def _collect(
    config: CollectConfig, resume: bool, overwrite: bool, progress: bool, part_worker: bool
) -> Path:
    config.validate()  # before importing lerobot (seconds): bad input fails fast
    from ccrig_data.schema import dataset_features  # pyarrow: see the imports above

    spec = env_spec(config.env)  # the env's defaults, so that what collect records is resolved
    if config.image_size is None:
        config = dataclasses.replace(config, image_size=spec.image_size)
    if config.horizon is None:  # None here too: the env's own, read from it below
        config = dataclasses.replace(config, horizon=spec.horizon)
    with contextlib.closing(_make_env(config)) as probe:
        features = dataset_features(probe)
        fps = env_fps(probe)
        assert fps is not None  # make_env refuses an env without one
        robot_type, fps = probe.robot_type, int(fps)
        space = probe.action_space
        config = dataclasses.replace(
            config,
            horizon=probe.horizon,
            goal_dim=goal_dim(probe),
            action_low=np.asarray(space.low, np.float64).reshape(-1).tolist(),
            action_high=np.asarray(space.high, np.float64).reshape(-1).tolist(),
        )
    root = Path(config.out)
    with writer_lock(root):  # before anything is checked or replaced: one writer at a time
        todo = config.episode_range()[_prepare_out(config, features, resume, overwrite) :]
        workers = 0 if part_worker else min(config.workers or os.cpu_count() or 1, len(todo) or 1)
        whole = config.shard is None and len(todo) == config.episodes  # a new collection
        if parts_dir(root).exists() or (workers > 1 and whole):
            _collect_in_parts(config, workers, progress)
        elif todo:
            _append_episodes(config, todo, features, robot_type, fps, workers, progress)
    return root


def _progress_bar(config: CollectConfig, done: int, progress: bool):
    return tqdm(
        total=len(config.episode_range()),
        initial=done,
        unit="episode",
        desc=f"collect {config.env}",
        disable=not progress,
        dynamic_ncols=True,
    )


def _die_with_parent() -> None:
    """Pool initializer: a worker dies with its parent (kill -9 included), so no orphan goes on
    writing its part, and holding its lock, against the next `--resume` (Linux)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _collect_in_parts(config: CollectConfig, workers: int, progress: bool) -> None:
    """Shard i/K of the collection into its parts directory by K workers at once, then merge
    them into `config.out`. Every part resumes on its own, so a killed collection continues where
    each part stopped; the parts' K is the one they were started with (`parts/workers`)."""
    root = Path(config.out)
    parts = parts_dir(root)
    parts.mkdir(parents=True, exist_ok=True)
    manifest = parts / "workers"
    if not manifest.exists():
        write_json(manifest, workers)
    workers = read_json(manifest)
    outs = [parts / f"shard-{i}-of-{workers}" for i in range(workers)]
    part_configs = [
        dataclasses.replace(config, shard=f"{i}/{workers}", out=str(out), workers=1)
        for i, out in enumerate(outs)
    ]

    episodes_done = mp.get_context("spawn").Array("q", workers, lock=False)  # the parts report

    def collected() -> int:  # a part's committed episodes, or the ones it wrote since, if more
        infos = [out / "meta/info.json" for out in outs]
        committed = [read_json(p)["total_episodes"] if p.is_file() else 0 for p in infos]
        return sum(max(c, n) for c, n in zip(committed, episodes_done, strict=True))

    bar = _progress_bar(config, collected(), progress)
    with _worker_pool(workers, _init_part_worker, (episodes_done,)) as pool:
        pending = [pool.submit(_collect_part, c, i) for i, c in enumerate(part_configs)]
        while not all(p.done() for p in pending):
            wait(pending, timeout=0.5, return_when=FIRST_EXCEPTION)
            bar.update(collected() - bar.n)
            failed = [p for p in pending if p.done() and p.exception()]
            if failed:
                failed[0].result()  # the failure as its worker raised it; the others stop
    bar.update(collected() - bar.n)
    bar.close()
    start = time.perf_counter()
    # lerobot (see the imports above) only now: while the parts write, this process waits
    from ccrig_data.merge import merge_into

    merge_into(root, outs, collection=config)
    (parts / "merged").touch()  # committed: from now on the parts are leftovers
    if progress:
        print(f"merged {workers} parts in {time.perf_counter() - start:.1f} s")
    remove_dir(parts, last="merged")


def _append_episodes(
    config: CollectConfig,
    todo: range,
    features: dict,
    robot_type: str,
    fps: int,
    workers: int,
    progress: bool,
) -> None:
    from ccrig_data.appender import DatasetAppender  # lerobot: see the imports above
    from ccrig_data.schema import RANDOM_TASK

    appender = DatasetAppender(
        Path(config.out),
        features,
        robot_type,
        flush_episodes=config.flush_episodes,
        flush_seconds=config.flush_seconds,
        metadata={COLLECT_CONFIG: dataclasses.asdict(config)},
        fps=fps,
    )
    done = len(config.episode_range()) - len(todo)
    shared = _worker.get("episodes_done")  # set in a part worker: the parent shows its progress
    with _progress_bar(config, done, progress) as bar, appender:
        for episode in _episodes(config, todo, workers):
            appender.add_episode(episode, RANDOM_TASK)
            bar.update(1)
            done += 1
            if shared is not None:
                shared[_worker["part"]] = done
