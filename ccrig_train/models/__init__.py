"""The CC-VAE and the plain VAE (RIG baseline), built from the shared conv blocks."""

from ccrig_train.models.ccvae import CCVAE
from ccrig_train.models.vae import VAE

__all__ = ["CCVAE", "VAE", "build_model"]


def build_model(kind: str, image_size: int, z_dim: int, context_dim: int, **widths) -> CCVAE | VAE:
    """The model a run config names (`ccvae` or `vae`)."""
    if kind == "ccvae":
        return CCVAE(image_size, z_dim, context_dim, **widths)
    if kind == "vae":
        widths.pop("context_dropout", None)
        return VAE(image_size, z_dim, **widths)
    raise ValueError(f"unknown model kind {kind!r}")
