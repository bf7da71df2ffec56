"""The simulated excavator's execution error: where a stone is really released.

Paper, "Robotic stone wall assembly": the median positional error of each settled stone with
respect to its planned pose was 0.108 m and the mean pose error (Eq. 12) (0.128 +- 0.088 m,
0.218 +- 0.172) on the freestanding wall. Part of that is the machine (arm deflection, the
stone shifting in the grasp: "unpredictable settling occurs that causes the stone to translate or
rotate slightly", "Refinement"), part is the stone settling after release, which the physics
simulates. The defaults below are the machine's share, chosen so that the simulated settled
errors land near the paper's (see `benchmarks/freestanding_wall.py`).

The released stone is then moved back along its approach direction until it clears the ground
and the stones already there, as the machine lowering it along the approach would stop at first
contact.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drystone.errors import InputError
from drystone.geometry.distance_field import sample_together
from drystone.geometry.transforms import (
    invert_transform,
    random_rotation,
    rotation_about_axis,
    transform_points,
)


@dataclass(frozen=True, kw_only=True)
class ExecutionErrorConfig:
    """Release error of the machine (module docstring)."""

    position_sigma_m: float = 0.05
    """Standard deviation of the horizontal release error along each of x and y."""
    vertical_sigma_m: float = 0.01
    """Standard deviation of the vertical release error."""
    rotation_sigma_deg: float = 5.0
    """Standard deviation of the release rotation angle (about a uniformly random axis)."""
    clearance_m: float = 0.005
    """The stone is released this far clear of everything it would otherwise touch."""
    max_backoff_m: float = 0.6
    """Longest move back along the approach direction to find clearance."""

    def __post_init__(self) -> None:
        for name in ("position_sigma_m", "vertical_sigma_m", "rotation_sigma_deg", "clearance_m", "max_backoff_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be >= 0, got {value}")

    def to_dict(self) -> dict:
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


def perturbed_pose(T_planned: np.ndarray, *, rng: np.random.Generator, config: ExecutionErrorConfig = ExecutionErrorConfig()) -> np.ndarray:
    """The planned pose moved and turned by the machine's error, about the stone's centroid."""
    T = np.array(T_planned, dtype=float)
    axis = random_rotation(rng)[:, 0]
    angle = np.deg2rad(rng.normal(0.0, config.rotation_sigma_deg)) if config.rotation_sigma_deg > 0 else 0.0
    T[:3, :3] = rotation_about_axis(axis, angle) @ T[:3, :3]
    T[:3, 3] += np.array([rng.normal(0.0, config.position_sigma_m), rng.normal(0.0, config.position_sigma_m),
                          rng.normal(0.0, config.vertical_sigma_m)])
    return T


def back_off(
    points_stone: np.ndarray,
    T_world_stone: np.ndarray,
    direction: np.ndarray,
    obstacles: Sequence[tuple[object, np.ndarray]],
    ground_height,
    *,
    config: ExecutionErrorConfig = ExecutionErrorConfig(),
) -> tuple[np.ndarray, float]:
    """Move the stone along ``direction`` (unit, world) until its ``points_stone`` clear the ground
    (``ground_height(xy) -> z``) and every obstacle ((distance field in its own frame, T_world_obstacle))
    by config.clearance_m. Returns the new pose and the distance moved (max_backoff_m when it never cleared)."""
    direction = np.asarray(direction, dtype=float)
    if not np.all(np.isfinite(direction)) or np.linalg.norm(direction) < 1e-9:
        direction = np.array([0.0, 0.0, 1.0])
    direction = direction / np.linalg.norm(direction)
    T = np.array(T_world_stone, dtype=float)
    step = 0.01
    obstacles = _reachable(transform_points(T, points_stone), direction * (config.max_backoff_m + step), obstacles,
                           config.clearance_m)
    to_obstacle = [invert_transform(T_world_obstacle) for _, T_world_obstacle in obstacles]
    rotated = points_stone @ T[:3, :3].T  # transform_points without the translation, which the steps change
    moved = 0.0
    while True:
        # The next _BATCH positions of the 1 cm steps at once (the last one where the longest
        # move is reached), then the first that clears, as if they were tried one by one.
        states = []
        while len(states) < _BATCH:
            states.append((T[:3, 3].copy(), moved))
            if moved >= config.max_backoff_m:
                break
            T[:3, 3] += step * direction
            moved += step
        world = (rotated[None] + np.array([t for t, _ in states])[:, None, :]).reshape(-1, 3)
        worst = (world[:, 2] - ground_height(world[:, :2])).reshape(len(states), -1).min(axis=1)
        for (field, _), T_obstacle_world in zip(obstacles, to_obstacle):
            (distance, _), = sample_together((field,), transform_points(T_obstacle_world, world))
            worst = np.minimum(worst, distance.reshape(len(states), -1).min(axis=1))
        clear = np.flatnonzero(worst >= config.clearance_m)
        if len(clear) or states[-1][1] >= config.max_backoff_m:
            translation, moved = states[int(clear[0])] if len(clear) else states[-1]
            T[:3, 3] = translation
            return T, moved


_BATCH = 8
"""Back-off positions tried at once: one lookup per obstacle for all of them, most stones clear
within a few centimetres."""


def _reachable(world_points: np.ndarray, sweep: np.ndarray, obstacles: Sequence[tuple[object, np.ndarray]],
               clearance_m: float) -> list[tuple[object, np.ndarray]]:
    """The obstacles that might come within ``clearance_m`` of the points as they move by up to
    ``sweep``. Exact pruning: outside its grid a field samples at least its smallest border value
    plus the distance to the grid box, and no point of the sweep comes nearer the box than the
    sweep's bounding box comes to the box's world bounding box."""
    low = world_points.min(axis=0) + np.minimum(sweep, 0.0)
    high = world_points.max(axis=0) + np.maximum(sweep, 0.0)
    kept = []
    for field, T_world_obstacle in obstacles:
        box = transform_points(np.asarray(T_world_obstacle, dtype=float), field.box_corners)
        gap = np.maximum(0.0, np.maximum(box.min(axis=0) - high, low - box.max(axis=0)))
        separation = float(np.sqrt(gap @ gap))
        if separation == 0.0 or separation + field.border_min_m < clearance_m:
            kept.append((field, T_world_obstacle))
    return kept
