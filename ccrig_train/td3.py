"""Goal-conditioned TD3 (Fujimoto et al. 2018), the one agent used by `offline-rl` and `finetune`.

`TD3.update` is CleanRL's `td3_continuous_action.py` written out top to bottom; three things make
it faster without changing the maths (bench/td3.py measures them against a plain CleanRL update):

- the twin critics are one stacked network (weights `(2, in, out)`, batched matmuls): one call
  and one optimizer parameter per layer for both;
- Adam runs fused (CPU and CUDA) and the target networks move with one foreach lerp;
- the actor loss backpropagates through critic 1 with its weights frozen, so no weight gradients
  are computed only to be thrown away; `update` returns detached tensors, never `.item()`, so
  the caller decides when to pay for a device sync.

Inputs are `concat(observation latent, goal latent)`; the critics see that plus the action.
There are no terminal states (goal reaching is truncated at the horizon), so no done mask.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ccrig_data.errors import CcrigError
from ccrig_data.io import read_json, write_json
from ccrig_train.buffer import Batch
from ccrig_train.checkpoint import latest_step, load_checkpoint, save_checkpoint
from ccrig_train.configs import TD3Config

AGENT_FILE = "agent.json"


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])  # no ReLU after the output layer


class Actor(nn.Module):
    """Deterministic policy: MLP -> tanh, rescaled to the action box."""

    action_scale: torch.Tensor  # buffers (register_buffer)
    action_bias: torch.Tensor

    def __init__(self, in_dim: int, hidden: list[int], low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        low_t, high_t = (torch.as_tensor(b, dtype=torch.float32) for b in (low, high))
        self.net = _mlp([in_dim, *hidden, len(low_t)])
        self.register_buffer("action_scale", (high_t - low_t) / 2)
        self.register_buffer("action_bias", (high_t + low_t) / 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(x)) * self.action_scale + self.action_bias


class EnsembleCritic(nn.Module):
    """`n` independent Q MLPs as stacked weights (each layer one batched matmul), every member
    initialised like `nn.Linear` (uniform +-1/sqrt(fan_in)). `layer_norm` normalises every hidden
    layer (no affine parameters) before its ReLU, which keeps offline Q-values from running away
    on actions the data never took (ExORL, Yarats et al. 2022)."""

    def __init__(
        self, in_dim: int, hidden: list[int], n: int = 2, layer_norm: bool = False
    ) -> None:
        super().__init__()
        self.layer_norm = layer_norm
        sizes = [in_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            weight = torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def forward(
        self, x: torch.Tensor, action: torch.Tensor, members: int | None = None
    ) -> torch.Tensor:
        """Q values of shape (members, B); `members=1` evaluates critic 1 alone (actor loss)."""
        n = len(self.weights[0]) if members is None else members
        h = torch.cat([x, action], dim=1).expand(n, -1, -1)  # the same input for every member
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if members is not None:  # a view; only used where the weights need no gradient
                w, b = w[:members], b[:members]
            h = torch.baddbmm(b, h, w)
            if i < last:
                if self.layer_norm:
                    h = nn.functional.layer_norm(h, h.shape[-1:])
                h = h.relu_()  # in place: baddbmm's backward needs its inputs, not its output
        return h.squeeze(-1)


def _adam(params: Any, lr: float) -> torch.optim.Adam:
    """Fused Adam where torch supports it for the device (CPU and CUDA), else foreach."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except RuntimeError:
        return torch.optim.Adam(params, lr=lr, foreach=True)


class TD3:
    """Actor, twin critics, their targets and optimizers, and the update rule: fresh for
    `offline-rl`, or `TD3.load`ed from the checkpoint `save` wrote to evaluate or finetune."""

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        config: TD3Config | None = None,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        self.config = cfg = config or TD3Config()
        cfg.validate()
        self.device = torch.device(device)
        self.obs_dim, self.goal_dim = obs_dim, goal_dim
        self.action_low = np.asarray(action_low, np.float32)
        self.action_high = np.asarray(action_high, np.float32)
        self.action_dim = len(self.action_low)
        hidden = list(self.config.hidden)
        in_dim = obs_dim + goal_dim
        self.actor = Actor(in_dim, hidden, self.action_low, self.action_high).to(self.device)
        critic = EnsembleCritic(in_dim + self.action_dim, hidden, layer_norm=cfg.critic_layer_norm)
        self.critic = critic.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = _adam(self.actor.parameters(), self.config.actor_lr)
        self.critic_opt = _adam(self.critic.parameters(), self.config.critic_lr)
        self._low = torch.as_tensor(self.action_low, device=self.device)
        self._high = torch.as_tensor(self.action_high, device=self.device)
        # Target-policy noise has its own generator, saved with the checkpoint, so a resumed
        # run draws the same noise as an uninterrupted one (on CPU and on CUDA).
        self.generator = torch.Generator(self.device).manual_seed(seed)
        self.num_updates = 0
        self._online: list[torch.Tensor] = [*self.actor.parameters(), *self.critic.parameters()]
        self._targets: list[torch.Tensor] = [
            *self.actor_target.parameters(),
            *self.critic_target.parameters(),
        ]

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One TD3 gradient step; returns detached scalar tensors (no device sync here)."""
        cfg = self.config
        obs = torch.cat([batch.obs, batch.goal], dim=1)
        next_obs = torch.cat([batch.next_obs, batch.goal], dim=1)

        with torch.no_grad():
            noise = torch.randn(batch.action.shape, generator=self.generator, device=self.device)
            noise = (noise * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
            next_action = self.actor_target(next_obs) + noise * self.actor.action_scale
            next_action = torch.maximum(torch.minimum(next_action, self._high), self._low)
            next_q = self.critic_target(next_obs, next_action).min(dim=0).values
            target = cfg.reward_scale * batch.reward + cfg.gamma * next_q

        q = self.critic(obs, batch.action)  # (2, B): both critics at once
        critic_loss = (q - target).pow(2).mean(dim=1).sum()  # = MSE(Q1) + MSE(Q2)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.num_updates += 1
        metrics = {"critic_loss": critic_loss.detach(), "q": q.detach().mean()}

        if self.num_updates % cfg.policy_delay == 0:
            self.critic.requires_grad_(False)  # gradients flow to the action, not to Q's weights
            action = self.actor(obs)
            q_pi = self.critic(obs, action, members=1)
            if cfg.bc_alpha:  # TD3+BC: Q at the scale of its batch, and stay near the data
                bc = ((action - batch.action) / self.actor.action_scale).pow(2).mean()
                actor_loss = -cfg.bc_alpha * q_pi.mean() / q_pi.abs().mean().detach() + bc
                metrics["bc_loss"] = bc.detach()
            else:
                actor_loss = -q_pi.mean()
            self.critic.requires_grad_(True)
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            with torch.no_grad():
                torch._foreach_lerp_(self._targets, self._online, cfg.tau)
            metrics["actor_loss"] = actor_loss.detach()
        return metrics

    @torch.inference_mode()
    def act(self, obs: torch.Tensor | np.ndarray, goal: torch.Tensor | np.ndarray) -> np.ndarray:
        """Deterministic actions for (N, obs_dim) observations and (N, goal_dim) goals."""
        x = np.concatenate([np.asarray(obs, np.float32), np.asarray(goal, np.float32)], axis=1)
        return self.actor(torch.as_tensor(x, device=self.device)).cpu().numpy()

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, action: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Both critics' Q(obs, action, goal), shape (2, N)."""
        return self.critic(torch.cat([obs, goal], dim=1), action)

    def modules(self) -> dict[str, nn.Module]:
        names = ("actor", "critic", "actor_target", "critic_target")
        return {name: getattr(self, name) for name in names}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor_opt": self.actor_opt, "critic_opt": self.critic_opt}

    def spec(self) -> dict[str, Any]:
        """What `load` needs to rebuild the networks (written once as RUN_DIR/agent.json)."""
        return {
            "obs_dim": self.obs_dim,
            "goal_dim": self.goal_dim,
            "action_low": self.action_low.tolist(),
            "action_high": self.action_high.tolist(),
            "td3": dataclasses.asdict(self.config),
        }

    def save(
        self,
        run_dir: Path,
        step: int,
        rng: np.random.Generator | None = None,
        extra: dict[str, Any] | None = None,
    ) -> Path:
        """Checkpoint networks, targets, optimizers, update count and RNG states at `step`."""
        write_json(Path(run_dir) / AGENT_FILE, self.spec())
        rng_state = self.generator.get_state().tolist()
        state = {"num_updates": self.num_updates, "td3_rng": rng_state, **(extra or {})}
        return save_checkpoint(
            run_dir, step, self.modules(), self.optimizers(), extra=state, rng=rng
        )

    @classmethod
    def load(
        cls,
        run_dir: Path,
        device: torch.device | str = "cpu",
        step: int | None = None,
        rng: np.random.Generator | None = None,
    ) -> tuple[TD3, dict[str, Any]]:
        """Rebuild the agent from a run directory's checkpoint (`step`, default the newest); returns
        it and the checkpoint's `{"step", **extra}`, restoring `rng` (a buffer's generator) too."""
        run_dir = Path(run_dir)
        if not (run_dir / AGENT_FILE).is_file() or (step is None and latest_step(run_dir) is None):
            raise CcrigError(f"{run_dir} holds no TD3 checkpoint (no {AGENT_FILE} / checkpoints)")
        spec = read_json(run_dir / AGENT_FILE)
        low, high = (np.asarray(spec[k], np.float32) for k in ("action_low", "action_high"))
        config = TD3Config(**spec["td3"])
        agent = cls(spec["obs_dim"], spec["goal_dim"], low, high, config, device)
        info = load_checkpoint(
            run_dir, agent.modules(), agent.optimizers(), rng=rng, step=step, device=agent.device
        )
        agent.num_updates = int(info.pop("num_updates"))
        agent.generator.set_state(torch.tensor(info.pop("td3_rng"), dtype=torch.uint8))
        return agent, info
