"""Context-conditioned VAE (paper section "Context-Conditioned VAEs"; the authors' DeltaCVAE).

e0(s0) -> z_c = BN(Linear(dropout(features))) is deterministic; q(z_t | s_t, s0) reads
[e(s_t), z_c]; the decoder sees [z_t, z_c] and the context decoder d0 sees z_c alone, so
everything constant within an episode can flow through z_c without a KL cost.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from ccrig_train.configs import CONV_CHANNELS, ENCODER_HIDDEN
from ccrig_train.models.blocks import ConvDecoder, ConvEncoder, reparameterize


class CCVAE(nn.Module):
    kind = "ccvae"

    def __init__(
        self,
        image_size: int,
        z_dim: int,
        context_dim: int,
        channels: Sequence[int] = CONV_CHANNELS,
        hidden: Sequence[int] = ENCODER_HIDDEN,
        context_dropout: float = 0.1,
    ) -> None:
        super().__init__()
        self.z_dim, self.context_dim = z_dim, context_dim
        self.encoder = ConvEncoder(image_size, channels, hidden)
        self.context_encoder = ConvEncoder(image_size, channels, hidden)
        feat = self.encoder.out_dim
        self.context_head = nn.Sequential(
            nn.Dropout(context_dropout), nn.Linear(feat, context_dim), nn.BatchNorm1d(context_dim)
        )
        self.fc_mu = nn.Linear(feat + context_dim, z_dim)
        self.fc_logvar = nn.Linear(feat + context_dim, z_dim)
        shape = (self.encoder.spatial, channels[-1], hidden[::-1])  # mirrors the encoder
        self.decoder = ConvDecoder(image_size, z_dim + context_dim, *shape)
        self.context_decoder = ConvDecoder(image_size, context_dim, *shape)

    def encode_context(self, s0: torch.Tensor) -> torch.Tensor:
        return self.context_head(self.context_encoder(s0))

    def encode(self, s_t: torch.Tensor, z_c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = torch.cat([self.encoder(s_t), z_c], dim=1)
        return self.fc_mu(h), self.fc_logvar(h)

    def decode(self, z_t: torch.Tensor, z_c: torch.Tensor) -> torch.Tensor:
        return self.decoder(torch.cat([z_t, z_c], dim=1))

    def forward(
        self,
        s_t: torch.Tensor,
        s0: torch.Tensor,
        generator: torch.Generator | None = None,
        others: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """`others`: k more frames of each s_t's episode, as k blocks of the batch; their z_t means
        come back as `mu_others`, encoded with s_t (one set of batch-norm statistics), not decoded."""
        z_c = self.encode_context(s0)
        out = {}
        if others is None:
            mu, logvar = self.encode(s_t, z_c)
        else:
            blocks = 1 + len(others) // len(s_t)
            mu, logvar = self.encode(torch.cat([s_t, others]), z_c.repeat(blocks, 1))
            mu, out["mu_others"], logvar = mu[: len(s_t)], mu[len(s_t) :], logvar[: len(s_t)]
        z_t = reparameterize(mu, logvar, generator)
        return {
            "recon": self.decode(z_t, z_c),
            "recon_context": self.context_decoder(z_c),
            "mu": mu,
            "logvar": logvar,
            "z_c": z_c,
            **out,
        }
