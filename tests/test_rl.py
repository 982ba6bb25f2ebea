"""Offline RL: relabelling buffer, TD3 learning, resume, goal-image eval, CLI errors.

Everything runs on real datasets from the real collector (nav2d, 60 episodes x 20 steps) and a
real (tiny, briefly trained) CC-VAE; the whole module takes well under a minute on one core.
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from conftest import collect_small, train_tiny_ccvae
from safetensors.torch import load_file
from typer.testing import CliRunner

import cli.rl  # noqa: F401  (registers offline-rl and eval)
from ccrig_data.errors import CcrigError
from ccrig_train.buffer import ReplayBuffer
from ccrig_train.configs import EvalConfig, OfflineRLConfig, RelabelConfig, TD3Config
from ccrig_train.evaluate import evaluate
from ccrig_train.latents import dataset_latents
from ccrig_train.offline import build_buffer, train_offline
from ccrig_train.policy import GoalReachingPolicy
from ccrig_train.rollouts import evaluate_env
from cli.app import app

SMALL = TD3Config(hidden=[64, 64])


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def nav(tmp_path_factory):
    return collect_small(
        tmp_path_factory.mktemp("data") / "nav2d", "nav2d", 60, 20, flush_episodes=100
    )


@pytest.fixture(scope="module")
def ccvae(nav, tmp_path_factory):
    """A real CC-VAE run, trained for a few steps: enough to give z_c per episode."""
    return train_tiny_ccvae(nav, tmp_path_factory.mktemp("vae"))


def _oracle_buffer(nav, **kwargs) -> tuple[ReplayBuffer, object]:
    latents = dataset_latents(nav, "oracle")
    buffer = ReplayBuffer(2, 2, prior="states", **kwargs)
    for _, rows in latents.episodes():
        buffer.add_episode(latents.obs[rows], latents.action[rows])
    return buffer, latents


def test_transitions_never_cross_episodes(nav):
    buffer, lat = _oracle_buffer(nav)
    episodes = len(np.unique(lat.episode_index))
    assert buffer.num_transitions == len(lat.obs) - episodes == 60 * 19
    a = buffer.sample_arrays(20_000)
    row = a["row"]
    assert (lat.episode_index[row] == lat.episode_index[row + 1]).all()
    assert (lat.frame_index[row + 1] == lat.frame_index[row] + 1).all()
    assert lat.frame_index[row].min() == 1  # frame 0 is s0, the context frame: no transition
    assert lat.frame_index[row].max() == 19  # the last frame (20) is never a transition start
    np.testing.assert_array_equal(a["next_obs"], lat.obs[row + 1])
    np.testing.assert_array_equal(a["action"], lat.action[row])
    # hindsight goals: a later frame of the same episode
    future = a["source"] == 2
    for r, g in zip(row[future][:500], a["goal"][future][:500], strict=True):
        same = np.flatnonzero((lat.obs == g).all(1))
        assert any(lat.episode_index[s] == lat.episode_index[r] and s > r for s in same)


def test_prior_goal_keeps_own_context(nav, ccvae):
    from ccrig_train.encoder import load_encoder

    encoder = load_encoder(ccvae, "cpu")
    lat = dataset_latents(nav, "ccrig", encoder, ccvae)
    c = encoder.context_dim
    assert c > 0 and lat.context_dim == c and lat.obs.shape[1] == encoder.latent_dim
    # z_c is a function of s0 only: constant within an episode, different across episodes
    for _, rows in lat.episodes()[:5]:
        assert np.abs(lat.obs[rows, -c:] - lat.obs[rows.start, -c:]).max() < 1e-5
    assert not np.allclose(lat.obs[0, -c:], lat.obs[-1, -c:])
    buffer = build_buffer(lat, np.unique(lat.episode_index), "ccrig", RelabelConfig(), 0, "cpu")
    a = buffer.sample_arrays(10_000)
    prior = a["source"] == 1
    np.testing.assert_array_equal(a["goal"][prior][:, -c:], a["obs"][prior][:, -c:])
    z_t = a["goal"][prior][:, :-c]
    assert abs(z_t.mean()) < 0.05 and abs(z_t.std() - 1) < 0.05  # N(0, I) on the z_t part
    # random data has no rollout goal: its 0.2 share goes to the prior (0.7 prior, 0.3 future)
    assert not (a["source"] == 0).any()
    assert abs(prior.mean() - 0.7) < 0.02 and abs((a["source"] == 2).mean() - 0.3) < 0.02


def test_rollout_goals_online_fraction_and_capacity(nav):
    buffer, lat = _oracle_buffer(nav)
    goal = np.array([3.0, -3.0], np.float32)
    rows = lat.episodes()[0][1]
    for _ in range(5):
        buffer.add_episode(lat.obs[rows] + 100.0, lat.action[rows], goal=goal, online=True)
    a = buffer.sample_arrays(20_000, online_fraction=0.5)
    online = a["obs"][:, 0] > 50
    assert abs(online.mean() - 0.5) < 1e-3
    src = a["source"][online]  # online episodes carry a goal: the authors' 0.2 / 0.5 / 0.3
    assert abs((src == 0).mean() - 0.2) < 0.02 and abs((src == 1).mean() - 0.5) < 0.02
    np.testing.assert_array_equal(
        a["goal"][online][src == 0], np.broadcast_to(goal, ((src == 0).sum(), 2))
    )
    assert not (a["source"][~online] == 0).any()
    small = ReplayBuffer(2, 2, prior="states", capacity=50)
    for i in range(5):  # 5 episodes of 20 frames into 50: the 2 newest whole ones remain
        small.add_episode(lat.obs[rows] + i, lat.action[rows])
    assert small.num_frames == 40 and small.num_transitions == 38
    assert small.sample_arrays(1000)["obs"][:, 0].min() >= lat.obs[rows, 0].min() + 3


def test_geometric_future_offsets(nav):
    """future_geometric p: the hindsight goal is t+1+k with k ~ Geometric(p), capped at the end;
    the generator advances as much as with uniform offsets (same batches otherwise)."""
    relabel = RelabelConfig(rollout=0.0, prior=0.0, future=1.0, future_geometric=0.5)
    geometric, lat = _oracle_buffer(nav, relabel=relabel, seed=1)
    uniform, _ = _oracle_buffer(nav, relabel=RelabelConfig(0.0, 0.0, 1.0), seed=1)
    a, b = geometric.sample_arrays(20_000), uniform.sample_arrays(20_000)
    np.testing.assert_array_equal(a["row"], b["row"])
    row = a["row"]
    offset = np.array([np.flatnonzero((lat.obs[r + 1 :] == g).all(1))[0] for r, g in
                       zip(row[:2000], a["goal"][:2000], strict=True)])  # fmt: skip
    assert abs((offset == 0).mean() - 0.5) < 0.04  # P(k = 0) = p
    assert (lat.episode_index[row[:2000] + 1 + offset] == lat.episode_index[row[:2000]]).all()
    assert offset.mean() < 1.2  # uniform offsets over 19-frame episodes average ~5


def test_sparse_reward_is_zero_within_the_radius(nav):
    """sparse_radius r: reward 0 where ||obs' - goal|| < r, else -1; the same batches as dense."""
    sparse, _ = _oracle_buffer(nav, relabel=RelabelConfig(sparse_radius=0.3), seed=2)
    dense, _ = _oracle_buffer(nav, seed=2)
    a, b = sparse.sample_arrays(5000), dense.sample_arrays(5000)
    np.testing.assert_array_equal(a["goal"], b["goal"])
    np.testing.assert_array_equal(a["reward"], np.where(b["reward"] > -0.3, 0.0, -1.0))
    assert 0 < (a["reward"] == 0).mean() < 1


def test_diagnostics_score_q_against_the_runs_own_reward(nav, tmp_path):
    """A run trained with the sparse reward is diagnosed with it: its hindsight returns are sums
    of discounted 0 / -1 rewards (at most 1 / (1 - gamma) in size), and its TD errors too."""
    relabel = RelabelConfig(sparse_radius=1e-6)  # every reward -1, but at t' = t + 1
    config = OfflineRLConfig(dataset=str(nav), out=str(tmp_path / "rl"), method="oracle",
                             steps=20, td3=SMALL, relabel=relabel, save_every=20, device="cpu")  # fmt: skip
    out = train_offline(config, progress=False)
    diag = json.loads(
        evaluate(EvalConfig(run=str(out), dataset=str(nav), device="cpu")).read_text()
    )
    gamma = SMALL.gamma
    returns = diag["hindsight_return"]
    # with -1 per step until the goal frame and 0 at it: -(1 - gamma^n) / (1 - gamma), n >= 0 steps
    assert -1 / (1 - gamma) <= returns["mean"] - returns["std"] and returns["mean"] < -0.5
    dense = dataclasses.replace(config, out=str(tmp_path / "dense"), relabel=RelabelConfig())
    out = train_offline(dense, progress=False)
    diag = json.loads(
        evaluate(EvalConfig(run=str(out), dataset=str(nav), device="cpu")).read_text()
    )
    assert diag["hindsight_return"]["mean"] != returns["mean"]


def test_reward_shapes_and_values(nav):
    buffer, _ = _oracle_buffer(nav)
    b = buffer.sample(128)
    assert b.obs.shape == b.next_obs.shape == b.goal.shape == (128, 2)
    assert b.action.shape == (128, 2) and b.reward.shape == (128,)
    assert b.reward.dtype == torch.float32
    torch.testing.assert_close(b.reward, -(b.next_obs - b.goal).norm(dim=1))
    assert (b.reward <= 0).all()


def test_same_seed_same_batches(nav):
    a, _ = _oracle_buffer(nav, seed=3)
    b, _ = _oracle_buffer(nav, seed=3)
    c, _ = _oracle_buffer(nav, seed=4)
    x, y, z = a.sample_arrays(64), b.sample_arrays(64), c.sample_arrays(64)
    for key in x:
        np.testing.assert_array_equal(x[key], y[key])
    assert not np.array_equal(x["goal"], z["goal"])


@pytest.mark.slow
def test_oracle_beats_random_on_nav2d(nav, tmp_path):
    config = OfflineRLConfig(
        dataset=str(nav),
        out=str(tmp_path / "rl"),
        method="oracle",
        steps=3000,
        td3=SMALL,
        holdout=0.0,
        save_every=3000,
        device="cpu",
    )
    policy = GoalReachingPolicy.load(train_offline(config, progress=False), "cpu")
    result = evaluate_env(policy, "nav2d", episodes=30, seed=1000)
    ours, rand = result["policy"], result["random"]
    assert len(ours["distance"]["per_episode"]) == 30
    # random ends ~4.5 from the goal; a learned policy is typically at ~1.5
    assert ours["distance"]["mean"] < 0.6 * rand["distance"]["mean"]
    assert ours["success"]["mean"] >= rand["success"]["mean"] + 0.25


def _weights(run_dir, step):
    return load_file(str(run_dir / "checkpoints" / f"{step:08d}" / "model.safetensors"))


def test_resume_equals_uninterrupted(nav, tmp_path):
    def config(out, steps):
        return OfflineRLConfig(
            dataset=str(nav),
            out=str(out),
            method="oracle",
            steps=steps,
            td3=SMALL,
            save_every=20,
            log_every=10,
            device="cpu",
            seed=5,
        )

    full = train_offline(config(tmp_path / "full", 60), progress=False)
    part = train_offline(config(tmp_path / "part", 20), progress=False)
    with pytest.raises(CcrigError, match="--resume or --overwrite"):
        train_offline(config(tmp_path / "part", 60), progress=False)
    with pytest.raises(CcrigError, match="different settings"):
        train_offline(dataclasses.replace(config(tmp_path / "part", 60), seed=6), resume=True)
    saved = json.loads((part / "config.json").read_text())
    del saved["holdout"]  # a run saved before the setting existed: it counts as its default
    (part / "config.json").write_text(json.dumps(saved))
    with pytest.raises(CcrigError, match=r"different settings \(holdout\)"):
        train_offline(dataclasses.replace(config(tmp_path / "part", 60), holdout=0.2), resume=True)
    train_offline(config(tmp_path / "part", 60), resume=True, progress=False)
    a, b = _weights(full, 60), _weights(part, 60)
    assert a.keys() == b.keys() and len(a) > 8
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    state = [json.loads((r / "checkpoints/00000060/state.json").read_text()) for r in (full, part)]
    assert state[0]["numpy_rng"] == state[1]["numpy_rng"]
    assert state[0]["extra"] == state[1]["extra"]


def test_ccrig_train_eval_video_goal_image_and_diagnostics(nav, ccvae, tmp_path, monkeypatch):
    import av
    import cv2

    out = tmp_path / "rl"
    config = OfflineRLConfig(
        dataset=str(nav),
        out=str(out),
        method="ccrig",
        vae=str(ccvae),
        steps=40,
        td3=SMALL,
        save_every=40,
        log_every=20,
        device="cpu",
        eval_env="nav2d",
        eval_every=20,
        eval_episodes=2,
        cache_dir=str(tmp_path / "latents"),
    )
    train_offline(config, progress=False)
    assert len(list((tmp_path / "latents").glob("*.npy"))) == 1  # encoded once, cached
    rows = (out / "eval.csv").read_text().splitlines()
    assert len(rows) == 3 and "policy/latent_distance" in rows[0]
    assert list((out / "tb").glob("events.*"))

    path = evaluate(
        EvalConfig(run=str(out), env="nav2d", episodes=3, video=True, videos=2, device="cpu")
    )
    result = json.loads(path.read_text())
    for who in ("policy", "random"):
        assert set(result[who]) == {"distance", "success", "latent_distance"}
        assert len(result[who]["latent_distance"]["per_episode"]) == 3
    videos = sorted((out / "videos_nav2d").glob("*.mp4"))
    assert len(videos) == 2
    with av.open(str(videos[0])) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 21 and frames[0].shape == (192, 384, 3)  # frame | goal, 4x upscaled

    policy = GoalReachingPolicy.load(out, "cpu")
    from ccrig_data.envs import make_env

    env = make_env("nav2d")
    obs, _ = env.reset(seed=0)
    goal_image = env.render_goal(env.sample_goal())
    action = policy.act(obs["image"], obs["image"], goal_image)
    assert action.shape == (2,) and np.abs(action).max() <= 1.0
    png = tmp_path / "goal.png"
    cv2.imwrite(str(png), cv2.cvtColor(goal_image, cv2.COLOR_RGB2BGR))
    runner = CliRunner()
    res = runner.invoke(
        app,
        [
            "eval",
            str(out),
            "--env",
            "nav2d",
            "--episodes",
            "2",
            "--goal-image",
            str(png),
            "--device",
            "cpu",
        ],
    )
    assert res.exit_code == 0, res.output
    assert (out / "eval_nav2d_goal_image.json").is_file()

    monkeypatch.delenv("CCRIG_CACHE", raising=False)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    diag = json.loads(
        evaluate(EvalConfig(run=str(out), dataset=str(nav), device="cpu")).read_text()
    )
    split = json.loads((out / "split.json").read_text())
    assert diag["episodes"] == len(split["heldout_episodes"]) == 6
    assert {"td_error_abs", "q", "hindsight_return", "latent_distance_to_goal"} <= set(diag)
    assert list((ccvae / "latents").glob("*.npy")) and not any(cwd.iterdir())  # VAE run's cache


def test_cli_errors(nav, ccvae, tmp_path):
    runner = CliRunner()

    def run(*args):
        res = runner.invoke(app, list(args))
        assert res.exit_code == 2, res.output
        assert res.output.count("\n") == 1 and res.output.startswith("error: ")
        return res.output

    base = ["offline-rl", "--dataset", str(nav), "--steps", "5", "--device", "cpu", "--quiet"]
    assert "needs a trained CC-VAE" in run(*base, "--method", "ccrig", "--out", str(tmp_path / "a"))
    assert "needs a vae run" in run(
        *base, "--method", "rig", "--vae", str(ccvae), "--out", str(tmp_path / "b")
    )
    assert "'sac' is not one of 'ccrig', 'rig', 'oracle'" in run(
        *base, "--method", "sac", "--out", str(tmp_path / "c")
    )
    assert "--hidden" in run(*base, "--method", "oracle", "--hidden", "4x4", "--out", str(tmp_path))
    no_state = tmp_path / "no_state"
    shutil.copytree(nav, no_state)
    info = json.loads((no_state / "meta/info.json").read_text())
    del info["features"]["observation.state"]
    (no_state / "meta/info.json").write_text(json.dumps(info))
    base[2] = str(no_state)
    assert "observation.state" in run(*base, "--method", "oracle", "--out", str(tmp_path / "d"))
    ok = runner.invoke(
        app,
        [
            "offline-rl",
            "--dataset",
            str(nav),
            "--method",
            "oracle",
            "--steps",
            "5",
            "--hidden",
            "16",
            "--out",
            str(tmp_path / "e"),
            "--quiet",
            "--device",
            "cpu",
        ],
    )
    assert ok.exit_code == 0, ok.output
    assert "2-D states but pusher has 4-D" in run("eval", str(tmp_path / "e"), "--env", "pusher")
    assert "exactly one of" in run("eval", str(tmp_path / "e"))
    assert "not an RL run" in run("eval", str(tmp_path), "--env", "nav2d")


def test_eval_renders_at_the_image_size_the_policy_learned_from(tmp_path, monkeypatch):
    from conftest import collect_small

    from ccrig_data.envs import make_env as real_make_env
    from ccrig_train import rollouts

    data = collect_small(tmp_path / "d32", "nav2d", 6, 5, image_size=32)
    run = train_offline(
        OfflineRLConfig(
            dataset=str(data),
            out=str(tmp_path / "rl"),
            method="oracle",
            steps=2,
            device="cpu",
            threads=1,
            holdout=0.0,
        ),  # fmt: skip
        progress=False,
    )
    policy = GoalReachingPolicy.load(run, "cpu")
    assert policy.image_size == 32
    sizes = []

    def recording_make_env(name, **kw):
        env = real_make_env(name, **kw)
        sizes.append(env.observation_space["image"].shape[0])
        return env

    monkeypatch.setattr(rollouts, "make_env", recording_make_env)
    evaluate_env(policy, "nav2d", 1, baseline=False)
    assert sizes == [32]


def _constant_action_batch(n: int = 64, action: float = 0.7):
    from ccrig_train.buffer import Batch

    gen = torch.Generator().manual_seed(0)
    obs, goal = torch.randn(n, 2, generator=gen), torch.randn(n, 2, generator=gen)
    return Batch(obs, torch.full((n, 2), action), torch.zeros(n), obs.clone(), goal)


def test_td3_bc_term_keeps_the_actor_on_the_data_actions():
    """TD3+BC (bc_alpha > 0): with Q flat (zero rewards) the BC term is what the actor learns,
    so it reproduces the data's action; plain TD3 has no such pull and logs no bc_loss."""
    from ccrig_train.td3 import TD3

    batch = _constant_action_batch()
    low, high = -np.ones(2), np.ones(2)
    bc = TD3(2, 2, low, high, dataclasses.replace(SMALL, bc_alpha=0.01), "cpu", seed=0)
    plain = TD3(2, 2, low, high, SMALL, "cpu", seed=0)
    for _ in range(800):
        bc_metrics, plain_metrics = bc.update(batch), plain.update(batch)
    assert "bc_loss" in bc_metrics and "bc_loss" not in plain_metrics
    np.testing.assert_allclose(bc.act(batch.obs, batch.goal), 0.7, atol=0.06)
    assert np.abs(plain.act(batch.obs, batch.goal) - 0.7).mean() > 0.1


def test_layer_norm_critics_train_save_and_load(tmp_path):
    from ccrig_train.td3 import TD3

    config = dataclasses.replace(SMALL, critic_layer_norm=True, bc_alpha=2.5)
    agent = TD3(2, 2, -np.ones(2), np.ones(2), config, "cpu", seed=0)
    batch = _constant_action_batch()
    for _ in range(4):
        agent.update(batch)
    agent.save(tmp_path, step=4)
    loaded, state = TD3.load(tmp_path)
    assert state["step"] == 4 and loaded.config == config and loaded.critic.layer_norm
    q = agent.q_values(batch.obs, batch.action, batch.goal)
    torch.testing.assert_close(loaded.q_values(batch.obs, batch.action, batch.goal), q)
    plain = TD3(2, 2, -np.ones(2), np.ones(2), SMALL, "cpu", seed=0)
    plain.critic.load_state_dict(agent.critic.state_dict())  # same weights, no LayerNorm
    assert not torch.allclose(plain.q_values(batch.obs, batch.action, batch.goal), q)


def test_eval_baselines_are_computed_once_per_task_set(nav, tmp_path, monkeypatch):
    """The random and still baselines depend on the task set and the observer, not the policy:
    a second evaluation on the same tasks reads them back, another seed computes them anew."""
    monkeypatch.setenv("CCRIG_CACHE", str(tmp_path / "cache"))
    config = OfflineRLConfig(
        dataset=str(nav), out=str(tmp_path / "rl"), method="oracle", steps=2, td3=SMALL,
        device="cpu", holdout=0.0,
    )  # fmt: skip
    policy = GoalReachingPolicy.load(train_offline(config, progress=False), "cpu")
    first = evaluate_env(policy, "nav2d", episodes=3, seed=5)
    again = evaluate_env(policy, "nav2d", episodes=3, seed=5)
    other = evaluate_env(policy, "nav2d", episodes=3, seed=6)
    assert (first["baselines_cached"], again["baselines_cached"]) == (False, True)
    assert other["baselines_cached"] is False
    for b in ("random", "still"):
        assert again[b] == first[b] and other[b] != first[b]
    assert again["policy"] == first["policy"]
    assert "baselines_cached" not in evaluate_env(policy, "nav2d", 3, seed=5, baseline=False)


def test_eval_baselines_are_shared_by_methods_with_their_own_latent_distance(
    nav, ccvae, tmp_path, monkeypatch
):
    """One task set's baselines serve every method: a CC-RIG policy evaluated after an oracle one
    on the same tasks reads them back (no rollouts) with the latent distance in its own space,
    equal to the bit to what it computes with an empty cache; a damaged cache is recomputed."""
    monkeypatch.setenv("CCRIG_CACHE", str(tmp_path / "cache"))
    policies = {}
    for method in ("oracle", "ccrig"):
        config = OfflineRLConfig(
            dataset=str(nav), out=str(tmp_path / method), method=method, steps=2, td3=SMALL,
            device="cpu", holdout=0.0, vae=str(ccvae) if method == "ccrig" else None,
        )  # fmt: skip
        policies[method] = GoalReachingPolicy.load(train_offline(config, progress=False), "cpu")
    oracle = evaluate_env(policies["oracle"], "nav2d", episodes=5, seed=7, lockstep=2)
    shared = evaluate_env(policies["ccrig"], "nav2d", episodes=5, seed=7, lockstep=2)
    monkeypatch.setenv("CCRIG_CACHE", str(tmp_path / "empty"))
    alone = evaluate_env(policies["ccrig"], "nav2d", episodes=5, seed=7, lockstep=2)
    assert (oracle["baselines_cached"], shared["baselines_cached"]) == (False, True)
    assert alone["baselines_cached"] is False
    for b in ("random", "still"):
        assert shared[b] == alone[b]
        assert shared[b]["latent_distance"] != oracle[b]["latent_distance"]
        for metric in ("distance", "success"):
            assert shared[b][metric] == oracle[b][metric]
    (cache,) = (tmp_path / "empty" / "baselines").iterdir()
    cache.write_bytes(cache.read_bytes()[:100])  # a torn file from another writer
    again = evaluate_env(policies["ccrig"], "nav2d", episodes=5, seed=7, lockstep=2)
    assert again["baselines_cached"] is False and again["random"] == alone["random"]


@pytest.mark.parametrize("method", ["oracle", "ccrig"])
def test_episodes_stepped_together_score_as_one_at_a_time(nav, ccvae, tmp_path, method):
    """Evaluation steps LOCKSTEP episodes together with one batched encoding and action per
    step: the same episodes, to float rounding, as one at a time (7 episodes, 3 at a time:
    chunks of 3, 3 and 1), and the videos of the first 4 span two chunks."""
    config = OfflineRLConfig(
        dataset=str(nav), out=str(tmp_path / "rl"), method=method, steps=20, td3=SMALL,
        device="cpu", holdout=0.0, vae=str(ccvae) if method == "ccrig" else None,
    )  # fmt: skip
    policy = GoalReachingPolicy.load(train_offline(config, progress=False), "cpu")
    one = evaluate_env(policy, "nav2d", 7, seed=3, baseline=False, lockstep=1)
    videos = tmp_path / "videos"
    three = evaluate_env(
        policy, "nav2d", 7, 3, baseline=False, lockstep=3, video_dir=videos, videos=4
    )
    for name, values in one["policy"].items():
        np.testing.assert_allclose(
            three["policy"][name]["per_episode"], values["per_episode"], atol=1e-4
        )
    assert sorted(p.name for p in videos.iterdir()) == [f"episode_{i:03d}.mp4" for i in range(4)]


def test_periodic_evaluation_runs_at_eval_horizon(nav, tmp_path, monkeypatch):
    """--eval-horizon: offline-rl's periodic evaluation runs tasks of that length (the pusher's
    are 100 steps on 50-step random data), not the data's horizon."""
    from ccrig_data.envs import make_env as real_make_env
    from ccrig_train import rollouts

    horizons = []

    def recording_make_env(name, **kw):
        env = real_make_env(name, **kw)
        horizons.append(env.horizon)
        return env

    monkeypatch.setattr(rollouts, "make_env", recording_make_env)  # the eval env's
    config = OfflineRLConfig(
        dataset=str(nav), out=str(tmp_path / "rl"), method="oracle", steps=2, td3=SMALL,
        device="cpu", holdout=0.0, eval_env="nav2d", eval_every=2, eval_episodes=1,
        eval_horizon=7,
    )  # fmt: skip
    train_offline(config, progress=False)
    assert horizons[-1] == 7 and (tmp_path / "rl" / "eval.csv").is_file()
