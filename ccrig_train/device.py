"""Device choice and seeding, shared by every training stage."""

from __future__ import annotations

import random

import numpy as np
import torch

from ccrig_data.errors import CcrigError


def resolve_device(name: str) -> torch.device:
    """`auto` picks CUDA when available; asking for CUDA without one is a user error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise CcrigError(
            "--device cuda was asked for but no CUDA device is available; use --device cpu"
        )
    if name != "cpu" and not name.startswith("cuda"):
        raise CcrigError(f"unknown device {name!r}; use auto, cpu or cuda")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
