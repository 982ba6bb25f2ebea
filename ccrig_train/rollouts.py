"""Goal-image evaluation in an env: rollouts of a policy beside the baselines, and their videos.

Env evaluation follows the authors' protocol: every episode resets the env (new colour / walls),
keeps s0 (the image at reset) for z_c, lets the env sample a goal state, renders the goal image
with that episode's context, encodes z_g = encode(goal image, s0) and runs the deterministic
actor for the horizon. The true-state metrics at the final step (`env.metric_names`) and the final
latent distance ||zbar_T - z_g|| are reported as mean, std and per episode, beside the same
numbers for the baselines on the same episodes (same seeds, same goals): a uniform-random policy
and one that never moves. The baselines never depend on the policy, so they are cached per task
set (`_baseline_cache`): their true-state metrics and final observations, from which each
method's latent distance is encoded anew (an encoding of the finals, not 2 x N rollouts).

Episodes run LOCKSTEP at a time, each in its own env, stepped together: one batched encoding
and one batched action per step for all of them, instead of one image at a time (at batch 1
the encoder's per-layer dispatch, not its arithmetic, is the cost). The env steps are the
same; the encodings agree with one-image ones to float rounding.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import io
import zipfile
from pathlib import Path
from typing import Any, Protocol

import av
import numpy as np
from gymnasium.spaces import Box

from ccrig_data.envs import GoalEnv, env_fps, goal_dim, make_env, state_dim
from ccrig_data.envs.protocol import Frame, Observation
from ccrig_data.errors import CcrigError
from ccrig_data.io import cache_dir, write_atomic
from ccrig_train.configs import BASELINES
from ccrig_train.latents import Observer, check_oracle_goal
from ccrig_train.policy import GoalReachingPolicy

VIDEO_SCALE = 4  # 48 px -> 192 px per panel
LOCKSTEP = 20  # episodes stepped together (bench/finetune.py: ~0.1 ms per image encoded, not 0.8)


class Actor(Protocol):
    """What `rollouts` runs: one action per env observation, towards each episode's goal that
    the observer encoded (`GoalReachingPolicy` and the baselines)."""

    def act_envs(
        self, observations: list[Observation], goals: np.ndarray, observer: Observer
    ) -> np.ndarray: ...


class RandomPolicy:
    """The uniform-random baseline: each action drawn from the env's box with `rng`."""

    def __init__(self, space: Box, rng: np.random.Generator) -> None:
        self.space, self.rng = space, rng
        # float64, as uniform draws anyway (gymnasium types the bounds as no dtype numpy takes)
        self.low, self.high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)

    def act_envs(
        self, observations: list[Observation], goals: np.ndarray, observer: Observer
    ) -> np.ndarray:
        size = (len(observations), *self.low.shape)
        return self.rng.uniform(self.low, self.high, size).astype(np.float32)


class StillPolicy:
    """The baseline that never moves (zero actions): on the pusher it is what the task's start
    already scores, so the policy must push to beat it."""

    def __init__(self, space: Box) -> None:
        self.space = space

    def act_envs(
        self, observations: list[Observation], goals: np.ndarray, observer: Observer
    ) -> np.ndarray:
        return np.zeros((len(observations), *self.space.shape), np.float32)


def baseline_policy(name: str, space: Box, seed: int) -> Actor:
    """The baseline `name` (one of `configs.BASELINES`) on the env's action `space`; the random
    one draws from `default_rng(seed)` over all of an evaluation's episodes."""
    if name == "random":
        return RandomPolicy(space, np.random.default_rng(seed))
    if name == "still":
        return StillPolicy(space)
    raise ValueError(f"no baseline {name!r}; the baselines are {BASELINES}")


def _video_frame(frame: Frame, goal: Frame) -> Frame:
    """Current frame and goal image side by side, upscaled (nearest) for visibility."""
    both = np.concatenate([frame, goal], axis=1)
    return np.repeat(np.repeat(both, VIDEO_SCALE, axis=0), VIDEO_SCALE, axis=1)


def write_video(path: Path, frames: list[Frame], fps: int = 10) -> None:
    """H.264 MP4 (yuv420p, plays everywhere) with PyAV."""
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = w - w % 2, h - h % 2, "yuv420p"
        for frame in frames:
            image = np.ascontiguousarray(frame[: h - h % 2, : w - w % 2])
            container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
        container.mux(stream.encode())


def rollouts(
    policy: Actor,
    envs: list[GoalEnv],
    seeds: list[int],
    horizon: int,
    observer: Observer,
    goal_image: Frame | None = None,
    record: int = 0,
) -> list[dict[str, Any]]:
    """Evaluation episodes of a policy or of a baseline (`baseline_policy`), one per env and
    seed, stepped together; the first `record` are recorded as video frames. Each episode's
    context, goal and final observation come back beside its metrics (the baselines' cache).

    Each env's goal state is sampled right after its reset, so a baseline on the same seed faces
    the same colour, walls, start and goal as the policy.
    """
    observations, contexts, goal_states, goal_images = [], [], [], []
    for env, seed in zip(envs, seeds, strict=True):
        obs, reset_info = env.reset(seed=seed)
        goal_state = env.sample_goal()
        env.set_goal(goal_state)
        observations.append(obs)
        contexts.append(reset_info.get("reset_observation", obs)["image"])
        goal_states.append(goal_state)
        goal_images.append(env.render_goal(goal_state) if goal_image is None else goal_image)
    observer.reset_batch(np.stack(contexts))
    goals = observer.goal_batch(np.stack(goal_images), np.stack(goal_states))
    pairs = zip(observations[:record], goal_images[:record], strict=True)
    frames = [[_video_frame(o["image"], g)] for o, g in pairs]
    infos: list[dict[str, Any]] = [{} for _ in envs]
    for _ in range(horizon):
        actions = policy.act_envs(observations, goals, observer)
        for i, env in enumerate(envs):
            observations[i], _, _, _, infos[i] = env.step(actions[i])
        for i, episode_frames in enumerate(frames):
            episode_frames.append(_video_frame(observations[i]["image"], goal_images[i]))
    distances = _latent_distances(observer.observe_envs(observations), goals)
    out = []
    for i, env in enumerate(envs):
        result = {name: float(infos[i][name]) for name in env.metric_names}
        result["latent_distance"] = distances[i]
        out.append(
            {
                "metrics": result,
                "frames": frames[i] if i < len(frames) else [],
                "context": contexts[i],
                "goal_image": goal_images[i],
                "goal_state": goal_states[i],
                "final": observations[i],
            }
        )
    return out


def _latent_distances(finals: np.ndarray, goals: np.ndarray) -> list[float]:
    """||zbar_T - z_g|| of each episode (row), as `rollouts` and the baselines' cache report it."""
    return [float(np.linalg.norm(final - goal)) for final, goal in zip(finals, goals, strict=True)]


def _summarise(per_episode: list[dict[str, float]]) -> dict[str, Any]:
    values = {name: np.array([m[name] for m in per_episode]) for name in per_episode[0]}
    return {
        name: {"mean": float(np.mean(v)), "std": float(np.std(v)), "per_episode": v.tolist()}
        for name, v in values.items()
    }


def _check_env(env: GoalEnv, env_name: str, policy: GoalReachingPolicy) -> None:
    """The env takes the policy's actions and (oracle) has its states and state goals."""
    if env.action_space.shape[0] != policy.agent.action_dim:
        raise CcrigError(
            f"the policy has {policy.agent.action_dim}-D actions but {env_name} takes "
            f"{env.action_space.shape[0]}-D; evaluate in the env the data came from"
        )
    states = state_dim(env)
    if policy.method == "oracle":
        check_oracle_goal(f"env {env_name}", goal_dim(env), states)
    if policy.method == "oracle" and states != policy.agent.obs_dim:
        raise CcrigError(
            f"the oracle policy was trained on {policy.agent.obs_dim}-D states but "
            f"{env_name} has {states}-D states; evaluate in the env the data came from"
        )


def evaluate_env(
    policy: GoalReachingPolicy,
    env_name: str,
    episodes: int,
    seed: int = 0,
    horizon: int | None = None,
    video_dir: Path | None = None,
    videos: int = 3,
    goal_image: Frame | None = None,
    baseline: bool = True,
    lockstep: int = LOCKSTEP,
) -> dict[str, Any]:
    """Policy and baseline metrics over `episodes` env episodes (seeds seed..seed+N-1).

    `horizon` defaults to the policy's (the horizon its data was collected with), else the env's.
    `baseline=False` skips the baselines (periodic evaluation computes them once). `lockstep`
    episodes run at a time (module docstring).
    """
    horizon = policy.horizon if horizon is None else horizon
    with contextlib.ExitStack() as opened:
        envs = [
            opened.enter_context(
                contextlib.closing(
                    make_env(env_name, image_size=policy.image_size, horizon=horizon)
                )
            )
            for _ in range(max(min(lockstep, episodes), 1))
        ]
        env = envs[0]
        _check_env(env, env_name, policy)
        fps = env_fps(env)
        assert fps is not None  # make_env refuses an env without one
        steps = env.horizon
        results: dict[str, Any] = {}
        cache = _baseline_cache(env, episodes, seed, goal_image, len(envs)) if baseline else None
        cached = (
            _read_baselines(cache, env.metric_names, policy.observer, len(envs))
            if cache is not None
            else None
        )
        if cached is not None:
            results.update(cached)
        todo = [] if not baseline or cached is not None else list(BASELINES)
        episodes_of: dict[str, list[dict[str, Any]]] = {}
        for name in ["policy", *todo]:
            actor = policy if name == "policy" else baseline_policy(name, env.action_space, seed)
            record = videos if video_dir is not None and name == "policy" else 0
            outs: list[dict[str, Any]] = []
            for start in range(0, episodes, len(envs)):
                seeds = list(range(seed + start, seed + min(start + len(envs), episodes)))
                chunk = envs[: len(seeds)]
                outs += rollouts(
                    actor, chunk, seeds, steps, policy.observer, goal_image, max(record - start, 0)
                )
            for i, out in enumerate(outs):
                if out["frames"] and video_dir is not None:
                    write_video(Path(video_dir) / f"episode_{i:03d}.mp4", out["frames"], fps)
            results[name] = _summarise([out["metrics"] for out in outs])
            episodes_of[name] = outs
        if todo and cache is not None:
            _write_baselines(cache, {b: episodes_of[b] for b in BASELINES}, env.metric_names)
        summary = {"env": env_name, "episodes": episodes, "horizon": steps, "seed": seed}
        if baseline:
            summary["baselines_cached"] = cached is not None
        return {**summary, **results}


def _baseline_cache(
    env: GoalEnv, episodes: int, seed: int, goal_image: Frame | None, lockstep: int
) -> Path | None:
    """Where the baselines of one task set are cached: they depend on the env (its code, image
    size, horizon), the episodes' seeds and goal, never on the policy or its encoder (the latent
    distance is encoded anew from the stored observations), so every method evaluated on the
    same tasks reuses them. None for an env whose code cannot be read (nothing to key it on)."""
    key = hashlib.sha256()
    for cls in type(env.unwrapped).__mro__[:-1]:  # the env's code, its base classes' too
        try:
            key.update(Path(inspect.getfile(cls)).read_bytes())
        except (OSError, TypeError):
            return None
    for part in (
        type(env.unwrapped).__qualname__,
        env.unwrapped.image_size if hasattr(env.unwrapped, "image_size") else None,
        env.horizon,
        episodes,
        seed,
        lockstep,  # the random baseline draws step by step across the episodes stepped together
    ):
        key.update(repr(part).encode())
    if goal_image is not None:
        key.update(np.ascontiguousarray(goal_image).tobytes())
    return cache_dir("baselines") / f"{key.hexdigest()[:24]}.npz"


def _write_baselines(
    path: Path, outs: dict[str, list[dict[str, Any]]], metric_names: tuple[str, ...]
) -> None:
    """The baselines' episodes as arrays (an .npz, read back without pickle): the task set's
    contexts and goals (the same for every baseline), then per baseline its true-state metrics
    and final observations."""
    first = next(iter(outs.values()))
    arrays: dict[str, Any] = {
        k: np.stack([out[k] for out in first]) for k in ("context", "goal_image")
    }
    arrays["goal_state"] = np.stack([np.asarray(out["goal_state"]) for out in first])
    for name, episodes in outs.items():
        for metric in metric_names:
            arrays[f"{name}.{metric}"] = np.array([e["metrics"][metric] for e in episodes])
        for key in ("image", "state"):
            arrays[f"{name}.final_{key}"] = np.stack([e["final"][key] for e in episodes])
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    write_atomic(path, buffer.getvalue())


def _read_baselines(
    path: Path, metric_names: tuple[str, ...], observer: Observer, lockstep: int
) -> dict[str, Any] | None:
    """The cached baselines of `path` in `observer`'s space, or None when there are none (or
    the file is damaged: they are computed again). The latent distances are encoded in the
    chunks `rollouts` stepped, so they equal an uncached evaluation's to the bit."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as stored:
            arrays = {key: stored[key] for key in stored.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return None
    try:
        metrics = {b: {m: arrays[f"{b}.{m}"].tolist() for m in metric_names} for b in BASELINES}
        finals = {b: (arrays[f"{b}.final_image"], arrays[f"{b}.final_state"]) for b in BASELINES}
    except KeyError:  # written by another version of this code, with other metrics
        return None
    distances: dict[str, list[float]] = {b: [] for b in BASELINES}
    for start in range(0, len(arrays["context"]), lockstep):
        rows = slice(start, start + lockstep)
        observer.reset_batch(arrays["context"][rows])  # each chunk's contexts and goals once
        goals = observer.goal_batch(arrays["goal_image"][rows], arrays["goal_state"][rows])
        for b, (images, states) in finals.items():
            distances[b] += _latent_distances(
                observer.observe_batch(images[rows], states[rows]), goals
            )
    results = {}
    for b in BASELINES:
        per_episode = [
            {**{m: metrics[b][m][i] for m in metric_names}, "latent_distance": d}
            for i, d in enumerate(distances[b])
        ]
        results[b] = _summarise(per_episode)
    return results
