"""Multi-colour pusher: a mocap-driven hand pushes a puck whose colour changes every episode.

A stand-in for multiworld's Sawyer pusher (see docs/original-settings.md, "Environments"): only the
hand matters, not the arm, so the hand is a geom on a mocap body moved in the table plane.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from ccrig_data.envs import PUSHER as SPEC
from ccrig_data.envs.protocol import ImageGoalEnv

TIMESTEP = 0.002
SUBSTEPS = 50
# The hand is moved towards its target in this many equal increments per env step, so it sweeps
# through the puck instead of jumping 4 cm at once.
MOVE_CHUNKS = 10
ACTION_SCALE = 0.04
HAND_Z = 0.06
HAND_RADIUS = 0.015
PUCK_RADIUS = 0.05
PUCK_HALF_HEIGHT = 0.015
HAND_LOW, HAND_HIGH = np.array([-0.1, 0.5]), np.array([0.1, 0.7])
PUCK_LOW, PUCK_HIGH = np.array([-0.19, 0.51]), np.array([0.19, 0.69])
# Tasks (reset without `random_start`, as evaluation and finetuning do): the authors' start, the
# puck at (0, 0.6) and the hand below it, and puck goals the hand can push the puck to. The hand
# (|x| <= 0.1, radius 0.015) touches a puck of radius 0.05 only while the puck's centre is
# within |x| <= 0.165, so the authors' goal range |x| <= 0.19 made ~24% of tasks unsolvable.
PUCK_START = np.array([0.0, 0.6])
HAND_START = np.array([0.0, 0.5])
PUCK_GOAL_LOW, PUCK_GOAL_HIGH = np.array([-0.15, 0.51]), np.array([0.15, 0.69])
HAND_GOAL_LOW, HAND_GOAL_HIGH = np.array([-0.05, 0.55]), np.array([0.05, 0.65])
TABLE_LOW, TABLE_HIGH = np.array([-1.2, -0.6]), np.array([1.2, 1.8])
SETTLE_SUBSTEPS = 25
SUCCESS_THRESHOLD = 0.06

# The hand is a vertical capsule hanging from the mocap body at z = HAND_Z; its tip stops 5 mm
# above the table, below the puck's top (3 cm), so it pushes the puck without touching the table.
# Shadows, multisampling and finely tessellated primitives make software (llvmpipe) rendering
# several times slower and are invisible at 48x48, so they are turned off / coarse.
# The camera looks along +y, pitched 45 degrees down, centred on the puck range.
_XML = f"""
<mujoco model="ccrig_multicolor_pusher">
  <option timestep="{TIMESTEP}"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="4" numquads="1"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
  </visual>
  <worldbody>
    <light directional="true" pos="0 0.3 1" dir="0 0.3 -1" diffuse="0.35 0.35 0.35"
           specular="0 0 0"/>
    <camera name="topview" pos="0 0.09 0.51" xyaxes="1 0 0 0 0.7071 0.7071" fovy="45"/>
    <geom name="table" type="plane" pos="0 0.6 0" size="1.2 1.2 0.01"
          rgba="0.5 0.5 0.5 1" friction="0.6 0.005 0.0001"/>
    <body name="hand" mocap="true" pos="0 0.6 {HAND_Z}">
      <geom name="hand" type="capsule" fromto="0 0 0 0 0 -0.04" size="{HAND_RADIUS}"
            rgba="0.1 0.1 0.12 1" friction="0.6 0.005 0.0001"/>
      <geom name="wrist" type="sphere" size="0.022" contype="0" conaffinity="0"
            rgba="0.1 0.1 0.12 1"/>
    </body>
    <body name="puck" pos="0 0.6 {PUCK_HALF_HEIGHT}">
      <freejoint name="puck"/>
      <geom name="puck" type="cylinder" size="{PUCK_RADIUS} {PUCK_HALF_HEIGHT}" mass="0.1"
            rgba="1 0 0 1" friction="0.6 0.005 0.0001"/>
    </body>
  </worldbody>
</mujoco>
"""


class MultiColorPusherEnv(ImageGoalEnv):
    """Push a random-colour puck; goals are hand and puck positions, the context is the colour.

    `reset()` starts a task from the authors' fixed start; `reset(options={"random_start":
    True})` then moves hand and puck anywhere (random-interaction collection: the data then
    covers every puck position a goal can ask for), `"agent"` the hand only (the puck stays at
    the task start, as in the authors' random data), and returns the task start it moved from as
    `info["reset_observation"]`, the episode's context s0 (the authors' s0 at reset).
    """

    metric_names = ("hand_distance", "puck_distance", "hand_puck_distance", "success")
    context_names = ("color",)
    state_names = ["hand_x", "hand_y", "puck_x", "puck_y"]
    robot_type = SPEC.robot_type
    fps = SPEC.fps
    metadata = {**ImageGoalEnv.metadata, "render_fps": SPEC.fps}

    def __init__(
        self,
        image_size: int = SPEC.image_size,
        horizon: int = SPEC.horizon,
        render_mode: str | None = None,
    ) -> None:
        state_low = np.concatenate([HAND_LOW, TABLE_LOW]).astype(np.float32)
        state_high = np.concatenate([HAND_HIGH, TABLE_HIGH]).astype(np.float32)
        space = gym.spaces.Box(state_low, state_high, dtype=np.float32)
        super().__init__(image_size, horizon, render_mode, space)
        self.model = mujoco.MjModel.from_xml_string(_XML)
        self.data = mujoco.MjData(self.model)
        self._puck_geom = self.model.geom("puck").id
        self._puck_qpos = self.model.jnt_qposadr[self.model.joint("puck").id]
        self._renderer: mujoco.Renderer | None = None
        self._image = np.zeros((image_size, image_size, 3), np.uint8)

    # --- gymnasium API -------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        mujoco.mj_resetData(self.model, self.data)
        self._color = rng.uniform(0.0, 1.0, 3).astype(np.float32)
        self.model.geom_rgba[self._puck_geom, :3] = self._color
        self._place(HAND_START, PUCK_START)
        mujoco.mj_step(self.model, self.data, nstep=SETTLE_SUBSTEPS)
        self._goal = self.sample_goal()
        self._steps = 0
        obs = self._observe()
        info = self._info(obs["state"])
        start = (options or {}).get("random_start")
        if start:
            hand = rng.uniform(HAND_LOW, HAND_HIGH)
            puck = PUCK_START if start == "agent" else rng.uniform(PUCK_LOW, PUCK_HIGH)
            while np.linalg.norm(puck - hand) < PUCK_RADIUS + HAND_RADIUS + 0.01:
                if start == "agent":
                    hand = rng.uniform(HAND_LOW, HAND_HIGH)
                else:
                    puck = rng.uniform(PUCK_LOW, PUCK_HIGH)
            self._place(hand, puck)
            mujoco.mj_step(self.model, self.data, nstep=SETTLE_SUBSTEPS)
            reset_obs, obs = obs, self._observe()
            info = {**self._info(obs["state"]), "reset_observation": reset_obs}
        return obs, info

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # --- goal API (ccrig_data.envs.protocol.GoalEnv) -------------------------------------
    def sample_goal(self) -> np.ndarray:
        hand = self.np_random.uniform(HAND_GOAL_LOW, HAND_GOAL_HIGH)
        puck = self.np_random.uniform(PUCK_GOAL_LOW, PUCK_GOAL_HIGH)
        return np.concatenate([hand, puck]).astype(np.float32)

    def render_goal(self, goal: np.ndarray) -> np.ndarray:
        """Render hand and puck at `goal`, then restore the exact physics state: all of what
        integration reads (MuJoCo's mjSTATE_INTEGRATION: positions, velocities, mocap, the
        solver's warm start, ...), so the next step is the one it would have been on every
        MuJoCo release (restoring qpos/qvel/mocap alone was exact on 4.0, not on 3.x)."""
        goal = np.asarray(goal, np.float64).reshape(4)
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        saved = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, saved, spec)
        self._place(goal[:2], goal[2:])
        image = self._render()
        mujoco.mj_setState(self.model, self.data, saved, spec)
        mujoco.mj_forward(self.model, self.data)
        return image

    # --- internals ------------------------------------------------------------------------
    def _act(self, action: np.ndarray) -> None:
        start = self.data.mocap_pos[0, :2].copy()
        target = np.clip(start + action * ACTION_SCALE, HAND_LOW, HAND_HIGH)
        for i in range(1, MOVE_CHUNKS + 1):
            self.data.mocap_pos[0, :2] = start + (target - start) * (i / MOVE_CHUNKS)
            mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS // MOVE_CHUNKS)

    def _place(self, hand: np.ndarray, puck: np.ndarray) -> None:
        """Put the hand and a resting, upright puck at the given xy positions."""
        self.data.mocap_pos[0] = (hand[0], hand[1], HAND_Z)
        q = self._puck_qpos
        self.data.qpos[q : q + 7] = (puck[0], puck[1], PUCK_HALF_HEIGHT, 1.0, 0.0, 0.0, 0.0)
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _state(self) -> np.ndarray:
        q = self._puck_qpos
        state = np.concatenate([self.data.mocap_pos[0, :2], self.data.qpos[q : q + 2]])
        return state.astype(np.float32)

    def _render(self) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera="topview")
        return self._renderer.render()

    def _info(self, state: np.ndarray) -> dict[str, Any]:
        hand_distance = float(np.linalg.norm(state[:2] - self._goal[:2]))
        puck_distance = float(np.linalg.norm(state[2:] - self._goal[2:]))
        return {
            "context": {"color": self._color.copy()},
            "hand_distance": hand_distance,
            "puck_distance": puck_distance,
            "hand_puck_distance": float(np.linalg.norm(state[:2] - state[2:])),
            "success": float(hand_distance + puck_distance < SUCCESS_THRESHOLD),
        }
