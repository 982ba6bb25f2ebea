"""`ccrig finetune`: online finetuning of an offline-rl policy; every rollout joins the dataset.

The loop is the authors' online schedule at episode granularity: explore one episode, append it
(to the LeRobot dataset *and* the replay buffer), take `updates_per_episode` TD3 steps, and
evaluate every `eval_every` episodes. It reuses the offline stage's pieces unchanged: the same
`ReplayBuffer` (built from the dataset by `offline.build_buffer`, then grown online) and the
same `TD3` (loaded from the offline run with its critics, targets and optimizers).

Exploration: each episode resets the env (new context), encodes s0, imagines a goal — ccrig:
z_g ~ N(0, I) joined with the episode's z_c; rig: z_g ~ N(0, I); oracle: the env's goal state —
and acts with Gaussian noise plus epsilon-random actions. The episode is written with task
`policy rollout` and a record in `meta/ccrig_episodes.jsonl` holding the goal it pursued (and the
latents its buffer used, so a resume rebuilds exactly that buffer), which
the buffer uses as its rollout goal, now and when the dataset is loaded again.

Crash safety: the dataset is committed, then the agent checkpointed, every `save_every`
episodes. Progress is counted from the dataset's records (those tagged with this run), so a
resume after kill -9 never duplicates an episode; the agent restarts from its last checkpoint.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ccrig_data.errors import CcrigError
from ccrig_data.io import load_config, prepare_run_dir, save_config
from ccrig_train.configs import FinetuneConfig, OfflineRLConfig

if TYPE_CHECKING:
    from ccrig_data.dataset import Dataset

CURVE_CSV = "curve.csv"
CURVE_PNG = "curve.png"
DEFAULT_EPSILON = {"pusher": 0.3, "nav2d": 0.2}  # docs/original-settings.md (TD3)
RESUMABLE = frozenset(
    {"episodes", "eval_every", "eval_episodes", "save_every", "device", "threads"}
)


def _check_features(env: Any, info: dict) -> None:
    """The env must produce exactly the dataset's features, or lerobot would refuse the frames."""
    from ccrig_data.dataset import CONTEXT_FRAME_KEY, dataset_features

    mine = {k: list(v["shape"]) for k, v in dataset_features(env).items()}
    if CONTEXT_FRAME_KEY not in info["features"]:  # optional: datasets from before it, yours
        del mine[CONTEXT_FRAME_KEY]
    theirs = {k: list(info["features"][k]["shape"]) for k in info["features"] if k in mine}
    missing = sorted(
        set(info["features"])
        - set(mine)
        - {"timestamp", "frame_index", "episode_index", "index", "task_index"}
    )
    if mine != theirs or missing:
        raise CcrigError(
            f"the env's frames {mine} do not match the dataset's features "
            f"(missing {missing}, dataset {theirs}); finetune in the env the data came from"
        )


def _imagined_goal(
    method: str, s0_obs: np.ndarray, context_dim: int, env: Any, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray | None]:
    """(goal in the method's space, goal state or None) for one exploration episode."""
    if method == "oracle":
        state = env.sample_goal().astype(np.float32)
        return state, state
    goal = rng.standard_normal(len(s0_obs)).astype(np.float32)
    if context_dim:
        goal[-context_dim:] = s0_obs[-context_dim:]  # the episode's own z_c
    return goal, None


def explore_episode(
    policy: Any,
    env: Any,
    method: str,
    context_dim: int,
    sigma: float,
    epsilon: float,
    seed_sequence: np.random.SeedSequence,
) -> dict[str, Any]:
    """One on-policy episode with an imagined goal: frames for the dataset, latents for the buffer."""
    from ccrig_data.collect import episode_frames

    env_seed, noise_seed = seed_sequence.generate_state(2)
    rng = np.random.default_rng(noise_seed)
    obs, info = env.reset(seed=int(env_seed))
    reset_obs = info.get("reset_observation")  # the episode's s0, stored as its context frame
    policy.observer.reset((obs if reset_obs is None else reset_obs)["image"])
    latent = policy.observer.observe(obs["image"], obs["state"])
    goal, goal_state = _imagined_goal(method, latent, context_dim, env, rng)
    if goal_state is not None:
        env.set_goal(goal_state)
    low, high = env.action_space.low, env.action_space.high
    observations, actions, latents = [obs], [], [latent]
    for _ in range(env.horizon):
        action = policy.act_latent(latent, goal)
        action = action + sigma * (high - low) / 2 * rng.standard_normal(action.shape)
        if rng.random() < epsilon:
            action = rng.uniform(low, high)
        actions.append(np.clip(action, low, high).astype(np.float32))
        obs, _, _, _, info = env.step(actions[-1])
        latent = policy.observer.observe(obs["image"], obs["state"])
        observations.append(obs)
        latents.append(latent)
    n = len(actions)  # the final observation has no action: it is not a dataset frame
    return {
        "frames": episode_frames(observations, actions, info["context"], reset_obs),
        "obs": np.stack(latents[:n]),
        "action": np.stack(actions),
        "goal": goal,
        "goal_state": goal_state,
        "metrics": {name: float(info[name]) for name in env.metric_names},
    }


def finetune(
    config: FinetuneConfig, resume: bool = False, overwrite: bool = False, progress: bool = True
) -> Path:
    """Finetune (or resume finetuning) an offline-rl run online; returns FT_DIR."""
    from ccrig_data.dataset import Dataset, resolve_root
    from ccrig_data.io import writer_lock

    config.validate()
    run = Path(config.run)
    if not (run / "config.json").is_file() or not (run / "agent.json").is_file():
        raise CcrigError(f"{run} is not an offline-rl run (no config.json / agent.json)")
    offline = load_config(OfflineRLConfig, run / "config.json")
    root = resolve_root(config.dataset)
    with writer_lock(root):  # one writer: a concurrent collect or finetune is refused
        return _finetune(config, offline, Dataset.open(root), resume, overwrite, progress)


def _finetune(
    config: FinetuneConfig,
    offline: OfflineRLConfig,
    ds: Dataset,
    resume: bool,
    overwrite: bool,
    progress: bool,
) -> Path:
    from ccrig_data.dataset import POLICY_TASK, DatasetAppender
    from ccrig_data.envs import make_env
    from ccrig_train.device import resolve_device, seed_everything
    from ccrig_train.encoder import load_encoder
    from ccrig_train.evaluate import GoalReachingPolicy, PeriodicEval, plot_curves
    from ccrig_train.latents import Observer, dataset_latents
    from ccrig_train.loop import Cadence, TrainingLoop
    from ccrig_train.offline import build_buffer
    from ccrig_train.td3 import TD3

    env = make_env(config.env, image_size=ds.image_size)
    try:
        _check_features(env, ds.info)
        device = resolve_device(config.device)
        if config.threads:
            torch.set_num_threads(config.threads)
        inputs = (ds.root, Path(config.run), *([Path(offline.vae)] if offline.vae else []))
        out = prepare_run_dir(
            config.out, config, resume, overwrite, RESUMABLE, "finetune-run", inputs
        )
        seed_everything(config.seed)
        encoder = load_encoder(offline.vae, str(device)) if offline.vae is not None else None
        vae_dir = Path(offline.vae) if offline.vae else None
        latents = dataset_latents(ds, offline.method, encoder, vae_dir, progress=progress)
        episodes = np.unique(latents.episode_index)
        buffer = build_buffer(
            latents, episodes, offline.method, offline.relabel, config.seed, device
        )
        run_id = str(out.resolve())
        done = sum(r.get("finetune_run") == run_id for r in ds.records.values())
        has_checkpoint = resume and (out / "agent.json").is_file()
        agent, state = TD3.load(
            out if has_checkpoint else Path(config.run),
            device,
            rng=buffer.rng if has_checkpoint else None,
        )
        env_steps = int(state.get("env_steps", 0)) if has_checkpoint else 0
        save_config(config, out)
        observer = Observer(offline.method, encoder)
        policy = GoalReachingPolicy(agent, observer, offline.vae, ds.image_size)
        policy.save_spec(out)
        epsilon = DEFAULT_EPSILON.get(config.env, 0.2) if config.epsilon is None else config.epsilon
        updates = config.updates_per_episode
        updates = env.horizon if updates is None else updates
        online_fraction = 1.0 - config.offline_fraction
        periodic = PeriodicEval(
            policy,
            config.env,
            config.eval_episodes,
            config.seed + 10_000,
            out / CURVE_CSV,
            env_steps,
        )

        def evaluate(_: int) -> dict[str, float]:
            row = periodic(env_steps, {"episodes": done})
            plot_curves({"policy": [out]}, CURVE_CSV, out / CURVE_PNG, "env steps")
            return row

        def episode(_: int) -> dict[str, Any]:
            nonlocal done, env_steps
            seeds = np.random.SeedSequence([config.seed, 7, done])
            ep = explore_episode(
                policy,
                env,
                offline.method,
                latents.context_dim,
                config.exploration_sigma,
                epsilon,
                seeds,
            )
            record = {
                "method": offline.method,
                "encoder": encoder.fingerprint if encoder else None,
                "goal_latent": ep["goal"].tolist(),
                "goal_state": None if ep["goal_state"] is None else ep["goal_state"].tolist(),
                "finetune_run": run_id,
                "finetune_episode": done,
                # the buffer's own latents: a reload uses them, so a resume is bit-identical
                "latents": ep["obs"].tolist() if encoder is not None else None,
            }
            appender.add_episode(ep["frames"], POLICY_TASK, record)
            buffer.add_episode(ep["obs"], ep["action"], ep["goal"], online=True)
            done += 1
            env_steps += len(ep["action"])
            loop.log("explore", ep["metrics"])
            sums: dict[str, Any] = {}
            for _ in range(updates):
                metrics = agent.update(buffer.sample(agent.config.batch_size, online_fraction))
                sums = {k: sums.get(k, 0.0) + v for k, v in metrics.items()}
            return {k: v / max(updates, 1) for k, v in sums.items()}

        def save(_: int) -> None:
            appender.flush()  # the dataset first: progress is counted from its records
            agent.save(out, done, rng=buffer.rng, extra={"env_steps": env_steps})

        loop = TrainingLoop(
            out,
            config,
            config.episodes,
            done,
            Cadence(1, config.save_every, config.eval_every, eval_at_start=True, eval_at_end=True),
            unit="episode",
            desc=f"finetune {offline.method}",
            progress=progress,
            x_axis=lambda: env_steps,
        )
        # commits only in save() (checkpoint order: dataset, then agent), so a kill -9 never leaves
        # the dataset with episodes the agent's checkpoint has not trained on: resume is exact
        with DatasetAppender(ds.root, flush_episodes=math.inf, flush_seconds=math.inf) as appender:
            loop.fit(episode, save, evaluate)
        return out
    finally:
        env.close()
