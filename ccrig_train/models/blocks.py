"""Conv encoder and deconv decoder shared by the CC-VAE and the VAE (the authors' shapes).

Encoder: convs (kernels 5,3,3; channels 16,32,64; strides 3,2,2; no padding) then FC
500-300-150, batch norm + ReLU throughout. Decoder: FC 150-300-500 -> 64 x s x s (s = the
encoder's final spatial size) -> deconvs (kernel 3, stride 2) to 32 and 16 channels -> output
deconv (stride 3) to 3 x S x S, sigmoid. At 48 px this is exactly the original network
(3x3x64 = 576 features, output kernel 6); for other sizes the flattened size comes from a dummy
forward and the output kernel is chosen so the decoder lands exactly on S (64 px: kernel 10).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

CONV_KERNELS = (5, 3, 3)
CONV_STRIDES = (3, 2, 2)
DECONV_CHANNELS = (32, 16)
DECONV_KERNEL, DECONV_STRIDE, OUT_STRIDE = 3, 2, 3


def mlp(sizes: Sequence[int]) -> nn.Sequential:
    """Linear + BatchNorm + ReLU for each consecutive pair of sizes."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.BatchNorm1d(b), nn.ReLU()]
    return nn.Sequential(*layers)


class ConvEncoder(nn.Module):
    """Image (B, 3, S, S) in [0, 1] -> features (B, hidden[-1])."""

    def __init__(self, image_size: int, channels: Sequence[int], hidden: Sequence[int]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        ins = (3, *channels[:-1])
        for c_in, c, k, s in zip(ins, channels, CONV_KERNELS, CONV_STRIDES, strict=True):
            layers += [nn.Conv2d(c_in, c, k, s), nn.BatchNorm2d(c), nn.ReLU()]
        self.conv = nn.Sequential(*layers)
        with torch.no_grad():
            out = self.conv.eval()(torch.zeros(1, 3, image_size, image_size))
        self.conv.train()
        self.spatial = out.shape[-1]
        self.fc = mlp([out.numel(), *hidden])
        self.out_dim = hidden[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.conv(x).flatten(1))


class ConvDecoder(nn.Module):
    """Latent (B, in_dim) -> image (B, 3, S, S) in [0, 1]."""

    def __init__(
        self, image_size: int, in_dim: int, spatial: int, top_channels: int, hidden: Sequence[int]
    ) -> None:
        super().__init__()
        self.top_shape = (top_channels, spatial, spatial)
        self.fc = nn.Sequential(
            mlp([in_dim, *hidden]),
            nn.Linear(hidden[-1], top_channels * spatial * spatial),
            nn.ReLU(),
        )
        layers: list[nn.Module] = []
        c_in, size = top_channels, spatial
        for c in DECONV_CHANNELS:
            deconv = nn.ConvTranspose2d(c_in, c, DECONV_KERNEL, DECONV_STRIDE)
            layers += [deconv, nn.BatchNorm2d(c), nn.ReLU()]
            c_in, size = c, (size - 1) * DECONV_STRIDE + DECONV_KERNEL
        out_kernel = image_size - (size - 1) * OUT_STRIDE
        if out_kernel < OUT_STRIDE:
            raise ValueError(f"image size {image_size} is too small for this decoder")
        layers += [nn.ConvTranspose2d(c_in, 3, out_kernel, OUT_STRIDE), nn.Sigmoid()]
        self.deconv = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.deconv(self.fc(z).view(-1, *self.top_shape))


def reparameterize(
    mu: torch.Tensor, logvar: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """z = mu + sigma * eps; pass a generator to keep evaluation off the training RNG."""
    eps = torch.randn(mu.shape, device=mu.device, dtype=mu.dtype, generator=generator)
    return mu + torch.exp(0.5 * logvar) * eps
