"""The goal API every ccrig environment offers (and that a user's own env must offer to plug in).

Every command names an env the same way: `pusher`, `nav2d`, or a gymnasium id, registered or
importable in the `module:Id` form (`ccrig collect --env my_pkg.module:MyRobot-v0`, and the same
`--env` for `eval`, `finetune` and `offline-rl --eval-env`): gymnasium imports `my_pkg.module`
first, whose import registers `MyRobot-v0`. `make_env` (envs/__init__.py) builds it.

**Constructor.** ccrig passes at most two keywords, each only when it has a value and only when
the constructor names it (or takes `**kwargs`); both are optional:

- `image_size=` (int): the square image size, from collect's `--image-size` and, for eval and
  finetune, the dataset's. An env without it must render at the dataset's size (finetune checks);
- `horizon=` (int): steps per episode, from collect's `--horizon` and, for eval and finetune,
  the horizon the dataset was collected with. An env without it keeps its own `horizon`, and a
  different one asked for is refused in one line.

ccrig never passes `render_mode=` (observations carry the image; gymnasium passes it only when
asked), so the env must render without it.

A goal-reaching env is a gymnasium env whose

- observation is a dict with `image` (H x W x 3 uint8), `state` (float32 true state),
  `achieved_goal` and `desired_goal` (float32, in goal space: the whole state or a slice of it);
  the image must not show the goal (goal images come from `render_goal`, hindsight goals from
  the frames themselves: a goal marker drawn in every frame would make the two disagree);
- `action_space` is a Box of any size and bounds (recorded in the dataset; offline-rl's actor
  acts inside it);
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
  descriptors stored in the dataset as `context.<name>`, exactly the names of `context_names`;
  an env without context has `context_names = ()` and may leave `context` out) and the true-state
  metrics named by `metric_names` (floats or bools, e.g. distances and `success`), measured
  against the current desired goal;
- `sample_goal()` draws a goal (np.float32, goal space), `set_goal(goal)` makes it the desired
  goal, and `render_goal(goal)` renders the scene at that goal with the episode's context
  without changing the current state: it must leave the state unchanged (simulator included), as
  evaluation and finetuning call it mid-episode and go on stepping;
- attributes `horizon` (steps per episode; the env truncates there), `fps` (steps per second, a
  whole number: the dataset's fps, its timestamps are frame_index / fps; gymnasium's
  `metadata["render_fps"]` serves when there is no `fps` attribute), `state_names` (one per
  entry of `state`), `metric_names`, `context_names` and `robot_type` (stored in the dataset).

**Goals that are a slice of the state** (FetchPush's object position) work for `--method ccrig`
and `rig`, whose goals are images. The oracle needs goals that are the whole state
(`desired_goal` the size of `state`, `achieved_goal` == `state`): its policy takes the goal where
it takes the state, and its relabelled rewards compare states; an oracle with a smaller goal is
refused in one line before any work (offline-rl from the dataset's record, eval and finetune
from the env).

**Defaults.** What ccrig assumes about an env beyond this protocol (collect's horizon and
image size, the latent sizes, finetune's epsilon, ...) is its `EnvSpec` (spec.py), registered
beside the env with `register_spec`; an env without one gets `EnvSpec()`'s.

**What ccrig writes.** `collect` records in `meta/ccrig_collect.json` the horizon, the goal size
and the action box beside its settings; eval and finetune default to that horizon, and finetune
refuses another unless `--allow-other-horizon`. `finetune` appends its rollouts to `--dataset`
(the dataset grows: the same offline-rl command then trains on more data), so to keep the
original, copy it first (`cp -r data/mine data/mine-ft`) and finetune into the copy.

Evaluation and finetuning use only this protocol, so a real-robot env that implements it works.
"""

from __future__ import annotations

from typing import Any, Protocol, SupportsFloat, runtime_checkable

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

Frame = NDArray[np.uint8]  # one H x W x 3 image
Observation = dict[str, np.ndarray]  # `image`, `state`, `achieved_goal`, `desired_goal`


@runtime_checkable
class GoalEnv(Protocol):
    """The env every stage takes (the text above); `make_env` checks an env has each attribute
    and method of the goal API before it hands one out. Its annotated attributes are the goal
    API's (`envs.GOAL_API`); gymnasium's own members are properties and methods, read-only here
    because ccrig only reads them."""

    horizon: int
    fps: int
    robot_type: str
    state_names: list[str]
    metric_names: tuple[str, ...]
    context_names: tuple[str, ...]

    @property
    def action_space(self) -> gym.spaces.Box: ...
    @property
    def observation_space(self) -> gym.spaces.Dict: ...
    @property
    def unwrapped(self) -> GoalEnv: ...  # the env under any wrappers: a goal env too

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]: ...
    def step(
        self, action: np.ndarray
    ) -> tuple[Observation, SupportsFloat, bool, bool, dict[str, Any]]: ...
    def close(self) -> None: ...
    def sample_goal(self) -> np.ndarray: ...
    def set_goal(self, goal: np.ndarray) -> None: ...
    def render_goal(self, goal: np.ndarray) -> Frame: ...


class ImageGoalEnv(gym.Env):
    """What the built-in envs share (a user's env need not derive from it): 2-D actions in [-1, 1],
    the observation dict, goals in state space, the distance reward, truncation at `horizon`.
    A subclass provides `_act(action)`, `_state()`, `_render()` and `_info(state)`, and its
    `fps` and `metadata["render_fps"]` from its `EnvSpec` (ccrig_data/envs/__init__.py)."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"]}
    fps: int  # and metadata["render_fps"]: the subclass's EnvSpec's
    _image: Frame  # the latest observation's, which `render` returns
    _goal: np.ndarray
    _color: np.ndarray  # the episode's context

    def __init__(
        self, image_size: int, horizon: int, render_mode: str | None, state_space: gym.spaces.Box
    ) -> None:
        self.image_size, self.horizon, self.render_mode = image_size, horizon, render_mode
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        image_space = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        goal_keys = ("state", "achieved_goal", "desired_goal")
        spaces: dict[str, gym.Space] = {"image": image_space}
        spaces |= dict.fromkeys(goal_keys, state_space)
        self.observation_space = gym.spaces.Dict(spaces)
        self._goal = np.zeros(state_space.shape, np.float32)
        self._color = np.zeros(3, np.float32)
        self._steps = 0

    def step(self, action: np.ndarray) -> tuple[Observation, float, bool, bool, dict[str, Any]]:
        self._act(np.clip(np.asarray(action, np.float64), -1.0, 1.0))
        self._steps += 1
        obs = self._observe()
        reward = -float(np.linalg.norm(obs["state"] - self._goal))
        truncated = self._steps >= self.horizon
        return obs, reward, False, truncated, self._info(obs["state"])

    def render(self) -> Frame:
        return self._image.copy()

    def set_goal(self, goal: np.ndarray) -> None:
        self._goal = np.asarray(goal, np.float32).reshape(self._goal.shape).copy()

    def _observe(self) -> Observation:
        state = self._state()
        self._image = self._render()
        return {
            "image": self._image,
            "state": state,
            "achieved_goal": state.copy(),
            "desired_goal": self._goal.copy(),
        }

    # the subclass's part: move, read the true state, draw the scene, the metrics at `state`
    def _act(self, action: np.ndarray) -> None:
        raise NotImplementedError

    def _state(self) -> np.ndarray:
        raise NotImplementedError

    def _render(self) -> Frame:
        raise NotImplementedError

    def _info(self, state: np.ndarray) -> dict[str, Any]:
        raise NotImplementedError
