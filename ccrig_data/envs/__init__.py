"""The simulated CC-RIG environments, registered with gymnasium and with their `EnvSpec` on
import, and `make_env` / `env_spec`, through which every stage reaches an env and its defaults.

`MUJOCO_GL` defaults to EGL (headless rendering) and must be set before mujoco is first
imported, hence before the env modules are. `LP_NUM_THREADS` defaults to 0: without a GPU, EGL
renders with Mesa's llvmpipe, which splits every frame across one thread per core; for frames of
48 px the hand-off costs more than it saves (a pusher step 1.97 -> 1.68 ms of CPU, the same
pixels; docs/performance.md), and beside a second job on 2 cores its threads only contend.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import os
from typing import Any, cast

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")  # llvmpipe renders in the calling thread

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from ccrig_data.envs.protocol import GoalEnv  # noqa: E402
from ccrig_data.envs.spec import (  # noqa: E402
    BuiltInSpec,
    EnvSpec,
    register_spec,
    registered_spec,
    spec_of_robot,
)
from ccrig_data.errors import CcrigError  # noqa: E402

# The built-in envs' defaults, each stated here once (the env classes read theirs from here):
# the authors' latent sizes but nav2d's z_c (ccrig_train/vae_train.py's docstring), their TD3
# exploration epsilon (docs/original-settings.md), the pusher's 100-step tasks.
PUSHER = BuiltInSpec(
    robot_type="ccrig_mocap_hand",
    horizon=100,
    task_horizon=100,
    fps=10,
    z_dim=6,
    context_dim=4,
    vae_z_dim=4,
    epsilon=0.3,
    object_metric="puck_distance",
    other_metrics=("hand_distance",),
)
NAV2D = BuiltInSpec(
    robot_type="ccrig_point_robot",
    horizon=20,
    fps=10,
    z_dim=2,
    context_dim=8,
    vae_z_dim=6,
    epsilon=0.2,
    object_metric="distance",
)
_BUILT_IN = {  # short name: gymnasium id, class in ccrig_data/envs/<name>.py, spec
    "pusher": ("ccrig/MultiColorPusher-v0", "MultiColorPusherEnv", PUSHER),
    "nav2d": ("ccrig/MultiColorNav2D-v0", "MultiColorNav2DEnv", NAV2D),
}
ENV_IDS = {name: env_id for name, (env_id, _, _) in _BUILT_IN.items()}

for _name, (_env_id, _class, _spec) in _BUILT_IN.items():
    if _env_id not in gym.registry:  # no TimeLimit wrapper: the envs truncate at their `horizon`
        gym.register(_env_id, f"ccrig_data.envs.{_name}:{_class}", max_episode_steps=None)
    register_spec(_env_id, _spec)


def _gym_id(name: str) -> str:
    """The gymnasium id of an env as commands name it: a short name, an id, or `module:Id`, whose
    module is imported first (gymnasium's convention: importing it registers the id)."""
    env_id = ENV_IDS.get(name, name)
    if ":" in env_id:
        module, env_id = env_id.split(":", 1)
        importlib.import_module(module)
    return env_id


def env_spec(name: str | None, robot_type: str | None = None) -> EnvSpec:
    """The defaults of the env `name` (as every command names it), else of the registered env
    whose datasets have `robot_type` (data that does not name its env), else `EnvSpec()`'s. An
    env module that cannot be imported here (data from another machine) gets the latter two;
    `make_env` is where a missing env is refused."""
    spec = None
    if name is not None:
        with contextlib.suppress(ImportError):
            spec = registered_spec(_gym_id(name))
    return spec or spec_of_robot(robot_type) or EnvSpec()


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
    then differs from the one asked for, or whose fps is not a whole number, is refused; an env
    that states no fps runs at its registered `EnvSpec`'s.

    A user's own goal env plugs in by id, registered or importable (`"my_pkg:MyRobot-v0"`
    imports my_pkg first, gymnasium's convention). Returns the bare env (`.unwrapped`):
    gymnasium 1.x wrappers no longer forward attributes, and callers need the goal API directly.
    """
    try:
        env_id = _gym_id(name)
        kwargs.update(_accepted(env_id, {"image_size": image_size, "horizon": horizon}))
        made = gym.make(env_id, **kwargs).unwrapped
    except (gym.error.Error, ModuleNotFoundError) as exc:
        known = ", ".join([*ENV_IDS, *ENV_IDS.values()])
        raise CcrigError(
            f"unknown environment {name!r} ({exc}); known: {known}, or a registered gymnasium id"
        ) from None
    except TypeError as exc:
        raise CcrigError(f"env {name!r} does not take {sorted(kwargs)} ({exc})") from None
    spec = registered_spec(env_id)
    if env_fps(made) is None and spec is not None and spec.fps is not None:
        made.fps = spec.fps  # type: ignore[attr-defined]  # no rate of its own: its spec's
    missing = [attr for attr in GOAL_API if not hasattr(made, attr)]
    if env_fps(made) is None:
        missing.append("fps (or metadata['render_fps'], or its EnvSpec's fps)")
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
