"""`ccrig finetune`: rollouts appended to the same dataset, old data intact, kill -9 + resume."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import ccrig_cli, collect_small, train_tiny_ccvae

from ccrig_data.columns import read_columns, read_episode_records
from ccrig_data.dataset import open_dataset
from ccrig_data.envs import make_env
from ccrig_data.errors import CcrigError
from ccrig_data.schema import POLICY_TASK, RANDOM_TASK
from ccrig_train.configs import FinetuneConfig, OfflineRLConfig, TD3Config
from ccrig_train.finetune import finetune
from ccrig_train.latents import dataset_latents
from ccrig_train.offline import train_offline

CCRIG = [sys.executable, "-c", "from cli.main import main; main()"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def offline_run(tmp_path_factory):
    """A random nav2d dataset and an oracle offline-rl run on it."""
    base = tmp_path_factory.mktemp("ft")
    data = collect_small(base / "nav", "nav2d", 30, 10)
    config = OfflineRLConfig(
        dataset=str(data),
        out=str(base / "rl"),
        method="oracle",
        steps=300,
        td3=TD3Config(hidden=[32, 32]),
        save_every=300,
    )
    return data, train_offline(config, progress=False)


def frame_rows(root):
    rows = []
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path, columns=["observation.image", "episode_index", "action"])
        images = [img["bytes"] for img in table.column("observation.image").to_pylist()]
        rows += list(zip(table.column("episode_index").to_pylist(), images, strict=True))
    return rows


def tiny_ccrig_run(data, tmp_path, **kw):
    """A tiny CC-VAE and a 20-update ccrig offline-rl run on it: (vae dir, rl dir)."""
    vae = train_tiny_ccvae(data, tmp_path)
    config = OfflineRLConfig(
        dataset=str(data),
        out=str(tmp_path / "rl"),
        method="ccrig",
        vae=str(vae),
        steps=20,
        td3=TD3Config(hidden=[32, 32]),
        save_every=20,
        **kw,
    )
    return vae, train_offline(config, progress=False)


def fresh_copy(data, tmp_path):
    copy = tmp_path / "nav"
    shutil.copytree(data, copy)
    return copy


def test_rollouts_are_appended_and_earlier_episodes_never_change(offline_run, tmp_path):
    data, rl = offline_run
    data = fresh_copy(data, tmp_path)
    before = frame_rows(data)
    out = finetune(
        FinetuneConfig(
            run=str(rl),
            dataset=str(data),
            env="nav2d",
            out=str(tmp_path / "ft"),
            episodes=4,
            eval_every=2,
            eval_episodes=3,
            save_every=2,
        ),
        progress=False,
    )
    ds = open_dataset(data)  # lerobot opens the grown dataset
    # s0, then the data's horizon 10 (collect recorded it; nav2d's own is 20)
    assert ds.num_episodes == 34 and ds.num_frames == 30 * 11 + 4 * 11
    assert frame_rows(data)[: len(before)] == before
    cols = read_columns(
        data, ["episode_index", "frame_index", "context_frame", "observation.state"]
    )
    new = cols["episode_index"].reshape(-1) >= 30  # each rollout starts from its s0, as collect's
    s0 = cols["context_frame"].reshape(-1)[new]
    np.testing.assert_array_equal(s0, cols["frame_index"].reshape(-1)[new] == 0)
    np.testing.assert_array_equal(cols["observation.state"][new][s0], np.zeros((4, 2)))
    tasks = [ds.meta.episodes[i]["tasks"] for i in range(34)]
    assert tasks[:30] == [[RANDOM_TASK]] * 30 and tasks[30:] == [[POLICY_TASK]] * 4
    records = read_episode_records(data)
    assert sorted(records) == [30, 31, 32, 33]
    assert all(r["method"] == "oracle" and len(r["goal_state"]) == 2 for r in records.values())
    # the new episodes come back as online episodes with their rollout goals
    latents = dataset_latents(data, "oracle")
    assert latents.online == {30, 31, 32, 33}
    np.testing.assert_allclose(latents.rollout_goals[31], records[31]["goal_state"])
    # a learning curve, checkpoints, and a run dir that `ccrig eval` accepts
    lines = (out / "curve.csv").read_text().splitlines()
    assert lines[0].startswith("step,episodes,policy/distance")
    assert [line.split(",")[1] for line in lines[1:]] == ["0", "2", "4"]
    assert (out / "curve.png").stat().st_size > 1000
    result = ccrig_cli("eval", out, "--env", "nav2d", "--episodes", "2")
    assert result.returncode == 0, result.stderr
    assert json.loads((out / "eval_nav2d.json").read_text())["policy"]["distance"]["mean"] >= 0


@pytest.mark.slow
def test_kill_minus_9_then_resume_keeps_every_episode_and_duplicates_none(offline_run, tmp_path):
    data, rl = offline_run
    data = fresh_copy(data, tmp_path)
    before = frame_rows(data)
    out = tmp_path / "ft"
    args = [
        "finetune",
        str(rl),
        "--dataset",
        str(data),
        "--env",
        "nav2d",
        "--out",
        str(out),
        "--eval-every",
        "0",
        "--eval-episodes",
        "2",
        "--save-every",
        "2",
        "--quiet",
        "--threads",
        "1",
    ]
    proc = subprocess.Popen([*CCRIG, *args, "--episodes", "200"], stderr=subprocess.PIPE)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if (out / "checkpoints" / "last").exists() and len(read_episode_records(data)) >= 4:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ds = open_dataset(data)  # every committed episode readable after kill -9
    appended = ds.num_episodes - 30
    assert appended >= 4 and frame_rows(data)[: len(before)] == before
    target = appended + 3
    resumed = subprocess.run(
        [*CCRIG, *args, "--episodes", str(target), "--resume"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr
    records = read_episode_records(data)
    assert open_dataset(data).num_episodes == 30 + target
    assert sorted(r["finetune_episode"] for r in records.values()) == list(range(target))
    assert frame_rows(data)[: len(before)] == before


def test_mismatched_env_and_bad_input_are_refused_with_nothing_written(offline_run, tmp_path):
    data, rl = offline_run
    data = fresh_copy(data, tmp_path)
    before = frame_rows(data)

    def run(*args):
        return ccrig_cli("finetune", *args)

    wrong_env = run(
        str(rl), "--dataset", str(data), "--env", "pusher", "--out", str(tmp_path / "a")
    )
    assert wrong_env.returncode == 2 and "do not match the dataset" in wrong_env.stderr
    not_a_run = run(
        str(tmp_path), "--dataset", str(data), "--env", "nav2d", "--out", str(tmp_path / "b")
    )
    assert not_a_run.returncode == 2 and "not an offline-rl run" in not_a_run.stderr
    bad = run(
        str(rl),
        "--dataset",
        str(data),
        "--env",
        "nav2d",
        "--out",
        str(tmp_path / "c"),
        "--offline-fraction",
        "1.5",
    )
    assert bad.returncode == 2 and "--offline-fraction" in bad.stderr
    split = run(
        *(str(rl), "--dataset", str(data), "--env", "nav2d", "--out", str(tmp_path / "d")),
        *("--explore-envs", "2", "--save-every", "5"),
    )
    assert split.returncode == 2 and "not a multiple of --explore-envs 2" in split.stderr
    assert len(split.stderr.strip().splitlines()) == 1
    assert frame_rows(data) == before and not (tmp_path / "a").exists()
    assert not (tmp_path / "d").exists()


@pytest.mark.slow
def test_ccrig_exploration_goals_keep_the_episodes_own_context(offline_run, tmp_path):
    from ccrig_data.frames import load_frames
    from ccrig_train.encoder import load_encoder

    data, _ = offline_run
    data = fresh_copy(data, tmp_path)
    vae, rl = tiny_ccrig_run(data, tmp_path, cache_dir=str(tmp_path / "cache"))
    finetune(
        FinetuneConfig(
            run=str(rl),
            dataset=str(data),
            env="nav2d",
            out=str(tmp_path / "ft"),
            episodes=2,
            eval_every=0,
            eval_episodes=1,
            save_every=1,
        ),
        progress=False,
    )
    encoder = load_encoder(vae, "cpu")
    frames = load_frames(data, cache_dir=tmp_path / "cache")
    records = read_episode_records(data)
    assert sorted(records) == [30, 31]
    for episode, record in records.items():
        assert record["encoder"] == encoder.fingerprint
        s0 = frames.images[np.flatnonzero(frames.episode_index == episode)[0]]
        z_c = encoder.encode(s0[None], s0[None])[0, -encoder.context_dim :].numpy()
        goal = np.asarray(record["goal_latent"], np.float32)
        np.testing.assert_allclose(goal[-encoder.context_dim :], z_c, atol=1e-5)
        assert len(goal) == encoder.latent_dim
    before = dataset_latents(data, "ccrig", encoder, vae, tmp_path / "cache")
    assert before.online == {30, 31}

    # --explore-goals dataset: a stored frame's z_t, the episode's own z_c; env: the env's goal
    # image encoded with s0 (the env made again from the episode's seed renders the same goal)
    for kind, episode in (("dataset", 32), ("env", 33)):
        finetune(
            FinetuneConfig(
                run=str(rl), dataset=str(data), env="nav2d", out=str(tmp_path / kind),
                episodes=1, eval_every=0, eval_episodes=1, save_every=1, explore_goals=kind,
            ),
            progress=False,
        )  # fmt: skip
        record = read_episode_records(data)[episode]
        goal = np.asarray(record["goal_latent"], np.float32)
        frames = load_frames(data, cache_dir=tmp_path / "cache")
        s0 = frames.images[np.flatnonzero(frames.episode_index == episode)[0]][None]
        z_c = encoder.encode(s0, s0)[0, -encoder.context_dim :].numpy()
        np.testing.assert_allclose(goal[-encoder.context_dim :], z_c, atol=1e-5)
        z = encoder.z_dim
        if kind == "dataset":
            assert record["goal_state"] is None
            assert np.abs(before.obs[:, :z] - goal[:z]).max(axis=1).min() < 1e-5
        else:
            env = make_env("nav2d", horizon=10)
            env.reset(seed=int(np.random.SeedSequence([0, 7, 0]).generate_state(2)[0]))
            np.testing.assert_allclose(record["goal_state"], env.sample_goal(), atol=1e-6)
            image = env.render_goal(np.asarray(record["goal_state"], np.float32))[None]
            np.testing.assert_allclose(goal, encoder.encode(image, s0)[0].numpy(), atol=1e-5)


@pytest.mark.parametrize("method", ["oracle", "ccrig"])
def test_episodes_explored_together_are_those_explored_one_at_a_time(offline_run, tmp_path, method):
    """With no updates (the policy fixed) four episodes explored together in four envs are the
    four a one-env run explores with the same seeds: same env seeds, goals, noise and actions
    (the batched encoding agrees with one image's to float rounding)."""
    data, run = offline_run
    if method == "ccrig":
        _, run = tiny_ccrig_run(data, tmp_path)
    explored = {}
    for envs in (1, 4):
        copy = tmp_path / f"data-{envs}"
        shutil.copytree(data, copy)
        config = FinetuneConfig(
            run=str(run), dataset=str(copy), env="nav2d", out=str(tmp_path / f"ft-{envs}"),
            episodes=4, eval_every=0, eval_episodes=1, save_every=4, updates_per_episode=0,
            explore_envs=envs,
        )  # fmt: skip
        finetune(config, progress=False)
        cols = read_columns(copy, ["episode_index", "action", "observation.state"])
        new = cols["episode_index"].reshape(-1) >= 30
        records = read_episode_records(copy)
        explored[envs] = (
            cols["action"][new],
            cols["observation.state"][new],
            np.array([records[e]["goal_latent"] for e in sorted(records)]),
        )
    (actions, states, goals), (actions4, states4, goals4) = explored[1], explored[4]
    assert len(goals) == 4 and np.abs(np.diff(actions, axis=0)).max() > 0.01  # it acts
    np.testing.assert_allclose(actions4, actions, atol=1e-5)
    np.testing.assert_allclose(states4, states, atol=1e-5)
    np.testing.assert_allclose(goals4, goals, atol=1e-5)


@pytest.mark.parametrize(("method", "explore_envs"), [("oracle", 1), ("ccrig", 1), ("oracle", 2)])
def test_a_resumed_finetune_equals_an_uninterrupted_one(
    offline_run, tmp_path, method, explore_envs
):
    """Stopped after 2 episodes and resumed to 4, the weights equal those of a straight run
    (explore_envs 2: each stop falls between the pairs explored together)."""
    import torch
    from safetensors.torch import load_file

    data, run = offline_run
    if method == "ccrig":
        _, run = tiny_ccrig_run(data, tmp_path)
    weights = {}
    for name, stops in (("straight", [4]), ("resumed", [2, 4])):
        copy = tmp_path / f"data-{name}"
        shutil.copytree(data, copy)
        for i, episodes in enumerate(stops):
            config = FinetuneConfig(
                run=str(run), dataset=str(copy), env="nav2d", out=str(tmp_path / f"ft-{name}"),
                episodes=episodes, eval_every=0, eval_episodes=1, save_every=2, device="cpu",
                explore_envs=explore_envs,
            )  # fmt: skip
            finetune(config, resume=i > 0, progress=False)
        weights[name] = load_file(
            str(tmp_path / f"ft-{name}" / "checkpoints" / "00000004" / "model.safetensors")
        )
    a, b = weights["straight"], weights["resumed"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize(("explore_envs", "episodes", "kept"), [(1, 4, 3), (2, 6, 4)])
def test_ctrl_c_during_an_episodes_updates_then_resume_equals_an_uninterrupted_run(
    offline_run, tmp_path, monkeypatch, explore_envs, episodes, kept
):
    """A real SIGINT in the middle of episode 3's updates (saves every 2 episodes): the stop
    waits for the episode to finish and checkpoints it, so the dataset the appender commits on
    its way out and the agent agree, and the resumed run ends with the straight run's weights.
    Explored in pairs, the stop also learns from episode 4, explored with episode 3, so that
    the checkpoint falls between pairs as a straight run's do."""
    import torch
    from safetensors.torch import load_file

    from ccrig_train.td3 import TD3

    data, run = offline_run
    update, calls = TD3.update, []

    def update_then_ctrl_c(agent, batch):
        calls.append(1)
        if len(calls) == 25:  # episode 3 of 10-step episodes, half way through its updates
            os.kill(os.getpid(), signal.SIGINT)
        return update(agent, batch)

    weights = {}
    for name in ("straight", "interrupted"):
        copy = tmp_path / f"data-{name}"
        shutil.copytree(data, copy)
        config = FinetuneConfig(
            run=str(run), dataset=str(copy), env="nav2d", out=str(tmp_path / f"ft-{name}"),
            episodes=episodes, eval_every=0, eval_episodes=1, save_every=2, device="cpu",
            explore_envs=explore_envs,
        )  # fmt: skip
        if name == "interrupted":
            # Python's own Ctrl-C handler: a pytest-xdist worker ignores SIGINT
            previous = signal.signal(signal.SIGINT, signal.default_int_handler)
            try:
                with monkeypatch.context() as patch:
                    patch.setattr(TD3, "update", update_then_ctrl_c)
                    with pytest.raises(KeyboardInterrupt):
                        finetune(config, progress=False)
            finally:
                signal.signal(signal.SIGINT, previous)
            # episode 3 is whole (and with it the rest of its group)
            assert sorted(read_episode_records(copy)) == list(range(30, 30 + kept))
            assert (tmp_path / f"ft-{name}" / "checkpoints" / f"{kept:08d}").is_dir()
            finetune(config, resume=True, progress=False)
        else:
            finetune(config, progress=False)
        weights[name] = load_file(
            str(tmp_path / f"ft-{name}" / "checkpoints" / f"{episodes:08d}" / "model.safetensors")
        )
    a, b = weights["straight"], weights["interrupted"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_run_saved_with_null_defaults_resumes_and_its_config_shows_them_resolved(
    offline_run, tmp_path
):
    """config.json shows the defaults resolved (the env's epsilon, the data's horizon, one
    update per step) and names its kind; a run saved before, with nulls and no kind (as users
    have them), resumes with the same command: io.prepare_run_dir reads a null as its default."""
    data, rl = offline_run
    out = tmp_path / "ft"
    config = FinetuneConfig(
        run=str(rl), dataset=str(fresh_copy(data, tmp_path)), env="nav2d", out=str(out),
        episodes=1, eval_every=0, eval_episodes=1, save_every=1, device="cpu",
    )  # fmt: skip
    finetune(config, progress=False)
    saved = json.loads((out / "config.json").read_text())
    assert saved["kind"] == "finetune-run"
    assert (saved["epsilon"], saved["horizon"], saved["updates_per_episode"]) == (0.2, 10, 10)
    old = {k: v for k, v in saved.items() if k != "kind"}
    old.update(epsilon=None, horizon=None, updates_per_episode=None)
    (out / "config.json").write_text(json.dumps(old))
    finetune(dataclasses.replace(config, episodes=2), resume=True, progress=False)
    assert json.loads((out / "config.json").read_text()) == {**saved, "episodes": 2}
    with pytest.raises(CcrigError, match=r"different settings \(epsilon\)"):
        finetune(dataclasses.replace(config, episodes=3, epsilon=0.5), resume=True, progress=False)


def test_from_scratch_starts_from_fresh_networks_with_the_same_buffer(offline_run, tmp_path):
    """--from-scratch (the paper's off-policy comparison): the run's architecture and settings,
    initialised afresh with the finetune's seed, not the run's trained weights."""
    import torch

    from ccrig_train.td3 import TD3

    data, rl = offline_run
    runs = {}
    for scratch in (False, True):
        out = tmp_path / f"scratch-{scratch}"
        config = FinetuneConfig(
            run=str(rl),
            dataset=str(fresh_copy(data, out)),
            env="nav2d",
            out=str(out / "ft"),
            episodes=1,
            updates_per_episode=0,
            eval_episodes=1,
            save_every=1,
            seed=3,
            from_scratch=scratch,
        )
        runs[scratch] = TD3.load(finetune(config, progress=False))[0]
    trained, _ = TD3.load(rl)
    fresh = TD3(
        trained.obs_dim,
        trained.goal_dim,
        trained.action_low,
        trained.action_high,
        trained.config,
        "cpu",
        seed=3,
    )

    def same(a: TD3, b: TD3) -> bool:
        pairs = zip(a.actor.state_dict().values(), b.actor.state_dict().values(), strict=True)
        return all(torch.equal(x, y) for x, y in pairs)

    assert same(runs[False], trained) and not same(runs[True], trained)
    assert same(runs[True], fresh)
