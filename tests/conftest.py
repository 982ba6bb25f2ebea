"""Shared fixtures: small real datasets written by the real collector (real MuJoCo, real LeRobot)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from typer.testing import CliRunner

os.environ.setdefault("MUJOCO_GL", "egl")


def ccrig_cli(*args: str | Path) -> subprocess.CompletedProcess:
    """`ccrig ARGS` run in this process, through the same typer app as the console script: the
    same exit code, stdout and stderr, without a fresh interpreter's 3-5 s of imports. Tests
    that need a process of their own (kill -9, signals, a lock another process holds) start one."""
    from cli.main import app  # importing cli.main registers every command

    args = [str(a) for a in args]
    result = CliRunner().invoke(app, args, catch_exceptions=False)
    return subprocess.CompletedProcess(
        ["ccrig", *args], result.exit_code, result.stdout, result.stderr
    )


def processes_marked(token: str) -> list[int]:
    """The live processes started with CCRIG_TEST_MARK=`token` in their environment (children
    inherit it, orphans too): what a test's command left running."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            if (
                proc.name.isdigit()
                and f"CCRIG_TEST_MARK={token}".encode() in (proc / "environ").read_bytes()
            ):
                found.append(int(proc.name))
        except OSError:  # gone, or not ours
            pass
    return found


def wait_until_gone(token: str, seconds: float) -> list[int]:
    """Wait up to `seconds` for the processes marked `token` to exit; those still alive."""
    import time

    deadline = time.monotonic() + seconds
    while processes_marked(token) and time.monotonic() < deadline:
        time.sleep(0.02)
    return processes_marked(token)


def collect_small(out: Path, env: str, episodes: int, horizon: int, seed: int = 0, **kw) -> Path:
    from ccrig_data.collect import collect
    from ccrig_data.config import CollectConfig

    config = CollectConfig(
        env=env, episodes=episodes, horizon=horizon, out=str(out), seed=seed, workers=1, **kw
    )
    return collect(config, progress=False)


def train_tiny_ccvae(data: Path, root: Path) -> Path:
    """A real CC-VAE run trained for a few steps: enough to give each episode its z_c."""
    from ccrig_train.configs import VAETrainConfig
    from ccrig_train.vae_train import train_vae

    config = VAETrainConfig(
        dataset=str(data),
        out=str(root / "ccvae"),
        model="ccvae",
        steps=10,
        batch_size=16,
        eval_every=10,
        save_every=10,
        log_every=10,
        cache_dir=str(root / "cache"),
    )
    return train_vae(config, progress=False)


@pytest.fixture(scope="session")
def nav2d_dataset(tmp_path_factory) -> Path:
    """24 nav2d episodes of 10 frames."""
    return collect_small(tmp_path_factory.mktemp("data") / "nav2d", "nav2d", 24, 10)


@pytest.fixture(scope="session")
def pusher_dataset(tmp_path_factory) -> Path:
    """12 pusher episodes of 10 frames."""
    return collect_small(tmp_path_factory.mktemp("data") / "pusher", "pusher", 12, 10)


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small matmuls on a shared CPU: one thread is faster and avoids OpenMP stalls."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
