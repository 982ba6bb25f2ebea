"""`ccrig train-vae` and `ccrig vae-report` (torch stays inside the commands: fast CLI start)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ccrig_train.configs import VAETrainConfig
from cli.app import DEVICE_HELP, command
from cli.options import config_command


@config_command("train-vae", VAETrainConfig)
def train_vae(
    config: VAETrainConfig,
    resume: bool = typer.Option(False, help="continue from RUN_DIR/checkpoints/last"),
    overwrite: bool = typer.Option(False, help="replace an existing VAE run at --out"),
    quiet: bool = typer.Option(False, help="no progress bar"),
) -> None:
    """Train a CC-VAE or VAE on (s0, s_t) pairs of a dataset's episodes."""
    # the stage loads here, not at `ccrig --help` (torch, lerobot: seconds)
    from ccrig_train.vae_train import train_vae as run_train

    run_dir = run_train(config, resume=resume, overwrite=overwrite, progress=not quiet)
    typer.echo(f"{run_dir}: trained {config.steps} steps; figures in {run_dir / 'figures'}")


@command("vae-report")
def vae_report(
    run_dir: Path = typer.Argument(..., help="a `ccrig train-vae` run directory"),
    dataset: str = typer.Option(..., help="dataset to probe (held-out episodes are scored)"),
    device: str = typer.Option("auto", help=DEVICE_HELP),
    as_json: bool = typer.Option(False, "--json", help="print JSON instead of the table"),
) -> None:
    """Linear probes of context and positions from z_t / z_c, and sample colour fidelity."""
    # the stage loads here, not at `ccrig --help` (torch, lerobot: seconds)
    from ccrig_train.vae_report import format_report
    from ccrig_train.vae_report import vae_report as run_report

    report = run_report(run_dir, dataset, device=device)
    typer.echo(json.dumps(report, indent=2) if as_json else format_report(report))
