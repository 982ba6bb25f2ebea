"""Plain conv VAE for the RIG baseline: the CC-VAE's encoder/decoder shapes, no context."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from ccrig_train.configs import CONV_CHANNELS, ENCODER_HIDDEN
from ccrig_train.models.blocks import ConvDecoder, ConvEncoder, reparameterize


class VAE(nn.Module):
    kind = "vae"
    context_dim = 0

    def __init__(
        self,
        image_size: int,
        z_dim: int,
        channels: Sequence[int] = CONV_CHANNELS,
        hidden: Sequence[int] = ENCODER_HIDDEN,
    ) -> None:
        super().__init__()
        self.z_dim = z_dim
        self.encoder = ConvEncoder(image_size, channels, hidden)
        self.fc_mu = nn.Linear(self.encoder.out_dim, z_dim)
        self.fc_logvar = nn.Linear(self.encoder.out_dim, z_dim)
        shape = (self.encoder.spatial, channels[-1], hidden[::-1])  # mirrors the encoder
        self.decoder = ConvDecoder(image_size, z_dim, *shape)

    def encode(self, s_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.encoder(s_t)
        return self.fc_mu(h), self.fc_logvar(h)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z)

    def forward(
        self,
        s_t: torch.Tensor,
        s0: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        others: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """With `others`, their means come back as `mu_others` (as the CC-VAE's forward does)."""
        out = {}
        if others is None:
            mu, logvar = self.encode(s_t)
        else:
            mu, logvar = self.encode(torch.cat([s_t, others]))
            mu, out["mu_others"], logvar = mu[: len(s_t)], mu[len(s_t) :], logvar[: len(s_t)]
        z = reparameterize(mu, logvar, generator)
        return {"recon": self.decode(z), "mu": mu, "logvar": logvar, **out}
