"""`ccrig eval`: a trained policy's goal-image rollouts in an env (`rollouts.evaluate_env`,
videos optional, a goal image of the user's optional), or its held-out diagnostics on a
dataset (`diagnostics.dataset_diagnostics`); the metrics JSON lands in the run directory.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import cv2
import numpy as np

from ccrig_data.dataset import Dataset
from ccrig_data.errors import CcrigError
from ccrig_data.io import write_json
from ccrig_train.configs import EvalConfig
from ccrig_train.diagnostics import dataset_diagnostics
from ccrig_train.policy import GoalReachingPolicy
from ccrig_train.rollouts import evaluate_env


def _load_goal_image(path: str, size: int) -> np.ndarray:
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise CcrigError(f"cannot read goal image {path!r} (need a PNG/JPEG file)")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


def file_name_part(env: str) -> str:
    """An env name as part of a file name: `my_pkg.module:MyEnv-v0` -> `my_pkg.module_MyEnv-v0`
    (no `:`, which some file systems and tools refuse, and no `/`, which would be a folder)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", env)


def evaluate(config: EvalConfig) -> Path:
    """Run `ccrig eval`; returns the metrics JSON path (RL_DIR/eval_<env>.json /
    eval_dataset.json; the env name with `:` and `/` as `_`: `file_name_part`)."""
    config.validate()
    run_dir = Path(config.run)
    policy = GoalReachingPolicy.load(run_dir, config.device)
    if config.dataset is not None:
        ds = Dataset.open(config.dataset)  # the command's one handle
        result = dataset_diagnostics(run_dir, policy, ds, config.seed)
        path = run_dir / "eval_dataset.json"
    else:
        env = config.env
        assert env is not None  # validate: exactly one of --env and --dataset
        goal = None
        if config.goal_image is not None:
            encoder = policy.observer.encoder
            if encoder is None:  # the oracle (every other method has one)
                raise CcrigError("an oracle policy takes goal states, not --goal-image")
            goal = _load_goal_image(config.goal_image, encoder.image_size)
        suffix = "_goal_image" if goal is not None else ""
        name = file_name_part(env)
        video_dir = run_dir / f"videos_{name}{suffix}" if config.video else None
        result = evaluate_env(
            policy,
            env,
            config.episodes,
            config.seed,
            config.horizon,
            video_dir=video_dir,
            videos=config.videos,
            goal_image=goal,
        )
        path = run_dir / f"eval_{name}{suffix}.json"
        if goal is not None:
            result["note"] = (
                "every episode pursued the given goal image; the state metrics are measured "
                "against the env's own sampled goal, so only latent_distance refers to it"
            )
    write_json(path, {"config": dataclasses.asdict(config), **result})
    return path
