"""The simulated CC-RIG environments, registered with gymnasium on import.

`MUJOCO_GL` defaults to EGL (headless rendering) and must be set before mujoco is first
imported, hence before the env modules are.
"""

from __future__ import annotations

import importlib
import inspect
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

from ccrig_data.envs.protocol import GoalEnv  # noqa: E402
from ccrig_data.errors import CcrigError  # noqa: E402

ENV_IDS = {"pusher": "ccrig/MultiColorPusher-v0", "nav2d": "ccrig/MultiColorNav2D-v0"}
_CLASSES = {"pusher": "MultiColorPusherEnv", "nav2d": "MultiColorNav2DEnv"}

for _name, _env_id in ENV_IDS.items():
    if _env_id not in gym.registry:  # no TimeLimit wrapper: the envs truncate at their `horizon`
        gym.register(_env_id, f"ccrig_data.envs.{_name}:{_CLASSES[_name]}", max_episode_steps=None)


def _accepted(env_id: str, given: dict) -> dict:
    """The given (not None) arguments that the env's constructor takes: ours take image_size and
    horizon; a user's env gets them only if its signature names them."""
    entry = gym.spec(env_id).entry_point
    creator = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
    params = inspect.signature(creator).parameters
    anything = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    return {k: v for k, v in given.items() if v is not None and (anything or k in params)}


GOAL_API = ("sample_goal", "set_goal", "render_goal", *GoalEnv.__annotations__)


def make_env(
    name: str, image_size: int | None = None, horizon: int | None = None, **kwargs
) -> gym.Env:
    """The one env factory: a short name ("pusher", "nav2d") or any gymnasium id, checked
    against the goal API of `protocol.py`; `image_size` / `horizon` are passed only when given.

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
        env = gym.make(env_id, **kwargs).unwrapped
    except (gym.error.Error, ModuleNotFoundError) as exc:
        known = ", ".join([*ENV_IDS, *ENV_IDS.values()])
        raise CcrigError(
            f"unknown environment {name!r} ({exc}); known: {known}, or a registered gymnasium id"
        ) from None
    except TypeError as exc:
        raise CcrigError(f"env {name!r} does not take {sorted(kwargs)} ({exc})") from None
    missing = [attr for attr in GOAL_API if not hasattr(env, attr)]
    if missing:
        env.close()
        raise CcrigError(
            f"env {name!r} lacks part of the goal API: {', '.join(missing)}; "
            "see ccrig_data/envs/protocol.py"
        )
    return env
