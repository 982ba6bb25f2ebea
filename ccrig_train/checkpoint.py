"""Checkpoints without pickle: tensors in safetensors, everything else in JSON.

Layout: `RUN_DIR/checkpoints/<step>/model.safetensors` (module weights, keys `<name>.<param>`),
`training_state.safetensors` (optimizer tensors, torch RNG state), `state.json` (step, optimizer
hyperparameters, numpy/python RNG states, the caller's extra) and `RUN_DIR/checkpoints/last`
(naming the newest complete step). A checkpoint is written to a temporary directory renamed into
place, and `last` is replaced atomically: a kill at any moment leaves the previous one loadable.
"""

from __future__ import annotations

import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ccrig_data.errors import CcrigError
from ccrig_data.io import read_json, write_atomic, write_json

KEEP = 3  # checkpoints kept per run, newest first


def checkpoint_dir(run_dir: Path) -> Path:
    return Path(run_dir) / "checkpoints"


def latest_step(run_dir: Path) -> int | None:
    """The newest complete checkpoint's step, or None when there is none."""
    last = checkpoint_dir(run_dir) / "last"
    if not last.is_file():
        return None
    step = int(last.read_text().strip())
    return step if (checkpoint_dir(run_dir) / f"{step:08d}" / "state.json").is_file() else None


def _flatten_optimizer(name: str, opt: torch.optim.Optimizer, tensors: dict) -> dict:
    """The optimizer's state without its tensors, which go into `tensors` as `name.pid.key`."""
    state = opt.state_dict()
    plain = {"param_groups": state["param_groups"], "state": {}}
    for pid, entries in state["state"].items():
        plain["state"][str(pid)] = {k: v for k, v in entries.items() if not torch.is_tensor(v)}
        for key, value in entries.items():
            if torch.is_tensor(value):
                tensors[f"{name}.{pid}.{key}"] = value.detach().cpu().contiguous()
    return plain


def _unflatten_optimizer(name: str, tensors: dict, plain: dict) -> dict:
    state: dict[int, dict] = {int(pid): dict(entries) for pid, entries in plain["state"].items()}
    for key, value in tensors.items():
        if key.startswith(f"{name}."):
            pid, entry = key.removeprefix(f"{name}.").split(".", 1)
            state.setdefault(int(pid), {})[entry] = value
    return {"state": state, "param_groups": plain["param_groups"]}


def save_checkpoint(
    run_dir: Path,
    step: int,
    modules: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    extra: dict[str, Any],
    rng: np.random.Generator | None = None,
) -> Path:
    """Write checkpoint `step` atomically, point `last` at it, keep the newest `KEEP`."""
    root = checkpoint_dir(run_dir)
    final = root / f"{step:08d}"
    tmp = root / f".tmp-{step:08d}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    weights = {
        f"{name}.{key}": value.detach().cpu().contiguous()
        for name, module in modules.items()
        for key, value in module.state_dict().items()
    }
    save_file(weights, str(tmp / "model.safetensors"))
    opt_tensors: dict[str, torch.Tensor] = {"torch_rng": torch.get_rng_state()}
    plain = {name: _flatten_optimizer(name, opt, opt_tensors) for name, opt in optimizers.items()}
    save_file(opt_tensors, str(tmp / "training_state.safetensors"))
    state = {
        "step": step,
        "optimizers": plain,
        "python_rng": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "numpy_rng": rng.bit_generator.state if rng is not None else None,
        "extra": extra,
    }
    write_json(tmp / "state.json", state)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    write_atomic(root / "last", f"{step}\n".encode())
    steps = sorted(int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit())
    for old in steps[:-KEEP]:
        shutil.rmtree(root / f"{old:08d}", ignore_errors=True)
    return final


def load_weights(
    path: Path, modules: dict[str, torch.nn.Module], device: torch.device | str = "cpu"
) -> None:
    """Load `<name>.<param>` tensors from a safetensors file into the named modules."""
    weights = load_file(str(path), device=str(device))
    for name, module in modules.items():
        n = len(name) + 1
        module.load_state_dict({k[n:]: v for k, v in weights.items() if k.startswith(f"{name}.")})


def load_checkpoint(
    run_dir: Path,
    modules: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    rng: np.random.Generator | None = None,
    step: int | None = None,
    device: torch.device | str = "cpu",
) -> dict[str, Any]:
    """Restore modules, optimizers and RNG states; returns `{"step": ..., **extra}`."""
    root = checkpoint_dir(run_dir)
    step = latest_step(run_dir) if step is None else step
    if step is None:
        raise CcrigError(f"no checkpoint in {root}; train first or drop --resume")
    ckpt = root / f"{step:08d}"
    load_weights(ckpt / "model.safetensors", modules, device)
    state = read_json(ckpt / "state.json")
    tensors = load_file(str(ckpt / "training_state.safetensors"))
    for name, opt in optimizers.items():
        opt.load_state_dict(_unflatten_optimizer(name, tensors, state["optimizers"][name]))
    torch.set_rng_state(tensors["torch_rng"])
    version, internal, gauss = state["python_rng"]
    random.setstate((version, tuple(internal), gauss))
    if rng is not None and state["numpy_rng"] is not None:
        rng.bit_generator.state = state["numpy_rng"]
    return {"step": state["step"], **state["extra"]}
