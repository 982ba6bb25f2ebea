"""`ccrig offline-rl`, `ccrig eval` and `ccrig finetune` (heavy imports stay inside the commands: fast CLI start)."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.app import command


def _hidden(text: str) -> list[int]:
    from ccrig_data.errors import CcrigError

    try:
        sizes = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise CcrigError(
            f"--hidden takes comma-separated layer sizes like 400,300, got {text!r}"
        ) from None
    if not sizes:
        raise CcrigError("--hidden needs at least one layer size")
    return sizes


@command("offline-rl")
def offline_rl(
    dataset: str = typer.Option(..., help="dataset directory or repo id"),
    vae: Path = typer.Option(None, help="VAE run dir: a CC-VAE for ccrig, a VAE for rig"),
    method: str = typer.Option("ccrig", help="ccrig, rig or oracle (true state)"),
    steps: int = typer.Option(100_000, help="gradient updates in total"),
    out: Path = typer.Option(..., help="RL run directory to write"),
    seed: int = typer.Option(0),
    device: str = typer.Option("auto", help="auto, cpu or cuda"),
    resume: bool = typer.Option(False, help="continue from the run's last checkpoint"),
    overwrite: bool = typer.Option(False, help="replace an existing run at --out"),
    batch_size: int = typer.Option(128),
    hidden: str = typer.Option("400,300", help="MLP layer sizes of actor and critics"),
    holdout: float = typer.Option(0.1, help="fraction of episodes held out for eval --dataset"),
    save_every: int = typer.Option(5000),
    eval_env: str = typer.Option(None, help="evaluate periodically in pusher or nav2d"),
    eval_every: int = typer.Option(0, help="updates between evaluations (0: none)"),
    eval_episodes: int = typer.Option(10),
    threads: int = typer.Option(0, help="torch CPU threads (0: torch's default)"),
    quiet: bool = typer.Option(False, help="no progress bar"),
) -> None:
    """Train goal-conditioned TD3 from a dataset alone (the paper's off-policy experiment)."""
    from ccrig_train.offline import OfflineRLConfig, train_offline
    from ccrig_train.td3 import TD3Config

    config = OfflineRLConfig(
        dataset=dataset,
        out=str(out),
        method=method,
        vae=str(vae) if vae else None,
        steps=steps,
        seed=seed,
        device=device,
        td3=TD3Config(hidden=_hidden(hidden), batch_size=batch_size),
        holdout=holdout,
        save_every=save_every,
        eval_env=eval_env,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        threads=threads,
    )
    run_dir = train_offline(config, resume=resume, overwrite=overwrite, progress=not quiet)
    typer.echo(f"{run_dir}: {steps} updates; evaluate with `ccrig eval {run_dir} --env ...`")


@command("eval")
def eval_(
    run: Path = typer.Argument(..., help="an offline-rl (or finetune) run directory"),
    env: str = typer.Option(None, help="pusher or nav2d: goal-image rollouts"),
    dataset: str = typer.Option(None, help="held-out diagnostics on a dataset instead"),
    episodes: int = typer.Option(10),
    seed: int = typer.Option(0),
    video: bool = typer.Option(False, help="write MP4s of the first rollouts beside the goal"),
    goal_image: Path = typer.Option(None, help="a goal image (PNG) instead of env-sampled goals"),
    horizon: int = typer.Option(0, help="steps per episode (0: the env's)"),
    device: str = typer.Option("auto"),
) -> None:
    """Evaluate a policy on goal images (metrics JSON in the run dir, random baseline beside)."""
    import json

    from ccrig_train.evaluate import EvalConfig, evaluate

    config = EvalConfig(
        run=str(run),
        env=env,
        dataset=dataset,
        episodes=episodes,
        seed=seed,
        video=video,
        goal_image=str(goal_image) if goal_image else None,
        horizon=horizon or None,
        device=device,
    )
    path = evaluate(config)
    result = json.loads(path.read_text())
    if env is not None:
        for who in ("policy", "random"):
            line = ", ".join(f"{k} {v['mean']:.3f}±{v['std']:.3f}" for k, v in result[who].items())
            typer.echo(f"{who:>6}: {line}")
    typer.echo(f"metrics: {path}")


@command("finetune")
def finetune_(
    run: Path = typer.Argument(..., help="the offline-rl run to start from"),
    dataset: str = typer.Option(..., help="the dataset the rollouts are appended to"),
    env: str = typer.Option(..., help="pusher, nav2d or a gymnasium id with the goal API"),
    episodes: int = typer.Option(50, help="on-policy episodes in total"),
    out: Path = typer.Option(..., help="finetune run directory to write"),
    seed: int = typer.Option(0),
    device: str = typer.Option("auto", help="auto, cpu or cuda"),
    resume: bool = typer.Option(False, help="continue from the run's last checkpoint"),
    overwrite: bool = typer.Option(False, help="replace an existing run at --out"),
    updates_per_episode: int = typer.Option(
        None, help="TD3 updates per episode (default: the horizon, one per env step)"
    ),
    offline_fraction: float = typer.Option(0.5, help="share of each batch from offline data"),
    eval_every: int = typer.Option(10, help="episodes between evaluations"),
    eval_episodes: int = typer.Option(10),
    save_every: int = typer.Option(5, help="episodes between dataset commits and checkpoints"),
    threads: int = typer.Option(0, help="torch CPU threads (0: torch's default)"),
    quiet: bool = typer.Option(False, help="no progress bar"),
) -> None:
    """Finetune a policy online; its rollouts are appended to the dataset as new episodes."""
    from ccrig_train.finetune import CURVE_CSV, CURVE_PNG, FinetuneConfig, finetune

    config = FinetuneConfig(
        run=str(run),
        dataset=dataset,
        env=env,
        out=str(out),
        episodes=episodes,
        seed=seed,
        device=device,
        updates_per_episode=updates_per_episode,
        offline_fraction=offline_fraction,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        save_every=save_every,
        threads=threads,
    )
    out_dir = finetune(config, resume=resume, overwrite=overwrite, progress=not quiet)
    typer.echo(f"{out_dir}: learning curve {out_dir / CURVE_CSV}, {out_dir / CURVE_PNG}")
