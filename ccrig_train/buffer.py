"""The relabelling replay buffer shared by `offline-rl` and `finetune`.

It stores whole episodes of per-frame observations (latents or states) and actions; a transition
is a frame t with a successor t+1 *in the same episode* (T frames give T-1), so none crosses an
episode boundary. Goals and rewards are made per batch at sample time, one numpy call per column:

- rollout goal: the goal the episode's policy pursued (online episodes; `add_episode(goal=...)`);
- prior goal: `gaussian` draws z_g ~ N(0, I) for the z_t part and keeps the transition's *own*
  z_c (the last `context_dim` entries; `rig` has none); `states` draws a stored observation
  uniformly (oracle: the state space has no N(0, I) prior, and dataset states are reachable);
- future goal: a later observation t' in (t, episode end] of the same episode (hindsight),
  uniform, or t' - t - 1 geometric with `future_geometric` p (capped at the episode's end).

Fractions default to the authors' 0.2 / 0.5 / 0.3 (rollout / prior / future). A transition whose
episode has no rollout goal (all random data) gets a prior goal instead: in the original the
rollout goal *is* a prior sample (z_g ~ N(0, I) with the episode's z_c), so random data keeps the
authors' prior : hindsight balance of 0.7 : 0.3.

Reward r = -||obs' - goal||, or with `sparse_radius` 0 within that distance and -1 elsewhere;
there are no terminals. `self.rng` is the only randomness and is
checkpointed with the agent, so a resumed run samples the same batches as an uninterrupted one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ccrig_data.errors import CcrigError
from ccrig_train.configs import RelabelConfig

PRIORS = ("gaussian", "states")


def goal_reward(next_obs: np.ndarray, goal: np.ndarray, sparse_radius: float = 0.0) -> np.ndarray:
    """-||obs' - goal|| over the last axis; with `sparse_radius`, 0 within it and -1 elsewhere."""
    distance = np.linalg.norm(next_obs - goal, axis=-1)
    return -(distance >= sparse_radius).astype(np.float32) if sparse_radius else -distance


@dataclass
class Batch:
    """One relabelled minibatch (tensors on the buffer's device); reward has shape (B,)."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    goal: torch.Tensor


class ReplayBuffer:
    """Episodes of (obs, action) with per-episode rollout goals; relabelled batches on demand."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        context_dim: int = 0,
        prior: str = "gaussian",
        relabel: RelabelConfig | None = None,
        capacity: int | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        if prior not in PRIORS:
            raise CcrigError(f"unknown goal prior {prior!r}; choose one of {', '.join(PRIORS)}")
        if not 0 <= context_dim < obs_dim:
            raise CcrigError(f"context_dim {context_dim} must be in [0, obs_dim={obs_dim})")
        self.relabel = relabel or RelabelConfig()
        self.relabel.validate()
        self.obs_dim, self.action_dim, self.context_dim = obs_dim, action_dim, context_dim
        self.prior, self.capacity = prior, capacity
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self._size = 0
        # np.ndarray: the arrays grow (np.concatenate, np.append), numpy types those any-shaped
        self._obs: np.ndarray = np.zeros((0, obs_dim), np.float32)
        self._action: np.ndarray = np.zeros((0, action_dim), np.float32)
        self._episode: np.ndarray = np.zeros(0, np.int64)  # row -> episode slot
        self._end: np.ndarray = np.zeros(0, np.int64)  # row -> row of its episode's last frame
        self._goal: np.ndarray = np.zeros((0, obs_dim), np.float32)  # episode slot -> rollout goal
        self._has_goal: np.ndarray = np.zeros(0, bool)
        self._online: np.ndarray = np.zeros(0, bool)
        self._rows: tuple[np.ndarray, np.ndarray] | None = None  # (offline, online) transitions

    def add_episode(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        goal: np.ndarray | None = None,
        online: bool = False,
    ) -> None:
        """Append one episode (obs (T, D), action (T, A)) with its rollout goal; `online` marks it
        for `sample(online_fraction=...)`. Beyond `capacity` frames the oldest episodes go."""
        obs = np.asarray(obs, np.float32)
        action = np.asarray(action, np.float32)
        if obs.shape[1:] != (self.obs_dim,) or action.shape != (len(obs), self.action_dim):
            raise CcrigError(
                f"episode shapes {obs.shape}, {action.shape} do not match the buffer's "
                f"obs_dim {self.obs_dim} / action_dim {self.action_dim}"
            )
        n, slot = len(obs), len(self._has_goal)
        self._reserve(self._size + n)
        rows = slice(self._size, self._size + n)
        self._obs[rows], self._action[rows] = obs, action
        self._episode[rows] = slot
        self._end[rows] = self._size + n - 1
        self._goal = np.concatenate([self._goal, np.zeros((1, self.obs_dim), np.float32)])
        if goal is not None:
            self._goal[slot] = np.asarray(goal, np.float32).reshape(self.obs_dim)
        self._has_goal = np.append(self._has_goal, goal is not None)
        self._online = np.append(self._online, online)
        self._size += n
        if self.capacity is not None and self._size > self.capacity:
            self._evict(self._size - self.capacity)
        self._rows = None

    def _reserve(self, size: int) -> None:
        if size <= len(self._obs):
            return
        new = max(size, 2 * len(self._obs), 1024)
        for name in ("_obs", "_action", "_episode", "_end"):
            old = getattr(self, name)
            grown = np.zeros((new, *old.shape[1:]), old.dtype)
            grown[: self._size] = old[: self._size]
            setattr(self, name, grown)

    def _evict(self, frames: int) -> None:
        """Drop the oldest whole episodes covering at least `frames` rows (FIFO)."""
        cut = int(self._end[frames - 1]) + 1  # first row after the episode holding row frames-1
        for name in ("_obs", "_action", "_episode", "_end"):
            arr = getattr(self, name)
            arr[: self._size - cut] = arr[cut : self._size]
        self._end[: self._size - cut] -= cut
        self._size -= cut

    def random_observation(self, rng: np.random.Generator) -> np.ndarray:
        """A stored observation drawn uniformly with the caller's `rng` (the buffer's own
        generator stays the batches')."""
        return self._obs[rng.integers(self._size)].copy()

    @property
    def num_frames(self) -> int:
        return self._size

    @property
    def num_transitions(self) -> int:
        return sum(map(len, self._transition_rows()))

    def _transition_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Rows that have a successor in their episode, split offline / online."""
        if self._rows is None:
            rows = np.flatnonzero(np.arange(self._size) < self._end[: self._size])
            online = self._online[self._episode[rows]]
            self._rows = (rows[~online], rows[online])
        return self._rows

    def _draw_rows(self, batch_size: int, online_fraction: float | None) -> np.ndarray:
        offline, online = self._transition_rows()
        if len(offline) + len(online) == 0:
            raise CcrigError("the replay buffer holds no transitions (episodes need 2+ frames)")
        if online_fraction is None or len(online) == 0 or len(offline) == 0:
            rows = np.concatenate([offline, online]) if len(online) else offline
            return rows[self.rng.integers(len(rows), size=batch_size)]
        n_online = int(round(online_fraction * batch_size))
        from_offline = offline[self.rng.integers(len(offline), size=batch_size - n_online)]
        return np.concatenate([from_offline, online[self.rng.integers(len(online), size=n_online)]])

    def sample_arrays(
        self, batch_size: int, online_fraction: float | None = None
    ) -> dict[str, np.ndarray]:
        """A relabelled batch as numpy arrays, plus `source` (0 rollout, 1 prior, 2 future)."""
        row = self._draw_rows(batch_size, online_fraction)
        obs, next_obs, action = self._obs[row], self._obs[row + 1], self._action[row]
        episode = self._episode[row]
        # Every draw happens for every sample, whatever its goal source: the generator advances
        # by the same amount per batch, which keeps resume and reproduction simple.
        u = self.rng.random(batch_size)
        offset = self.rng.random(batch_size)
        if self.prior == "gaussian":
            prior = self.rng.standard_normal((batch_size, self.obs_dim), dtype=np.float32)
            if self.context_dim:
                prior[:, -self.context_dim :] = obs[:, -self.context_dim :]  # own z_c
        else:
            prior = self._obs[self.rng.integers(self._size, size=batch_size)]
        f = self.relabel
        if f.future_geometric:  # the same uniform draw, through the geometric inverse CDF
            steps = np.floor(np.log1p(-offset) / np.log1p(-f.future_geometric)).astype(np.int64)
            future_row = np.minimum(row + 1 + steps, self._end[row])
        else:
            future_row = row + 1 + (offset * (self._end[row] - row)).astype(np.int64)
        source = np.where(
            u < f.future, 2, np.where((u < f.future + f.rollout) & self._has_goal[episode], 0, 1)
        )
        goal = np.where(
            (source == 2)[:, None],
            self._obs[future_row],
            np.where((source == 0)[:, None], self._goal[episode], prior),
        )
        reward = goal_reward(next_obs, goal, f.sparse_radius)
        return {
            "obs": obs,
            "action": action,
            "reward": reward.astype(np.float32),
            "next_obs": next_obs,
            "goal": goal.astype(np.float32),
            "source": source,
            "row": row,
        }

    def sample(self, batch_size: int, online_fraction: float | None = None) -> Batch:
        """A relabelled batch on the device, moved in one host-to-device copy. `online_fraction`
        (finetune): that share comes from online episodes while there are any; None: uniform."""
        a = self.sample_arrays(batch_size, online_fraction)
        d, k = self.obs_dim, self.action_dim
        packed = np.concatenate(
            [a["obs"], a["action"], a["reward"][:, None], a["next_obs"], a["goal"]], axis=1
        )
        t = torch.from_numpy(packed).to(self.device, non_blocking=True)
        obs, action, reward, next_obs, goal = torch.split(t, [d, k, 1, d, d], dim=1)
        return Batch(obs, action, reward.squeeze(1), next_obs, goal)
