"""`ccrig reproduce` (does CC-RIG beat RIG here?) and `ccrig demo` (the whole pipeline, small)."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.app import command


def _names(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


@command()
def reproduce(
    out: Path = typer.Option(Path("results"), help="tables and figures land in OUT/<env>/"),
    env: str = typer.Option("nav2d,pusher", help="comma-separated envs"),
    scale: str = typer.Option(
        "small",
        help="demo, small, medium (small, 3x VAE steps), cpu (the paper's effect on this 2-core "
        "machine, hours; docs/reproduction.md) or paper (GPU)",
    ),
    methods: str = typer.Option("ccrig,rig,oracle"),
    seeds: str = typer.Option("", help="comma-separated seeds (default: the scale's)"),
    finetune: bool = typer.Option(True, help="also finetune online (scale's episode count)"),
    work: Path = typer.Option(None, help="where datasets and runs go (default OUT/<env>/work)"),
    device: str = typer.Option("auto"),
    threads: int = typer.Option(0, help="torch CPU threads (0: torch's default)"),
    jobs: int = typer.Option(1, help="runs at once, each its own process (use --threads 1)"),
) -> None:
    """Collect, train CC-VAE/VAE, offline-rl for every method and seed, eval: tables + figures."""
    from ccrig_train.reproduce import ReproduceConfig
    from ccrig_train.reproduce import reproduce as run

    config = ReproduceConfig(
        out=str(out),
        envs=_names(env),
        scale=scale,
        methods=_names(methods),
        seeds=tuple(int(s) for s in _names(seeds)) or None,
        finetune=finetune,
        device=device,
        threads=threads,
        work=str(work) if work else None,
        jobs=jobs,
    )
    typer.echo(f"results in {run(config)}")


@command()
def demo(
    out: Path = typer.Option(Path("demo"), help="datasets, runs, tables and figures"),
    env: str = typer.Option("nav2d", help="nav2d (fastest) or pusher"),
    device: str = typer.Option("auto"),
) -> None:
    """The main job on a small default: collect -> train-vae -> offline-rl -> eval, all methods."""
    from ccrig_train.reproduce import ReproduceConfig
    from ccrig_train.reproduce import reproduce as run

    results = run(ReproduceConfig(out=str(out), envs=(env,), scale="demo", device=device))
    figures = results / env
    typer.echo(f"figures: {figures / 'samples.png'}, {figures / 'curves.png'}")
    typer.echo(f"table:   {figures / 'table.md'}; runs and dataset under {figures / 'work'}")
