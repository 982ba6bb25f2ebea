"""`ccrig reproduce` / `ccrig demo`: does CC-RIG beat RIG here? The whole pipeline, one command.

Per env: collect one random dataset; train a CC-VAE and a VAE on it (seed 0, shared by the RL
seeds; with `--vae-per-seed` one of each per seed) and report their probes; for each method
(ccrig, rig, oracle) and seed, run offline-rl with periodic evaluation (the learning curves),
evaluate the final policy on goal images, and optionally finetune online. Results land in
OUT/<env>/: table.md (mean ± std over seeds of each seed's mean over eval episodes; offline and
finetuned), curves.png (the online learning curves when the profile finetunes, beside
offline_curves.png; else the offline ones), offpolicy.png with `--offpolicy` (the paper's
off-policy figure: per method, finetunes from the offline policy against finetunes from
untrained networks with the same data in the buffer), samples.png (contexts / CC-VAE samples /
VAE samples), vae_report.json and results.json (the tables' metrics, every curve figure's
numbers under `curves`, and the sitting's wall time and stages).
Every stage is skipped when its output is already complete, so an interrupted reproduction
continues where it stopped.

Scales (`configs.SCALES`): `demo` (one env, minutes), `small` (this 2-core machine, ~20-30 min per
env), `medium`, `cpu` (hours) and `paper` (the authors' sizes, for a GPU machine).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import time
from collections.abc import Iterator, Sequence
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ccrig_data.collect import COLLECT_CONFIG, collect
from ccrig_data.envs import env_spec
from ccrig_data.errors import CcrigError
from ccrig_data.frames import load_frames
from ccrig_data.io import read_json, write_json
from ccrig_train.checkpoint import latest_step
from ccrig_train.configs import (
    BASELINES,
    ENCODER_KIND,
    CollectConfig,
    EvalConfig,
    FinetuneConfig,
    Method,
    OfflineRLConfig,
    RelabelConfig,
    ReproduceConfig,
    Scale,
    TD3Config,
    VAEKind,
    VAETrainConfig,
)
from ccrig_train.encoder import load_encoder
from ccrig_train.eval_log import plot_curves
from ccrig_train.evaluate import evaluate
from ccrig_train.finetune import CURVE_CSV, finetune
from ccrig_train.jobs import in_processes
from ccrig_train.offline import train_offline
from ccrig_train.vae_report import vae_report
from ccrig_train.vae_train import image_grid, train_vae, write_png


def _log(message: str) -> None:
    print(f"[reproduce] {message}", flush=True)


STAGES_LOG = "stages.jsonl"  # in the work dir: every stage that ran, its sitting and wall time
SITTING_ENV = "CCRIG_REPRODUCE_SITTING"  # set by reproduce_env, inherited by its job processes


@contextlib.contextmanager
def _stage(name: str, work: Path, path: Path) -> Iterator[None]:
    """Log a stage that runs (stages already complete are skipped silently) and its wall time,
    also as a line of WORK/stages.jsonl: which sitting ran it and the `path` it wrote, so that
    results.json counts the sittings of its own table's stages only."""
    _log(f"{name} ...")
    t0 = time.perf_counter()
    yield
    wall = time.perf_counter() - t0
    _log(f"{name}: {wall:.0f} s")
    line = {
        "stage": name,
        "path": str(path.resolve()),
        "wall_s": round(wall, 1),
        "sitting": os.environ.get(SITTING_ENV),
    }
    with open(Path(work) / STAGES_LOG, "a") as f:  # one short line per write: appends stay whole
        f.write(json.dumps(line) + "\n")


def _sittings(work: Path, paths: set[Path]) -> dict[str, Any]:
    """The stages of WORK/stages.jsonl that wrote one of `paths` (a table's dataset, VAEs and
    runs), and how many sittings ran them: other commands' stages in the same work dir (another
    `--methods` or `--offpolicy`) are not this table's."""
    log = work / STAGES_LOG
    lines = [json.loads(line) for line in log.read_text().splitlines()] if log.is_file() else []
    stages = [s for s in lines if s.get("path") in {str(p.resolve()) for p in paths}]
    return {"sittings": len({s["sitting"] for s in stages}), "stages": stages}


def _collect(env: str, scale: Scale, work: Path) -> Path:
    root = work / f"{env}-random"
    config = CollectConfig(
        env=env,
        episodes=scale.episodes,
        horizon=scale.horizon,
        out=str(root),
        task_start_fraction=scale.task_start_fraction,
    )
    done = (root / COLLECT_CONFIG).is_file()
    if done and read_json(root / "meta" / "info.json")["total_episodes"] >= scale.episodes:
        return root
    with _stage(f"collect {env}: {scale.episodes} x {scale.horizon} -> {root}", work, root):
        return collect(config, resume=True, progress=False)  # starts it, or its parts, afresh


def _vae_path(work: Path, model: str, seed: int) -> Path:
    """Where the `model` VAE of `seed` trains; seed 0's is the one the seeds share by default."""
    return work / (model if seed == 0 else f"{model}-s{seed}")


def _train_vae(
    model: VAEKind, seed: int, data: Path, scale: Scale, work: Path, cfg: ReproduceConfig
) -> Path:
    run = _vae_path(work, model, seed)
    if latest_step(run) != scale.vae_steps:
        config = VAETrainConfig(
            dataset=str(data),
            out=str(run),
            model=model,
            seed=seed,
            steps=scale.vae_steps,
            batch_size=scale.vae_batch,
            device=cfg.device,
            eval_every=max(scale.vae_steps // 4, 1),
            save_every=max(scale.vae_steps // 4, 1),
            threads=cfg.threads,
        )
        with _stage(f"train-vae {run.name}: {scale.vae_steps} steps -> {run}", work, run):
            train_vae(config, resume=(run / "config.json").is_file(), progress=False)
    if not (run / "report.json").is_file():
        vae_report(run, data, cfg.device)
    return run


def _offline(
    method: Method,
    seed: int,
    env: str,
    data: Path,
    vae: Path | None,
    scale: Scale,
    work: Path,
    cfg: ReproduceConfig,
) -> Path:
    run = _run_path(work, method, seed)
    if latest_step(run) == scale.rl_steps:
        return run
    config = OfflineRLConfig(
        dataset=str(data),
        out=str(run),
        method=method,
        vae=str(vae) if vae else None,
        steps=scale.rl_steps,
        seed=seed,
        device=cfg.device,
        td3=TD3Config(
            hidden=list(scale.hidden),
            bc_alpha=scale.bc_alpha,
            critic_layer_norm=scale.critic_layer_norm,
        ),
        relabel=RelabelConfig(*scale.relabel),
        save_every=max(scale.rl_steps // scale.curve_points, 1),
        eval_env=env,
        eval_every=max(scale.rl_steps // scale.curve_points, 1),
        eval_episodes=scale.curve_episodes or max(scale.eval_episodes // 2, 5),
        eval_horizon=scale.task_horizon,
        threads=cfg.threads,
    )
    with _stage(f"offline-rl {method} seed {seed}: {scale.rl_steps} updates -> {run}", work, run):
        return train_offline(config, resume=(run / "config.json").is_file(), progress=False)


def _check_trained_on(run: Path, vae: Path | None) -> None:
    """Refuse, before any stage runs, to go on with an RL run of the work dir that another VAE
    trained (`--vae-per-seed` switched on or off for it): it is kept as it is."""
    if not (run / "config.json").is_file():
        return
    trained_on = read_json(run / "config.json").get("vae")
    if (Path(trained_on).name if trained_on else None) != (vae.name if vae else None):
        raise CcrigError(
            f"{run} was trained on the VAE {trained_on}, this reproduction's is {vae} "
            "(--vae-per-seed switched?): give another --work, or move the run away"
        )


def _evaluate(run: Path, env: str, scale: Scale, seed: int, cfg: ReproduceConfig) -> dict:
    path = run / f"eval_{env}.json"
    config = EvalConfig(
        run=str(run),
        env=env,
        episodes=scale.eval_episodes,
        seed=1000 + seed,
        horizon=scale.task_horizon,
        device=cfg.device,
    )
    if not _same_eval(path, config):  # a missing file, or one a `ccrig eval` by hand overwrote
        with _stage(f"eval {run.name}: {scale.eval_episodes} episodes", run.parent, run):
            evaluate(config)
    return read_json(path)


def _same_eval(path: Path, config: EvalConfig) -> bool:
    """Whether `path` holds an evaluation made with `config`'s episodes, seed and env."""
    if not path.is_file():
        return False
    stored = read_json(path).get("config", {})
    return all(stored.get(k) == getattr(config, k) for k in ("env", "episodes", "seed", "horizon"))


def _finetune(
    run: Path,
    env: str,
    data: Path,
    scale: Scale,
    seed: int,
    work: Path,
    cfg: ReproduceConfig,
    from_scratch: bool = False,
) -> Path:
    """Finetune `run` (or, `from_scratch`, fresh networks of its shape) on its own copy of the
    data (finetuning appends to it)."""
    out = _finetune_path(run, from_scratch)
    name = out.name.removesuffix("-ft")
    copy = work / f"{env}-ft-{name.removeprefix('rl-')}"
    if not copy.exists():
        shutil.copytree(data, copy.with_name(copy.name + ".partial"), dirs_exist_ok=True)
        copy.with_name(copy.name + ".partial").rename(copy)
    config = FinetuneConfig(
        run=str(run),
        dataset=str(copy),
        env=env,
        out=str(out),
        episodes=scale.finetune_episodes,
        seed=seed,
        device=cfg.device,
        eval_every=max(scale.finetune_episodes // scale.finetune_evals, 1),
        eval_episodes=scale.curve_episodes or max(scale.eval_episodes // 2, 5),
        horizon=scale.task_horizon,
        allow_other_horizon=scale.task_horizon is not None,
        threads=cfg.threads,
        from_scratch=from_scratch,
    )
    done = (
        (out / "config.json").is_file()
        and (out / "curve.csv").is_file()
        and ((out / "curve.csv").read_text().splitlines()[-1].split(",")[1] == str(config.episodes))
    )
    if not done:
        with _stage(f"finetune {name}: {scale.finetune_episodes} episodes -> {out}", work, out):
            finetune(config, resume=(out / "config.json").is_file(), progress=False)
    return out


def _mean_std(values: list[float]) -> str:
    return f"{np.mean(values):.3f} ± {np.std(values):.3f}"


def _table(env: str, results: dict[str, Any], cfg: ReproduceConfig, seeds: tuple[int, ...]) -> str:
    spec = env_spec(env)
    columns = [spec.object_metric, *spec.other_metrics, "success", "latent_distance"]
    vaes = (
        "each seed trains its own CC-VAE and VAE"
        if cfg.vae_per_seed
        else "the seeds share one CC-VAE and one VAE (seed 0's): ± is the RL seeds' spread alone"
    )
    lines = [
        f"# {env}: goal reaching from images ({cfg.scale} scale, seeds {list(seeds)})",
        "",
        "Final-step metrics on env-sampled goal images, each seed's mean over its eval episodes,",
        f"then mean ± std over seeds; {vaes}.",
        "`latent_distance` is in each method's own space (not comparable across methods).",
        "`random` is a uniform-random policy on the same episodes, `still` one that never moves",
        "(the task's start as it is).",
        "",
        "| method | stage | " + " | ".join(columns) + " |",
        "|---|---|" + "---|" * len(columns),
    ]
    for method, stages in results.items():
        for stage, per_seed in stages.items():
            cells = [_mean_std([r[c]["mean"] for r in per_seed]) for c in columns]
            lines.append(f"| {method} | {stage} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _samples(data: Path, vaes: dict[str, Path], path: Path, contexts: int = 8) -> None:
    """The paper's figure: contexts s0 / CC-VAE samples with that z_c / VAE prior samples;
    `vaes`: kind -> run (one seed's)."""
    ccvae = load_encoder(vaes["ccvae"], "cpu")
    frames = load_frames(data, image_size=ccvae.image_size)
    starts = np.unique(frames.first_frame)
    pick = np.random.default_rng(0).choice(starts, size=min(contexts, len(starts)), replace=False)
    s0 = np.array(frames.images[np.sort(pick)])
    gen = torch.Generator().manual_seed(0)
    z_c = ccvae.encode(s0, s0)[:, ccvae.z_dim :]
    rows = [s0]
    for _ in range(3):
        z = torch.randn(len(s0), ccvae.z_dim, generator=gen)
        rows.append(ccvae.decode(torch.cat([z, z_c], dim=1)))
    if "vae" in vaes:
        vae = load_encoder(vaes["vae"], "cpu")
        rows += [vae.decode(torch.randn(len(s0), vae.latent_dim, generator=gen)) for _ in range(3)]
    write_png(path, image_grid(rows))


def _run_path(work: Path, method: str, seed: int) -> Path:
    return work / f"rl-{method}-s{seed}"


def _finetune_path(run: Path, from_scratch: bool) -> Path:
    return run.with_name(f"{run.name}-scratch-ft" if from_scratch else f"{run.name}-ft")


def _scale_for(env: str, cfg: ReproduceConfig) -> Scale:
    """The profile's sizes for `env`, with the env's task horizon unless the profile sets one."""
    scale = cfg.scale_for(env)
    if scale.task_horizon is None:
        scale = dataclasses.replace(scale, task_horizon=env_spec(env).task_horizon)
    return scale


def _work_dir(env: str, cfg: ReproduceConfig) -> Path:
    return Path(cfg.work) / env if cfg.work else Path(cfg.out) / env / "work"


def _run_stages(
    env: str,
    data: Path,
    vaes: dict[tuple[str, int], Path],
    scale: Scale,
    work: Path,
    cfg: ReproduceConfig,
) -> tuple[dict[str, dict[str, list]], dict[str, dict[str, list[Path]]]]:
    """Train the VAEs (`vaes`: (kind, seed) -> run) and run every method and seed's stages,
    `cfg.jobs` at a time; returns the metrics per method and stage (the table's order) and the
    run dirs per stage and method.
    """
    seeds = cfg.seeds or scale.seeds
    # Each stage of a method and seed is a call of its own: offline-rl, each finetune (from
    # the offline policy; with --offpolicy also from scratch), an evaluation of each. The pool
    # starts the ready call earliest in this order: offline runs (the finetunes wait for them),
    # then finetunes, then the evaluations, short calls that fill the cores at the end. One
    # call per method and seed left a core idle for most of the last finetune (~9 of 123
    # minutes, performance.md).
    # Within each kind the longest chains go first: the pixel methods wait for their VAEs and
    # encode every frame they finetune on (CC-RIG its contexts too); the oracle's runs fill the
    # cores around them.
    longest = [*ENCODER_KIND, *cfg.methods]
    units = [(m, s) for m in sorted(cfg.methods, key=longest.index) for s in seeds]
    runs = {(m, s): _run_path(work, m, s) for m, s in units}
    online = scale.finetune_episodes > 0 and cfg.finetune
    tunings = {"finetuned": False} if online else {}  # a stage's name -> from scratch
    if online and cfg.offpolicy:
        tunings["finetuned from scratch"] = True
    calls: list[tuple[Any, ...]] = [(_train_vae, m, s, data, scale, work, cfg) for m, s in vaes]
    needs: list[set[int]] = [set() for _ in vaes]

    def call(fn: Any, *args: Any, after: set[int]) -> int:
        calls.append((fn, *args))
        needs.append(after)
        return len(calls) - 1

    # each image method's VAE: its seed's with --vae-per-seed, else seed 0's
    vae_key = {
        u: (ENCODER_KIND[u[0]], u[1] if cfg.vae_per_seed else 0)
        for u in units
        if u[0] in ENCODER_KIND
    }
    vae_run = {u: vaes[key] for u, key in vae_key.items()}
    for u, run in runs.items():
        _check_trained_on(run, vae_run.get(u))
    vae_calls = list(vaes)  # the first calls, in this order
    offline = {
        u: call(
            _offline,
            *u,
            env,
            data,
            vae_run.get(u),
            scale,
            work,
            cfg,
            after={vae_calls.index(vae_key[u])} if u in vae_key else set(),
        )
        for u in units
    }
    tuned = {
        (u, stage): call(
            _finetune, runs[u], env, data, scale, u[1], work, cfg, scratch, after={offline[u]}
        )
        for stage, scratch in tunings.items()
        for u in units
    }
    evals = {(u, "offline"): (runs[u], offline[u]) for u in units} | {
        (u, stage): (_finetune_path(runs[u], scratch), tuned[u, stage])
        for stage, scratch in tunings.items()
        for u in units
    }
    evaluations = {
        key: call(_evaluate, run, env, scale, key[0][1], cfg, after={needed})
        for key, (run, needed) in evals.items()
    }
    finished = in_processes(cfg.jobs, calls, needs)
    metrics = {key: finished[i] for key, i in evaluations.items()}
    return _gather(metrics, {key: run for key, (run, _) in evals.items()}, seeds, cfg)


def _gather(
    metrics: dict[tuple[tuple[str, int], str], dict],
    evaluated: dict[tuple[tuple[str, int], str], Path],
    seeds: Sequence[int],
    cfg: ReproduceConfig,
) -> tuple[dict[str, dict[str, list]], dict[str, dict[str, list[Path]]]]:
    """The evaluations' metrics per method and stage in the table's order (the baselines from
    the first method's offline evaluations), and the evaluated run dirs per stage and method."""
    stages = list(dict.fromkeys(stage for _, stage in metrics))
    results: dict[str, dict[str, list]] = {b: {"-": []} for b in BASELINES}
    by_stage: dict[str, dict[str, list[Path]]] = {stage: {} for stage in stages}
    for method in cfg.methods:
        results[method] = {}
        for seed in seeds:
            for stage in stages:
                found = metrics[(method, seed), stage]
                results[method].setdefault(stage, []).append(found["policy"])
                by_stage[stage].setdefault(method, []).append(evaluated[(method, seed), stage])
                if method == cfg.methods[0] and stage == "offline":
                    for b in BASELINES:
                        results[b]["-"].append(found[b])
    return results, by_stage


def reproduce_env(env: str, cfg: ReproduceConfig) -> dict[str, Any]:
    """Run (or finish) one env's reproduction and write its tables and figures."""
    scale = _scale_for(env, cfg)
    seeds = cfg.seeds or scale.seeds
    out = Path(cfg.out) / env
    work = _work_dir(env, cfg)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    os.environ[SITTING_ENV] = f"{time.time():.0f}-{os.getpid()}"
    data = _collect(env, scale, work)
    models = [ENCODER_KIND[m] for m in ENCODER_KIND if m in cfg.methods]
    vae_seeds = seeds if cfg.vae_per_seed else (0,)
    vaes = {(m, s): _vae_path(work, m, s) for s in vae_seeds for m in models}
    results, by_stage = _run_stages(env, data, vaes, scale, work, cfg)
    runs_of, ft_runs = by_stage["offline"], by_stage.get("finetuned", {})
    scratch_runs = by_stage.get("finetuned from scratch", {})
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(_table(env, results, cfg, seeds))
    # curves.png: the online learning curves (the paper's figure) when the profile finetunes
    names = [env_spec(env).object_metric, "success"]
    offline_png = out / ("offline_curves.png" if ft_runs else "curves.png")
    curves = {  # each figure's numbers, also in results.json
        offline_png.name: plot_curves(
            runs_of, "eval.csv", offline_png, f"{env}: offline TD3 updates", names
        )
    }
    if ft_runs:
        x = f"{env}: online env steps (after offline pretraining)"
        curves["curves.png"] = plot_curves(ft_runs, CURVE_CSV, out / "curves.png", x, names)
    if scratch_runs:  # the paper's off-policy figure: the same online data, two starts
        starts = {}
        for method, scratch in scratch_runs.items():
            starts[f"{method}: offline-pretrained"] = ft_runs[method]
            starts[f"{method}: from scratch"] = scratch
        x = f"{env}: online env steps (same offline data in the buffer)"
        curves["offpolicy.png"] = plot_curves(starts, CURVE_CSV, out / "offpolicy.png", x, names)
    if "ccvae" in models:  # the first seed's VAEs
        _samples(data, {m: vaes[m, vae_seeds[0]] for m in models}, out / "samples.png")
    reports = {run.name: read_json(run / "report.json") for run in vaes.values()}
    write_json(out / "vae_report.json", reports)  # keyed ccvae, vae (seed 0), ccvae-s1, ...
    sitting = {
        "wall_s": round(time.perf_counter() - t0, 1),  # this sitting, skipped stages included
        **_sittings(
            work,
            {
                data,
                *vaes.values(),
                *chain(*runs_of.values(), *ft_runs.values(), *scratch_runs.values()),
            },
        ),
    }
    results_json = {
        "config": dataclasses.asdict(cfg),
        **sitting,
        "results": results,
        "curves": curves,
    }
    write_json(out / "results.json", results_json)
    _log(f"{env}: wrote {out}/table.md and figures; {sitting['wall_s']:.0f} s this sitting")
    return results


def reproduce(cfg: ReproduceConfig) -> Path:
    """Every env of `cfg`; returns the results directory."""
    cfg.validate()
    for env in cfg.envs:
        reproduce_env(env, cfg)
        print((Path(cfg.out) / env / "table.md").read_text())
        reports = read_json(Path(cfg.out) / env / "vae_report.json")
        print(json.dumps({k: v.get("probes") for k, v in reports.items()}, indent=1))
    return Path(cfg.out)
