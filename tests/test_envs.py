"""The simulated envs: goal API, determinism, contact-only pushing, walls, rendering."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from ccrig_data.envs import ENV_IDS, make_env
from ccrig_data.envs.nav2d import WALL_CONFIGS, MultiColorNav2DEnv, _padded_box
from ccrig_data.envs.protocol import GoalEnv
from ccrig_data.envs.pusher import HAND_HIGH, HAND_LOW, MultiColorPusherEnv
from ccrig_data.errors import CcrigError

NAMES = list(ENV_IDS)


@pytest.fixture
def pusher():
    env = MultiColorPusherEnv()
    yield env
    env.close()


def _rollout(env: gym.Env, seed: int, steps: int = 5) -> list[dict[str, np.ndarray]]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(0)
    observations = [obs]
    for _ in range(steps):
        observations.append(env.step(rng.uniform(-1, 1, 2).astype(np.float32))[0])
    return observations


@pytest.mark.parametrize("name", NAMES)
def test_make_env_spaces_and_goal_api(name):
    env = make_env(name)
    assert isinstance(env, GoalEnv)
    assert env.action_space == gym.spaces.Box(-1, 1, (2,), np.float32)
    assert env.fps == 10 and isinstance(env.robot_type, str)
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space
    assert len(env.state_names) == obs["state"].shape[0]
    np.testing.assert_array_equal(obs["achieved_goal"], obs["state"])
    goal = env.sample_goal()
    assert goal.dtype == np.float32 and goal.shape == obs["desired_goal"].shape
    env.set_goal(goal)
    obs, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
    np.testing.assert_array_equal(obs["desired_goal"], goal)
    assert reward == pytest.approx(-np.linalg.norm(obs["achieved_goal"] - goal), abs=1e-5)
    assert not terminated and not truncated
    env.close()


def test_make_env_unknown_name():
    with pytest.raises(CcrigError, match="known: pusher, nav2d"):
        make_env("cartpole")


@pytest.mark.parametrize("name", NAMES)
def test_reset_is_deterministic_per_seed(name):
    env_a, env_b = make_env(name), make_env(name)
    for obs_a, obs_b in zip(_rollout(env_a, 3), _rollout(env_b, 3), strict=True):
        np.testing.assert_array_equal(obs_a["image"], obs_b["image"])
        np.testing.assert_array_equal(obs_a["state"], obs_b["state"])
        np.testing.assert_array_equal(obs_a["desired_goal"], obs_b["desired_goal"])
    _, info_a = env_a.reset(seed=7)
    _, info_b = env_b.reset(seed=7)
    for key, value in info_a["context"].items():
        np.testing.assert_array_equal(value, info_b["context"][key])
    colors = {tuple(env_a.reset(seed=s)[1]["context"]["color"]) for s in range(5)}
    assert len(colors) == 5
    colors = {tuple(env_a.reset()[1]["context"]["color"]) for _ in range(5)}
    assert len(colors) == 5, "colours must change across unseeded resets too"
    env_a.close()
    env_b.close()


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("size", [48, 64])
def test_image_shape_and_dtype(name, size):
    env = make_env(name, image_size=size)
    obs, _ = env.reset(seed=0)
    for image in (obs["image"], env.render(), env.render_goal(env.sample_goal())):
        assert image.shape == (size, size, 3) and image.dtype == np.uint8
    assert obs in env.observation_space
    env.close()


@pytest.mark.parametrize("name", NAMES)
def test_info_carries_metrics_and_context(name):
    env = make_env(name)
    _, info_reset = env.reset(seed=0)
    info_step = env.step(env.action_space.sample())[-1]
    for info in (info_reset, info_step):
        assert set(info["context"]) == set(env.context_names)
        for value in info["context"].values():
            assert isinstance(value, np.ndarray) and value.dtype == np.float32
        for metric in env.metric_names:
            assert type(info[metric]) is float
        assert info["success"] in (0.0, 1.0)
    assert info_reset["context"]["color"].shape == (3,)
    assert np.all((0 <= info_reset["context"]["color"]) & (info_reset["context"]["color"] <= 1))
    env.close()


@pytest.mark.parametrize("name,horizon", [("pusher", 7), ("nav2d", 3)])
def test_truncates_at_horizon(name, horizon):
    env = make_env(name, horizon=horizon)
    env.reset(seed=0)
    flags = [env.step(np.zeros(2, np.float32))[2:4] for _ in range(horizon)]
    assert flags == [(False, False)] * (horizon - 1) + [(False, True)]
    env.close()


def test_default_horizons():
    assert make_env("pusher").horizon == 100
    assert make_env("nav2d").horizon == 20


def test_the_built_in_envs_state_their_defaults_once_in_their_spec():
    """Each built-in env's defaults live in its `EnvSpec` (ccrig_data/envs/__init__.py), which
    the env class reads and every stage looks up by name, gymnasium id or the data's robot."""
    from ccrig_data.envs import ENV_IDS, NAV2D, PUSHER, EnvSpec, env_spec

    for name, spec in (("pusher", PUSHER), ("nav2d", NAV2D)):
        env = make_env(name)
        assert (env.horizon, env.fps, env.metadata["render_fps"]) == (spec.horizon, 10, 10)
        assert (env.image_size, env.robot_type) == (spec.image_size, spec.robot_type)
        assert spec.object_metric in env.metric_names
        assert set(spec.other_metrics) <= set(env.metric_names)
        assert env_spec(name) is env_spec(ENV_IDS[name]) is env_spec(None, env.robot_type) is spec
        env.close()
    assert (PUSHER.z_dim, PUSHER.context_dim, PUSHER.vae_z_dim, PUSHER.epsilon) == (6, 4, 4, 0.3)
    assert (NAV2D.z_dim, NAV2D.context_dim, NAV2D.vae_z_dim, NAV2D.epsilon) == (2, 8, 6, 0.2)
    assert (PUSHER.task_horizon, NAV2D.task_horizon) == (100, None)
    unknown = EnvSpec()  # an env without a spec, or one whose module is not here: the defaults
    assert env_spec("no_such_module:Robot-v0") == env_spec(None, "someone_elses_robot") == unknown
    assert (unknown.z_dim, unknown.context_dim, unknown.vae_z_dim) == (6, 4, 4)  # the pusher's
    assert (unknown.epsilon, unknown.image_size, unknown.horizon) == (0.2, 48, None)


# --- pusher ------------------------------------------------------------------------------
def _place(env: MultiColorPusherEnv, hand, puck) -> None:
    env._place(np.asarray(hand, float), np.asarray(puck, float))


def test_hand_pushes_puck_only_on_contact(pusher):
    pusher.reset(seed=0)
    _place(pusher, (-0.1, 0.6), (0.0, 0.6))
    for _ in range(6):
        state = pusher.step(np.array([1.0, 0.0], np.float32))[0]["state"]
    assert state[0] == pytest.approx(0.1)
    assert state[2] > 0.1, "the puck is pushed ahead of the hand"
    assert abs(state[3] - 0.6) < 0.01
    assert pusher.step(np.zeros(2, np.float32))[-1]["hand_puck_distance"] < 0.08

    rest = state[2:].copy()
    for _ in range(5):
        state = pusher.step(np.array([-1.0, 0.3], np.float32))[0]["state"]
    np.testing.assert_allclose(state[2:], rest, atol=1e-4)
    assert state[0] < 0.0


def test_hand_stays_in_bounds(pusher):
    pusher.reset(seed=1)
    for action in ([1, 1], [-1, -1], [1, -1], [-1, 1]):
        for _ in range(8):
            state = pusher.step(np.array(action, np.float32) * 2)[0]["state"]
            assert np.all(HAND_LOW - 1e-6 <= state[:2]) and np.all(state[:2] <= HAND_HIGH + 1e-6)
        np.testing.assert_allclose(state[:2], np.where(np.array(action) > 0, HAND_HIGH, HAND_LOW))


def test_pusher_reset_does_not_overlap(pusher):
    for seed in range(20):
        obs, info = pusher.reset(seed=seed, options={"random_start": True})
        assert info["hand_puck_distance"] > 0.065
        assert np.all(HAND_LOW <= obs["state"][:2]) and np.all(obs["state"][:2] <= HAND_HIGH)


def test_pusher_tasks_start_fixed_and_ask_for_reachable_pucks(pusher):
    """A task starts where the authors' did; its puck goal is one the hand can push to."""
    from ccrig_data.envs.pusher import HAND_RADIUS, PUCK_RADIUS

    reach = HAND_HIGH[0] + HAND_RADIUS + PUCK_RADIUS
    starts, goals = [], []
    for seed in range(50):
        obs, _ = pusher.reset(seed=seed)
        starts.append(obs["state"])
        goals.append(obs["desired_goal"])
        random_start = pusher.reset(seed=seed, options={"random_start": True})[0]["state"]
        starts.append(random_start)
    fixed, scattered = np.array(starts[0::2]), np.array(starts[1::2])
    np.testing.assert_allclose(fixed, np.tile([0.0, 0.5, 0.0, 0.6], (50, 1)), atol=1e-3)
    assert scattered[:, 2].std() > 0.05  # collection's random starts still cover the table
    goals = np.array(goals)
    assert np.abs(goals[:, 2]).max() <= reach - 0.01 and np.abs(goals[:, 2]).max() > 0.1


def test_pusher_render_goal_keeps_state(pusher):
    obs, _ = pusher.reset(seed=2)
    qpos, qvel = pusher.data.qpos.copy(), pusher.data.qvel.copy()
    goal = np.array([0.05, 0.55, -0.15, 0.68], np.float32)
    goal_image = pusher.render_goal(goal)
    np.testing.assert_array_equal(pusher.data.qpos, qpos)
    np.testing.assert_array_equal(pusher.data.qvel, qvel)
    np.testing.assert_array_equal(pusher._state(), obs["state"])
    np.testing.assert_array_equal(pusher._render(), obs["image"])
    assert np.abs(goal_image.astype(int) - obs["image"].astype(int)).max() > 50

    # The goal image equals the image of the scene actually brought to the goal.
    _place(pusher, goal[:2], goal[2:])
    np.testing.assert_array_equal(pusher._render(), goal_image)


def test_puck_is_drawn_in_the_episode_colour(pusher):
    goal = np.array([0.0, 0.7, 0.0, 0.6], np.float32)
    images, colors = [], []
    for seed in range(3):
        colors.append(pusher.reset(seed=seed)[1]["context"]["color"])
        images.append(pusher.render_goal(goal).astype(int))
    # The puck's top face at the image centre: its channel order follows the colour's.
    for image, color in zip(images, colors, strict=True):
        centre = image[23, 24]
        assert np.argmax(centre) == np.argmax(color) and np.argmin(centre) == np.argmin(color)
    assert np.abs(images[0] - images[1]).max() > 30


def test_camera_sees_whole_puck_range(pusher):
    pusher.reset(seed=0)
    pusher.model.geom_rgba[pusher._puck_geom, :3] = (1.0, 0.0, 0.0)
    far_hand = np.array([0.0, 0.7])
    empty = pusher.render_goal(np.array([*far_hand, 5.0, 5.0]))

    def puck_pixels(x: float, y: float) -> np.ndarray:
        image = pusher.render_goal(np.array([*far_hand, x, y]))
        return np.abs(image.astype(int) - empty.astype(int)).sum(-1) > 30

    centre = puck_pixels(0.0, 0.6).sum()
    assert centre > 10
    for x in (-0.19, 0.19):
        for y in (0.51, 0.69):
            changed = puck_pixels(x, y)
            # Perspective shrinks the far side, but a cut-off puck would lose far more.
            assert changed.sum() >= 0.6 * centre
            border = np.concatenate([changed[0], changed[-1], changed[:, 0], changed[:, -1]])
            assert not border.any(), "the puck touches the image border"


# --- nav2d -------------------------------------------------------------------------------
def _nav_with_walls(walls: tuple[str, ...], pos) -> MultiColorNav2DEnv:
    """A reset nav2d env forced to the given wall layout and position."""
    env = MultiColorNav2DEnv()
    env.reset(seed=0)
    env._config = WALL_CONFIGS.index(walls)
    env._boxes = [_padded_box(w) for w in walls]
    env._background = env._draw_walls(walls)
    env._pos = np.asarray(pos, float)
    return env


def test_wall_configs_are_all_small_subsets():
    assert len(WALL_CONFIGS) == 15 and len(set(WALL_CONFIGS)) == 15
    assert WALL_CONFIGS[0] == () and [len(c) for c in WALL_CONFIGS[1:5]] == [1] * 4
    assert all(len(c) == 2 for c in WALL_CONFIGS[5:11])
    assert all(len(c) == 3 for c in WALL_CONFIGS[11:])


def test_walls_block_the_ball():
    env = _nav_with_walls(("right",), (-3.5, 0.0))
    for _ in range(10):
        obs = env.step(np.array([1.0, 0.0], np.float32))[0]
        assert obs["state"][0] <= 1.5 - 1.2 + 1e-5, "the ball crossed the right wall"
    assert obs["state"][0] > 0.0, "the ball stops at the wall, not before it"
    # Sliding along the wall: pushing diagonally still moves the ball in y.
    y_before = obs["state"][1]
    obs = env.step(np.array([1.0, 1.0], np.float32))[0]
    assert obs["state"][1] == pytest.approx(y_before + 1.0)
    # Above the wall's padded end the ball passes.
    env._pos = np.array([-3.5, 3.0])
    for _ in range(10):
        obs = env.step(np.array([1.0, 0.0], np.float32))[0]
    assert obs["state"][0] == pytest.approx(4.0)


def test_ball_moves_freely_without_walls():
    env = _nav_with_walls((), (-3.5, 0.0))
    for _ in range(10):
        obs = env.step(np.array([1.0, 0.0], np.float32))[0]
    assert obs["state"][0] == pytest.approx(4.0)
    obs = env.step(np.array([-3.0, 0.5], np.float32))[0]
    np.testing.assert_allclose(obs["state"], [3.0, 0.5], atol=1e-6)


def test_nav_starts_and_goals_avoid_walls():
    env = MultiColorNav2DEnv()
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        for pos in (obs["state"], obs["desired_goal"], env.sample_goal()):
            assert not env._inside_wall(pos.astype(float))


def test_nav_render_goal_draws_ball_at_goal():
    env = MultiColorNav2DEnv()
    obs, info = env.reset(seed=4)
    state = obs["state"].copy()
    goal = -state  # the ball's mirror image: far from the current position
    image = env.render_goal(goal)
    np.testing.assert_array_equal(env._pos.astype(np.float32), state)
    np.testing.assert_array_equal(env.render(), obs["image"])
    color = np.rint(info["context"]["color"] * 255)

    def pixel(img, xy):
        col = int((xy[0] + 5.2) / 10.4 * 48)
        row = int((5.2 - xy[1]) / 10.4 * 48)
        return img[row, col].astype(float)

    np.testing.assert_allclose(pixel(image, goal), color, atol=2)
    np.testing.assert_allclose(pixel(obs["image"], state), color, atol=2)
    assert np.abs(pixel(obs["image"], goal) - color).max() > 2


def test_nav_s0_shows_the_context_with_the_ball_at_the_centre_whatever_the_start():
    """The episode's s0 (`reset_observation`) holds colour and walls only: the start is elsewhere."""
    env = MultiColorNav2DEnv()
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        s0 = info["reset_observation"]
        np.testing.assert_array_equal(s0["state"], [0.0, 0.0])
        np.testing.assert_array_equal(s0["image"], env.render_goal(np.zeros(2)))
        assert not np.array_equal(obs["image"], s0["image"])


def test_evaluation_takes_s0_from_the_reset_observation():
    from ccrig_train.latents import Observer
    from ccrig_train.rollouts import StillPolicy, rollouts

    class RecordingObserver(Observer):
        def reset_batch(self, context_images: np.ndarray) -> None:
            self.s0 = np.array(context_images)
            super().reset_batch(context_images)

    observer = RecordingObserver("oracle")
    envs = [make_env("nav2d"), make_env("nav2d")]
    rollouts(StillPolicy(envs[0].action_space), envs, [7, 8], 2, observer)
    for s0, seed in zip(observer.s0, [7, 8], strict=True):
        _, info = make_env("nav2d").reset(seed=seed)
        np.testing.assert_array_equal(s0, info["reset_observation"]["image"])


@pytest.mark.parametrize("name", NAMES)
def test_render_goal_does_not_perturb_the_rollout(name):
    """A rollout with render_goal calls in between equals one without (physics state intact)."""
    env_a, env_b = make_env(name), make_env(name)
    env_a.reset(seed=5)
    env_b.reset(seed=5)
    for action in ([1, 0], [0.5, 1], [-1, -0.2], [0, 0]):
        env_b.render_goal(env_b.sample_goal())
        obs_a = env_a.step(np.array(action, np.float32))[0]
        obs_b = env_b.step(np.array(action, np.float32))[0]
        np.testing.assert_array_equal(obs_a["state"], obs_b["state"])
        np.testing.assert_array_equal(obs_a["image"], obs_b["image"])


class HalfGoalEnv(gym.Env):
    """A user's env that forgot most of the goal API (defined outside the package)."""

    horizon = 5
    fps = 10

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(0, 1, (2,))
        self.action_space = gym.spaces.Box(-1, 1, (2,))

    def sample_goal(self):
        return np.zeros(2, np.float32)


def test_the_env_factory_names_what_a_user_env_lacks():
    from ccrig_data.envs import make_env

    gym.register("test/HalfGoal-v0", entry_point=HalfGoalEnv)
    with pytest.raises(CcrigError) as err:
        make_env("test/HalfGoal-v0", image_size=64, horizon=3)  # sizes it does not take: not given
    message = str(err.value)
    assert "lacks part of the goal API" in message
    for missing in ("set_goal", "render_goal", "robot_type", "metric_names", "context_names"):
        assert missing in message
    assert "sample_goal," not in message and "horizon," not in message
    assert make_env("nav2d", image_size=32, horizon=3).observation_space["image"].shape == (
        32,
        32,
        3,
    )


def test_software_rendering_runs_in_the_calling_thread_unless_the_user_says_otherwise():
    """llvmpipe's per-core render threads cost more than they save on 48-px frames: importing
    the envs defaults LP_NUM_THREADS to 0, and leaves a user's own value alone."""
    import os
    import subprocess
    import sys

    code = "import os, ccrig_data.envs; print(os.environ['LP_NUM_THREADS'])"
    env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"}
    for preset, expected in ((None, "0"), ("3", "3")):
        run_env = env if preset is None else env | {"LP_NUM_THREADS": preset}
        out = subprocess.run(
            [sys.executable, "-c", code], env=run_env, capture_output=True, text=True
        )
        assert out.stdout.strip() == expected, out.stderr
