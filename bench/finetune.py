"""Where a finetune's time goes: its wall time against the arithmetic it cannot avoid.

    .venv/bin/python bench/finetune.py [--episodes 20] [--horizon 100] [--explore-envs 1]
        [--device cpu|cuda]

A CC-RIG finetune on the pusher (a 40 x 50 random dataset, a briefly trained CC-VAE and offline
policy, built once in --work) runs with each part timed where it happens: env steps with
rendering, the on-policy step's image encoding and action, the dataset's buffering and commits,
TD3 updates with their batch sampling, and evaluation. Then, in the same run, the references:
the same number of pure TD3 updates (the same agent, buffer and batch size) and of pure env
steps with rendering (random actions, a reset per episode), each timed alone. Printed:

- finetune wall time without evaluation / (pure updates + pure env steps)   (target <= 1.3)
- the on-policy step's encoding + action + dataset buffering / its env step (target <= 0.3);
  `--explore-envs N` explores N episodes together (finetune's option), sharing each step's
  encoding and action between them
- evaluation on its own line: the start one (computes the baselines) and the end one (reuses
  them), against the policy's own rollouts of the same tasks timed alone    (target <= 1.2),
  and those rollouts stepped together (`rollouts.LOCKSTEP` at a time) against one at a time
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch


class Stopwatch:
    """Seconds spent inside wrapped methods, by part (nested parts are not subtracted); a part
    timed inside an evaluation counts as "<part> (eval)", so exploration's own stay apart."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.evaluations: list[float] = []
        self._undo: list[tuple[object, str, object]] = []
        self._in_eval = False

    def wrap(self, owner: object, name: str, part: str) -> None:
        original = getattr(owner, name)

        def timed(*args, **kwargs):
            key = f"{part} (eval)" if self._in_eval else part
            outer = part == "evaluation" and not self._in_eval
            self._in_eval |= outer
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                seconds = time.perf_counter() - start
                self.seconds[key] += seconds
                self.calls[key] += 1
                if outer:
                    self._in_eval = False
                    self.evaluations.append(seconds)

        self._undo.append((owner, name, original))
        setattr(owner, name, timed)

    def restore(self) -> None:
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)
        self._undo.clear()


def build_inputs(work: Path, seed: int) -> tuple[Path, Path]:
    """A pusher dataset and a ccrig offline-rl run on it (trained briefly: only time matters)."""
    from ccrig_data.collect import collect
    from ccrig_data.config import CollectConfig
    from ccrig_train.configs import OfflineRLConfig, TD3Config, VAETrainConfig
    from ccrig_train.offline import train_offline
    from ccrig_train.vae_train import train_vae

    data, vae, run = work / "pusher", work / "ccvae", work / "rl-ccrig"
    if not (data / "meta/info.json").is_file():
        collect(
            CollectConfig(env="pusher", episodes=40, horizon=50, out=str(data), seed=seed),
            progress=False,
        )
    if not (vae / "checkpoints").is_dir():
        train_vae(VAETrainConfig(dataset=str(data), out=str(vae), steps=50, seed=seed))
    if not (run / "agent.json").is_file():
        config = OfflineRLConfig(
            dataset=str(data),
            out=str(run),
            method="ccrig",
            vae=str(vae),
            steps=200,
            seed=seed,
            td3=TD3Config(bc_alpha=10.0, critic_layer_norm=True),
        )
        train_offline(config, progress=False)
    return data, run


def time_finetune(data: Path, run: Path, args: argparse.Namespace, out: Path) -> Stopwatch:
    """One finetune (a copy of the dataset: finetune appends to it), its parts timed."""
    from ccrig_data.appender import DatasetAppender
    from ccrig_data.envs.protocol import ImageGoalEnv
    from ccrig_train import eval_log, finetune
    from ccrig_train.buffer import ReplayBuffer
    from ccrig_train.latents import Observer
    from ccrig_train.td3 import TD3

    watch = Stopwatch()
    watch.wrap(ImageGoalEnv, "step", "env step + render")
    watch.wrap(ImageGoalEnv, "reset", "env reset")
    watch.wrap(Observer, "observe_envs", "encode")
    watch.wrap(Observer, "reset_batch", "encode")
    watch.wrap(TD3, "act", "act")
    watch.wrap(DatasetAppender, "add_episode", "dataset buffering")
    watch.wrap(DatasetAppender, "flush", "dataset commits")
    watch.wrap(TD3, "update", "TD3 update")
    watch.wrap(ReplayBuffer, "sample", "batch sampling")
    watch.wrap(finetune, "explore_episodes", "explore (all of it)")
    watch.wrap(eval_log.PeriodicEval, "__call__", "evaluation")
    watch.wrap(finetune, "plot_curves", "curve plot")  # as the online loop calls it
    dataset = out / "data"
    shutil.copytree(data, dataset)
    config = finetune.FinetuneConfig(
        run=str(run),
        dataset=str(dataset),
        env="pusher",
        out=str(out / "ft"),
        episodes=args.episodes,
        eval_every=0,
        eval_episodes=args.eval_episodes,
        save_every=args.explore_envs * max(1, 5 // args.explore_envs),
        explore_envs=args.explore_envs,
        device=args.device,
        threads=args.threads,
        horizon=args.horizon,
        allow_other_horizon=True,
        seed=args.seed,
    )
    start = time.perf_counter()
    try:
        finetune.finetune(config, progress=False)
    finally:
        watch.seconds["finetune wall"] = time.perf_counter() - start
        watch.restore()
    return watch


@contextmanager
def timed(seconds: dict[str, float], part: str) -> Iterator[None]:
    start = time.perf_counter()
    yield
    seconds[part] = time.perf_counter() - start


def time_references(
    data: Path, run: Path, updates: int, episodes: int, args: argparse.Namespace
) -> dict[str, float]:
    """Pure TD3 updates (with sampling, as finetune does) and pure env steps, each alone."""
    from ccrig_data.dataset import Dataset
    from ccrig_data.envs import make_env
    from ccrig_data.io import load_config
    from ccrig_train.configs import OfflineRLConfig
    from ccrig_train.device import resolve_device
    from ccrig_train.encoder import load_encoder
    from ccrig_train.latents import dataset_latents
    from ccrig_train.offline import build_buffer
    from ccrig_train.policy import GoalReachingPolicy
    from ccrig_train.rollouts import evaluate_env
    from ccrig_train.td3 import TD3

    seconds: dict[str, float] = {}
    device = resolve_device(args.device)
    offline = load_config(OfflineRLConfig, run / "config.json")
    encoder = load_encoder(offline.vae, str(device))
    ds = Dataset.open(data)
    latents = dataset_latents(ds, "ccrig", encoder, Path(offline.vae), progress=False)
    episodes_index = np.unique(latents.episode_index)
    buffer = build_buffer(latents, episodes_index, "ccrig", offline.relabel, args.seed, device)
    agent, _ = TD3.load(run, device)
    for _ in range(20):  # warm-up, as the finetune's first episode is
        agent.update(buffer.sample(agent.config.batch_size))
    with timed(seconds, "pure TD3 updates"):
        for _ in range(updates):
            agent.update(buffer.sample(agent.config.batch_size))
    env = make_env("pusher", image_size=ds.image_size, horizon=args.horizon)
    rng = np.random.default_rng(args.seed)
    low, high = env.action_space.low, env.action_space.high
    with timed(seconds, "pure env steps"):
        for episode in range(episodes):
            env.reset(seed=args.seed + episode)
            for _ in range(env.horizon):
                env.step(rng.uniform(low, high).astype(np.float32))
    env.close()
    policy = GoalReachingPolicy.load(run, str(device))
    with timed(seconds, "policy rollouts alone"):
        evaluate_env(policy, "pusher", args.eval_episodes, 0, args.horizon, baseline=False)
    with timed(seconds, "policy rollouts one at a time"):
        evaluate_env(
            policy, "pusher", args.eval_episodes, 0, args.horizon, baseline=False, lockstep=1
        )
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="finetune episodes")
    parser.add_argument("--horizon", type=int, default=100, help="steps per episode (pusher: 100)")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument(
        "--explore-envs", type=int, default=1, help="finetune --explore-envs (episodes together)"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", default=None, help="keep the inputs here (default: a temp dir)")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["CCRIG_CACHE"] = str(Path(tmp) / "cache")  # baselines computed fresh
        work = Path(args.work) if args.work else Path(tmp) / "inputs"
        data, run = build_inputs(work, args.seed)
        watch = time_finetune(data, run, args, Path(tmp))
        steps = args.episodes * args.horizon
        ref = time_references(data, run, watch.calls["TD3 update"], args.episodes, args)
    report(watch, ref, steps, args)


def report(watch: Stopwatch, ref: dict[str, float], steps: int, args: argparse.Namespace) -> None:
    s = watch.seconds
    evaluation = s["evaluation"] + s["curve plot"]
    train = s["finetune wall"] - evaluation
    floor = ref["pure TD3 updates"] + ref["pure env steps"]
    observations = steps + args.episodes  # each episode's first observation is encoded too
    on_policy = s["encode"] + s["act"] + s["dataset buffering"]
    print(
        f"finetune: {args.episodes} episodes x {args.horizon} steps, {watch.calls['TD3 update']} "
        f"TD3 updates, {args.explore_envs} episode(s) explored together, device {args.device}, "
        f"{args.threads} thread(s)"
    )
    print("parts outside evaluation (seconds):")
    for part in (
        "env step + render",
        "env reset",
        "encode",
        "act",
        "dataset buffering",
        "dataset commits",
        "batch sampling",
        "TD3 update",
        "explore (all of it)",
    ):
        print(f"  {part:22s} {s[part]:8.2f}  ({watch.calls[part]} calls)")
    print(f"  {'evaluation + plots':22s} {evaluation:8.2f}")
    print(f"  {'finetune wall':22s} {s['finetune wall']:8.2f}")
    print("references, each timed alone:")
    print(f"  {'pure TD3 updates':22s} {ref['pure TD3 updates']:8.2f}")
    print(f"  {'pure env steps':22s} {ref['pure env steps']:8.2f}  ({steps} steps)")
    print(f"finetune without evaluation {train:.2f} s; pure updates + env steps {floor:.2f} s")
    print(f"ratio: {train / floor:.2f}x (target <= 1.3)")
    per_step = ref["pure env steps"] / steps
    print(
        f"on-policy step: encode {1e3 * s['encode'] / observations:.2f} + act "
        f"{1e3 * s['act'] / steps:.2f} + dataset buffering "
        f"{1e3 * s['dataset buffering'] / steps:.2f} ms, against {1e3 * per_step:.2f} ms per "
        "pure env step + render"
    )
    print(f"overhead ratio: {on_policy / steps / per_step:.2f}x (target <= 0.3)")
    start, end = watch.evaluations[0], watch.evaluations[-1]
    alone = ref["policy rollouts alone"]
    print(
        f"evaluation of {args.eval_episodes} episodes: {start:.2f} s at the start (computes the "
        f"baselines), {end:.2f} s at the end (reuses them); the policy's rollouts alone {alone:.2f} s"
    )
    print(f"evaluation ratio: {end / alone:.2f}x (target <= 1.2)")
    from ccrig_train.rollouts import LOCKSTEP

    one = ref["policy rollouts one at a time"]
    together = min(LOCKSTEP, args.eval_episodes)
    print(
        f"the policy's rollouts, {together} episodes stepped together: {alone:.2f} s; one at a "
        f"time: {one:.2f} s; ratio {alone / one:.2f}x"
    )


if __name__ == "__main__":
    main()
