"""`ccrig offline-rl`: goal-conditioned TD3 trained purely from a dataset (no env interaction).

The paper's off-policy experiment: the random dataset goes into the relabelling buffer, then N
gradient updates. RL_DIR gets config.json, split.json (held-out episodes), agent.json and
policy.json (what `TD3.load` / `GoalReachingPolicy.load` need), checkpoints/ (safetensors,
`last`), tb/ (TensorBoard) and, with --eval-env, eval.csv. A resumed run equals an
uninterrupted one at the same step: the buffer's and TD3's generators are checkpointed and
evaluation consumes neither.
"""

from __future__ import annotations

import dataclasses
from contextlib import closing
from pathlib import Path

import numpy as np
import torch

from ccrig_data.dataset import Dataset, check_run_dataset, record_run_dataset
from ccrig_data.envs import goal_dim, make_env, state_dim
from ccrig_data.errors import CcrigError
from ccrig_data.frames import split_episodes
from ccrig_data.io import check_batch_size, prepare_run_dir, save_config, write_json
from ccrig_data.schema import ACTION_KEY, STATE_KEY
from ccrig_train.buffer import ReplayBuffer
from ccrig_train.configs import OfflineRLConfig, RelabelConfig, check_method
from ccrig_train.device import resolve_device, seed_everything
from ccrig_train.encoder import load_encoder
from ccrig_train.eval_log import PeriodicEval
from ccrig_train.latents import (
    DatasetLatents,
    Observer,
    action_bounds,
    check_oracle_goal,
    dataset_latents,
)
from ccrig_train.loop import Cadence, TrainingLoop
from ccrig_train.policy import GoalReachingPolicy
from ccrig_train.td3 import TD3

# Settings that may differ between a run and its --resume (everything else must match).
RESUMABLE = frozenset(
    {"steps", "save_every", "log_every", "eval_every", "eval_episodes", "eval_horizon"}
    | {"device", "threads"}
)


def build_buffer(
    latents: DatasetLatents,
    episodes: np.ndarray,
    method: str,
    relabel: RelabelConfig,
    seed: int,
    device: torch.device,
) -> ReplayBuffer:
    """The relabelling buffer over `episodes` of the dataset, with the method's goal prior."""
    buffer = ReplayBuffer(
        latents.obs.shape[1],
        latents.action.shape[1],
        context_dim=latents.context_dim,
        prior="states" if method == "oracle" else "gaussian",
        relabel=relabel,
        seed=seed,
        device=device,
    )
    keep = set(episodes.tolist())
    for episode, rows in latents.episodes():
        if episode in keep:
            goal = latents.rollout_goals.get(episode)
            online = episode in latents.online
            buffer.add_episode(latents.obs[rows], latents.action[rows], goal, online=online)
    if buffer.num_transitions == 0:
        raise CcrigError("the dataset has no transitions (every episode has a single frame)")
    return buffer


def _env_action_bounds(
    env_name: str, action_dim: int, method: str, image_size: int | None, horizon: int | None
) -> tuple[np.ndarray, np.ndarray]:
    """The eval env's action box, after checking that it fits the dataset's actions (and, for the
    oracle, that its goals are states)."""
    with closing(make_env(env_name, image_size=image_size, horizon=horizon)) as env:
        space = env.action_space
        if method == "oracle":
            check_oracle_goal(f"--eval-env {env_name}", goal_dim(env), state_dim(env))
    if space.shape != (action_dim,):
        raise CcrigError(
            f"the dataset's actions are {action_dim}-D but {env_name} takes "
            f"{space.shape[0]}-D actions; --eval-env must be the data's env"
        )
    return space.low.astype(np.float32), space.high.astype(np.float32)


def _check_inputs(config: OfflineRLConfig, ds) -> tuple[np.ndarray, np.ndarray] | None:
    """What can be refused from the dataset's metadata and the eval env alone, before the run
    directory exists: the oracle's goal rule, and the eval env's action box (returned)."""
    state = ds.features.get(STATE_KEY, {}).get("shape")
    if config.method == "oracle":
        goal_size = ds.collection.goal_dim if ds.collection else None
        state_size = int(np.prod(state)) if state else None
        check_oracle_goal(f"the dataset {ds}", goal_size, state_size)
    if config.eval_env is None:
        return None
    action = ds.features.get(ACTION_KEY, {}).get("shape") or [0]
    dim = int(np.prod(action))
    return _env_action_bounds(config.eval_env, dim, config.method, ds.image_size, ds.horizon)


def _split(latents: DatasetLatents, config: OfflineRLConfig) -> tuple[np.ndarray, np.ndarray]:
    """(training, held-out) episodes: the seeded split, or all for training with --holdout 0."""
    train_eps, heldout_eps = split_episodes(latents.episode_index, config.holdout, config.seed)
    if config.holdout == 0.0:
        train_eps, heldout_eps = np.unique(latents.episode_index), np.zeros(0, np.int64)
    return train_eps, heldout_eps


def _start_agent(
    config: OfflineRLConfig,
    out: Path,
    resume: bool,
    device: torch.device,
    buffer: ReplayBuffer,
    bounds: tuple[np.ndarray, np.ndarray],
) -> tuple[TD3, int]:
    """The agent and the update to go on from: the run's checkpoint on --resume (the buffer's
    generator restored with it), else fresh networks acting in the action box `bounds`."""
    if resume and (out / "agent.json").is_file():
        agent, state = TD3.load(out, device, rng=buffer.rng)
        return agent, state["step"]
    dim = buffer.obs_dim  # observations and goals live in the same space
    return TD3(dim, dim, *bounds, config.td3, device, seed=config.seed), 0


def train_offline(
    config: OfflineRLConfig, resume: bool = False, overwrite: bool = False, progress: bool = True
) -> Path:
    """Train (or resume) an offline-rl run; returns RL_DIR."""
    config.validate()
    if config.vae is not None:  # absolute, so finetune and eval find it from any directory
        config = dataclasses.replace(config, vae=str(Path(config.vae).resolve()))
    ds = Dataset.open(config.dataset)  # before the run dir: a bad dataset writes nothing
    eval_bounds = _check_inputs(config, ds)
    device = resolve_device(config.device)
    if config.threads:
        torch.set_num_threads(config.threads)
    encoder = load_encoder(config.vae, str(device)) if config.vae is not None else None
    check_method(config.method, encoder)
    vae_dir = Path(config.vae) if config.vae else None
    inputs = (ds.root, *([vae_dir] if vae_dir else []))
    out = prepare_run_dir(config.out, config, resume, overwrite, RESUMABLE, inputs)
    check_run_dataset(out, ds, resume)
    seed_everything(config.seed)

    cache_dir = Path(config.cache_dir) if config.cache_dir else None
    latents = dataset_latents(ds, config.method, encoder, vae_dir, cache_dir, progress)
    # the action box: the eval env's, else the dataset's record or stats
    bounds = eval_bounds or action_bounds(ds, latents.action.shape[1])
    train_eps, heldout_eps = _split(latents, config)
    buffer = build_buffer(latents, train_eps, config.method, config.relabel, config.seed, device)
    check_batch_size(config.td3.batch_size, buffer.num_transitions, "transitions")
    agent, start = _start_agent(config, out, resume, device, buffer, bounds)
    horizon = GoalReachingPolicy.resumed_horizon(out, ds.horizon) if resume else ds.horizon
    if config.eval_env is not None and config.eval_horizon is None:  # resolved in config.json
        config = dataclasses.replace(config, eval_horizon=horizon)
    save_config(config, out)
    record_run_dataset(out, ds)
    write_json(
        out / "split.json",
        {
            "dataset": str(ds.root.resolve()),
            "train_episodes": train_eps.tolist(),
            "heldout_episodes": heldout_eps.tolist(),
        },
    )
    observer = Observer(config.method, encoder)
    policy = GoalReachingPolicy(agent, observer, config.vae, ds.image_size, horizon)
    policy.save_spec(out)
    evaluate = PeriodicEval(
        policy,
        config.eval_env,
        config.eval_episodes,
        config.seed,
        out / "eval.csv",
        start,
        horizon=config.eval_horizon,
    )
    cadence = Cadence(config.log_every, config.save_every, config.eval_every)
    desc = f"offline-rl {config.method}"
    loop = TrainingLoop(
        out, config, config.steps, start, cadence, unit="update", desc=desc, progress=progress
    )
    loop.fit(
        step=lambda _: agent.update(buffer.sample(config.td3.batch_size)),
        save=lambda step: agent.save(out, step, rng=buffer.rng),
        evaluate=evaluate if config.eval_every else None,
        postfix=("critic_loss", "q"),
    )
    return out
