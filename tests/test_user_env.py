"""A user's own goal env end to end (issue 25): `tests/goal_envs.py`'s SlideEnv is unlike every
built-in (goal a slice of the state, 3-D actions in another box, 25 Hz, a context of two columns
or none, a bool metric). What the protocol promises works, the rest is refused in one line
before any work, the dataset keeps the env's timing, and the horizon travels."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import ccrig_cli, collect_small

from ccrig_data.columns import read_columns, read_episode_records
from ccrig_data.dataset import open_dataset
from ccrig_data.errors import CcrigError
from ccrig_train.configs import EvalConfig, FinetuneConfig, OfflineRLConfig, TD3Config
from ccrig_train.evaluate import evaluate
from ccrig_train.finetune import _check_features, finetune
from ccrig_train.offline import train_offline
from ccrig_train.policy import GoalReachingPolicy

SLIDE = "goal_envs:ccrig_test/Slide-v0"
SPEC_DOT = "goal_envs:ccrig_test/SpecDot-v0"  # a user's env with an EnvSpec of its own
BARE = "goal_envs:ccrig_test/SlideNoContext-v0"
ROOT = Path(__file__).parent.parent
TINY = TD3Config(hidden=[16, 16], batch_size=8)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def slide_data(out: Path, env: str = SLIDE, episodes: int = 6) -> Path:
    """Random Slide episodes of 4 steps (the env's own horizon is 6) at 32 px."""
    return collect_small(out, env, episodes, 4, image_size=32)


def tiny_ccrig_run(data: Path, root: Path) -> Path:
    from ccrig_train.configs import VAETrainConfig
    from ccrig_train.vae_train import train_vae

    vae = train_vae(
        VAETrainConfig(
            dataset=str(data),
            out=str(root / "vae"),
            image_size=32,
            steps=4,
            batch_size=8,
            eval_every=4,
            save_every=4,
            log_every=4,
            val_pairs=8,
            cache_dir=str(root / "cache"),
            device="cpu",
            threads=1,
        ),  # fmt: skip
        progress=False,
    )
    config = OfflineRLConfig(
        dataset=str(data), out=str(root / "rl"), method="ccrig", vae=str(vae), steps=4,
        td3=TINY, save_every=4, holdout=0.0, device="cpu", threads=1,
    )  # fmt: skip
    return train_offline(config, progress=False)


@pytest.fixture(scope="module")
def slide(tmp_path_factory) -> Path:
    return slide_data(tmp_path_factory.mktemp("slide") / "slide")


def test_the_dataset_keeps_the_envs_own_timing_and_what_it_is(slide, tmp_path):
    """25 Hz from `metadata["render_fps"]` gives a 25 fps dataset with timestamps k/25 that
    lerobot opens; an `fps` attribute (the Dot env's 5) wins; collect records the horizon, the
    goal size and the action box."""
    info = json.loads((slide / "meta/info.json").read_text())
    assert info["fps"] == 25
    cols = read_columns(slide, ["timestamp", "frame_index"])
    np.testing.assert_allclose(cols["timestamp"].reshape(-1), cols["frame_index"] / 25, atol=1e-6)
    assert open_dataset(slide).fps == 25  # lerobot checks the timestamps against the fps
    shapes = {k: v["shape"] for k, v in info["features"].items()}
    assert shapes["action"] == [3] and shapes["observation.state"] == [4]
    assert shapes["context.color"] == [3] and shapes["context.friction"] == [1]
    collected = json.loads((slide / "meta/ccrig_collect.json").read_text())
    assert collected["horizon"] == 4 and collected["goal_dim"] == 2
    assert collected["action_low"] == [-2, -2, 0] and collected["action_high"] == [2, 2, 1]
    dot = collect_small(tmp_path / "dot", "goal_envs:ccrig_test/Dot-v0", 1, 3, image_size=16)
    assert json.loads((dot / "meta/info.json").read_text())["fps"] == 5


def test_an_env_without_context_collects_no_context_columns(tmp_path):
    bare = slide_data(tmp_path / "bare", BARE, episodes=2)
    features = json.loads((bare / "meta/info.json").read_text())["features"]
    assert not [k for k in features if k.startswith("context.")]


def test_the_oracle_needs_goals_that_are_the_whole_state(slide, tmp_path):
    """The Slide goal is [x, y] of the state [x, y, vx, vy]: offline-rl, eval and finetune refuse
    an oracle in one line naming the rule, before any run directory or episode is written (eval
    used to fail in td3.act: `mat1 and mat2 shapes cannot be multiplied`)."""
    oracle = dict(method="oracle", steps=4, td3=TINY, save_every=4, device="cpu", threads=1)
    with pytest.raises(CcrigError, match="whole state") as refused:
        train_offline(OfflineRLConfig(str(slide), str(tmp_path / "rl"), **oracle), progress=False)
    assert "2-D goals but 4-D states" in str(refused.value)
    assert "\n" not in str(refused.value) and not (tmp_path / "rl").exists()
    # a dataset that does not say what its goals are (collected elsewhere) trains; the env refuses
    old = tmp_path / "old"
    shutil.copytree(slide, old)
    record = json.loads((old / "meta/ccrig_collect.json").read_text())
    del record["goal_dim"]
    (old / "meta/ccrig_collect.json").write_text(json.dumps(record))
    run = train_offline(OfflineRLConfig(str(old), str(tmp_path / "rl"), **oracle), progress=False)
    with pytest.raises(CcrigError, match="whole state"):
        evaluate(EvalConfig(run=str(run), env=SLIDE, episodes=1, device="cpu"))
    frames = json.loads((old / "meta/info.json").read_text())["total_frames"]
    with pytest.raises(CcrigError, match="whole state"):
        finetune(
            FinetuneConfig(str(run), str(old), SLIDE, str(tmp_path / "ft"), episodes=1),
            progress=False,
        )
    assert not (tmp_path / "ft").exists()
    assert json.loads((old / "meta/info.json").read_text())["total_frames"] == frames


@pytest.mark.parametrize("env", [SLIDE, BARE])
def test_ccrig_collect_train_eval_finetune_in_a_users_env(env, tmp_path):
    """The whole pipeline in the Slide env: the policy acts in the env's own box, eval runs the
    data's horizon and writes a file name without `:`, finetune appends episodes of the data's
    horizon at 25 fps, and refuses another horizon unless asked."""
    data = slide_data(tmp_path / "data", env, episodes=4)
    run = tiny_ccrig_run(data, tmp_path)
    policy = GoalReachingPolicy.load(run, "cpu")
    assert policy.horizon == 4
    np.testing.assert_array_equal(policy.agent.action_low, [-2, -2, 0])
    np.testing.assert_array_equal(policy.agent.action_high, [2, 2, 1])
    path = evaluate(EvalConfig(run=str(run), env=env, episodes=2, device="cpu"))
    assert path.name == f"eval_{env.replace(':', '_').replace('/', '_')}.json"
    result = json.loads(path.read_text())
    assert result["horizon"] == 4 and set(result["policy"]) >= {"distance", "success"}
    assert 0 <= result["policy"]["success"]["mean"] <= 1
    ft = dict(episodes=2, eval_every=0, eval_episodes=1, save_every=2, device="cpu", threads=1)
    config = FinetuneConfig(str(run), str(data), env, str(tmp_path / "ft"), **ft)
    out = finetune(config, progress=False)
    info = json.loads((data / "meta/info.json").read_text())
    assert info["total_episodes"] == 6 and info["total_frames"] == 6 * 4 and info["fps"] == 25
    cols = read_columns(data, ["timestamp", "frame_index", "episode_index"])
    new = cols["episode_index"].reshape(-1) >= 4
    np.testing.assert_allclose(cols["timestamp"][new], cols["frame_index"][new] / 25, atol=1e-6)
    assert sorted(read_episode_records(data)) == [4, 5]
    assert GoalReachingPolicy.load(out, "cpu").horizon == 4
    other = FinetuneConfig(str(run), str(data), env, str(tmp_path / "ft5"), horizon=5, **ft)
    with pytest.raises(CcrigError, match="--horizon 5 differs from the 4 steps") as refused:
        finetune(other, progress=False)
    assert "--allow-other-horizon" in str(refused.value) and not (tmp_path / "ft5").exists()
    other.allow_other_horizon, other.episodes, other.save_every = True, 1, 1
    finetune(other, progress=False)
    assert json.loads((data / "meta/info.json").read_text())["total_frames"] == 6 * 4 + 5


def test_the_cli_speaks_module_ids_and_names_the_file_without_the_colon(slide, tmp_path):
    """`eval --help` names gymnasium ids, and `ccrig eval --env module:Id` says the horizon."""
    help_text = " ".join(ccrig_cli("eval", "--help").stdout.split())
    assert "gymnasium id" in help_text and "pusher or nav2d)" not in help_text
    run = tiny_ccrig_run(slide, tmp_path)
    done = ccrig_cli("eval", run, "--env", SLIDE, "--episodes", "1", "--device", "cpu")
    assert done.returncode == 0, done.stderr
    assert "1 episodes of 4 steps" in done.stdout
    assert (run / "eval_goal_envs_ccrig_test_Slide-v0.json").is_file()


def test_a_horizon_the_env_cannot_take_is_refused(tmp_path):
    from ccrig_data.envs import make_env

    fixed = "goal_envs:ccrig_test/SlideFixedHorizon-v0"
    assert make_env(fixed).horizon == make_env(fixed, horizon=6).horizon == 6
    with pytest.raises(CcrigError, match="runs 6-step episodes, not the 4 asked for"):
        make_env(fixed, horizon=4)
    with pytest.raises(CcrigError, match="not the 4 asked for"):
        collect_small(tmp_path / "fixed", fixed, 1, 4)
    assert not (tmp_path / "fixed").exists()


def test_an_fps_that_is_not_a_whole_number_is_refused():
    import gymnasium as gym
    from goal_envs import SlideEnv

    from ccrig_data.envs import make_env

    class HalfHertz(SlideEnv):
        fps = 12.5

    gym.register("ccrig_test/HalfHertz-v0", entry_point=HalfHertz)
    with pytest.raises(CcrigError, match="fps 12.5: an env needs `fps`"):
        make_env("ccrig_test/HalfHertz-v0")


def test_a_finetune_refusal_names_the_keys_that_differ(slide):
    from ccrig_data.envs import make_env

    info = json.loads((slide / "meta/info.json").read_text())
    env = make_env(SLIDE, image_size=16)
    with pytest.raises(CcrigError) as refused:
        _check_features(env, info)
    assert "observation.image [16, 16, 3] vs [32, 32, 3]" in str(refused.value)
    bare = make_env(BARE, image_size=32)
    with pytest.raises(CcrigError) as refused:
        _check_features(bare, info)
    assert "only the dataset has context.color, context.friction" in str(refused.value)
    assert "missing []" not in str(refused.value)


def test_the_contract_is_written_where_users_read():
    """protocol.py and README's bring-your-own section name every constructor keyword ccrig
    passes, render_mode (never passed), fps, the `module:Id` form, and that finetune appends."""
    import ccrig_data.envs.protocol as protocol
    from ccrig_data.envs import CONSTRUCTOR_KEYWORDS

    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Bring your own robot", 1)[1].split("\n## ", 1)[0]
    for text in (protocol.__doc__, section):
        flat = " ".join(text.split())
        for keyword in (*CONSTRUCTOR_KEYWORDS, "render_mode"):
            assert f"`{keyword}=`" in flat, keyword
        for needle in ("render_fps", "module:Id", "appends", "copy", "not show the goal"):
            assert needle in flat, needle
        assert "leave the state unchanged" in flat or "without changing the current state" in flat


def test_a_users_env_states_its_defaults_in_its_spec_and_every_stage_reads_them(tmp_path):
    """An `EnvSpec` registered beside a user's env (tests/goal_envs.py) is what ccrig defaults
    to: collect's image size and horizon, the rate of an env that states none, train-vae's
    latent sizes (found from the env the dataset records), finetune's epsilon, each written
    resolved in the configs; a field it leaves out is `EnvSpec()`'s."""
    from goal_envs import DOT_SPEC

    from ccrig_data.collect import collect
    from ccrig_data.config import CollectConfig
    from ccrig_data.envs import EnvSpec, env_spec, make_env
    from ccrig_train.configs import VAETrainConfig
    from ccrig_train.finetune import resolve_defaults
    from ccrig_train.vae_train import train_vae

    assert env_spec(SPEC_DOT) is DOT_SPEC and env_spec(SLIDE) == EnvSpec()
    assert DOT_SPEC.object_metric == EnvSpec().object_metric
    env = make_env(SPEC_DOT)
    assert env.fps == 7 and env.horizon == 8  # its own horizon; collect asks for the spec's
    config = CollectConfig(env=SPEC_DOT, episodes=4, out=str(tmp_path / "dot"), workers=1)
    data = collect(config, progress=False)
    info = json.loads((data / "meta/info.json").read_text())
    assert info["fps"] == 7 and info["features"]["observation.image"]["shape"][:2] == [24, 24]
    recorded = json.loads((data / "meta/ccrig_collect.json").read_text())
    assert (recorded["image_size"], recorded["horizon"]) == (24, 5)
    vae = train_vae(
        VAETrainConfig(
            dataset=str(data),
            out=str(tmp_path / "vae"),
            image_size=32,
            steps=2,
            batch_size=4,
            eval_every=2,
            save_every=2,
            log_every=2,
            val_pairs=4,
            cache_dir=str(tmp_path / "cache"),
            device="cpu",
            threads=1,
        ),  # fmt: skip
        progress=False,
    )
    saved = json.loads((vae / "config.json").read_text())
    assert (saved["z_dim"], saved["context_dim"], saved["kind"]) == (3, 2, "vae-run")
    plain = FinetuneConfig(run="r", dataset=str(data), env=SPEC_DOT, out=str(tmp_path / "ft"))
    resolved = resolve_defaults(plain, make_env(SPEC_DOT, horizon=5))
    assert (resolved.epsilon, resolved.horizon, resolved.updates_per_episode) == (0.5, 5, 5)
