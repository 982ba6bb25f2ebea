"""The goal API every ccrig environment offers (and that a user's own env must offer to plug in).

A goal-reaching env is a gymnasium env whose

- observation is a dict with `image` (H x W x 3 uint8), `state` (float32 true state),
  `achieved_goal` and `desired_goal` (float32, in goal space, a slice of the state);
- `reset(seed=...)` draws a new context (object colour, walls, ...) deterministically per seed;
  `reset(options={"random_start": True})` may start anywhere (random-interaction collection asks
  for it; a plain reset starts a task, as evaluation and finetuning do), and
  `{"random_start": "agent"}` moves only what the policy controls (the pusher's hand), leaving
  the objects where a task starts them (`collect --task-start-fraction`; an env without objects
  may treat it as True). An env that moves the
  scene away from where it set it up may return the observation it moved from as
  `info["reset_observation"]` (the pusher on a random start, nav2d on every reset): the episode's
  s0, stored as the context frame by collection and finetuning and encoded as s0 by evaluation,
  so s0 shows the context (colour, walls), not where the objects happened to start (the authors'
  s0 at reset);
- `info` (from reset and step) carries `context` (a dict of float32 arrays, the per-episode
  descriptors stored in the dataset as `context.<name>`) and the true-state metrics named by
  `metric_names` (distances, `success`), measured against the current desired goal;
- `sample_goal()` draws a goal state (np.float32, goal space), `set_goal(goal)` makes it the
  desired goal, and `render_goal(goal)` renders the scene at that goal with the episode's
  context without changing the current state;
- attributes `horizon` (steps per episode; the env truncates there), `fps`, `state_names` (one
  per entry of `state`), `metric_names`, `context_names` and `robot_type` (stored in the dataset).

Evaluation and finetuning use only this protocol, so a real-robot env that implements it works.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np


@runtime_checkable
class GoalEnv(Protocol):
    horizon: int
    fps: int
    robot_type: str
    state_names: list[str]
    metric_names: tuple[str, ...]
    context_names: tuple[str, ...]

    def sample_goal(self) -> np.ndarray: ...
    def set_goal(self, goal: np.ndarray) -> None: ...
    def render_goal(self, goal: np.ndarray) -> np.ndarray: ...


class ImageGoalEnv(gym.Env):
    """What the built-in envs share (a user's env need not derive from it): 2-D actions in [-1, 1],
    the observation dict, goals in state space, the distance reward, truncation at `horizon`.
    A subclass provides `_act(action)`, `_state()`, `_render()` and `_info(state)`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    fps = 10

    def __init__(
        self, image_size: int, horizon: int, render_mode: str | None, state_space: gym.Space
    ) -> None:
        self.image_size, self.horizon, self.render_mode = image_size, horizon, render_mode
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        image_space = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        goal_keys = ("state", "achieved_goal", "desired_goal")
        spaces = {"image": image_space, **dict.fromkeys(goal_keys, state_space)}
        self.observation_space = gym.spaces.Dict(spaces)
        self._goal = np.zeros(state_space.shape, np.float32)
        self._color = np.zeros(3, np.float32)
        self._steps = 0

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        self._act(np.clip(np.asarray(action, np.float64), -1.0, 1.0))
        self._steps += 1
        obs = self._observe()
        reward = -float(np.linalg.norm(obs["state"] - self._goal))
        truncated = self._steps >= self.horizon
        return obs, reward, False, truncated, self._info(obs["state"])

    def render(self) -> np.ndarray:
        return self._image.copy()

    def set_goal(self, goal: np.ndarray) -> None:
        self._goal = np.asarray(goal, np.float32).reshape(self._goal.shape).copy()

    def _observe(self) -> dict[str, np.ndarray]:
        state = self._state()
        self._image = self._render()
        return {
            "image": self._image,
            "state": state,
            "achieved_goal": state.copy(),
            "desired_goal": self._goal.copy(),
        }
