"""Multi-colour 2D point navigation: a ball of random colour moves among one of 15 wall layouts.

A re-implementation of multiworld's image point-mass env as the CC-RIG experiments configured it
(docs/original-settings.md, "Environments"): pure numpy physics and OpenCV drawing, so it is fast.
"""

from __future__ import annotations

import itertools
from typing import Any

import cv2
import gymnasium as gym
import numpy as np

from ccrig_data.envs import NAV2D as SPEC
from ccrig_data.envs.protocol import ImageGoalEnv

BOUND = 4.0
BALL_RADIUS = 1.2
VIEW_BOUND = 5.2
WALL_HALF_SIZE = 1.5
WALL_HALF_THICKNESS = 0.05
SUCCESS_THRESHOLD = 0.6
WALL_NAMES = ("right", "left", "bottom", "top")
# Config id -> walls present: all subsets of WALL_NAMES of size 0..3, by size, then in
# itertools.combinations order: 0 = none, 1..4 = one wall, 5..10 = two walls, 11..14 = three.
WALL_CONFIGS: tuple[tuple[str, ...], ...] = tuple(
    combo for size in range(4) for combo in itertools.combinations(WALL_NAMES, size)
)
# Each wall as a segment (x0, y0, x1, y1), x0 <= x1 and y0 <= y1, on the central square.
_H = WALL_HALF_SIZE
WALL_SEGMENTS = {
    "right": (_H, -_H, _H, _H),
    "left": (-_H, -_H, -_H, _H),
    "bottom": (-_H, -_H, _H, -_H),
    "top": (-_H, _H, _H, _H),
}
# Fractional bits of the ball's pixel coordinates: small moves still change the image smoothly.
_SHIFT = 4


def _padded_box(wall: str) -> np.ndarray:
    """The region the ball's centre may not enter: the thin wall box grown by the ball radius."""
    x0, y0, x1, y1 = WALL_SEGMENTS[wall]
    pad = WALL_HALF_THICKNESS + BALL_RADIUS
    return np.array([[x0 - pad, y0 - pad], [x1 + pad, y1 + pad]])


class MultiColorNav2DEnv(ImageGoalEnv):
    """Navigate a random-colour ball to a goal position; the context is colour and wall layout.

    Every reset draws the scene with the ball at the centre first and returns that image as
    `info["reset_observation"]`, the episode's s0, then moves the ball to its random start: s0
    shows the colour and the walls, never where the ball happens to start (docs/reproduction.md,
    nav2d).
    """

    metric_names = ("distance", "success")
    context_names = ("color", "walls")
    state_names = ["x", "y"]
    robot_type = SPEC.robot_type
    fps = SPEC.fps
    metadata = {**ImageGoalEnv.metadata, "render_fps": SPEC.fps}

    def __init__(
        self,
        image_size: int = SPEC.image_size,
        horizon: int = SPEC.horizon,
        render_mode: str | None = None,
    ) -> None:
        space = gym.spaces.Box(-BOUND, BOUND, (2,), np.float32)
        super().__init__(image_size, horizon, render_mode, space)
        self._scale = image_size / (2 * VIEW_BOUND)  # pixels per world unit
        self._pos = np.zeros(2)
        self._config = 0
        self._boxes: list[np.ndarray] = []
        self._background = np.full((image_size, image_size, 3), 255, np.uint8)
        self._image = self._background

    # --- gymnasium API -------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        self._color = self.np_random.uniform(0.0, 1.0, 3).astype(np.float32)
        self._config = int(self.np_random.integers(len(WALL_CONFIGS)))
        walls = WALL_CONFIGS[self._config]
        self._boxes = [_padded_box(w) for w in walls]
        self._background = self._draw_walls(walls)
        self._pos = np.zeros(2)  # the scene at reset: the ball at the centre, clear of any wall
        reset_obs = self._observe()
        self._pos = self._free_position()
        self._goal = self.sample_goal()
        self._steps = 0
        obs = self._observe()
        return obs, {**self._info(obs["state"]), "reset_observation": reset_obs}

    # --- goal API (ccrig_data.envs.protocol.GoalEnv) -------------------------------------
    def sample_goal(self) -> np.ndarray:
        return self._free_position().astype(np.float32)

    def render_goal(self, goal: np.ndarray) -> np.ndarray:
        return self._draw(np.asarray(goal, np.float64).reshape(2))

    # --- internals ------------------------------------------------------------------------
    def _inside_wall(self, pos: np.ndarray) -> bool:
        return any(bool(np.all((box[0] < pos) & (pos < box[1]))) for box in self._boxes)

    def _free_position(self) -> np.ndarray:
        pos = self.np_random.uniform(-BOUND, BOUND, 2)
        while self._inside_wall(pos):
            pos = self.np_random.uniform(-BOUND, BOUND, 2)
        return pos

    def _act(self, delta: np.ndarray) -> None:
        """Move one axis at a time, stopping at the first padded wall box the move would enter.

        Per-axis handling lets the ball slide along a wall (as multiworld's point mass does).
        The ball is never strictly inside a box, so the stopping point is the box's near face.
        """
        pos = self._pos.copy()
        for axis in (0, 1):
            other = 1 - axis
            start = pos[axis]
            end = float(np.clip(start + delta[axis], -BOUND, BOUND))
            for lo, hi in self._boxes:
                if not lo[other] < pos[other] < hi[other]:
                    continue
                if start <= lo[axis] < end:
                    end = lo[axis]
                elif end < hi[axis] <= start:
                    end = hi[axis]
            pos[axis] = end
        self._pos = pos

    def _to_pixels(self, xy: np.ndarray) -> tuple[float, float]:
        """World (y up, +-VIEW_BOUND) to image coordinates (row down)."""
        return (xy[0] + VIEW_BOUND) * self._scale, (VIEW_BOUND - xy[1]) * self._scale

    def _draw_walls(self, walls: tuple[str, ...]) -> np.ndarray:
        image = np.full((self.image_size, self.image_size, 3), 255, np.uint8)
        thickness = max(1, round(self.image_size / 48))
        for wall in walls:
            segment = WALL_SEGMENTS[wall]
            ends = [self._to_pixels(np.array(xy)) for xy in (segment[:2], segment[2:])]
            start, end = [(round(x), round(y)) for x, y in ends]
            cv2.line(image, start, end, (0, 0, 0), thickness)
        return image

    def _draw(self, pos: np.ndarray) -> np.ndarray:
        """Draw the ball at `pos` over the walls, anti-aliased at sub-pixel precision."""
        cx, cy = self._to_pixels(pos)
        f = 2**_SHIFT
        image = self._background.copy()
        color = tuple(float(c) for c in self._color * 255.0)
        centre = (round(cx * f), round(cy * f))
        radius = round(BALL_RADIUS * self._scale * f)
        cv2.circle(image, centre, radius, color, -1, cv2.LINE_AA, _SHIFT)
        return image

    def _state(self) -> np.ndarray:
        return self._pos.astype(np.float32)

    def _render(self) -> np.ndarray:
        return self._draw(self._pos)

    def _info(self, state: np.ndarray) -> dict[str, Any]:
        distance = float(np.linalg.norm(state - self._goal))
        return {
            "context": {"color": self._color.copy(), "walls": np.array([self._config], np.float32)},
            "distance": distance,
            "success": float(distance < SUCCESS_THRESHOLD),
        }
