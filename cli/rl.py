"""`ccrig offline-rl`, `ccrig eval` and `ccrig finetune` (heavy imports stay inside the commands: fast CLI start)."""

from __future__ import annotations

import json

import typer

from ccrig_train.configs import EvalConfig, FinetuneConfig, OfflineRLConfig
from cli.options import config_command


@config_command("offline-rl", OfflineRLConfig)
def offline_rl(
    config: OfflineRLConfig,
    resume: bool = typer.Option(False, help="continue from the run's last checkpoint"),
    overwrite: bool = typer.Option(False, help="replace an existing RL run at --out"),
    quiet: bool = typer.Option(False, help="no progress bar"),
) -> None:
    """Train goal-conditioned TD3 from a dataset alone (the paper's off-policy experiment)."""
    # the stage loads here, not at `ccrig --help` (torch, lerobot: seconds)
    from ccrig_train.offline import train_offline

    run_dir = train_offline(config, resume=resume, overwrite=overwrite, progress=not quiet)
    typer.echo(f"{run_dir}: {config.steps} updates; evaluate with `ccrig eval {run_dir} --env ...`")


@config_command("eval", EvalConfig)
def eval_(
    config: EvalConfig, run: str = typer.Argument(..., help="an offline-rl or finetune run")
) -> None:
    """Evaluate a policy on goal images (metrics JSON in the run dir, random baseline beside)."""
    # the stage loads here, not at `ccrig --help` (torch, lerobot: seconds)
    from ccrig_train.evaluate import evaluate

    path = evaluate(config)
    result = json.loads(path.read_text())
    if config.env is not None:
        typer.echo(f"{result['episodes']} episodes of {result['horizon']} steps in {config.env}")
        for who in ("policy", "random", "still"):
            line = ", ".join(f"{k} {v['mean']:.3f}±{v['std']:.3f}" for k, v in result[who].items())
            typer.echo(f"{who:>6}: {line}")
    typer.echo(f"metrics: {path}")


@config_command("finetune", FinetuneConfig)
def finetune_(
    config: FinetuneConfig,
    run: str = typer.Argument(..., help="the offline-rl run to start from"),
    resume: bool = typer.Option(False, help="continue from the run's last checkpoint"),
    overwrite: bool = typer.Option(False, help="replace an existing finetune run at --out"),
    quiet: bool = typer.Option(False, help="no progress bar"),
) -> None:
    """Finetune a policy online; its rollouts are appended to the dataset as new episodes."""
    # the stage loads here, not at `ccrig --help` (torch, lerobot: seconds)
    from ccrig_train.finetune import CURVE_CSV, CURVE_PNG, finetune

    out_dir = finetune(config, resume=resume, overwrite=overwrite, progress=not quiet)
    typer.echo(f"{out_dir}: learning curve {out_dir / CURVE_CSV}, {out_dir / CURVE_PNG}")
