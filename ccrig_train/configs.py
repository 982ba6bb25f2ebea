"""Every stage's config and its validation, in one light module: the single source of each
setting. It imports no torch, no lerobot and no numpy (tests/test_layout.py checks), so the CLI
and a reader's script can load and check configs without the training stack.

`CollectConfig` (`ccrig collect`) is defined in ccrig_data/config.py, beside `option`, because
ccrig_data never imports ccrig_train (collect and merge need it without the training package);
it is re-exported here so that every config can be imported from this one module. Every training
config, `ReproduceConfig` and its profiles (`SCALES`) included, is defined here.

`cli/options.py` makes the CLI's options from these fields; each run saves its config as
RUN_DIR/config.json, which `--config RUN/config.json` loads back to rerun the stage exactly.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Protocol, TypedDict, get_args

from ccrig_data.config import CollectConfig, Device, option
from ccrig_data.errors import CcrigError, check_range

__all__ = [
    "BASELINES",
    "METHODS",
    "SCALES",
    "CollectConfig",
    "Device",
    "EvalConfig",
    "FinetuneConfig",
    "Method",
    "OfflineRLConfig",
    "RelabelConfig",
    "ReproduceConfig",
    "Scale",
    "TD3Config",
    "VAETrainConfig",
    "check_method",
]

Method = Literal["ccrig", "rig", "oracle"]
VAEKind = Literal["ccvae", "vae"]
METHODS: tuple[str, ...] = get_args(Method)  # the one tuple of method names (tests/test_layout.py)
ENCODER_KIND = {"ccrig": "ccvae", "rig": "vae"}  # the VAE kind each image method needs
CONV_CHANNELS = (16, 32, 64)  # the authors' encoder (docs/original-settings.md)
ENCODER_HIDDEN = (500, 300, 150)
# Larger inputs cost gigabytes before the first step (the frame cache holds every frame at this
# size; the encoder's first dense layer grows with its square): 4096 tried to allocate 48 GiB.
MAX_IMAGE_SIZE = 256


def resolved[T](value: T | None, flag: str) -> T:
    """A setting whose default depends on the env or the data (None until its stage's
    `resolve_defaults` fills it); refused while it is still None."""
    if value is None:
        raise CcrigError(f"{flag} is unset: resolve the config's defaults first")
    return value


@dataclass
class VAETrainConfig:
    """Everything a VAE run depends on; saved as RUN_DIR/config.json with defaults resolved."""

    run_kind: ClassVar[str] = "vae-run"  # written in config.json (io.save_config)
    # what runs saved before a field existed ran with (io.with_saved_defaults)
    saved_without: ClassVar[dict[str, Any]] = {"lr_schedule": "constant"}
    dataset: str = option("datasets/pusher", "dataset directory or repo id", required=True)
    out: str = option("runs/vae", "run directory to write", required=True)
    model: VAEKind = option("ccvae", "ccvae (CC-RIG) or vae (the RIG baseline)")
    steps: int = option(10_000, "gradient steps")
    batch_size: int = option(128, "(s_t, s0) pairs per step")
    seed: int = option(0, "seed of initialisation, batches and noise")
    device: Device = option("auto", "where to train: auto (CUDA when available), cpu or cuda")
    image_key: str | None = option(None, "image or video feature (default: the dataset's only one)")
    image_size: int = option(48, "model input size in pixels (48, 64, 84, ...)")
    z_dim: int | None = option(
        None, "z_t size (VAE: latent size); default: the data's env's (pusher 6 / VAE 4)"
    )
    context_dim: int | None = option(
        None, "z_c size of the CC-VAE (default: the data's env's, pusher 4, nav2d 8)"
    )
    channels: list[int] = option(list(CONV_CHANNELS), "conv channels of the encoders")
    hidden: list[int] = option(list(ENCODER_HIDDEN), "fully connected sizes after the convs")
    context_dropout: float = option(0.1, "dropout on e0(s0) before z_c")
    context_weight: float = option(1.0, "weight w of log p(s0 | z_c)")
    beta_start: float = option(1e-5, "KL weight at step 0 (authors: 1; see vae_train's docstring)")
    beta_end: float = option(1e-5, "KL weight at --beta-steps (authors: 50)")
    beta_steps: int | None = option(None, "steps of the linear beta ramp (default: --steps)")
    temporal_weight: float = option(
        0.0,
        "weight of a slowness term on the z_t means: the squared distance between consecutive "
        "frames' means over that between two frames of the same episode (scale-free), so that "
        "z_t lays the episode's motion out without folding it (0: off, the authors' loss; 0.01 "
        "did not help on nav2d: docs/reproduction.md, section 9b)",
    )
    lr: float = option(1e-3, "Adam learning rate")
    lr_schedule: Literal["constant", "cosine"] = option(
        "cosine",
        "the learning rate over the run: cosine from --lr down to 0 at --steps, so that the last "
        "weights settle instead of landing where one noisy step left them (docs/reproduction.md, "
        "section 8d), or constant (the authors')",
    )
    weight_decay: float = option(0.0, "Adam weight decay")
    val_fraction: float = option(0.1, "fraction of episodes held out for validation")
    val_pairs: int = option(1024, "fixed validation pairs scored every --eval-every")
    color_jitter: list[float] = option(
        [0.0, 0.0, 0.0, 0.0], "brightness,contrast,saturation,hue jitter, same for s_t and its s0"
    )
    eval_every: int = option(1000, "validation loss and figures every N steps")
    save_every: int = option(1000, "checkpoint every N steps")
    log_every: int = option(50, "TensorBoard scalars every N steps")
    cache_dir: str | None = option(
        None, "frame cache (default: $CCRIG_CACHE/frames or ~/.cache/ccrig/frames)"
    )
    threads: int = option(0, "torch CPU threads (0: torch's default; 1 is often faster when busy)")

    def validate(self) -> None:
        """Check a resolved config (`vae_train.resolve_defaults` fills the None fields first)."""
        if self.model not in ("ccvae", "vae"):
            raise CcrigError(f"--model must be ccvae or vae, got {self.model!r}")
        for name in ("steps", "batch_size", "eval_every", "save_every", "log_every", "z_dim"):
            value = getattr(self, name)
            if value <= 0:
                raise CcrigError(f"--{name.replace('_', '-')} must be positive, got {value}")
        if self.model == "ccvae" and resolved(self.context_dim, "--context-dim") <= 0:
            raise CcrigError(f"--context-dim must be positive for a CC-VAE, got {self.context_dim}")
        check_range("--image-size", self.image_size, 32, MAX_IMAGE_SIZE)
        if len(self.color_jitter) != 4:
            raise CcrigError(f"--color-jitter takes four numbers b,c,s,h; got {self.color_jitter}")
        check_range("--steps", self.steps, 1, 100_000_000)
        check_range("--lr", self.lr, 1e-12, 1.0)
        if self.lr_schedule not in ("constant", "cosine"):
            raise CcrigError(f"--lr-schedule must be constant or cosine, got {self.lr_schedule!r}")
        check_range("--weight-decay", self.weight_decay, 0.0, 1.0)
        check_range("--z-dim", resolved(self.z_dim, "--z-dim"), 1, 4096)
        check_range("--seed", self.seed, 0, 2**32 - 1)
        if self.beta_start < 0 or self.beta_end < 0:
            raise CcrigError("--beta-start and --beta-end must be >= 0")
        check_range("--temporal-weight", self.temporal_weight, 0.0, 1e6)


class _Encoder(Protocol):
    kind: str  # "ccvae" or "vae"


def check_method(method: str, encoder: _Encoder | None) -> None:
    """The method/encoder pairing rules, as one-line user errors (`encoder`: the loaded --vae)."""
    if method not in METHODS:
        raise CcrigError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if method == "oracle":
        if encoder is not None:
            raise CcrigError("--method oracle uses the true state; drop --vae")
    elif encoder is None:
        kind = "CC-VAE" if method == "ccrig" else "VAE"
        raise CcrigError(f"--method {method} needs a trained {kind} run: pass --vae RUN_DIR")
    elif encoder.kind != ENCODER_KIND[method]:
        raise CcrigError(
            f"--method {method} needs a {ENCODER_KIND[method]} run but --vae is a {encoder.kind} "
            f"run; use --method {'ccrig' if encoder.kind == 'ccvae' else 'rig'} or another --vae"
        )


@dataclass
class TD3Config:
    """TD3 hyperparameters; the defaults are the CC-RIG authors' (docs/original-settings.md)."""

    hidden: list[int] = option([400, 300], "MLP layer sizes of actor and critics")
    actor_lr: float = option(1e-3, "actor Adam learning rate")
    critic_lr: float = option(1e-3, "critics' Adam learning rate")
    gamma: float = option(0.99, "discount")
    tau: float = option(0.01, "target networks' update rate")
    policy_noise: float = option(0.2, "target policy noise (times the action scale)")
    noise_clip: float = option(0.5, "target policy noise clip")
    policy_delay: int = option(2, "critic updates per actor update")
    batch_size: int = option(128, "transitions per update")
    reward_scale: float = option(1.0, "reward multiplier")
    bc_alpha: float = option(
        0.0,
        "TD3+BC's alpha: actor loss -alpha*Q/mean|Q| + (pi(s) - a)^2, larger leaves Q more in "
        "charge (Fujimoto & Gu: 2.5); 0: plain TD3, no BC term",
    )
    critic_layer_norm: bool = option(
        False, "LayerNorm after every hidden layer of the critics (ExORL-style offline critics)"
    )

    def validate(self) -> None:
        if not self.hidden or min(self.hidden) <= 0:
            raise CcrigError(f"--hidden needs positive layer sizes, got {self.hidden}")
        if self.batch_size <= 0 or self.policy_delay <= 0:
            raise CcrigError("--batch-size and the policy delay must be positive")
        if not 0.0 <= self.gamma < 1.0 or not 0.0 < self.tau <= 1.0:
            raise CcrigError(f"need 0 <= gamma < 1 and 0 < tau <= 1, got {self.gamma}, {self.tau}")
        check_range("--bc-alpha", self.bc_alpha, 0.0, 1e6)


@dataclass
class RelabelConfig:
    """Goal mix and reward of each batch; see ccrig_train/buffer.py for the no-rollout-goal rule."""

    rollout: float = option(0.2, "share of goals from the episode's own rollout goal")
    prior: float = option(0.5, "share from the prior (N(0, I) with the own z_c; oracle: states)")
    future: float = option(0.3, "share from a later frame of the same episode (hindsight)")
    future_geometric: float = option(
        0.0,
        "p of a geometric offset to the future frame, nearer frames likelier (OGBench: "
        "1 - gamma); 0: uniform over the rest of the episode",
    )
    sparse_radius: float = option(
        0.0,
        "reward 0 within this distance of the goal and -1 elsewhere (OGBench's sparse reward); "
        "0: the dense -||obs' - goal||",
    )

    def validate(self) -> None:
        parts = (self.rollout, self.prior, self.future)
        if min(parts) < 0 or abs(sum(parts) - 1.0) > 1e-6:
            raise CcrigError(f"goal fractions must be >= 0 and sum to 1, got {parts}")
        check_range("--relabel-future-geometric", self.future_geometric, 0.0, 0.999)
        check_range("--relabel-sparse-radius", self.sparse_radius, 0.0, 1e6)


@dataclass
class OfflineRLConfig:
    """Everything an offline-rl run depends on; saved as RL_DIR/config.json with defaults
    resolved."""

    run_kind: ClassVar[str] = "rl-run"  # written in config.json (io.save_config)
    dataset: str = option(help="dataset directory or repo id")
    out: str = option(help="RL run directory to write")
    method: Method = option("ccrig", "ccrig (CC-VAE), rig (VAE) or oracle (true state)")
    vae: str | None = option(None, "VAE run dir: a CC-VAE for ccrig, a VAE for rig")
    steps: int = option(100_000, "gradient updates in total")
    seed: int = option(0, "seed of the networks, batches and noise")
    device: Device = option("auto", "where to train: auto (CUDA when available), cpu or cuda")
    td3: TD3Config = field(default_factory=TD3Config)
    relabel: RelabelConfig = field(default_factory=RelabelConfig, metadata={"prefix": "relabel-"})
    holdout: float = option(0.1, "fraction of episodes held out for `ccrig eval --dataset`")
    save_every: int = option(5000, "checkpoint every N updates")
    log_every: int = option(250, "TensorBoard scalars every N updates")
    eval_env: str | None = option(
        None, "evaluate periodically in this env (pusher, nav2d or a gymnasium id)"
    )
    eval_every: int = option(0, "updates between evaluations (0: none)")
    eval_episodes: int = option(10, "episodes per evaluation")
    eval_horizon: int | None = option(
        None, "steps per evaluation episode (default: the data's horizon, else the env's)"
    )
    cache_dir: str | None = option(
        None, "latent cache (default: $CCRIG_CACHE/latents, else VAE_RUN/latents)"
    )
    threads: int = option(0, "torch CPU threads (0: torch's default)")

    def validate(self) -> None:
        self.td3.validate()
        self.relabel.validate()
        if self.steps <= 0 or self.save_every <= 0 or self.log_every <= 0:
            raise CcrigError("--steps, save_every and log_every must be positive")
        check_range("--steps", self.steps, 1, 100_000_000)
        check_range("--seed", self.seed, 0, 2**32 - 1)
        if not 0.0 <= self.holdout < 1.0:
            raise CcrigError(f"--holdout must be in [0, 1), got {self.holdout}")
        if self.eval_every < 0 or self.eval_episodes <= 0:
            raise CcrigError("--eval-every must be >= 0 and --eval-episodes positive")
        if self.eval_every and self.eval_env is None:
            raise CcrigError("--eval-every needs --eval-env (pusher, nav2d or a gymnasium id)")
        if self.eval_horizon is not None:
            check_range("--eval-horizon", self.eval_horizon, 1, 100_000)
        if self.vae is None:  # the method name, and the VAE that ccrig / rig need
            check_method(self.method, None)


@dataclass
class FinetuneConfig:
    """Everything a finetune run depends on; saved as FT_DIR/config.json with defaults resolved
    (`finetune.resolve_defaults`)."""

    run_kind: ClassVar[str] = "finetune-run"  # written in config.json (io.save_config)
    run: str = option(help="the offline-rl run to start from")
    dataset: str = option(
        help="the dataset the rollouts are appended to: it grows (copy it first to keep it as it is)"
    )
    env: str = option(help="pusher, nav2d or a gymnasium id with the goal API (envs/protocol.py)")
    out: str = option(help="finetune run directory to write")
    episodes: int = option(50, "on-policy episodes in total")
    seed: int = option(0, "seed of exploration (env resets, noise) and batches")
    device: Device = option("auto", "where to train: auto (CUDA when available), cpu or cuda")
    updates_per_episode: int | None = option(
        None, "TD3 updates per episode (default: the horizon, one per env step as the authors)"
    )
    offline_fraction: float = option(0.5, "share of each batch from the offline (random) data")
    exploration_sigma: float = option(0.3, "Gaussian action noise (times the action scale)")
    explore_goals: Literal["prior", "dataset", "env"] = option(
        "prior",
        "each episode's goal: prior (the paper's imagined goals, z_t ~ N(0, I) with the "
        "episode's z_c; the oracle: the env's goal state), dataset (a random stored frame's "
        "latent, its z_t with the episode's z_c), or env (the env's goal rendered and encoded: "
        "task knowledge, for diagnosis)",
    )
    epsilon: float | None = option(
        None, "random-action probability (default: the env's, pusher 0.3, nav2d 0.2)"
    )
    explore_envs: int = option(
        1,
        "episodes explored together, each in its own env: one batched image encoding and action "
        "per step (bench/finetune.py); each then joins the dataset and gets its updates in turn, "
        "so a group's later episodes come from a policy up to N-1 episodes older (the authors "
        "explored 1000 steps, 10 pusher episodes, before each epoch's updates)",
    )
    eval_every: int = option(10, "episodes between evaluations (0: only at the start and end)")
    eval_episodes: int = option(10, "episodes per evaluation")
    save_every: int = option(5, "episodes between dataset commits and checkpoints")
    threads: int = option(0, "torch CPU threads (0: torch's default)")
    horizon: int | None = option(
        None,
        "steps per episode (default: the horizon the dataset was collected with, else the "
        "env's); another than the data's needs --allow-other-horizon",
    )
    allow_other_horizon: bool = option(
        False, "let --horizon differ from the data's (the dataset then mixes episode lengths)"
    )
    from_scratch: bool = option(
        False,
        "start from an untrained policy of the run's networks (same data in the buffer, 0 "
        "offline updates): the paper's off-policy comparison against the pretrained start",
    )

    def validate(self) -> None:
        if self.episodes <= 0 or self.eval_episodes <= 0 or self.save_every <= 0:
            raise CcrigError("--episodes, --eval-episodes and --save-every must be positive")
        if not 0.0 <= self.offline_fraction <= 1.0:
            raise CcrigError(f"--offline-fraction must be in [0, 1], got {self.offline_fraction}")
        if self.exploration_sigma < 0 or not 0.0 <= (self.epsilon or 0.0) <= 1.0:
            raise CcrigError("need --exploration-sigma >= 0 and 0 <= --epsilon <= 1")
        if self.eval_every < 0:
            raise CcrigError("--eval-every must be >= 0")
        check_range("--explore-envs", self.explore_envs, 1, 256)
        if self.save_every % self.explore_envs:
            raise CcrigError(
                f"--save-every {self.save_every} is not a multiple of --explore-envs "
                f"{self.explore_envs}: checkpoints fall between the groups explored together; "
                "pass a multiple"
            )
        check_range("--episodes", self.episodes, 1, 10_000_000)
        check_range("--seed", self.seed, 0, 2**32 - 1)
        if self.updates_per_episode is not None:
            check_range("--updates-per-episode", self.updates_per_episode, 0, 1_000_000)
        if self.horizon is not None:
            check_range("--horizon", self.horizon, 2, 100_000)


# Every evaluation reports these beside the policy, on the same episodes: uniform-random actions,
# and zero actions (the scene as it starts: on the pusher, what a policy must beat by pushing).
BASELINES = ("random", "still")


@dataclass
class EvalConfig:
    """`ccrig eval` settings; saved beside the metrics they produced."""

    run: str = option(help="an offline-rl (or finetune) run directory")
    env: str | None = option(
        None,
        "goal-image rollouts in this env: pusher, nav2d or a gymnasium id with the goal API "
        "(my_pkg.module:MyEnv-v0, ccrig_data/envs/protocol.py)",
    )
    dataset: str | None = option(None, "held-out diagnostics on a dataset instead")
    episodes: int = option(10, "rollouts (each its own env seed)")
    seed: int = option(0, "first env seed")
    video: bool = option(False, "write MP4s of the first rollouts beside the goal")
    videos: int = option(3, "rollouts recorded with --video")
    goal_image: str | None = option(None, "a goal image (PNG) instead of env-sampled goals")
    horizon: int | None = option(
        None, "steps per episode (default: the horizon of the policy's data, else the env's)"
    )
    device: Device = option("auto", "where to run: auto, cpu or cuda")

    def validate(self) -> None:
        if (self.env is None) == (self.dataset is None):
            raise CcrigError("pass exactly one of --env (rollouts) or --dataset (diagnostics)")
        if self.episodes <= 0:
            raise CcrigError(f"--episodes must be positive, got {self.episodes}")
        if self.horizon is not None:
            check_range("--horizon", self.horizon, 1, 100_000)


@dataclass(frozen=True)
class Scale:
    episodes: int  # random episodes collected
    horizon: int  # steps per random episode
    vae_steps: int
    rl_steps: int
    eval_episodes: int
    seeds: tuple[int, ...]
    curve_points: int = 4  # evaluations during offline-rl
    finetune_episodes: int = 0
    finetune_evals: int = 2  # evaluations during finetune, besides the one at its start
    curve_episodes: int | None = None  # episodes of each evaluation during training (eval / 2)
    hidden: tuple[int, ...] = (400, 300)
    vae_batch: int = 128
    relabel: tuple[float, float, float] = (0.2, 0.5, 0.3)  # rollout / prior / future goals
    task_start_fraction: float = 0.0  # random episodes whose objects start at the task start
    bc_alpha: float = 0.0  # TD3+BC's alpha (0: plain TD3)
    critic_layer_norm: bool = False
    # steps of an evaluation / finetune episode; None: the env's `EnvSpec.task_horizon` (the
    # pusher's 100-step tasks, longer than its 50-step random data), else the data's horizon
    task_horizon: int | None = None


class _Shared(TypedDict):
    """The `Scale` keywords that both envs of a profile share."""

    vae_steps: int
    rl_steps: int
    eval_episodes: int
    seeds: tuple[int, ...]
    curve_points: int
    curve_episodes: int


# The cpu profile's settings for both envs (why: the comment at "cpu" below).
CPU = _Shared(
    vae_steps=7500, rl_steps=10_000, eval_episodes=200, seeds=(0, 1, 2), curve_points=2,
    curve_episodes=25,
)  # fmt: skip
SCALES: dict[str, dict[str, Scale]] = {
    "demo": {
        "nav2d": Scale(
            1000, 20, 2000, 4000, 20, (0,), curve_points=2, hidden=(256, 256), vae_batch=64
        ),
        "pusher": Scale(60, 50, 800, 2000, 10, (0,), curve_points=2, hidden=(256, 256)),
    },
    "small": {
        "nav2d": Scale(1000, 20, 2500, 6000, 30, (0, 1), finetune_episodes=20),
        "pusher": Scale(400, 50, 2500, 6000, 20, (0, 1), finetune_episodes=10),
    },
    # small's data and RL with 3x the VAE training: does a better representation separate the
    # methods? (copying small's work dir in first resumes its VAE runs instead of starting over)
    "medium": {
        "nav2d": Scale(1000, 20, 7500, 6000, 30, (0, 1)),
        "pusher": Scale(400, 50, 7500, 6000, 20, (0, 1)),
    },
    # The profile that shows the paper's effect on this 2-core CPU (docs/reproduction.md): enough
    # online finetuning for the oracle to push (60k env steps on the pusher), 3 seeds, 2 jobs.
    # 200 eval episodes: 50-episode means of one policy differed by 0.026 between task sets
    # (per-episode std 0.033; section 5); nav2d evaluates cheaply (20 steps, OpenCV) and gets the
    # same. Curves evaluate 25 episodes (as run: eval / 2 when it evaluated 50).
    # The pusher's offline stage pushes (reproduction.md, section 7): random episodes that start
    # the puck where tasks do, TD3+BC (alpha 10) with LayerNorm critics, hindsight-heavy goals
    # (offline: 80% future, 20% random dataset states / N(0, I)), 20k updates.
    "cpu": {
        "nav2d": Scale(1000, 20, finetune_episodes=1000, finetune_evals=10, **CPU),
        "pusher": Scale(
            1000,
            50,
            finetune_episodes=600,
            finetune_evals=12,
            task_start_fraction=1.0,
            bc_alpha=10.0,
            critic_layer_norm=True,
            relabel=(0.2, 0.0, 0.8),
            **(CPU | {"rl_steps": 20_000}),
        ),
    },
    "paper": {
        "nav2d": Scale(1000, 100, 150_000, 100_000, 50, (0, 1, 2), finetune_episodes=500),
        "pusher": Scale(1000, 100, 150_000, 100_000, 50, (0, 1, 2), finetune_episodes=1000),
    },
}


@dataclass
class ReproduceConfig:
    """What `ccrig reproduce` runs; saved in OUT/<env>/results.json."""

    out: str = option("results", "tables and figures land in OUT/<env>/")
    envs: tuple[str, ...] = option(("nav2d", "pusher"), "comma-separated envs", flag="env")
    scale: Literal["demo", "small", "medium", "cpu", "paper"] = option(
        "small",
        "demo (minutes), small, medium (small, 3x VAE steps), cpu (the paper's effect on this "
        "2-core machine, hours; docs/reproduction.md) or paper (a GPU)",
    )
    methods: tuple[str, ...] = option(METHODS, "comma-separated methods")
    seeds: tuple[int, ...] | None = option(None, "comma-separated seeds (default: the scale's)")
    finetune: bool = option(True, "also finetune online (the scale's episode count)")
    offpolicy: bool = option(
        False,
        "also finetune each method and seed from untrained networks (same data, 0 offline "
        "updates): the paper's off-policy figure, OUT/<env>/offpolicy.png (doubles the finetunes)",
    )
    vae_per_seed: bool = option(
        False,
        "train each seed its own CC-VAE and VAE (the authors' launcher trains one per run), so "
        "the table's ± holds the representation's spread too; default: seed 0's, shared by "
        "the seeds (the VAE stages cost seeds x as much)",
    )
    device: Device = option("auto", "where to train: auto (CUDA when available), cpu or cuda")
    threads: int = option(0, "torch CPU threads per process (0: torch's default)")
    work: str | None = option(None, "where datasets and runs go (default OUT/<env>/work)")
    jobs: int = option(1, "stages at once, in that many processes (use --threads 1 on a small CPU)")
    overrides: dict[str, Any] | None = option(None, "Scale fields to replace", cli=False)

    def scale_for(self, env: str) -> Scale:
        scale = SCALES[self.scale][env]
        return dataclasses.replace(scale, **self.overrides) if self.overrides else scale

    def validate(self) -> None:
        if self.scale not in SCALES:
            raise CcrigError(f"unknown --scale {self.scale!r}; choose one of {', '.join(SCALES)}")
        envs = SCALES[self.scale]
        for env in self.envs:
            if env not in envs:
                raise CcrigError(f"unknown env {env!r}; choose from {', '.join(envs)}")
        for method in self.methods:
            if method not in METHODS:
                raise CcrigError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
        for flag, values in (("--methods", self.methods), ("--seeds", self.seeds or ())):
            if len(set(values)) != len(values):
                raise CcrigError(f"{flag} names one twice ({values}); give each once")
        if self.jobs < 1:
            raise CcrigError(f"--jobs must be at least 1, got {self.jobs}")
