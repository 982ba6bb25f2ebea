"""`ccrig train-vae` and `ccrig vae-report` (torch stays inside the commands: fast CLI start)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from cli.app import command


@command("train-vae")
def train_vae(
    dataset: str = typer.Option(..., help="dataset directory or repo id (LeRobot v3.0)"),
    model: str = typer.Option("ccvae", help="ccvae (CC-RIG) or vae (RIG baseline)"),
    out: Path = typer.Option(..., help="run directory to write"),
    steps: int = typer.Option(10_000, help="gradient steps"),
    batch_size: int = typer.Option(128),
    seed: int = typer.Option(0),
    device: str = typer.Option("auto", help="auto, cpu or cuda"),
    image_key: str = typer.Option(None, help="image/video feature (default: the only one)"),
    image_size: int = typer.Option(48, help="model input size (48, 64, 84, ...)"),
    z_dim: int = typer.Option(None, help="z_t size (VAE: latent size); default per env"),
    context_dim: int = typer.Option(None, help="z_c size; default 4"),
    beta_start: float = typer.Option(1e-5, help="KL weight at step 0 (authors: 1)"),
    beta_end: float = typer.Option(1e-5, help="KL weight at --beta-steps (authors: 50)"),
    beta_steps: int = typer.Option(None, help="steps of the linear beta ramp (default: --steps)"),
    context_weight: float = typer.Option(1.0, help="weight w of log p(s0 | z_c)"),
    lr: float = typer.Option(None, help="Adam learning rate (default per env)"),
    weight_decay: float = typer.Option(None, help="Adam weight decay (default per env)"),
    color_jitter: str = typer.Option(
        "0,0,0,0", help="brightness,contrast,saturation,hue jitter, same for s_t and its s0"
    ),
    eval_every: int = typer.Option(1000, help="validation loss and figures every N steps"),
    save_every: int = typer.Option(1000, help="checkpoint every N steps"),
    threads: int = typer.Option(
        0, help="torch CPU threads (0: torch's default; 1 is often faster on a busy machine)"
    ),
    resume: bool = typer.Option(False, help="continue from RUN_DIR/checkpoints/last"),
    overwrite: bool = typer.Option(False, help="delete a non-empty RUN_DIR first"),
    quiet: bool = typer.Option(False, help="no progress bar"),
) -> None:
    """Train a CC-VAE or VAE on (s0, s_t) pairs of a dataset's episodes."""
    from ccrig_data.errors import CcrigError
    from ccrig_train.vae_train import VAETrainConfig
    from ccrig_train.vae_train import train_vae as run_train

    try:
        jitter = [float(v) for v in color_jitter.split(",")]
    except ValueError:
        jitter = []
    if len(jitter) != 4:
        raise CcrigError(f"--color-jitter takes four numbers b,c,s,h; got {color_jitter!r}")
    config = VAETrainConfig(
        dataset=dataset,
        model=model,
        out=str(out),
        steps=steps,
        batch_size=batch_size,
        seed=seed,
        device=device,
        image_key=image_key,
        image_size=image_size,
        z_dim=z_dim,
        context_dim=context_dim,
        beta_start=beta_start,
        beta_end=beta_end,
        beta_steps=beta_steps,
        context_weight=context_weight,
        lr=lr,
        weight_decay=weight_decay,
        color_jitter=jitter,
        eval_every=eval_every,
        save_every=save_every,
        threads=threads,
    )
    run_dir = run_train(config, resume=resume, overwrite=overwrite, progress=not quiet)
    typer.echo(f"{run_dir}: trained {steps} steps; figures in {run_dir / 'figures'}")


@command("vae-report")
def vae_report(
    run_dir: Path = typer.Argument(..., help="a `ccrig train-vae` run directory"),
    dataset: str = typer.Option(..., help="dataset to probe (held-out episodes are scored)"),
    device: str = typer.Option("auto"),
    as_json: bool = typer.Option(False, "--json", help="print JSON instead of the table"),
) -> None:
    """Linear probes of context and positions from z_t / z_c, and sample colour fidelity."""
    from ccrig_train.vae_report import format_report
    from ccrig_train.vae_report import vae_report as run_report

    report = run_report(run_dir, dataset, device=device)
    typer.echo(json.dumps(report, indent=2) if as_json else format_report(report))
