"""Goal-image evaluation of a trained policy: env rollouts, videos, held-out dataset diagnostics.

Env evaluation follows the authors' protocol: every episode resets the env (new colour / walls),
keeps s0 (the image at reset) for z_c, lets the env sample a goal state, renders the goal image
with that episode's context, encodes z_g = encode(goal image, s0) and runs the deterministic
actor for the horizon. The true-state metrics at the final step (`env.metric_names`) and the final
latent distance ||zbar_T - z_g|| are reported as mean, std and per episode, beside the same
numbers for a uniform-random policy on the same episodes (same seeds, same goals).

`GoalReachingPolicy` is the same policy for use outside our envs (a user's robot loop).
"""

from __future__ import annotations

import csv
import dataclasses
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ccrig_data.errors import CcrigError
from ccrig_data.io import read_json, write_json
from ccrig_train.configs import BASELINES, EvalConfig
from ccrig_train.latents import Observer
from ccrig_train.td3 import TD3

POLICY_FILE = "policy.json"
VIDEO_SCALE = 4  # 48 px -> 192 px per panel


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
        from ccrig_train.device import resolve_device
        from ccrig_train.encoder import load_encoder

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


# --- env rollouts ---------------------------------------------------------------------------
def _video_frame(frame: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Current frame and goal image side by side, upscaled (nearest) for visibility."""
    both = np.concatenate([frame, goal], axis=1)
    return np.repeat(np.repeat(both, VIDEO_SCALE, axis=0), VIDEO_SCALE, axis=1)


def write_video(path: Path, frames: list[np.ndarray], fps: int = 10) -> None:
    """H.264 MP4 (yuv420p, plays everywhere) with PyAV."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = w - w % 2, h - h % 2, "yuv420p"
        for frame in frames:
            image = np.ascontiguousarray(frame[: h - h % 2, : w - w % 2])
            container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
        container.mux(stream.encode())


def _load_goal_image(path: str, size: int) -> np.ndarray:
    import cv2

    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise CcrigError(f"cannot read goal image {path!r} (need a PNG/JPEG file)")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


def rollout(
    policy: GoalReachingPolicy | str,
    env: Any,
    seed: int,
    horizon: int,
    action_rng: np.random.Generator,
    observer: Observer,
    goal_image: np.ndarray | None = None,
    record: bool = False,
) -> dict[str, Any]:
    """One evaluation episode of a policy or of a baseline (`"random"`, `"still"`).

    The env's goal state is sampled right after reset, so a baseline on the same seed faces the
    same colour, walls, start and goal as the policy. `still` never moves: on the pusher it is
    what the task's start already scores (the policy must push to beat it).
    """
    obs, reset_info = env.reset(seed=seed)
    observer.reset(reset_info.get("reset_observation", obs)["image"])
    goal_state = env.sample_goal()
    env.set_goal(goal_state)
    if goal_image is None:
        goal_image = env.render_goal(goal_state)
    goal = observer.goal(goal_image, goal_state)
    frames = [_video_frame(obs["image"], goal_image)] if record else []
    space = env.action_space
    info: dict[str, Any] = {}
    for _ in range(horizon):
        if policy == "random":
            action = action_rng.uniform(space.low, space.high).astype(np.float32)
        elif policy == "still":
            action = np.zeros(space.shape, np.float32)
        else:
            action = policy.act_latent(observer.observe(obs["image"], obs["state"]), goal)
        obs, _, _, _, info = env.step(action)
        if record:
            frames.append(_video_frame(obs["image"], goal_image))
    final = observer.observe(obs["image"], obs["state"])
    result = {name: float(info[name]) for name in env.metric_names}
    result["latent_distance"] = float(np.linalg.norm(final - goal))
    return {"metrics": result, "frames": frames}


def _stats(x: np.ndarray) -> dict[str, float]:
    return {"mean": float(np.mean(x)), "std": float(np.std(x))}


def _summarise(per_episode: list[dict[str, float]]) -> dict[str, Any]:
    values = {name: np.array([m[name] for m in per_episode]) for name in per_episode[0]}
    return {name: {**_stats(v), "per_episode": v.tolist()} for name, v in values.items()}


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def evaluate_env(
    policy: GoalReachingPolicy,
    env_name: str,
    episodes: int,
    seed: int = 0,
    horizon: int | None = None,
    video_dir: Path | None = None,
    videos: int = 3,
    goal_image: np.ndarray | None = None,
    baseline: bool = True,
) -> dict[str, Any]:
    """Policy and random-baseline metrics over `episodes` env episodes (seeds seed..seed+N-1).

    `horizon` defaults to the policy's (the horizon its data was collected with), else the env's.
    `baseline=False` skips the baselines (periodic evaluation computes them once).
    """
    from ccrig_data.envs import env_fps, goal_dim, make_env
    from ccrig_train.latents import check_oracle_goal

    horizon = policy.horizon if horizon is None else horizon
    env = make_env(env_name, image_size=policy.image_size, horizon=horizon)
    try:
        if env.action_space.shape[0] != policy.agent.action_dim:
            raise CcrigError(
                f"the policy has {policy.agent.action_dim}-D actions but {env_name} takes "
                f"{env.action_space.shape[0]}-D; evaluate in the env the data came from"
            )
        state_dim = env.observation_space["state"].shape[0]
        if policy.method == "oracle":
            check_oracle_goal(f"env {env_name}", goal_dim(env), state_dim)
        if policy.method == "oracle" and state_dim != policy.agent.obs_dim:
            raise CcrigError(
                f"the oracle policy was trained on {policy.agent.obs_dim}-D states but "
                f"{env_name} has {state_dim}-D states; evaluate in the env the data came from"
            )
        steps = env.horizon
        results: dict[str, Any] = {}
        cache = _baseline_cache(env, policy, episodes, seed, goal_image) if baseline else None
        cached = read_json(cache) if cache is not None and cache.is_file() else None
        if cached is not None:
            results.update(cached)
        todo = [] if not baseline or cached is not None else list(BASELINES)
        for name, actor in [("policy", policy), *((b, b) for b in todo)]:
            rng = np.random.default_rng(seed)
            per_episode = []
            for i in range(episodes):
                record = video_dir is not None and actor is policy and i < videos
                out = rollout(actor, env, seed + i, steps, rng, policy.observer, goal_image, record)
                per_episode.append(out["metrics"])
                if record:
                    path = Path(video_dir) / f"episode_{i:03d}.mp4"
                    write_video(path, out["frames"], env_fps(env))
            results[name] = _summarise(per_episode)
        if todo and cache is not None:
            write_json(cache, {b: results[b] for b in BASELINES})
        summary = {"env": env_name, "episodes": episodes, "horizon": steps, "seed": seed}
        if baseline:
            summary["baselines_cached"] = cached is not None
        return {**summary, **results}
    finally:
        env.close()


def _baseline_cache(
    env: Any, policy: GoalReachingPolicy, episodes: int, seed: int, goal_image: np.ndarray | None
) -> Path | None:
    """Where the baselines of one task set are cached: they depend on the env (its code, image
    size, horizon), the episodes' seeds and goal, and the observer (latent_distance), never on
    the policy, so every policy evaluated on the same tasks reuses them. None for an env whose
    code cannot be read (nothing to key a cache on)."""
    import hashlib
    import inspect

    from ccrig_data.io import cache_dir

    key = hashlib.sha256()
    for cls in type(env.unwrapped).__mro__[:-1]:  # the env's code, its base classes' too
        try:
            key.update(Path(inspect.getfile(cls)).read_bytes())
        except (OSError, TypeError):
            return None
    encoder = policy.observer.encoder
    for part in (
        type(env.unwrapped).__qualname__,
        env.unwrapped.image_size if hasattr(env.unwrapped, "image_size") else None,
        env.horizon,
        episodes,
        seed,
        policy.method,
        encoder.fingerprint if encoder is not None else None,
    ):
        key.update(repr(part).encode())
    if goal_image is not None:
        key.update(np.ascontiguousarray(goal_image).tobytes())
    return cache_dir("baselines") / f"{key.hexdigest()[:24]}.json"


class EvalLog:
    """Appends periodic evaluation rows to a CSV (offline eval.csv, finetune curve.csv), kept
    across --resume: rows after `start` (evaluated after the checkpoint a resume starts from) are
    dropped, and all of them for a run that starts again from step 0 (it evaluates step 0 again)."""

    def __init__(self, path: Path, start: int) -> None:
        self.path = path
        if path.is_file():
            rows = [r for r in _read_csv(path) if start and int(r["step"]) <= start]
            path.unlink()
            for r in rows:
                self._append(r)

    def _append(self, row: dict[str, Any]) -> None:
        """One row, under the file's own header when it has one (a resumed run's baselines come
        from the cache with their keys in another order than the first run wrote)."""
        new = not self.path.is_file()
        if not new:
            with open(self.path, newline="") as f:
                fields = next(csv.reader(f), None) or list(row)
        with open(self.path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row) if new else fields)
            if new:
                writer.writeheader()
            writer.writerow(row)

    def write(
        self, step: int, result: dict[str, Any], extra: dict[str, Any] | None = None
    ) -> dict[str, float]:
        row = {"step": step, **(extra or {})}
        for who in ("policy", *BASELINES):
            row.update({f"{who}/{k}": v["mean"] for k, v in result[who].items()})
        self._append(row)
        return row


def plot_curves(
    runs: dict[str, list[Path]], csv_name: str, path: Path, x: str, names: list[str] | None = None
) -> None:
    """Evaluation curves (`csv_name` of each run: offline eval.csv, finetune curve.csv) against
    `x`: per label the mean over its runs, the min-max band shaded, beside the baselines (random
    dashed, still dotted). `names`: the metrics (default: every policy metric of the CSV)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tables = {label: [_read_csv(run / csv_name) for run in rs] for label, rs in runs.items()}
    first = next(iter(tables.values()))[0][0]
    names = names or [k.split("/", 1)[1] for k in first if k.startswith("policy/")]
    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3), squeeze=False)
    for label, label_tables in tables.items():
        n = min(len(t) for t in label_tables)
        steps = [int(float(r["step"])) for r in label_tables[0][:n]]
        for ax, name in zip(axes[0], names, strict=True):
            values = np.array([[float(r[f"policy/{name}"]) for r in t[:n]] for t in label_tables])
            ax.plot(steps, values.mean(0), marker=".", label=label)
            ax.fill_between(steps, values.min(0), values.max(0), alpha=0.2)
    for ax, name in zip(axes[0], names, strict=True):
        for baseline, style in zip(BASELINES, ("--", ":"), strict=True):
            if first.get(f"{baseline}/{name}"):
                ax.axhline(float(first[f"{baseline}/{name}"]), ls=style, c="grey", label=baseline)
        ax.set_title(f"final {name}")
        ax.set_xlabel(x)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


class PeriodicEval:
    """`evaluate_env` during training (at the policy's horizon): the baselines once (they never
    change), every row kept in a CSV (`EvalLog`); returns the row's policy and baseline means."""

    def __init__(
        self,
        policy: GoalReachingPolicy,
        env: str,
        episodes: int,
        seed: int,
        csv: Path,
        start: int,
        horizon: int | None = None,
    ) -> None:
        self.policy, self.env, self.episodes, self.seed = policy, env, episodes, seed
        self.horizon = horizon  # None: the policy's
        self.log = EvalLog(csv, start)
        self.baselines: dict[str, Any] | None = None

    def __call__(self, step: int, extra: dict[str, Any] | None = None) -> dict[str, float]:
        first = self.baselines is None
        result = evaluate_env(
            self.policy, self.env, self.episodes, self.seed, self.horizon, baseline=first
        )
        if self.baselines is None:
            self.baselines = {b: result[b] for b in BASELINES}
        row = self.log.write(step, {**result, **self.baselines}, extra)
        return {k: v for k, v in row.items() if k.split("/")[0] in ("policy", *BASELINES)}


# --- held-out dataset diagnostics ------------------------------------------------------------
def dataset_diagnostics(
    run_dir: Path, policy: GoalReachingPolicy, dataset: str, seed: int = 0, samples: int = 4096
) -> dict[str, Any]:
    """Offline checks on held-out episodes, for data without a simulator.

    With hindsight goals g = zbar_{t'} (t' a later frame of the same episode): TD error of both
    critics, Q(s_t, a_t, g) against the discounted return actually observed in the data
    (sum of gamma^k * -||zbar_{t+k+1} - g|| up to t'), and the latent distance to the goal.
    Held-out episodes are those the run set aside (`split.json`) when D is its training data,
    else all of D's episodes.
    """
    from ccrig_data.dataset import Dataset, episode_spans
    from ccrig_train.latents import dataset_latents

    ds = Dataset.open(dataset)
    vae_dir = Path(policy.vae_dir) if policy.vae_dir else None
    latents = dataset_latents(ds, policy.method, policy.observer.encoder, vae_dir)
    split_path = Path(run_dir) / "split.json"
    split = read_json(split_path) if split_path.is_file() else None
    keep = slice(None)
    if split is not None and Path(split["dataset"]).resolve() == ds.root.resolve():
        heldout = np.asarray(split["heldout_episodes"], np.int64)
        if len(heldout) == 0:
            raise CcrigError(f"{run_dir} was trained on every episode of {dataset}; none held out")
        keep = np.isin(latents.episode_index, heldout)
    obs, action, episode = latents.obs[keep], latents.action[keep], latents.episode_index[keep]
    starts, lengths = episode_spans(episode)
    end = np.repeat(starts + lengths - 1, lengths)  # row -> last row of its episode
    rows = np.flatnonzero(np.arange(len(episode)) < end)
    if len(rows) == 0:
        raise CcrigError(f"{dataset} has no held-out transitions to diagnose")
    rng = np.random.default_rng(seed)
    row = rows[rng.integers(len(rows), size=samples)]
    goal_row = row + 1 + (rng.random(samples) * (end[row] - row)).astype(np.int64)
    goal = obs[goal_row]
    gamma = policy.agent.config.gamma
    # observed return to the goal frame: rewards of steps t..t'-1 (r_k = -||zbar_{k+1} - g||)
    k = np.arange(int((goal_row - row).max()))
    step_rows = np.minimum(row[:, None] + 1 + k[None], goal_row[:, None])
    valid = (row[:, None] + k[None]) < goal_row[:, None]
    rewards = -np.linalg.norm(obs[step_rows] - goal[:, None], axis=2) * valid
    returns = (rewards * gamma ** k[None]).sum(1)

    agent = policy.agent
    t = partial(torch.as_tensor, dtype=torch.float32, device=agent.device)
    q = agent.q_values(t(obs[row]), t(action[row]), t(goal)).cpu().numpy()  # no_grad, as is act
    next_action = agent.act(obs[row + 1], goal)
    next_q = agent.q_values(t(obs[row + 1]), t(next_action), t(goal)).cpu().numpy().min(0)
    reward = -np.linalg.norm(obs[row + 1] - goal, axis=1)
    td_error = q - (reward + gamma * next_q)[None]
    latent_distance = np.linalg.norm(obs[row] - goal, axis=1)
    return {
        "dataset": str(ds.root),
        "episodes": int(len(np.unique(episode))),
        "samples": samples,
        "td_error_abs": _stats(np.abs(td_error)),
        "q": _stats(q[0]),
        "hindsight_return": _stats(returns),
        "q_minus_return": _stats(q.min(0) - returns),
        "q_return_correlation": float(np.corrcoef(q.min(0), returns)[0, 1]),
        "latent_distance_to_goal": _stats(latent_distance),
    }


def file_name_part(env: str) -> str:
    """An env name as part of a file name: `my_pkg.module:MyEnv-v0` -> `my_pkg.module_MyEnv-v0`
    (no `:`, which some file systems and tools refuse, and no `/`, which would be a folder)."""
    import re

    return re.sub(r"[^A-Za-z0-9._-]", "_", env)


def evaluate(config: EvalConfig) -> Path:
    """Run `ccrig eval`; returns the metrics JSON path (RL_DIR/eval_<env>.json /
    eval_dataset.json; the env name with `:` and `/` as `_`: `file_name_part`)."""
    config.validate()
    run_dir = Path(config.run)
    policy = GoalReachingPolicy.load(run_dir, config.device)
    if config.dataset is not None:
        result = dataset_diagnostics(run_dir, policy, config.dataset, config.seed)
        path = run_dir / "eval_dataset.json"
    else:
        goal = None
        if config.goal_image is not None:
            if policy.method == "oracle":
                raise CcrigError("an oracle policy takes goal states, not --goal-image")
            goal = _load_goal_image(config.goal_image, policy.observer.encoder.image_size)
        suffix = "_goal_image" if goal is not None else ""
        name = file_name_part(config.env)
        video_dir = run_dir / f"videos_{name}{suffix}" if config.video else None
        result = evaluate_env(
            policy,
            config.env,
            config.episodes,
            config.seed,
            config.horizon,
            video_dir=video_dir,
            videos=config.videos,
            goal_image=goal,
        )
        path = run_dir / f"eval_{name}{suffix}.json"
        if goal is not None:
            result["note"] = (
                "every episode pursued the given goal image; the state metrics are measured "
                "against the env's own sampled goal, so only latent_distance refers to it"
            )
    write_json(path, {"config": dataclasses.asdict(config), **result})
    return path
