"""Updates/s of ccrig's TD3 against a plain CleanRL-style TD3 update, measured in the same run.

    .venv/bin/python bench/td3.py [--device cpu|cuda] [--batch-size 128] [--seconds 4]

Both agents get the same sizes (MLP 400-300, latent obs + goal inputs, 2-D actions), the same
batches (pre-built on the device, so only the update is timed) and the same policy delay. The
rounds alternate between the two so that load from other processes hits both alike; the best
round of each is reported, then the ratio (target >= 1.5).

Where the time goes: per update both do the same ~12 matmuls of the 400x300 layer (ours skips
critic-1 weight gradients in the actor step, 11.5), so ours wins on everything around them:
fused Adam instead of a per-parameter loop, one foreach lerp for the targets, one batched
critic call per layer. On a GPU each of those ops is a kernel launch, which dominates at batch
128; on a shared 2-core CPU the matmuls and the memory traffic both updates need (Adam's four
arrays per parameter, the target lerp; an actor forward takes ~350 us with its weights in cache
and ~450 us after 16 MB of other traffic) dominate, and the ratio measured 1.20-1.41x over runs
(2026-12, 1 thread). torch.compile did not pay there (70 s to compile on CPU).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ccrig_train.buffer import Batch
from ccrig_train.configs import TD3Config
from ccrig_train.device import resolve_device
from ccrig_train.td3 import TD3


class QNetwork(nn.Module):
    def __init__(self, in_dim: int, action_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim + action_dim, hidden[0])
        self.fc2 = nn.Linear(hidden[0], hidden[1])
        self.fc3 = nn.Linear(hidden[1], 1)

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = torch.cat([x, a], 1)
        return self.fc3(F.relu(self.fc2(F.relu(self.fc1(x)))))


class Actor(nn.Module):
    def __init__(self, in_dim: int, action_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden[0])
        self.fc2 = nn.Linear(hidden[0], hidden[1])
        self.fc_mu = nn.Linear(hidden[1], action_dim)
        self.register_buffer("action_scale", torch.ones(action_dim))
        self.register_buffer("action_bias", torch.zeros(action_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.fc2(F.relu(self.fc1(x))))
        return torch.tanh(self.fc_mu(x)) * self.action_scale + self.action_bias


class CleanRLTD3:
    """CleanRL's td3_continuous_action.py update, verbatim in structure (default optimizers)."""

    def __init__(self, in_dim: int, action_dim: int, cfg: TD3Config, device: torch.device) -> None:
        h = cfg.hidden
        self.cfg = cfg
        self.actor = Actor(in_dim, action_dim, h).to(device)
        self.qf1 = QNetwork(in_dim, action_dim, h).to(device)
        self.qf2 = QNetwork(in_dim, action_dim, h).to(device)
        self.target_actor = Actor(in_dim, action_dim, h).to(device)
        self.qf1_target = QNetwork(in_dim, action_dim, h).to(device)
        self.qf2_target = QNetwork(in_dim, action_dim, h).to(device)
        self.target_actor.load_state_dict(self.actor.state_dict())
        self.qf1_target.load_state_dict(self.qf1.state_dict())
        self.qf2_target.load_state_dict(self.qf2.state_dict())
        q_params = list(self.qf1.parameters()) + list(self.qf2.parameters())
        self.q_optimizer = torch.optim.Adam(q_params, lr=cfg.critic_lr)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.step = 0

    def update(self, b: Batch) -> float:
        cfg = self.cfg
        obs = torch.cat([b.obs, b.goal], 1)
        next_obs = torch.cat([b.next_obs, b.goal], 1)
        with torch.no_grad():
            clipped_noise = (torch.randn_like(b.action) * cfg.policy_noise).clamp(
                -cfg.noise_clip, cfg.noise_clip
            ) * self.target_actor.action_scale
            next_actions = (self.target_actor(next_obs) + clipped_noise).clamp(-1.0, 1.0)
            qf1_next = self.qf1_target(next_obs, next_actions)
            qf2_next = self.qf2_target(next_obs, next_actions)
            min_next = torch.min(qf1_next, qf2_next)
            next_q = b.reward.flatten() + cfg.gamma * min_next.view(-1)
        qf1_loss = F.mse_loss(self.qf1(obs, b.action).view(-1), next_q)
        qf2_loss = F.mse_loss(self.qf2(obs, b.action).view(-1), next_q)
        qf_loss = qf1_loss + qf2_loss
        self.q_optimizer.zero_grad()
        qf_loss.backward()
        self.q_optimizer.step()
        self.step += 1
        if self.step % cfg.policy_delay == 0:
            actor_loss = -self.qf1(obs, self.actor(obs)).mean()
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            pairs = [
                (self.actor, self.target_actor),
                (self.qf1, self.qf1_target),
                (self.qf2, self.qf2_target),
            ]
            for net, target in pairs:
                for param, target_param in zip(net.parameters(), target.parameters(), strict=True):
                    target_param.data.copy_(
                        cfg.tau * param.data + (1 - cfg.tau) * target_param.data
                    )
        return qf_loss


def _batches(n: int, obs_dim: int, batch: int, device: torch.device) -> list[Batch]:
    g = torch.Generator().manual_seed(0)

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g).to(device)

    return [
        Batch(
            r(batch, obs_dim),
            r(batch, 2).clamp(-1, 1),
            r(batch),
            r(batch, obs_dim),
            r(batch, obs_dim),
        )
        for _ in range(n)
    ]


def _rate(update, batches: list[Batch], seconds: float, device: torch.device) -> float:
    """Updates per second over about `seconds` (synchronised at both ends)."""
    done, start = 0, time.perf_counter()
    if device.type == "cuda":
        torch.cuda.synchronize()
    while time.perf_counter() - start < seconds:
        for b in batches:
            update(b)
        done += len(batches)
    if device.type == "cuda":
        torch.cuda.synchronize()
    return done / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="auto")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--obs-dim", type=int, default=10, help="latent size (z_t + z_c)")
    parser.add_argument("--seconds", type=float, default=4.0, help="per round and agent")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="CPU threads (1: small matmuls gain little from more, and a shared CPU makes "
        "OpenMP threads wait on each other)",
    )
    args = parser.parse_args()
    device = resolve_device(args.device)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = TD3Config(batch_size=args.batch_size)
    ours = TD3(args.obs_dim, args.obs_dim, -np.ones(2), np.ones(2), cfg, device)
    plain = CleanRLTD3(2 * args.obs_dim, 2, cfg, device)
    batches = _batches(32, args.obs_dim, args.batch_size, device)
    for agent in (ours, plain):  # warm-up: allocator, kernels, lazy init
        _rate(agent.update, batches, 0.5, device)
    best = {"ours": 0.0, "cleanrl": 0.0}
    for _ in range(args.rounds):
        best["cleanrl"] = max(best["cleanrl"], _rate(plain.update, batches, args.seconds, device))
        best["ours"] = max(best["ours"], _rate(ours.update, batches, args.seconds, device))
    print(
        f"device {device}, batch {args.batch_size}, MLP {cfg.hidden}, obs+goal {2 * args.obs_dim}"
    )
    print(f"cleanrl-style TD3: {best['cleanrl']:8.1f} updates/s")
    print(f"ccrig TD3:         {best['ours']:8.1f} updates/s")
    print(f"ratio:             {best['ours'] / best['cleanrl']:8.2f}x (target >= 1.5)")


if __name__ == "__main__":
    main()
