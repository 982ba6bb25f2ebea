"""`ccrig finetune`: online finetuning of an offline-rl policy; every rollout joins the dataset.

The authors' online schedule at episode granularity: explore one episode, append it to the
LeRobot dataset *and* the replay buffer, take `updates_per_episode` TD3 steps, evaluate every
`eval_every` episodes. The buffer is `offline.build_buffer`'s, grown online; the `TD3` is the
offline run's, with its critics, targets and optimizers.

Exploration: each episode resets the env (new context), encodes s0, imagines a goal (ccrig:
z_g ~ N(0, I) joined with the episode's z_c; rig: z_g ~ N(0, I); oracle: the env's goal state;
`--explore-goals` picks a stored frame's latent, or the env's goal image, instead) and acts
with Gaussian noise plus epsilon-random actions. `--explore-envs N` explores N episodes together,
each in its own env (one batched encoding and action per step), then learns from them one by one;
checkpoints fall between such groups. The episode is written with task
`policy rollout` and a record in `meta/ccrig_episodes.jsonl`: the goal it pursued (the buffer's
rollout goal, now and whenever the dataset is loaded again) and the latents its buffer used, so
a resume rebuilds exactly that buffer.

Speed: the episode is written to the dataset in a writer thread while the TD3 updates on it run
(lerobot's writer costs about a third of an env step per frame); at batch 1 the encoder's
per-layer dispatch, not its arithmetic, is an exploration step's cost, which `--explore-envs`
shares between episodes; bench/finetune.py times the parts.

Crash safety: every `save_every` episodes the dataset is committed, then the agent checkpointed.
Progress is counted from the dataset's records tagged with this run, so a resume after kill -9
never duplicates an episode; the agent restarts from its last checkpoint.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from contextlib import ExitStack, closing
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ccrig_data.appender import DatasetAppender
from ccrig_data.collect import episode_frames
from ccrig_data.dataset import Dataset
from ccrig_data.envs import GoalEnv, env_fps, env_spec, goal_dim, make_env, state_dim
from ccrig_data.errors import CcrigError
from ccrig_data.io import load_config, prepare_run_dir, save_config
from ccrig_data.schema import CONTEXT_FRAME_KEY, POLICY_TASK, dataset_features
from ccrig_train.buffer import ReplayBuffer
from ccrig_train.configs import FinetuneConfig, OfflineRLConfig, resolved
from ccrig_train.device import resolve_device, seed_everything
from ccrig_train.encoder import load_encoder
from ccrig_train.eval_log import PeriodicEval, plot_curves
from ccrig_train.latents import Observer, check_oracle_goal, dataset_latents
from ccrig_train.loop import Cadence, TrainingLoop, interrupts_held
from ccrig_train.offline import build_buffer
from ccrig_train.policy import GoalReachingPolicy
from ccrig_train.td3 import TD3

CURVE_CSV = "curve.csv"
CURVE_PNG = "curve.png"
RESUMABLE = frozenset(  # allow_other_horizon: a run saved before it existed resumes too
    {"episodes", "eval_every", "eval_episodes", "save_every", "device", "threads"}
    | {"allow_other_horizon"}
)
# lerobot's own columns, which no env produces
_INDEX_FEATURES = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def _check_features(env: GoalEnv, info: dict) -> None:
    """The env must produce exactly the dataset's features, or lerobot would refuse the frames:
    one line naming each key that differs (its shape in the env and in the dataset), and the
    ones only one side has."""
    mine = {k: list(v["shape"]) for k, v in dataset_features(env).items()}
    if CONTEXT_FRAME_KEY not in info["features"]:  # optional: datasets from before it, yours
        del mine[CONTEXT_FRAME_KEY]
    theirs = {k: list(v["shape"]) for k, v in info["features"].items() if k not in _INDEX_FEATURES}
    differ = [
        f"{k} {mine[k]} vs {theirs[k]}"
        for k in sorted(mine)
        if k in theirs and mine[k] != theirs[k]
    ]
    only_env = sorted(set(mine) - set(theirs))
    only_data = sorted(set(theirs) - set(mine))
    if differ or only_env or only_data:
        parts = [f"shapes differ (env vs dataset): {', '.join(differ)}"] if differ else []
        parts += [f"only the env has {', '.join(only_env)}"] if only_env else []
        parts += [f"only the dataset has {', '.join(only_data)}"] if only_data else []
        raise CcrigError(
            f"the env's frames do not match the dataset's features ({'; '.join(parts)}); "
            "finetune in the env the data came from"
        )


def _horizon(config: FinetuneConfig, ds: Dataset, resume: bool) -> int | None:
    """The episode length: --horizon, else the dataset's (collect recorded it), else the env's
    (None); a resumed run keeps its own. Another than the data's is refused unless
    --allow-other-horizon: the rollouts join the dataset, which would then mix episode lengths."""
    data = ds.horizon
    if config.horizon is None:
        return GoalReachingPolicy.resumed_horizon(config.out, data) if resume else data
    if data is not None and config.horizon != data and not config.allow_other_horizon:
        raise CcrigError(
            f"--horizon {config.horizon} differs from the {data} steps per episode {ds.root} was "
            "collected with; drop --horizon, or pass --allow-other-horizon to append episodes "
            "of another length"
        )
    return config.horizon


def resolve_defaults(config: FinetuneConfig, env: GoalEnv) -> FinetuneConfig:
    """Fill the None fields from the env the run steps (made at `_horizon`'s horizon): its
    spec's epsilon, its horizon, and one update per env step (the authors' schedule)."""
    eps, updates = config.epsilon, config.updates_per_episode
    return dataclasses.replace(
        config,
        epsilon=env_spec(config.env).epsilon if eps is None else eps,
        horizon=env.horizon,
        updates_per_episode=env.horizon if updates is None else updates,
    )


def _check_env(env: GoalEnv, name: str, ds: Dataset, method: str) -> None:
    """The env's frames, rate and (oracle) goals against the dataset's, before anything is written."""
    _check_features(env, ds.info)
    fps = env_fps(env)
    assert fps is not None  # make_env refuses an env without one
    if int(fps) != ds.fps:
        raise CcrigError(
            f"env {name!r} runs at {env_fps(env)} fps but {ds.root} was recorded at {ds.fps} fps;"
            " finetune in the env the data came from"
        )
    if method == "oracle":
        check_oracle_goal(f"env {name}", goal_dim(env), state_dim(env))


def explore_goals(
    kind: str,
    policy: GoalReachingPolicy,
    envs: list[GoalEnv],
    latents: np.ndarray,
    context_dim: int,
    buffer: ReplayBuffer,
    rngs: list[np.random.Generator],
) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """Each episode's goal latent (and the env goal state it stands for, if any) for
    `--explore-goals kind`, one row per env; a pixel method's imagined goal keeps its episode's
    own z_c (the row of `latents`, each episode's first observation)."""
    if kind == "env" or (kind == "prior" and policy.method == "oracle"):
        states = [env.sample_goal().astype(np.float32) for env in envs]
        for env, state in zip(envs, states, strict=True):
            env.set_goal(state)
        images = None
        if policy.method != "oracle":
            images = np.stack([env.render_goal(s) for env, s in zip(envs, states, strict=True)])
        goals = policy.observer.goal_batch(images, np.stack(states))
        return goals.astype(np.float32), list(states)
    dim = latents.shape[1]
    draws = [
        buffer.random_observation(rng) if kind == "dataset" else rng.standard_normal(dim)
        for rng in rngs
    ]
    goals = np.stack(draws).astype(np.float32)
    if context_dim:
        goals[:, -context_dim:] = latents[:, -context_dim:]  # each episode's own z_c
    return goals, [None] * len(envs)


def explore_episodes(
    policy: GoalReachingPolicy,
    envs: list[GoalEnv],
    goal_kind: str,
    buffer: ReplayBuffer,
    context_dim: int,
    sigma: float,
    epsilon: float,
    seed_sequences: list[np.random.SeedSequence],
) -> list[dict[str, Any]]:
    """On-policy episodes with imagined goals, one per env, stepped together (one batched
    encoding and one batched action per step): frames for the dataset, latents for the buffer.
    Each episode draws its env seed, goal and noise from its own seed sequence, whichever group
    it is explored in."""
    observer, n = policy.observer, len(envs)
    rngs, current, resets, s0s = [], [], [], []
    for env, seeds in zip(envs, seed_sequences, strict=True):
        env_seed, noise_seed = seeds.generate_state(2)
        rngs.append(np.random.default_rng(noise_seed))
        obs, info = env.reset(seed=int(env_seed))
        reset_obs = info.get("reset_observation")  # the episode's s0, stored as its context frame
        current.append(obs)
        resets.append(reset_obs)
        s0s.append((obs if reset_obs is None else reset_obs)["image"])
    observer.reset_batch(np.stack(s0s))
    latents = observer.observe_envs(current)
    goals, goal_states = explore_goals(goal_kind, policy, envs, latents, context_dim, buffer, rngs)
    low, high = envs[0].action_space.low, envs[0].action_space.high
    observations = [[obs] for obs in current]
    actions: list[list[np.ndarray]] = [[] for _ in envs]
    steps = [[latent] for latent in latents]
    infos: list[dict[str, Any]] = [{} for _ in envs]
    for _ in range(envs[0].horizon):
        chosen = policy.agent.act(latents, goals)
        for i, (env, rng) in enumerate(zip(envs, rngs, strict=True)):
            action = chosen[i] + sigma * (high - low) / 2 * rng.standard_normal(chosen[i].shape)
            if rng.random() < epsilon:
                action = rng.uniform(low.astype(np.float64), high.astype(np.float64))  # as it draws
            actions[i].append(np.clip(action, low, high).astype(np.float32))
            current[i], _, _, _, infos[i] = env.step(actions[i][-1])
            observations[i].append(current[i])
        latents = observer.observe_envs(current)
        for i in range(n):
            steps[i].append(latents[i])
    episodes = []
    for i, env in enumerate(envs):
        length = len(actions[i])  # the final observation has no action: it is not a dataset frame
        context = infos[i].get("context") or {}  # an env without context may leave it out
        episodes.append(
            {
                "frames": episode_frames(observations[i], actions[i], context, resets[i]),
                "obs": np.stack(steps[i][:length]),
                "action": np.stack(actions[i]),
                "goal": goals[i],
                "goal_state": goal_states[i],
                "metrics": {name: float(infos[i][name]) for name in env.metric_names},
            }
        )
    return episodes


class OnlineLoop:
    """The authors' online schedule, one episode per call of `episode`: explore with an imagined
    goal, append the episode to the dataset and the buffer, then `updates_per_episode` TD3
    updates. With `explore_envs` > 1 the first call of each group explores that many episodes
    together and the next calls take them in turn. `done` (episodes of this run in the dataset)
    and `env_steps` are the progress that `save` checkpoints and `evaluate` reports."""

    def __init__(
        self,
        config: FinetuneConfig,
        out: Path,
        policy: GoalReachingPolicy,
        envs: list[GoalEnv],
        buffer: ReplayBuffer,
        periodic: PeriodicEval,
        context_dim: int,
        done: int,
        env_steps: int,
    ) -> None:
        self.config, self.out, self.policy, self.envs = config, out, policy, envs
        self.context_dim = context_dim  # z_c's share of a latent: imagined goals keep it
        self.buffer, self.periodic = buffer, periodic
        self.done, self.env_steps = done, env_steps
        self.agent, self.encoder = policy.agent, policy.observer.encoder
        self.method, self.run_id = policy.method, str(out.resolve())
        self.epsilon = resolved(config.epsilon, "epsilon")  # resolve_defaults filled them
        self.updates = resolved(config.updates_per_episode, "updates_per_episode")
        self.pending: list[dict[str, Any]] = []  # explored with the group, not yet learnt from
        # the dataset appender and the loop's logger: finetune sets them once both exist
        self.appender: DatasetAppender
        self.log: Callable[[str, Mapping[str, float]], None]

    def episode(self, _: int) -> dict[str, Any]:
        config = self.config
        if not self.pending:
            count = min(len(self.envs), config.episodes - self.done)
            seeds = [np.random.SeedSequence([config.seed, 7, self.done + k]) for k in range(count)]
            self.pending = explore_episodes(
                self.policy, self.envs[:count], config.explore_goals, self.buffer,
                self.context_dim, config.exploration_sigma, self.epsilon, seeds,
            )  # fmt: skip
        # Once in the appender the episode is committed on the way out, Ctrl-C or not: a stop
        # waits for its updates and a checkpoint that matches, so the resume is exact.
        with interrupts_held() as held:
            sums = self._learn(self.pending.pop(0))
            if held:
                self.save(self.done)
        return {k: v / max(self.updates, 1) for k, v in sums.items()}

    def _learn(self, ep: dict[str, Any]) -> dict[str, Any]:
        """Append an explored episode to the dataset and the buffer, then train on it."""
        encoder = self.encoder
        record = {
            "method": self.method,
            "encoder": encoder.fingerprint if encoder else None,
            "goal_latent": ep["goal"].tolist(),
            "goal_state": None if ep["goal_state"] is None else ep["goal_state"].tolist(),
            "finetune_run": self.run_id,
            "finetune_episode": self.done,
            # the buffer's own latents: a reload uses them, so a resume is bit-identical
            "latents": ep["obs"].tolist() if encoder is not None else None,
        }
        self.appender.add_episode(ep["frames"], POLICY_TASK, record)
        self.buffer.add_episode(ep["obs"], ep["action"], ep["goal"], online=True)
        self.done += 1
        self.env_steps += len(ep["action"])
        self.log("explore", ep["metrics"])
        sums: dict[str, Any] = {}
        for _ in range(self.updates):
            batch = self.buffer.sample(
                self.agent.config.batch_size, 1.0 - self.config.offline_fraction
            )
            metrics = self.agent.update(batch)
            sums = {k: sums.get(k, 0.0) + v for k, v in metrics.items()}
        return sums

    def save(self, _: int) -> None:
        # A checkpoint falls between groups: the episodes explored with this one are learnt from
        # first (a Ctrl-C waits for them), so a resume explores what the straight run would.
        with interrupts_held():
            while self.pending:
                self._learn(self.pending.pop(0))
            self.appender.flush()  # the dataset first: progress is counted from its records
            extra = {"env_steps": self.env_steps}
            self.agent.save(self.out, self.done, rng=self.buffer.rng, extra=extra)

    def evaluate(self, _: int) -> dict[str, float]:
        row = self.periodic(self.env_steps, {"episodes": self.done})
        plot_curves({"policy": [self.out]}, CURVE_CSV, self.out / CURVE_PNG, "env steps")
        return row


def _start_agent(
    config: FinetuneConfig, out: Path, resume: bool, device: torch.device, buffer: ReplayBuffer
) -> tuple[TD3, int]:
    """The agent and env steps to go on from: this run's checkpoint on --resume, else the
    offline run's (or, --from-scratch, its networks and settings initialised afresh)."""
    if resume and (out / "agent.json").is_file():
        agent, state = TD3.load(out, device, rng=buffer.rng)
        return agent, int(state.get("env_steps", 0))
    agent, _ = TD3.load(Path(config.run), device)
    if config.from_scratch:
        dims, bounds = (agent.obs_dim, agent.goal_dim), (agent.action_low, agent.action_high)
        agent = TD3(*dims, *bounds, agent.config, device, seed=config.seed)
    return agent, 0


def finetune(
    config: FinetuneConfig, resume: bool = False, overwrite: bool = False, progress: bool = True
) -> Path:
    """Finetune (or resume finetuning) an offline-rl run online; returns FT_DIR."""
    config.validate()
    run = Path(config.run)
    if not (run / "config.json").is_file() or not (run / "agent.json").is_file():
        raise CcrigError(f"{run} is not an offline-rl run (no config.json / agent.json)")
    offline = load_config(OfflineRLConfig, run / "config.json")
    method = offline.method
    with ExitStack() as stack:
        # the command's one handle, under the one-writer lock: a concurrent collect or finetune
        # is refused, and the appender below appends through this handle
        ds = stack.enter_context(Dataset.open_locked(config.dataset))
        horizon = _horizon(config, ds, resume)
        envs = [
            stack.enter_context(
                closing(make_env(config.env, image_size=ds.image_size, horizon=horizon))
            )
            for _ in range(config.explore_envs)
        ]
        env = envs[0]
        _check_env(env, config.env, ds, method)
        config = resolve_defaults(config, env)
        device = resolve_device(config.device)
        if config.threads:
            torch.set_num_threads(config.threads)
        vae_dir = Path(offline.vae) if offline.vae else None
        inputs = (ds.root, Path(config.run), *([vae_dir] if vae_dir else []))
        resolve = partial(resolve_defaults, env=env)  # a saved null is the default it stood for
        out = prepare_run_dir(config.out, config, resume, overwrite, RESUMABLE, inputs, resolve)
        seed_everything(config.seed)
        encoder = load_encoder(offline.vae, str(device)) if offline.vae is not None else None
        latents = dataset_latents(ds, method, encoder, vae_dir, progress=progress)
        episodes = np.unique(latents.episode_index)
        buffer = build_buffer(latents, episodes, method, offline.relabel, config.seed, device)
        run_id = str(out.resolve())
        done = sum(r.get("finetune_run") == run_id for r in ds.records.values())
        agent, env_steps = _start_agent(config, out, resume, device, buffer)
        save_config(config, out)
        observer = Observer(method, encoder)
        policy = GoalReachingPolicy(agent, observer, offline.vae, ds.image_size, env.horizon)
        policy.save_spec(out)
        periodic = PeriodicEval(
            policy,
            config.env,
            config.eval_episodes,
            config.seed + 10_000,
            out / CURVE_CSV,
            env_steps,
        )
        online = OnlineLoop(
            config, out, policy, envs, buffer, periodic, latents.context_dim, done, env_steps
        )
        loop = TrainingLoop(
            out,
            config,
            config.episodes,
            done,
            Cadence(1, config.save_every, config.eval_every, eval_at_start=True, eval_at_end=True),
            unit="episode",
            desc=f"finetune {method}",
            progress=progress,
            x_axis=lambda: online.env_steps,
        )
        # commits only in save() (checkpoint order: dataset, then agent), so a kill -9 never leaves
        # the dataset with episodes the agent's checkpoint has not trained on: resume is exact;
        # the writer thread writes an episode while the agent trains on it
        with DatasetAppender(
            ds, flush_episodes=math.inf, flush_seconds=math.inf, background=True
        ) as appender:
            online.appender, online.log = appender, loop.log
            loop.fit(online.episode, online.save, online.evaluate)
        return out
