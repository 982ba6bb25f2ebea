"""Goal envs defined outside the ccrig package, as a user's own would be: `ccrig collect --env
goal_envs:ccrig_test/Dot-v0` imports this module (gymnasium's `module:id` convention)."""

from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np

from ccrig_data.envs import EnvSpec, register_spec


class NoGoalsEnv(gym.Env):
    """A coloured dot on a white square; actions move it. Lacks `set_goal` and `render_goal`."""

    metric_names = ("distance",)
    context_names = ("color",)
    state_names = ["x", "y"]
    robot_type = "ccrig_test_dot"
    fps = 5

    def __init__(self, image_size: int = 16, horizon: int = 8) -> None:
        self.image_size, self.horizon = image_size, horizon
        box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = box
        self.observation_space = gym.spaces.Dict(
            {
                "image": gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8),
                "state": box,
                "achieved_goal": box,
                "desired_goal": box,
            }
        )
        self._pos = np.zeros(2, np.float32)
        self._goal = np.zeros(2, np.float32)
        self._color = np.zeros(3, np.float32)
        self._steps = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._color = self.np_random.uniform(0, 1, 3).astype(np.float32)
        self._pos = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        self._goal = self.sample_goal()
        self._steps = 0
        return self._observe(), self._info()

    def step(self, action):
        self._pos = np.clip(self._pos + 0.2 * np.clip(action, -1, 1), -1, 1).astype(np.float32)
        self._steps += 1
        info = self._info()
        return self._observe(), -info["distance"], False, self._steps >= self.horizon, info

    def sample_goal(self) -> np.ndarray:
        return self.np_random.uniform(-1, 1, 2).astype(np.float32)

    def _draw(self, pos: np.ndarray) -> np.ndarray:
        n = self.image_size
        image = np.full((n, n, 3), 255, np.uint8)
        col, row = ((pos + 1) / 2 * (n - 2)).astype(int)
        image[row : row + 2, col : col + 2] = (self._color * 255).astype(np.uint8)
        return image

    def _observe(self) -> dict:
        return {
            "image": self._draw(self._pos),
            "state": self._pos.copy(),
            "achieved_goal": self._pos.copy(),
            "desired_goal": self._goal.copy(),
        }

    def _info(self) -> dict:
        distance = float(np.linalg.norm(self._pos - self._goal))
        return {"context": {"color": self._color.copy()}, "distance": distance}


class DotEnv(NoGoalsEnv):
    """The whole goal API: goals are dot positions."""

    def set_goal(self, goal: np.ndarray) -> None:
        self._goal = np.asarray(goal, np.float32).copy()

    def render_goal(self, goal: np.ndarray) -> np.ndarray:
        return self._draw(np.asarray(goal, np.float32))


class GatedDotEnv(DotEnv):
    """DotEnv whose every episode after its first waits, at reset, until the file named by
    `CCRIG_TEST_GATE` exists: a collection's progress can be looked at while its workers hold."""

    def reset(self, *, seed=None, options=None):
        self._resets = getattr(self, "_resets", 0) + 1
        gate = os.environ.get("CCRIG_TEST_GATE")
        while self._resets > 1 and gate and not os.path.exists(gate):
            time.sleep(0.05)
        return super().reset(seed=seed, options=options)


for _id, _cls in (
    ("ccrig_test/Dot-v0", DotEnv),
    ("ccrig_test/NoGoals-v0", NoGoalsEnv),
    ("ccrig_test/GatedDot-v0", GatedDotEnv),
):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_cls)


class SlideEnv(gym.Env):
    """A puck that slides, unlike every built-in env: the state [x, y, vx, vy] holds velocities
    the goal leaves out (the goal is the slice [x, y]), 3-D actions in a box that is not [-1, 1]
    (push x, push y in [-2, 2], brake in [0, 1]), 25 Hz given only as `metadata["render_fps"]`,
    a context of two columns (`context=False`: none, and no `info["context"]` at all), and
    metrics a float (`distance`) and a bool (`success`). The image shows the puck, never the goal.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
    state_names = ["x", "y", "vx", "vy"]
    metric_names = ("distance", "success")
    robot_type = "ccrig_test_slide"
    low = np.array([-2.0, -2.0, 0.0], np.float32)
    high = np.array([2.0, 2.0, 1.0], np.float32)

    def __init__(self, image_size: int = 32, horizon: int = 6, context: bool = True) -> None:
        self.image_size, self.horizon, self.with_context = image_size, horizon, context
        self.context_names = ("color", "friction") if context else ()
        self.action_space = gym.spaces.Box(self.low, self.high, dtype=np.float32)
        state = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
        goal = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict(
            {
                "image": gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8),
                "state": state,
                "achieved_goal": goal,
                "desired_goal": goal,
            }
        )
        self._state = np.zeros(4, np.float32)
        self._goal = np.zeros(2, np.float32)
        self._color = np.zeros(3, np.float32)
        self._friction = np.zeros(1, np.float32)
        self._steps = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._color = self.np_random.uniform(0.2, 1, 3).astype(np.float32)
        self._friction = self.np_random.uniform(0.1, 0.5, 1).astype(np.float32)
        start = (options or {}).get("random_start")  # a task starts at rest in the middle
        xy = self.np_random.uniform(-1, 1, 2) if start else np.zeros(2)
        self._state = np.array([*xy, 0.0, 0.0], np.float32)
        self._goal = self.sample_goal()
        self._steps = 0
        return self._observe(), self._info()

    def step(self, action):
        push, brake = np.clip(action, self.low, self.high)[:2], float(np.clip(action[2], 0, 1))
        velocity = self._state[2:] * (1 - self._friction[0] * brake) + 0.1 * push
        xy = np.clip(self._state[:2] + velocity, -1, 1)
        self._state = np.array([*xy, *velocity], np.float32)
        self._steps += 1
        info = self._info()
        return self._observe(), -info["distance"], False, self._steps >= self.horizon, info

    def sample_goal(self) -> np.ndarray:
        return self.np_random.uniform(-1, 1, 2).astype(np.float32)

    def set_goal(self, goal: np.ndarray) -> None:
        self._goal = np.asarray(goal, np.float32).reshape(2).copy()

    def render_goal(self, goal: np.ndarray) -> np.ndarray:
        return self._draw(np.asarray(goal, np.float32))

    def _draw(self, xy: np.ndarray) -> np.ndarray:
        n = self.image_size
        image = np.full((n, n, 3), 255, np.uint8)
        col, row = ((np.clip(xy, -1, 1) + 1) / 2 * (n - 3)).astype(int)
        image[row : row + 3, col : col + 3] = (self._color * 255).astype(np.uint8)
        return image

    def _observe(self) -> dict:
        return {
            "image": self._draw(self._state[:2]),
            "state": self._state.copy(),
            "achieved_goal": self._state[:2].copy(),
            "desired_goal": self._goal.copy(),
        }

    def _info(self) -> dict:
        distance = float(np.linalg.norm(self._state[:2] - self._goal))
        info = {"distance": distance, "success": distance < 0.2}
        if self.with_context:
            info["context"] = {"color": self._color.copy(), "friction": self._friction.copy()}
        return info


class FixedHorizonSlideEnv(SlideEnv):
    """A user's env whose constructor takes no `horizon=`: its episodes are always 6 steps."""

    def __init__(self, image_size: int = 32) -> None:
        super().__init__(image_size)


for _id, _cls, _kwargs in (
    ("ccrig_test/Slide-v0", SlideEnv, {}),
    ("ccrig_test/SlideNoContext-v0", SlideEnv, {"context": False}),
    ("ccrig_test/SlideFixedHorizon-v0", FixedHorizonSlideEnv, {}),
):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_cls, kwargs=_kwargs)


class RatelessDotEnv(DotEnv):
    """DotEnv that states no rate (no `fps`, no metadata["render_fps"]): its EnvSpec gives one."""

    fps = None
    robot_type = "ccrig_test_rateless_dot"


# A user's env with ccrig defaults of its own, registered beside it (ccrig_data/envs/spec.py):
# collect renders it at 24 px for 5 steps, at 7 Hz; train-vae gives it (z_t, z_c) = (3, 2) and
# the VAE 2; finetune explores with epsilon 0.5. The fields left out keep EnvSpec()'s.
DOT_SPEC = EnvSpec(
    horizon=5, fps=7, image_size=24, z_dim=3, context_dim=2, vae_z_dim=2, epsilon=0.5
)
if "ccrig_test/SpecDot-v0" not in gym.registry:
    gym.register(id="ccrig_test/SpecDot-v0", entry_point=RatelessDotEnv)
register_spec("ccrig_test/SpecDot-v0", DOT_SPEC)
