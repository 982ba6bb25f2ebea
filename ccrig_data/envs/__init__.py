"""The simulated CC-RIG environments, registered with gymnasium on import.

`MUJOCO_GL` defaults to EGL (headless rendering) and must be set before mujoco is first
imported, hence before the env modules are.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

from ccrig_data.errors import CcrigError  # noqa: E402

ENV_IDS = {"pusher": "ccrig/MultiColorPusher-v0", "nav2d": "ccrig/MultiColorNav2D-v0"}
_ENTRY_POINTS = {
    "pusher": "ccrig_data.envs.pusher:MultiColorPusherEnv",
    "nav2d": "ccrig_data.envs.nav2d:MultiColorNav2DEnv",
}

for _name, _env_id in ENV_IDS.items():
    if _env_id not in gym.registry:
        # The envs truncate themselves at their own `horizon`, so no TimeLimit wrapper.
        gym.register(id=_env_id, entry_point=_ENTRY_POINTS[_name], max_episode_steps=None)


def make_env(name: str, **kwargs) -> gym.Env:
    """Build an env by short name ("pusher", "nav2d") or any gymnasium id, e.g. `image_size=64`.

    A user's own goal env plugs in by id, registered or importable (`"my_pkg:MyRobot-v0"`
    imports my_pkg first, gymnasium's convention); it must offer the goal API of `protocol.py`.
    Returns the bare env (`.unwrapped`): gymnasium 1.x wrappers no longer forward attributes, and
    callers need the goal API (`sample_goal`, `set_goal`, `render_goal`) directly.
    """
    env_id = ENV_IDS.get(name, name)
    try:
        return gym.make(env_id, **kwargs).unwrapped
    except (gym.error.Error, ModuleNotFoundError) as exc:
        known = ", ".join([*ENV_IDS, *ENV_IDS.values()])
        raise CcrigError(
            f"unknown environment {name!r} ({exc}); known: {known}, or a registered gymnasium id"
        ) from None
