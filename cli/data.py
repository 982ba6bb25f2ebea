"""`ccrig collect`, `ccrig merge` and `ccrig info` (heavy imports stay inside the commands)."""

from __future__ import annotations

import json

import typer

from ccrig_data.config import CollectConfig
from cli.app import command
from cli.options import config_command


@config_command("collect", CollectConfig)
def collect(
    config: CollectConfig,
    resume: bool = typer.Option(False, help="continue an interrupted collection up to --episodes"),
    overwrite: bool = typer.Option(False, help="replace an existing dataset at --out"),
    quiet: bool = typer.Option(False, help="no progress bar"),
) -> None:
    """Collect random-interaction episodes into a LeRobot v3 dataset."""
    # the stage loads here, not at `ccrig --help` (torch, lerobot: seconds)
    from ccrig_data.collect import collect as run_collect
    from ccrig_data.info import dataset_summary

    root = run_collect(config, resume=resume, overwrite=overwrite, progress=not quiet)
    summary = dataset_summary(root)
    typer.echo(f"{root}: {summary['episodes']} episodes, {summary['frames']} frames")


@command()
def merge(
    out: str = typer.Argument(..., help="the merged dataset to write"),
    datasets: list[str] = typer.Argument(..., help="shards (any order) or compatible datasets"),
    overwrite: bool = typer.Option(False, help="replace an existing dataset at OUT"),
) -> None:
    """Merge shards of one collection (or compatible LeRobot v3 datasets) into one dataset."""
    # the stage loads here, not at `ccrig --help` (torch, lerobot: seconds)
    from ccrig_data.info import dataset_summary
    from ccrig_data.merge import merge as run_merge

    root = run_merge(out, datasets, overwrite=overwrite)
    summary = dataset_summary(root)
    typer.echo(f"{root}: {summary['episodes']} episodes, {summary['frames']} frames")


@command()
def info(
    dataset: str = typer.Argument(..., help="dataset directory or repo id"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
) -> None:
    """Summarise any LeRobot v3 dataset: episodes, features, tasks, contexts, size."""
    # the stage loads here, not at `ccrig --help` (torch, lerobot: seconds)
    from ccrig_data.info import dataset_summary, format_summary

    summary = dataset_summary(dataset)
    typer.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))
