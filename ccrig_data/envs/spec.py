"""What ccrig's stages assume about one env, stated once: its `EnvSpec`, registered beside the env.

Every default that depends on the env is a field here, and every stage reads it from here:
`collect` (horizon, image size), `make_env` (fps), `train-vae` (latent sizes, found from the
dataset's env), `finetune` (exploration epsilon) and `reproduce` (its task horizon, table and
curves). The built-in envs register theirs in `ccrig_data/envs/__init__.py`; a user's env
registers its own beside its gymnasium registration, naming only what differs:

    gym.register("MyRobot-v0", entry_point="my_pkg.module:MyRobot")
    register_spec("MyRobot-v0", EnvSpec(epsilon=0.1, z_dim=4))

An env without one gets `EnvSpec()`. (Not gymnasium's `EnvSpec`, `gym.spec(id)`, which says how
to build an env; this one says what ccrig does with it.)
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EnvSpec:
    """One env's defaults; a field left out takes the value here, meant for a user's env."""

    # the dataset `robot_type` the env writes: finds the spec of a dataset that does not name its
    # env (a merge of several collections, or data from before collect recorded it)
    robot_type: str | None = None
    # steps per episode when `collect` gets no --horizon (passed as `horizon=`); None: the env's own
    horizon: int | None = None
    # steps of reproduce's evaluation and finetune episodes, when its tasks are longer than its
    # random episodes (the pusher's: 100-step tasks, 50-step random data); None: the data's
    task_horizon: int | None = None
    # steps per second for an env that states none itself (no `fps`, no metadata["render_fps"])
    fps: int | None = None
    # the image size `collect` renders at when given no --image-size
    image_size: int = 48
    # train-vae's latent sizes: the CC-VAE's z_t and z_c, the RIG VAE's latent (a dataset of an
    # env without a spec gets the pusher's: the richer scene)
    z_dim: int = 6
    context_dim: int = 4
    vae_z_dim: int = 4
    # finetune's random-action probability during exploration
    epsilon: float = 0.2
    # the metric reproduce's table and curves lead with, and the further ones its table shows
    object_metric: str = "distance"
    other_metrics: tuple[str, ...] = ()


@dataclass(frozen=True, kw_only=True)
class BuiltInSpec(EnvSpec):
    """A built-in env's spec, which states what its env class reads from it (no None)."""

    robot_type: str
    horizon: int
    fps: int


_SPECS: dict[str, EnvSpec] = {}  # gymnasium id -> spec


def register_spec(env_id: str, spec: EnvSpec) -> None:
    """Make `spec` the defaults of the env registered with gymnasium as `env_id`."""
    _SPECS[env_id] = spec


def registered_spec(env_id: str) -> EnvSpec | None:
    return _SPECS.get(env_id)


def spec_of_robot(robot_type: str | None) -> EnvSpec | None:
    """The registered spec whose env writes datasets of `robot_type`, None if none does."""
    found = [s for s in _SPECS.values() if robot_type is not None and s.robot_type == robot_type]
    return found[0] if found else None
