"""`ccrig reproduce` (does CC-RIG beat RIG here?) and `ccrig demo` (the whole pipeline, small);
the pipeline loads inside the commands: fast CLI start."""

from __future__ import annotations

from pathlib import Path
from typing import cast

import typer

from ccrig_train.configs import Device, ReproduceConfig
from cli.app import DEVICE_HELP, command
from cli.options import config_command


@config_command("reproduce", ReproduceConfig)
def reproduce(config: ReproduceConfig) -> None:
    """Collect, train CC-VAE/VAE, offline-rl and finetune every method and seed, eval: tables +
    figures. Every stage resumes: the same command again continues where it stopped."""
    # the stages load here, not at `ccrig --help` (torch, lerobot: seconds)
    from ccrig_train.reproduce import reproduce as run

    typer.echo(f"results in {run(config)}")


@command()
def demo(
    out: Path = typer.Option(Path("demo"), help="datasets, runs, tables and figures"),
    env: str = typer.Option("nav2d", help="nav2d (fastest) or pusher"),
    device: str = typer.Option("auto", help=DEVICE_HELP),
) -> None:
    """The main job on a small default: collect -> train-vae -> offline-rl -> eval, all methods."""
    # the stages load here, not at `ccrig --help` (torch, lerobot: seconds)
    from ccrig_train.reproduce import reproduce as run

    # both cores: the two VAEs, then the three methods, train side by side (one thread each)
    # --device stays free text (cuda:1 too), as before; resolve_device refuses a bad one
    config = ReproduceConfig(
        out=str(out), envs=(env,), scale="demo", device=cast(Device, device), jobs=2, threads=1
    )
    figures = run(config) / env
    typer.echo(f"figures: {figures / 'samples.png'}, {figures / 'curves.png'}")
    typer.echo(f"table:   {figures / 'table.md'}; runs and dataset under {figures / 'work'}")
