"""`ccrig collect` and `ccrig info` (heavy imports stay inside the commands: fast CLI start)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from cli.app import command


@command()
def collect(
    env: str = typer.Option("pusher", help="pusher or nav2d"),
    episodes: int = typer.Option(100, help="total episodes in the dataset"),
    horizon: int = typer.Option(0, help="steps per episode (0: the env's default)"),
    out: Path = typer.Option(..., help="dataset directory to write"),
    seed: int = typer.Option(0),
    workers: int = typer.Option(0, help="env processes (0: one per core)"),
    image_size: int = typer.Option(48),
    resume: bool = typer.Option(False, help="continue an interrupted collection up to --episodes"),
    overwrite: bool = typer.Option(False, help="replace an existing dataset at --out"),
    quiet: bool = typer.Option(False, help="no progress bar"),
) -> None:
    """Collect random-interaction episodes into a LeRobot v3 dataset."""
    from ccrig_data.collect import CollectConfig
    from ccrig_data.collect import collect as run_collect

    config = CollectConfig(
        env=env,
        episodes=episodes,
        horizon=horizon or None,
        out=str(out),
        seed=seed,
        workers=workers,
        image_size=image_size,
    )
    root = run_collect(config, resume=resume, overwrite=overwrite, progress=not quiet)
    from ccrig_data.info import dataset_summary

    summary = dataset_summary(root)
    typer.echo(f"{root}: {summary['episodes']} episodes, {summary['frames']} frames")


@command()
def info(
    dataset: str = typer.Argument(..., help="dataset directory or repo id"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
) -> None:
    """Summarise any LeRobot v3 dataset: episodes, features, tasks, contexts, size."""
    from ccrig_data.info import dataset_summary, format_summary

    summary = dataset_summary(dataset)
    typer.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))
