"""`ccrig eval RUN --dataset D`: offline checks of a policy on held-out episodes, for data
without a simulator (a real robot's LeRobot dataset)."""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ccrig_data.columns import episode_spans
from ccrig_data.dataset import Dataset
from ccrig_data.errors import CcrigError
from ccrig_data.io import read_json
from ccrig_train.buffer import goal_reward
from ccrig_train.configs import RelabelConfig
from ccrig_train.latents import dataset_latents
from ccrig_train.policy import GoalReachingPolicy


def _stats(x: np.ndarray) -> dict[str, float]:
    return {"mean": float(np.mean(x)), "std": float(np.std(x))}


def _relabel(run_dir: Path) -> RelabelConfig:
    """The goal mix and reward a run trained with: its own config's, or for a finetune run
    (whose config names the offline run it started from) that run's."""
    if not (run_dir / "config.json").is_file():
        raise CcrigError(f"{run_dir} has no config.json: the run's reward is unknown")
    config = read_json(run_dir / "config.json")
    if "relabel" in config:
        return RelabelConfig(**config["relabel"])
    if config.get("run"):
        return _relabel(Path(config["run"]))
    raise CcrigError(f"{run_dir}/config.json records no goal relabelling; is it an RL run?")


def dataset_diagnostics(
    run_dir: Path, policy: GoalReachingPolicy, ds: Dataset, seed: int = 0, samples: int = 4096
) -> dict[str, Any]:
    """Offline checks on held-out episodes, for data without a simulator.

    With hindsight goals g = zbar_{t'} (t' a later frame of the same episode): TD error of both
    critics, Q(s_t, a_t, g) against the discounted return actually observed in the data
    (sum of gamma^k * r(zbar_{t+k+1}, g) up to t', with the run's own reward), and the latent
    distance to the goal.
    Held-out episodes are those the run set aside (`split.json`) when D is its training data,
    else all of D's episodes.
    """
    vae_dir = Path(policy.vae_dir) if policy.vae_dir else None
    latents = dataset_latents(ds, policy.method, policy.observer.encoder, vae_dir)
    split_path = Path(run_dir) / "split.json"
    split = read_json(split_path) if split_path.is_file() else None
    keep: slice | np.ndarray = slice(None)  # every row, or the held-out episodes' (a mask)
    if split is not None and Path(split["dataset"]).resolve() == ds.root.resolve():
        heldout = np.asarray(split["heldout_episodes"], np.int64)
        if len(heldout) == 0:
            raise CcrigError(f"{run_dir} was trained on every episode of {ds}; none held out")
        keep = np.isin(latents.episode_index, heldout)
    obs, action, episode = latents.obs[keep], latents.action[keep], latents.episode_index[keep]
    starts, lengths = episode_spans(episode)
    end = np.repeat(starts + lengths - 1, lengths)  # row -> last row of its episode
    rows = np.flatnonzero(np.arange(len(episode)) < end)
    if len(rows) == 0:
        raise CcrigError(f"{ds} has no held-out transitions to diagnose")
    rng = np.random.default_rng(seed)
    row = rows[rng.integers(len(rows), size=samples)]
    goal_row = row + 1 + (rng.random(samples) * (end[row] - row)).astype(np.int64)
    goal = obs[goal_row]
    gamma, scale = policy.agent.config.gamma, policy.agent.config.reward_scale
    reward_of = partial(goal_reward, sparse_radius=_relabel(Path(run_dir)).sparse_radius)
    # observed return to the goal frame: rewards of steps t..t'-1 (r_k = r(zbar_{k+1}, g))
    k = np.arange(int((goal_row - row).max()))
    step_rows = np.minimum(row[:, None] + 1 + k[None], goal_row[:, None])
    valid = (row[:, None] + k[None]) < goal_row[:, None]
    rewards = scale * reward_of(obs[step_rows], goal[:, None]) * valid
    returns = (rewards * gamma ** k[None]).sum(1)

    agent = policy.agent
    t = partial(torch.as_tensor, dtype=torch.float32, device=agent.device)
    q = agent.q_values(t(obs[row]), t(action[row]), t(goal)).cpu().numpy()  # no_grad, as is act
    next_action = agent.act(obs[row + 1], goal)
    next_q = agent.q_values(t(obs[row + 1]), t(next_action), t(goal)).cpu().numpy().min(0)
    reward = scale * reward_of(obs[row + 1], goal)
    td_error = q - (reward + gamma * next_q)[None]
    latent_distance = np.linalg.norm(obs[row] - goal, axis=1)
    return {
        "dataset": str(ds.root),
        "episodes": int(len(np.unique(episode))),
        "samples": samples,
        "td_error_abs": _stats(np.abs(td_error)),
        "q": _stats(q[0]),
        "hindsight_return": _stats(returns),
        "q_minus_return": _stats(q.min(0) - returns),
        "q_return_correlation": float(np.corrcoef(q.min(0), returns)[0, 1]),
        "latent_distance_to_goal": _stats(latent_distance),
    }
