"""The simulated CC-RIG environments, registered with gymnasium on import.

`MUJOCO_GL` defaults to EGL (headless rendering) and must be set before mujoco is first
imported, hence before the env modules are.
"""

from __future__ import annotations

import importlib
import inspect
import os
from typing import Any, cast

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from ccrig_data.envs.protocol import GoalEnv  # noqa: E402
from ccrig_data.errors import CcrigError  # noqa: E402

ENV_IDS = {"pusher": "ccrig/MultiColorPusher-v0", "nav2d": "ccrig/MultiColorNav2D-v0"}
_CLASSES = {"pusher": "MultiColorPusherEnv", "nav2d": "MultiColorNav2DEnv"}

for _name, _env_id in ENV_IDS.items():
    if _env_id not in gym.registry:  # no TimeLimit wrapper: the envs truncate at their `horizon`
        gym.register(_env_id, f"ccrig_data.envs.{_name}:{_CLASSES[_name]}", max_episode_steps=None)


# The keywords ccrig passes to an env's constructor, each only when it has a value and only when
# the constructor names it (or takes **kwargs): the image size (collect's --image-size; eval and
# finetune: the dataset's) and the episode length (collect's --horizon; eval and finetune: the
# horizon the dataset was collected with). ccrig never passes render_mode= (protocol.py).
CONSTRUCTOR_KEYWORDS = ("image_size", "horizon")


def _accepted(env_id: str, given: dict[str, Any]) -> dict[str, Any]:
    """The given (not None) arguments that the env's constructor takes: ours take image_size and
    horizon; a user's env gets them only if its signature names them."""
    entry = gym.spec(env_id).entry_point
    creator = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
    if not callable(creator):  # a spec with no entry point: inspect would say the same
        raise TypeError(f"{creator!r} is not a callable object")
    params = inspect.signature(creator).parameters
    anything = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    return {k: v for k, v in given.items() if v is not None and (anything or k in params)}


# `fps` is checked apart: an attribute, or gymnasium's `metadata["render_fps"]` (`env_fps`)
GOAL_API = (
    "sample_goal",
    "set_goal",
    "render_goal",
    *(a for a in GoalEnv.__annotations__ if a != "fps"),
)


def env_fps(env: GoalEnv | gym.Env) -> int | None:
    """The env's control rate in Hz, the dataset's fps: its `fps` attribute, else gymnasium's
    `metadata["render_fps"]`; None when it has neither."""
    fps = getattr(env, "fps", None)
    if fps is None:
        fps = (getattr(env, "metadata", None) or {}).get("render_fps")
    return fps


def _check_fps(name: str, fps: object) -> None:
    number = fps if isinstance(fps, int | float) and not isinstance(fps, bool) else None
    if number is None or not float(number).is_integer() or not 1 <= number <= 100_000:
        raise CcrigError(
            f"env {name!r} has fps {fps!r}: an env needs `fps` (or metadata['render_fps']), a "
            "whole number of steps per second (LeRobot datasets store an integer fps); see "
            "ccrig_data/envs/protocol.py"
        )


def goal_dim(env: GoalEnv) -> int | None:
    """The size of the env's goal space (`desired_goal`), None when its observation space does
    not say."""
    spaces = getattr(env.observation_space, "spaces", None) or {}
    space = spaces.get("desired_goal")
    return int(np.prod(space.shape)) if space is not None and space.shape is not None else None


def state_dim(env: GoalEnv) -> int | None:
    spaces = getattr(env.observation_space, "spaces", None) or {}
    space = spaces.get("state")
    return int(np.prod(space.shape)) if space is not None and space.shape is not None else None


def make_env(
    name: str, image_size: int | None = None, horizon: int | None = None, **kwargs: Any
) -> GoalEnv:
    """The one env factory: a short name ("pusher", "nav2d") or any gymnasium id, checked
    against the goal API of `protocol.py`; `image_size` / `horizon` are passed only when given
    (and only to a constructor that takes them: `CONSTRUCTOR_KEYWORDS`). An env whose `horizon`
    then differs from the one asked for, or whose fps is not a whole number, is refused.

    A user's own goal env plugs in by id, registered or importable (`"my_pkg:MyRobot-v0"`
    imports my_pkg first, gymnasium's convention). Returns the bare env (`.unwrapped`):
    gymnasium 1.x wrappers no longer forward attributes, and callers need the goal API directly.
    """
    env_id = ENV_IDS.get(name, name)
    try:
        if ":" in env_id:  # gymnasium's "module:id": importing the module registers the id
            module, env_id = env_id.split(":", 1)
            importlib.import_module(module)
        kwargs.update(_accepted(env_id, {"image_size": image_size, "horizon": horizon}))
        made = gym.make(env_id, **kwargs).unwrapped
    except (gym.error.Error, ModuleNotFoundError) as exc:
        known = ", ".join([*ENV_IDS, *ENV_IDS.values()])
        raise CcrigError(
            f"unknown environment {name!r} ({exc}); known: {known}, or a registered gymnasium id"
        ) from None
    except TypeError as exc:
        raise CcrigError(f"env {name!r} does not take {sorted(kwargs)} ({exc})") from None
    missing = [attr for attr in GOAL_API if not hasattr(made, attr)]
    if env_fps(made) is None:
        missing.append("fps (or metadata['render_fps'])")
    if missing:
        made.close()
        raise CcrigError(
            f"env {name!r} lacks part of the goal API: {', '.join(missing)}; "
            "see ccrig_data/envs/protocol.py"
        )
    # checked: it has the goal API (gymnasium types an env only as `Env`)
    env = cast(GoalEnv, made)
    try:
        _check_fps(name, env_fps(env))
        if horizon is not None and env.horizon != horizon:
            raise CcrigError(
                f"env {name!r} runs {env.horizon}-step episodes, not the {horizon} asked for "
                "(its constructor takes no horizon=); pass its own horizon or give it a horizon= "
                "keyword (ccrig_data/envs/protocol.py)"
            )
    except CcrigError:
        env.close()
        raise
    return env
