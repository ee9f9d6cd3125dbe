"""The push tasks' table, agent controller and block geometry, shared by the env and its exploratory pusher.

:class:`~envs.push.PushEnv` simulates them (``envs.push``); :class:`~envs.push_explorer.ExploratoryPusher`
plans on them (``envs.push_explorer``). Both import from here, and ``envs.push`` imports the explorer, so
the dependency runs one way: ``envs.push`` -> ``envs.push_explorer`` -> ``envs.push_physics``. Nothing here
imports a simulator or TorchRL.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from envs.registry import PUSH_SHAPES

__all__ = [
    "ACTION_SCALE",
    "AGENT_RADIUS",
    "CANVAS",
    "FRAMESKIP",
    "GOAL_OFFSET",
    "K_P",
    "K_V",
    "SHAPES",
    "SIM_DT",
    "SUBSTEPS",
    "WALL_HI",
    "WALL_LO",
    "WALL_RADIUS",
    "BlockGeometry",
]

SHAPES = PUSH_SHAPES  # the registry's push variants; a shape's index is its id in collected data

CANVAS = 512.0
WALL_LO, WALL_HI = 5.0, 506.0
WALL_RADIUS = 2.0
AGENT_RADIUS = 15.0
SIM_DT = 0.01
SUBSTEPS = 10  # 100 Hz simulation under a 10 Hz controller
FRAMESKIP = 5  # low-level actions per action block
ACTION_SCALE = 100.0  # px of target offset per unit of action
GOAL_OFFSET = 25  # low-level steps between the start and the goal state
K_P, K_V = 100.0, 20.0  # the agent's nominal PD gains

# The agent is kinematic, so walls cannot stop it: keep its PD target inside them instead.
_TARGET_LO = WALL_LO + WALL_RADIUS + AGENT_RADIUS
_TARGET_HI = WALL_HI - WALL_RADIUS - AGENT_RADIUS

# Boxes (x0, y0, x1, y1) in px, body frame, y pointing down. See ``BlockGeometry`` for the table.
_BOXES = {
    "T": [(-60, 0, 60, 30), (-15, 30, 15, 120)],
    "L": [(0, 0, 40, 120), (40, 80, 80, 120)],
    "Z": [(0, 0, 80, 40), (40, 40, 120, 80)],
    "plus": [(-60, -20, 60, 20), (-20, -60, 20, -20), (-20, 20, 20, 60)],
    "I": [(-20, -60, 20, 60)],
    "small_T": [(-60, 0, 60, 40), (-20, 40, 20, 80)],
    "square": [(-40, -40, 40, 40)],
}


@dataclass(frozen=True)
class BlockGeometry:
    """Geometry of a pushable block, in its body frame (px, y down, angle as pymunk's).

    The block's pose ``(x, y, angle)`` in the state is the pose of the body origin; pymunk's centre
    of gravity is the area-weighted centroid (mass 1 spread uniformly; for the T that is
    (0, 40.7), where gym-pusht puts the mean of its two boxes' centres, (0, 45)). The T keeps
    gym-pusht's origin (top-centre of the bar) so its states read like gym-pusht's; every other
    shape is re-centred so that its origin is its centroid.

    ========  =====  ===============================================  ==========================
    shape     scale  boxes (x0, y0, x1, y1) before re-centring         origin
    ========  =====  ===============================================  ==========================
    T         30     bar (-60, 0, 60, 30), stem (-15, 30, 15, 120)     bar top-centre
    L         40     leg (0, 0, 40, 120), foot (40, 80, 80, 120)       centroid
    Z         40     (0, 0, 80, 40), (40, 40, 120, 80)                 centroid
    plus      40     (-60, -20, 60, 20), (-20, -60, 20, -20),         centroid
                     (-20, 20, 20, 60)
    I         40     (-20, -60, 20, 60)                                centroid
    small_T   40     bar (-60, 0, 60, 40), stem (-20, 40, 20, 80)      centroid
    square    40     (-40, -40, 40, 40)                                centroid
    ========  =====  ===============================================  ==========================

    Args:
        name (str): one of :data:`SHAPES`.
        polygons (tuple of np.ndarray): convex pieces, each ``(4, 2)`` vertices in the body frame.
        centroid (np.ndarray): ``(2,)`` centre of mass in the body frame.

    Examples:
        >>> geom = BlockGeometry.make("T")
        >>> geom.centroid.round(2)
        array([ 0.  , 40.71])
        >>> geom.world_vertices(np.array([256.0, 256.0, 0.0])).shape
        (8, 2)
    """

    name: str
    polygons: tuple
    centroid: np.ndarray

    @classmethod
    def make(cls, name: str) -> "BlockGeometry":
        if name not in _BOXES:
            raise ValueError(f"Unknown shape {name!r}; expected one of {SHAPES}.")
        boxes = np.asarray(_BOXES[name], dtype=np.float64)
        areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        centres = np.stack([boxes[:, [0, 2]].mean(1), boxes[:, [1, 3]].mean(1)], axis=1)
        centroid = (areas[:, None] * centres).sum(0) / areas.sum()
        if name != "T":
            boxes = boxes - np.tile(centroid, 2)
            centroid = np.zeros(2)
        polygons = tuple(
            np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) for x0, y0, x1, y1 in boxes
        )
        return cls(name=name, polygons=polygons, centroid=centroid)

    @property
    def areas(self) -> np.ndarray:
        return np.array([np.ptp(p[:, 0]) * np.ptp(p[:, 1]) for p in self.polygons])

    def world_polygons(self, pose: np.ndarray) -> list[np.ndarray]:
        """Each convex piece's vertices in world px for a body-origin pose ``(x, y, angle)``."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        rot = np.array([[c, s], [-s, c]])  # right-multiplied: v @ rot == R(angle) v
        return [p @ rot + pose[:2] for p in self.polygons]

    def world_vertices(self, pose: np.ndarray) -> np.ndarray:
        return np.concatenate(self.world_polygons(pose), axis=0)

    def world_centroid(self, pose: np.ndarray) -> np.ndarray:
        c, s = math.cos(pose[2]), math.sin(pose[2])
        x, y = self.centroid
        return np.array([pose[0] + c * x - s * y, pose[1] + s * x + c * y])


def _pd_low_level_step(
    pos: np.ndarray, vel: np.ndarray, action: np.ndarray, k_p: float, k_v: float
) -> tuple[np.ndarray, np.ndarray]:
    """Agent motion over one low-level step, with the arithmetic of ``envs.push.PushEnv.step_low_level``.

    The agent is kinematic, so contacts never change its motion and this is exact.
    """
    target = np.clip(pos + np.clip(action, -1.0, 1.0) * ACTION_SCALE, _TARGET_LO, _TARGET_HI)
    pos, vel = pos.copy(), vel.copy()
    for _ in range(SUBSTEPS):
        vel += (k_p * (target - pos) - k_v * vel) * SIM_DT
        pos += vel * SIM_DT
    return pos, vel
