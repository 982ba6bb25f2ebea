"""The goal API every ccrig environment offers (and that a user's own env must offer to plug in).

A goal-reaching env is a gymnasium env whose

- observation is a dict with `image` (H x W x 3 uint8), `state` (float32 true state),
  `achieved_goal` and `desired_goal` (float32, in goal space, a slice of the state);
- `reset(seed=...)` draws a new context (object colour, walls, ...) and is deterministic per seed;
  `reset(options={"random_start": True})` may start anywhere (random-interaction collection
  asks for it; a plain reset starts a task, as evaluation and finetuning do). An env that moves
  the scene away from where it set it up may return the observation it moved from as
  `info["reset_observation"]` (the pusher on a random start; nav2d on every reset): it is then
  the episode's s0, stored as the context frame by collection and finetuning and encoded as s0
  by evaluation, so s0 shows the context (colour, walls) rather than where the objects happened
  to start (the authors' s0 at reset);
- `info` (from reset and step) carries `context` (a dict of float32 arrays, the per-episode
  descriptors that are stored in the dataset as `context.<name>`) and the true-state metrics
  named by `metric_names` (distances, `success`), measured against the current desired goal;
- `sample_goal()` draws a goal state (np.float32, goal space);
- `set_goal(goal)` makes it the desired goal (metrics are measured against it);
- `render_goal(goal)` renders the scene at that goal with the current episode's context,
  without changing the current state;
- attributes `horizon` (steps per episode; the env truncates there), `fps`, `state_names` (one
  per entry of `state`), `metric_names`, `context_names` and `robot_type` (stored in the dataset).

Evaluation and finetuning use only this protocol, so a real-robot env that implements it works.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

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
