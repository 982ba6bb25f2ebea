"""Training in several processes through Hugging Face Accelerate (LeRobot's own multi-GPU choice).

Under a launcher (`accelerate launch --multi_gpu ...` on GPUs, `torchrun` for CPU processes)
every process runs the same stage, draws the same batch rows from the same seeded generator and
trains on its own slice of them; DDP all-reduces the gradients, so an update equals the
one-process update on the whole batch (up to batch norm, whose statistics stay per process).
Logged scalars are averaged over the processes, so all make the same decisions (a non-finite loss
stops every one). Only rank 0 writes. Without a launcher this is one process and nothing changes.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ccrig_data.errors import CcrigError
from ccrig_train.device import resolve_device


@dataclass
class ProcessGroup:
    """This process's place among those a launcher started (alone: rank 0 of 1)."""

    rank: int = 0
    world: int = 1
    accelerator: Any = None

    @property
    def main(self) -> bool:
        return self.rank == 0

    def part(self, rows: np.ndarray) -> np.ndarray:
        """This process's slice of a batch every process drew alike."""
        return rows[self.rank :: self.world]

    def prepare(self, model: torch.nn.Module, opt: torch.optim.Optimizer) -> tuple[Any, Any]:
        """(the module to call for training, the optimizer): DDP-wrapped when there are several."""
        return (model, opt) if self.accelerator is None else self.accelerator.prepare(model, opt)

    def mean(self, scalars: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Each scalar averaged over the processes (the same values in every process), in one
        all-reduce per call: this runs every step."""
        if self.accelerator is None:
            return dict(scalars)
        stacked = torch.stack([v.detach() for v in scalars.values()])
        return dict(zip(scalars, self.accelerator.reduce(stacked, "mean").unbind(), strict=True))

    def share(self, value: Any) -> Any:
        """Rank 0's value, in every process."""
        if self.accelerator is None:
            return value
        from accelerate.utils import broadcast_object_list  # optional: the [scale] extra

        return broadcast_object_list([value])[0]

    def barrier(self) -> None:
        if self.accelerator is not None:
            self.accelerator.wait_for_everyone()


def process_group(device: str) -> tuple[ProcessGroup, torch.device]:
    """The process group a launcher set up (WORLD_SIZE > 1), and this process's device."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return ProcessGroup(), resolve_device(device)
    try:
        from accelerate import Accelerator  # optional: the [scale] extra
    except ImportError:
        raise CcrigError(
            "training in several processes needs Accelerate: pip install 'ccrig[scale]'"
        ) from None
    accelerator = Accelerator(cpu=device == "cpu")
    group = ProcessGroup(accelerator.process_index, accelerator.num_processes, accelerator)
    own: torch.device = accelerator.device  # "cpu:0" under a launcher; safetensors wants "cpu"
    return group, torch.device("cpu") if own.type == "cpu" else own
