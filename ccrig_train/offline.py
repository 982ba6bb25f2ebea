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

from ccrig_data.dataset import (
    ACTION_KEY,
    STATE_KEY,
    Dataset,
    check_run_dataset,
    record_run_dataset,
)
from ccrig_data.envs import goal_dim, make_env, state_dim
from ccrig_data.errors import CcrigError
from ccrig_data.frames import split_episodes
from ccrig_data.io import check_batch_size, prepare_run_dir, save_config, write_json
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
    out = prepare_run_dir(config.out, config, resume, overwrite, RESUMABLE, "rl-run", inputs)
    check_run_dataset(out, ds, resume)
    seed_everything(config.seed)

    cache_dir = Path(config.cache_dir) if config.cache_dir else None
    latents = dataset_latents(ds, config.method, encoder, vae_dir, cache_dir, progress)
    obs_dim, action_dim = latents.obs.shape[1], latents.action.shape[1]
    if eval_bounds is not None:  # the env's box, else the dataset's record or stats
        low, high = eval_bounds
    else:
        low, high = action_bounds(ds.root, action_dim)
    train_eps, heldout_eps = split_episodes(latents.episode_index, config.holdout, config.seed)
    if config.holdout == 0.0:
        train_eps, heldout_eps = np.unique(latents.episode_index), np.zeros(0, np.int64)
    buffer = build_buffer(latents, train_eps, config.method, config.relabel, config.seed, device)
    check_batch_size(config.td3.batch_size, buffer.num_transitions, "transitions")

    if resume and (out / "agent.json").is_file():
        agent, state = TD3.load(out, device, rng=buffer.rng)
        start = state["step"]
    else:
        agent = TD3(obs_dim, obs_dim, low, high, config.td3, device, seed=config.seed)
        start = 0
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
    horizon = GoalReachingPolicy.resumed_horizon(out, ds.horizon) if resume else ds.horizon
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
