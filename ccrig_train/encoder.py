"""`load_encoder(run_dir)`: a trained VAE run as a frozen image -> zbar function for RL and eval.

CC-VAE: zbar = [mu(s_t, s0), z_c(s0)]; VAE: zbar = mu(s_t). Images of any size are resized
with the same filter as the training frames (`ccrig_data.frames.resize_images`). The frozen
model has its batch norms folded into the layers before them (`fold_batch_norm`): the same
function to float rounding, and a rollout's one-image encodings ~2.5x faster on a CPU.
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from ccrig_data.errors import CcrigError
from ccrig_data.frames import resize_images
from ccrig_data.io import load_config
from ccrig_train.checkpoint import checkpoint_dir, latest_step, load_weights
from ccrig_train.configs import VAETrainConfig, resolved
from ccrig_train.device import resolve_device
from ccrig_train.models import CCVAE, VAE
from ccrig_train.vae_train import make_model, to_tensor, to_uint8

BATCH = 1024
Array = np.ndarray | torch.Tensor
# salts the weights' hash: latents cached or recorded under a fingerprint came from this function
ENCODING_VERSION = b"bn-folded"


class LatentEncoder(Protocol):
    """What the stages need of an encoder (`Encoder`, or a stand-in with the same surface): the
    latents of images (with their s0 for a CC-VAE), the context alone, and back to images."""

    kind: str  # "ccvae" or "vae" (configs.ENCODER_KIND)
    z_dim: int
    context_dim: int  # the trailing z_c entries of a latent; 0 for a plain VAE
    latent_dim: int
    image_size: int  # the size it encodes at (other sizes are resized)
    fingerprint: str  # of its weights: keys latent caches and finetune's records

    def context(self, context_images: Array) -> torch.Tensor: ...
    def encode(
        self, images: Array, context_images: Array | None = None, z_c: torch.Tensor | None = None
    ) -> torch.Tensor: ...
    def decode(self, zbar: Array) -> np.ndarray: ...


def fold_batch_norm[M: nn.Module](model: M) -> M:
    """An eval-mode copy of `model` with every BatchNorm that follows a conv, transposed conv or
    linear layer in an `nn.Sequential` folded into that layer (torch's own fusion utilities).
    At batch 1 the per-layer dispatch, not the arithmetic, is the cost: half the layers go."""
    model = copy.deepcopy(model).eval()
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        layers: list[nn.Module] = []
        for layer in seq:
            before = layers[-1] if layers else None
            if isinstance(layer, nn.BatchNorm2d) and isinstance(
                before, nn.Conv2d | nn.ConvTranspose2d
            ):
                transpose = isinstance(before, nn.ConvTranspose2d)
                layers[-1] = fuse_conv_bn_eval(before, layer, transpose=transpose)
            elif isinstance(layer, nn.BatchNorm1d) and isinstance(before, nn.Linear):
                layers[-1] = fuse_linear_bn_eval(before, layer)
            else:
                layers.append(layer)
        del seq[:]
        seq.extend(layers)
    return model


class Encoder:
    """Batched, no-grad, eval-mode encoding with a trained CC-VAE or VAE."""

    def __init__(
        self, model: CCVAE | VAE, config: VAETrainConfig, device: torch.device, fingerprint: str
    ) -> None:
        self.model = fold_batch_norm(model)
        self.config = config
        self.kind: str = config.model
        self.z_dim: int = resolved(config.z_dim, "z_dim")
        self.context_dim: int = resolved(config.context_dim, "context_dim")
        self.latent_dim: int = self.z_dim + self.context_dim
        self.image_size: int = config.image_size
        self.device, self.fingerprint = device, fingerprint

    def _prepare(self, images: Array) -> np.ndarray:
        images = images.cpu().numpy() if torch.is_tensor(images) else np.asarray(images)
        if images.ndim == 3:
            images = images[None]
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise CcrigError(
                f"encode expects uint8 (N, H, W, 3) images, got {images.dtype} {images.shape}"
            )
        return resize_images(images, self.image_size)

    def _batches(self, images: np.ndarray) -> Iterator[tuple[slice, torch.Tensor]]:
        """Each BATCH of `images` as a float tensor on the device, with its rows."""
        for i in range(0, len(images), BATCH):
            # np.array copies: memmaps are read-only
            yield slice(i, i + BATCH), to_tensor(np.array(images[i : i + BATCH]), self.device)

    @torch.inference_mode()
    def context(self, context_images: Array) -> torch.Tensor:
        """uint8 (N, H, W, 3) episode first frames -> z_c = e0(s0), float32 (N, context_dim):
        what a rollout computes once per episode and passes to every `encode` after it."""
        if not isinstance(self.model, CCVAE):
            raise CcrigError(f"a {self.kind} encoder has no context; only a CC-VAE does")
        s0 = self._prepare(context_images)
        out = [self.model.encode_context(s) for _, s in self._batches(s0)]
        return torch.cat(out) if out else torch.zeros(0, self.context_dim, device=self.device)

    @torch.inference_mode()
    def encode(
        self,
        images: Array,
        context_images: Array | None = None,
        z_c: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """uint8 (N, H, W, 3) -> float32 (N, latent_dim) on self.device; a CC-VAE needs each row's
        s0 as `context_images` or its `context(s0)` as `z_c` (one row is broadcast to all)."""
        images = self._prepare(images)
        if isinstance(self.model, CCVAE):
            if z_c is None:
                if context_images is None:
                    raise CcrigError(
                        "a CC-VAE encoder needs context_images (the episode's first frame)"
                    )
                z_c = self.context(context_images)
            z_c = z_c.to(self.device)
            if len(z_c) == 1 and len(images) > 1:
                z_c = z_c.expand(len(images), -1)
            if len(z_c) != len(images):
                raise CcrigError(f"{len(images)} images but {len(z_c)} context images")
            out = [
                torch.cat([self.model.encode(s_t, z_c[rows])[0], z_c[rows]], dim=1)
                for rows, s_t in self._batches(images)
            ]
        else:
            out = [self.model.encode(s_t)[0] for _, s_t in self._batches(images)]
        return torch.cat(out) if out else torch.zeros(0, self.latent_dim, device=self.device)

    @torch.no_grad()
    def decode(self, zbar: Array) -> np.ndarray:
        """(N, latent_dim) -> uint8 (N, S, S, 3) images (goal pictures, sample figures)."""
        zbar = torch.as_tensor(zbar, dtype=torch.float32, device=self.device)
        zbar = zbar.reshape(-1, self.latent_dim)
        if isinstance(self.model, CCVAE):
            return to_uint8(self.model.decode(zbar[:, : self.z_dim], zbar[:, self.z_dim :]))
        return to_uint8(self.model.decode(zbar))


def load_encoder(run_dir: str | Path, device: str = "auto") -> Encoder:
    """The newest checkpoint of a `ccrig train-vae` run, frozen for encoding."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise CcrigError(
            f"{run_dir} is not a VAE run (no config.json); run `ccrig train-vae` first"
        )
    step = latest_step(run_dir)
    if step is None:
        raise CcrigError(f"{run_dir} has no checkpoint yet; let `ccrig train-vae` save one first")
    config = load_config(VAETrainConfig, run_dir / "config.json")
    dev = resolve_device(device)
    model = make_model(config).to(dev)
    weights = checkpoint_dir(run_dir) / f"{step:08d}" / "model.safetensors"
    load_weights(weights, {"model": model}, dev)
    fingerprint = hashlib.sha256(ENCODING_VERSION + weights.read_bytes()).hexdigest()[:16]
    return Encoder(model, config, dev, fingerprint)
