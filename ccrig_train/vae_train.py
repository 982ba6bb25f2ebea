"""`ccrig train-vae`: train the CC-VAE (or the RIG baseline VAE) on (s0, s_t) pairs of any dataset.

One step: sample pair rows with a numpy Generator, gather both images from the uint8 memmap,
convert on the device, apply `vae_loss`, one Adam update. Every random number comes from a
checkpointed source (numpy Generator for batches, torch's global RNG for noise, dropout and
jitter), and evaluation uses its own generator, so `--resume` equals an uninterrupted run.

Defaults, and where they leave the authors' settings (docs/original-settings.md), measured on
300-episode pusher/nav2d datasets, 48 px, batch 64, 500-2000 steps on CPU:
- Latent sizes are the dataset's env's (`EnvSpec`, ccrig_data/envs/__init__.py; found from the
  env collect recorded, else the dataset's `robot_type`): pusher (z_t, z_c) = (6, 4), VAE 4;
  nav2d (2, 8), VAE 6 (the authors' z_c of 4 held the walls but not the ball's hue: docs/
  reproduction.md, section 6); an env without a spec (a real robot) gets `EnvSpec()`'s, the
  pusher's. `--z-dim/--context-dim` override them. Adam lr 1e-3 for both envs (the pusher's 1e-4
  barely moves in short runs), decayed to 0 over the run by a cosine (`--lr-schedule`): at a
  constant 1e-3 the last weights were one noisy step's (a pusher CC-VAE's validation loss rose
  by a third over its last 1,875 steps, and CC-RIG's offline puck distance with it: 0.081
  against 0.062 with the cosine, and 0.094 against 0.069 for a second seed; docs/reproduction.md,
  section 8d).
- The loss keeps the authors' form: per-pixel mean MSE plus beta times the KL summed over dims.
  With that scaling, their beta (1 -> 50) outweighs the reconstruction by orders of magnitude,
  and so does their L2 weight decay (1e-4 / 1e-3): on the pusher, whose puck covers ~3% of the
  image, both collapsed z_t to the mean image (KL 0, position R^2 ~ 0) even at beta 1e-5.
  Defaults are therefore weight decay 0 and a constant beta of 1e-5 (beta_start = beta_end);
  `--beta-start/--beta-end/--beta-steps` give the authors' linear ramp, which spans the whole
  run by default (their 1 -> 50 spanned all of their 150k steps).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ccrig_data.dataset import Dataset, check_run_dataset, record_run_dataset
from ccrig_data.envs import EnvSpec, env_spec
from ccrig_data.errors import CcrigError
from ccrig_data.frames import EpisodeOrder, Frames, load_frames, pair_rows, split_episodes
from ccrig_data.io import check_batch_size, load_config, prepare_run_dir, save_config, write_atomic
from ccrig_train.checkpoint import latest_step, load_checkpoint, save_checkpoint
from ccrig_train.configs import VAETrainConfig, resolved
from ccrig_train.device import seed_everything
from ccrig_train.distributed import ProcessGroup, process_group
from ccrig_train.loop import Cadence, TrainingLoop, check_finite
from ccrig_train.models import CCVAE, VAE, build_model


def dataset_spec(ds: Dataset) -> EnvSpec:
    """The spec of the env a dataset came from: the env collect recorded, else its robot type."""
    env = ds.collection.env if ds.collection is not None else None
    return env_spec(env, ds.info.get("robot_type"))


def resolve_defaults(config: VAETrainConfig, spec: EnvSpec) -> VAETrainConfig:
    """Fill the None fields from the data's env (`dataset_spec`) and the run length."""
    vae = config.model == "vae"
    z_dim = config.z_dim if config.z_dim is not None else spec.vae_z_dim if vae else spec.z_dim
    context_dim = 0 if vae else config.context_dim
    context_dim = spec.context_dim if context_dim is None else context_dim
    beta_steps = config.beta_steps or config.steps
    return dataclasses.replace(config, z_dim=z_dim, context_dim=context_dim, beta_steps=beta_steps)


def make_model(config: VAETrainConfig) -> CCVAE | VAE:
    return build_model(
        config.model,
        config.image_size,
        resolved(config.z_dim, "z_dim"),
        resolved(config.context_dim, "context_dim"),
        channels=config.channels,
        hidden=config.hidden,
        context_dropout=config.context_dropout,
    )


def beta_at(config: VAETrainConfig, step: int) -> float:
    """Linear beta schedule from beta_start to beta_end over beta_steps updates."""
    frac = min(1.0, step / max(1, resolved(config.beta_steps, "beta_steps")))
    return config.beta_start + (config.beta_end - config.beta_start) * frac


def lr_at(config: VAETrainConfig, step: int) -> float:
    """The learning rate of update `step` (0-based): --lr, or its cosine decay to 0 at --steps.
    A function of the step alone, so a resumed run sets the same rates as an uninterrupted one."""
    if config.lr_schedule == "constant":
        return config.lr
    return config.lr * 0.5 * (1.0 + math.cos(math.pi * min(step, config.steps) / config.steps))


def vae_loss(
    out: dict[str, torch.Tensor],
    s_t: torch.Tensor,
    s0: torch.Tensor,
    beta: float,
    context_weight: float,
    temporal_weight: float = 0.0,
) -> dict[str, torch.Tensor]:
    """-(log p(s_t|z_t,z_c) + w log p(s0|z_c)) + beta KL(q(z_t) || N(0, I)) [+ slowness].

    log p is -MSE averaged over pixels; the KL is summed over latent dims and averaged over the
    batch (the authors' scaling). The VAE has no context term. With `mu_others` in `out` (the
    means of each s_t's neighbouring frame, then of a random frame of its episode), the slowness
    term is E||mu - mu_next||^2 / E||mu - mu_other||^2: a step of the episode against the
    episode's spread. It is unchanged by rescaling z_t, so it shapes the layout of z_t without
    pulling on its size (which the KL holds), and a z_t that held only what is constant within
    an episode would not minimise it (its spread would vanish too).
    """
    recon = F.mse_loss(out["recon"], s_t)
    mu, logvar = out["mu"], out["logvar"]
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(dim=1)).mean()
    loss = recon + beta * kl
    terms = {"recon": recon, "kl": kl}
    if "recon_context" in out:
        terms["recon_context"] = F.mse_loss(out["recon_context"], s0)
        loss = loss + context_weight * terms["recon_context"]
    if "mu_others" in out:
        mu_next, mu_other = out["mu_others"].chunk(2)
        step = (mu - mu_next).pow(2).sum(dim=1).mean()
        spread = (mu - mu_other).pow(2).sum(dim=1).mean()
        terms["temporal"] = step / spread.clamp_min(1e-12)
        loss = loss + temporal_weight * terms["temporal"]
    terms["loss"] = loss
    return terms


def to_tensor(images: np.ndarray, device: torch.device) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, H, W) in [0, 1], converted on the device."""
    return torch.from_numpy(images).to(device, non_blocking=True).permute(0, 3, 1, 2).float() / 255


def sample_batch(
    frames,
    rows: np.ndarray,
    rng: np.random.Generator,
    batch_size: int,
    device: torch.device,
    kind: str,
    group: ProcessGroup | None = None,
    episodes: EpisodeOrder | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """(s_t, s0, others) for `batch_size` random rows: one fancy-index gather each from the
    memmap; with `episodes`, others = each row's neighbouring frame, then a random frame of its
    episode (`episode_others`). In a process group every process draws the same rows and keeps
    its own slice of them."""
    picked = rows[rng.integers(0, len(rows), batch_size)]
    if group is not None:
        picked = group.part(picked)
    s_t = to_tensor(frames.images[picked], device)
    others = None if episodes is None else episode_others(frames, picked, episodes, rng, device)
    if kind != "ccvae":
        return s_t, s_t, others  # the VAE ignores s0: skip the second gather
    return s_t, to_tensor(frames.images[frames.first_frame[picked]], device), others


def episode_others(
    frames: Frames,
    rows: np.ndarray,
    episodes: EpisodeOrder,
    rng: np.random.Generator,
    device: torch.device,
) -> torch.Tensor:
    """The slowness term's frames: each row's neighbour, then a random frame of its episode."""
    picked = np.concatenate([episodes.neighbour(rows), episodes.same_episode(rows, rng)])
    return to_tensor(frames.images[picked], device)


def image_grid(rows: list[np.ndarray], scale: int = 2) -> np.ndarray:
    """Rows of (n, S, S, 3) uint8 images -> one RGB image with thin white gaps."""
    gap = 2
    size = rows[0].shape[1]
    width = max(len(r) for r in rows)
    grid = np.full((len(rows) * (size + gap) + gap, width * (size + gap) + gap, 3), 255, np.uint8)
    for i, row in enumerate(rows):
        for j, im in enumerate(row):
            y, x = gap + i * (size + gap), gap + j * (size + gap)
            grid[y : y + size, x : x + size] = im
    return grid.repeat(scale, 0).repeat(scale, 1)


def write_png(path: Path, rgb: np.ndarray) -> None:
    _, data = cv2.imencode(".png", rgb[:, :, ::-1])
    write_atomic(path, data.tobytes())


def to_uint8(x: torch.Tensor) -> np.ndarray:
    return (x.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).cpu().numpy()


def _open_run_dir(config: VAETrainConfig, resume: bool, overwrite: bool, ds: Dataset) -> bool:
    """Whether the run resumes (on the dataset it started on, with its saved settings:
    `_run_config`); `io.prepare_run_dir` makes the directory or refuses."""
    out = prepare_run_dir(config.out, config, resume, overwrite, inputs=(ds.root,), keep_saved=True)
    check_run_dataset(out, ds, resume)
    return resume and (out / "config.json").is_file()


def _run_config(config: VAETrainConfig, ds, resuming: bool, world: int) -> VAETrainConfig:
    """The validated config of the run: a resumed run's saved one (but for its length and where
    it runs), else `config` with its defaults resolved."""
    if resuming:
        saved = load_config(VAETrainConfig, Path(config.out) / "config.json")
        config = dataclasses.replace(
            saved, steps=config.steps, device=config.device, out=config.out
        )
    else:
        config = resolve_defaults(config, dataset_spec(ds))
    config.validate()
    if config.batch_size % world:
        raise CcrigError(
            f"--batch-size {config.batch_size} must split evenly over {world} processes"
        )
    return config


def _split_rows(frames, config: VAETrainConfig, ds) -> tuple[np.ndarray, np.ndarray]:
    """(training rows, sorted validation rows): the seeded episode split, then the pairs."""
    train_eps, val_eps = split_episodes(frames.episode_index, config.val_fraction, config.seed)
    train_rows = pair_rows(frames, train_eps)
    short = np.setdiff1d(train_eps, frames.episode_index[train_rows])
    if len(short):
        warnings.warn(f"skipping {len(short)} episodes with fewer than 2 frames", stacklevel=3)
    if len(train_rows) == 0:
        raise CcrigError(f"{ds}: no training episode has 2 or more frames; a pair needs s0 and s_t")
    check_batch_size(config.batch_size, len(train_rows), "training frames")
    val_rows = np.random.default_rng(config.seed).permutation(pair_rows(frames, val_eps))
    return train_rows, np.sort(val_rows[: config.val_pairs])


@dataclasses.dataclass(eq=False)
class Evaluator:
    """Validation loss and figures on fixed pairs, with its own RNG (never the training one)."""

    model: CCVAE | VAE
    frames: Frames
    rows: np.ndarray
    config: VAETrainConfig
    device: torch.device
    run_dir: Path

    def __post_init__(self) -> None:
        self.episodes = EpisodeOrder.of(self.frames) if self.config.temporal_weight else None

    def _images(self, rows: np.ndarray) -> torch.Tensor:
        return to_tensor(self.frames.images[rows], self.device)

    @torch.no_grad()
    def __call__(self, step: int) -> dict[str, float]:
        cfg = self.config
        gen = torch.Generator(self.device).manual_seed(cfg.seed + 1)
        rng = np.random.default_rng(cfg.seed + 1)
        self.model.eval()
        sums: dict[str, float] = {}
        for i in range(0, len(self.rows), 256):
            rows = self.rows[i : i + 256]
            s_t, s0 = self._images(rows), self._images(self.frames.first_frame[rows])
            others = None
            if self.episodes is not None:
                others = episode_others(self.frames, rows, self.episodes, rng, self.device)
            out = self.model(s_t, s0, generator=gen, others=others)
            weights = (beta_at(cfg, step), cfg.context_weight, cfg.temporal_weight)
            for k, v in vae_loss(out, s_t, s0, *weights).items():
                sums[k] = sums.get(k, 0.0) + v.item() * len(rows)
        self._figures(gen)
        self.model.train()
        return {k: v / len(self.rows) for k, v in sums.items()}

    def _figures(self, gen: torch.Generator) -> None:
        model, first_frame = self.model, self.frames.first_frame
        mid = self.rows[np.linspace(0, len(self.rows) - 1, 8).astype(int)]
        s_t, s0 = self._images(mid), self._images(first_frame[mid])

        def noise(n: int) -> torch.Tensor:
            return torch.randn(n, model.z_dim, device=self.device, generator=gen)

        if isinstance(model, CCVAE):
            z_c = model.encode_context(s0)
            mu, _ = model.encode(s_t, z_c)
            recons = [s_t, model.decode(mu, z_c), s0, model.context_decoder(z_c)]
            # samples on the context of each of up to 8 validation episodes
            _, first = np.unique(self.frames.episode_index[self.rows], return_index=True)
            contexts = self._images(first_frame[self.rows[first[:8]]])
            z_c = model.encode_context(contexts)
            samples = [contexts] + [model.decode(noise(len(contexts)), z_c) for _ in range(6)]
        else:
            mu, _ = model.encode(s_t)
            recons = [s_t, model.decode(mu)]
            samples = [model.decode(noise(8)) for _ in range(6)]
        figures = self.run_dir / "figures"
        write_png(figures / "reconstructions.png", image_grid([to_uint8(x) for x in recons]))
        write_png(figures / "samples.png", image_grid([to_uint8(x) for x in samples]))


def _shared_frames(
    config: VAETrainConfig, ds: Dataset, group: ProcessGroup, progress: bool
) -> Frames:
    """The dataset's frames at the model's size: in a process group rank 0 decodes the frame cache
    first, and the others then read it."""
    if not group.main:
        group.barrier()
    cache_dir = Path(config.cache_dir) if config.cache_dir else None
    frames = load_frames(ds, config.image_key, config.image_size, cache_dir, progress=progress)
    if group.main:
        group.barrier()
    return frames


@dataclasses.dataclass(eq=False)
class Checkpoints:
    """The model, optimizer and both generators (numpy's for batches, torch's for noise, dropout
    and jitter; CUDA's on a GPU) saved and restored together, so `--resume` equals an
    uninterrupted run."""

    run_dir: Path
    model: nn.Module
    opt: torch.optim.Optimizer
    rng: np.random.Generator
    device: torch.device

    def restore(self) -> int:
        """The step of the newest checkpoint, restored into the run; 0 when there is none."""
        if latest_step(self.run_dir) is None:
            return 0
        state = load_checkpoint(
            self.run_dir, {"model": self.model}, {"opt": self.opt}, self.rng, device=self.device
        )
        if self.device.type == "cuda" and state.get("cuda_rng"):
            torch.cuda.set_rng_state(torch.tensor(state["cuda_rng"], dtype=torch.uint8))
        return state["step"]

    def save(self, step: int) -> None:
        extra = {}
        if self.device.type == "cuda":
            extra["cuda_rng"] = torch.cuda.get_rng_state().tolist()
        modules, optimizers = {"model": self.model}, {"opt": self.opt}
        save_checkpoint(self.run_dir, step, modules, optimizers, extra=extra, rng=self.rng)


@dataclasses.dataclass(eq=False)
class VAEUpdate:
    """One training step: a batch of (s_t, s0) pairs (with two more frames of each s_t's episode
    under --temporal-weight; colour-jittered alike with --color-jitter), `vae_loss` at the step's
    beta, one Adam update. A non-finite loss stops the run before the update, with the same
    verdict in every process of a group."""

    model: nn.Module  # the module to call: DDP-wrapped in a process group (`group.prepare`)
    opt: torch.optim.Optimizer
    kind: str  # the model's: ccvae or vae
    frames: Frames
    rows: np.ndarray  # the training pairs' rows
    rng: np.random.Generator
    config: VAETrainConfig
    device: torch.device
    group: ProcessGroup
    run_dir: Path

    def __post_init__(self) -> None:
        jitter = self.config.color_jitter  # brightness, contrast, saturation, hue
        self.jitter = None
        if any(jitter):  # torchvision's import pulls in torch's compiler: only when jittering
            from torchvision.transforms import v2

            self.jitter = v2.ColorJitter(*jitter)
        self.episodes = EpisodeOrder.of(self.frames) if self.config.temporal_weight else None

    def __call__(self, done: int) -> dict[str, torch.Tensor | float]:
        config = self.config
        s_t, s0, others = sample_batch(
            self.frames,
            self.rows,
            self.rng,
            config.batch_size,
            self.device,
            self.kind,
            self.group,
            self.episodes,
        )
        if self.jitter is not None:  # one draw of parameters per pair, shared by s_t and its s0
            images = [s_t, s0] if others is None else [s_t, s0, *others.chunk(2)]
            pairs = torch.stack([self.jitter(pair) for pair in torch.stack(images, dim=1)])
            s_t, s0 = pairs[:, 0], pairs[:, 1]
            others = None if others is None else torch.cat([pairs[:, 2], pairs[:, 3]])
        beta = beta_at(config, done - 1)
        out = self.model(s_t, s0, others=others)
        terms = vae_loss(out, s_t, s0, beta, config.context_weight, config.temporal_weight)
        self.opt.zero_grad(set_to_none=True)
        terms["loss"].backward()  # DDP all-reduces the gradients here
        terms = self.group.mean({k: v.detach() for k, v in terms.items()})
        loss = float(terms["loss"])  # every step, before the update: NaN never reaches the weights
        if not math.isfinite(loss):  # the same verdict in every process, worded by check_finite
            fix = "lower --lr or --beta-end and --resume or --overwrite"
            check_finite({"loss": loss}, f"at step {done - 1}", latest_step(self.run_dir), fix)
        for param_group in self.opt.param_groups:
            param_group["lr"] = lr_at(config, done - 1)
        self.opt.step()
        return {**terms, "beta": beta, "lr": self.opt.param_groups[0]["lr"]}


def train_vae(
    config: VAETrainConfig, resume: bool = False, overwrite: bool = False, progress: bool = False
) -> Path:
    """Train and return the run directory (config.json, checkpoints/, tb/, figures/)."""
    group, device = process_group(config.device)  # one process, or one of a launcher's
    run_dir = Path(config.out)
    ds = Dataset.open(config.dataset)  # fail on a bad dataset before touching the run dir
    resuming = group.share(_open_run_dir(config, resume, overwrite, ds) if group.main else None)
    config = _run_config(config, ds, resuming, group.world)
    frames = _shared_frames(config, ds, group, progress)
    config = dataclasses.replace(config, image_key=frames.image_key)

    seed_everything(config.seed)
    model = make_model(config).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    rng = np.random.default_rng(config.seed)
    train_rows, val_rows = _split_rows(frames, config, ds)
    if group.main:
        save_config(config, run_dir)
        record_run_dataset(run_dir, ds)
    evaluator = (
        Evaluator(model, frames, val_rows, config, device, run_dir) if len(val_rows) else None
    )
    checkpoints = Checkpoints(run_dir, model, opt, rng, device)
    start = checkpoints.restore() if resuming else 0
    if group.rank:  # the other processes' noise and dropout must differ from rank 0's
        torch.manual_seed(hash((config.seed, group.rank, start)) % 2**63)
    train_model, train_opt = group.prepare(model, opt)
    update = VAEUpdate(
        train_model, train_opt, model.kind, frames, train_rows, rng, config, device, group, run_dir
    )
    loop = TrainingLoop(
        run_dir,
        config,
        config.steps,
        start,
        Cadence(config.log_every, config.save_every, config.eval_every, eval_at_end=True),
        unit="step",
        desc=config.model,
        progress=progress,
        writes=group.main,
    )
    threads = torch.get_num_threads()
    if config.threads > 0:  # on a busy CPU, 1 thread can be several times faster than 2
        torch.set_num_threads(config.threads)
    try:
        loop.fit(update, save=checkpoints.save, evaluate=evaluator, postfix=("loss",))
    finally:
        torch.set_num_threads(threads)
    return run_dir
