"""The trained goal-conditioned policy: images (or states, oracle) in, actions out.

`GoalReachingPolicy` is what `ccrig eval` rolls out in our envs, and the same policy for use
outside them (a user's robot loop): `GoalReachingPolicy.load(RUN).act(image, s0, goal_image)`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ccrig_data.errors import CcrigError
from ccrig_data.io import read_json, write_json
from ccrig_train.device import resolve_device
from ccrig_train.encoder import load_encoder
from ccrig_train.latents import Observer
from ccrig_train.td3 import TD3

if TYPE_CHECKING:  # importing ccrig_data.envs registers the envs: not needed for a robot loop
    from ccrig_data.envs.protocol import Observation

POLICY_FILE = "policy.json"


@dataclasses.dataclass(eq=False)
class GoalReachingPolicy:
    """A trained goal-conditioned policy: images (or states, oracle) in, actions out."""

    agent: TD3
    observer: Observer
    vae_dir: str | None = None  # where the VAE run (and its latent cache) lives
    image_size: int | None = None  # of the data it learned from; None: the env's default
    horizon: int | None = None  # steps per episode of the data it learned from; None: the env's

    @property
    def method(self) -> str:
        return self.observer.method

    def save_spec(self, run_dir: Path) -> None:
        """Record how the policy encodes observations (policy.json), so `load` rebuilds it: the
        method, the VAE, and the image size and horizon of the data it learned from (envs render
        at that size and evaluation runs that many steps)."""
        vae = str(Path(self.vae_dir).resolve()) if self.vae_dir else None
        spec = {"method": self.method, "vae": vae, "image_size": self.image_size}
        spec["horizon"] = self.horizon
        write_json(Path(run_dir) / POLICY_FILE, spec)

    @classmethod
    def load(
        cls, run_dir: str | Path, device: str = "auto", step: int | None = None
    ) -> GoalReachingPolicy:
        """The policy of an `offline-rl` (or `finetune`) run directory, newest checkpoint."""
        run_dir = Path(run_dir)
        if not (run_dir / POLICY_FILE).is_file():
            raise CcrigError(
                f"{run_dir} is not an RL run (no {POLICY_FILE}); run `ccrig offline-rl`"
            )
        spec = read_json(run_dir / POLICY_FILE)
        dev = resolve_device(device)
        encoder = load_encoder(spec["vae"], str(dev)) if spec["vae"] is not None else None
        agent, _ = TD3.load(run_dir, dev, step=step)
        observer = Observer(spec["method"], encoder)
        return cls(agent, observer, spec["vae"], spec.get("image_size"), spec.get("horizon"))

    @staticmethod
    def resumed_horizon(run_dir: str | Path, default: int | None) -> int | None:
        """The horizon a run being resumed keeps: its policy.json's (None for a run saved before
        policies recorded one: the env's, as it ran), else `default`."""
        path = Path(run_dir) / POLICY_FILE
        return read_json(path).get("horizon") if path.is_file() else default

    def act_latent(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Action for one observation and goal already in the method's space."""
        return self.agent.act(np.asarray(obs)[None], np.asarray(goal)[None])[0]

    def act(
        self,
        image: np.ndarray | None,
        context_image: np.ndarray | None,
        goal_image: np.ndarray | None,
        state: np.ndarray | None = None,
        goal_state: np.ndarray | None = None,
    ) -> np.ndarray:
        """Action from the current image, the episode's first image s0 and a goal image.

        Oracle policies take `state` and `goal_state` instead. Encodes all three each call; in a
        loop, encode the goal once with `self.observer` and use `act_latent`.
        """
        if context_image is not None:
            self.observer.reset(context_image)
        obs = self.observer.observe(image, state)
        return self.act_latent(obs, self.observer.goal(goal_image, goal_state))

    def act_envs(
        self, observations: list[Observation], goals: np.ndarray, observer: Observer
    ) -> np.ndarray:
        """Actions for env observations (`image`, `state`), one per episode, and their goals
        `observer` encoded: the step of evaluation rollouts (`rollouts.rollouts`)."""
        return self.agent.act(observer.observe_envs(observations), goals)
