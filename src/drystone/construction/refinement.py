"""Refining a released stone's pose from the LiDAR map (paper, "Refinement").

Points belonging to the ground or to previously refined stones are segmented out of the map
first (here: every point within ``exclude_distance_m`` of the ground height field or of a known
stone, by that stone's own distance field at its believed pose). A point cloud sampled on the
stone's mesh is then registered to what is left near its approximate pose by point-to-plane ICP
(open3d, legacy API: ARCHITECTURE.md), coarse to fine, with a robust (Tukey) loss so that map
points of a neighbour whose twin pose is a little off do not drag the stone.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from drystone.errors import InputError
from drystone.geometry.distance_field import sample_together
from drystone.geometry.sampling import sample_surface_by_density
from drystone.geometry.transforms import (
    invert_transform,
    rotation_about_axis,
    transform_points,
)
from drystone.planning.scene import PlacedStone
from drystone.sim.physics import HeightField
from drystone.stones.record import Stone


@dataclass(frozen=True, kw_only=True)
class RefinementConfig:
    """ICP refinement settings (the paper gives none; chosen for 1 cm LiDAR noise and ~0.1 m release error)."""

    crop_margin_m: float = 0.25
    """Map points further than the stone's bounding radius plus this from its approximate centroid are ignored."""
    exclude_distance_m: float = 0.03
    """Map points this close to the ground or to a previously refined stone are removed before ICP."""
    correspondence_m: tuple[float, ...] = (0.1, 0.05, 0.02)
    """Maximum correspondence distance of each ICP stage, coarse to fine (the release error is ~0.1 m)."""
    iterations_per_stage: int = 30
    start_offsets_m: float = 0.12
    """ICP starts from the approximate pose and from it moved by this along x and y (a 3 x 3 grid):
    a stone that moved further than the first correspondence distance while settling is still found."""
    start_yaws_deg: tuple[float, ...] = (-15.0, 0.0, 15.0)
    """... and turned by these about the vertical."""
    fine_starts: int = 3
    """The starts whose first stage fits the most sample points are refined to the end (and the
    approximate pose itself, always), and the one that fits the most at the last stage is kept.
    With 1 (the first stage alone choosing) a stone was refined 25 deg wrong in 1 of 3 scans of
    the demo build's 11th placement (inlier fraction 0.40 at 2 cm against 0.63 at the true pose):
    at 10 cm a wrong start fits about as many points, and the twin's wrong stone misled the
    planner into 9 placements that fell."""
    sample_density_per_m2: float = 1500.0
    """Points sampled on the stone mesh for ICP (per m^2 of surface)."""
    min_points: int = 60
    """Fewer map points near the stone than this: no refinement (the approximate pose is kept)."""

    def __post_init__(self) -> None:
        if not self.correspondence_m or min(self.correspondence_m) <= 0:
            raise InputError(f"correspondence_m must be positive distances, got {self.correspondence_m}")
        if self.crop_margin_m < 0 or self.exclude_distance_m < 0 or self.min_points < 3:
            raise InputError("crop_margin_m and exclude_distance_m must be >= 0 and min_points >= 3")
        if self.fine_starts < 1:
            raise InputError(f"fine_starts must be >= 1, got {self.fine_starts}")


@dataclass(frozen=True, kw_only=True, eq=False)
class Refinement:
    """Outcome of one refinement."""

    T_world_stone: np.ndarray
    """The refined pose (the approximate pose when not ok)."""
    ok: bool
    reason: str
    points_used: int
    """Map points left near the stone after segmentation."""
    rmse_m: float
    """ICP inlier RMSE of the last stage."""
    fitness: float
    """Fraction of the stone's sample points with a map point within the last stage's distance."""


def segment_out_known(points: np.ndarray, *, ground: HeightField | None, known: Sequence[PlacedStone],
                      distance_m: float) -> np.ndarray:
    """(N,) bool: the points NOT within ``distance_m`` of the ground or of a known stone."""
    points = np.asarray(points, dtype=float)
    keep = np.ones(len(points), dtype=bool)
    if ground is not None and len(points):
        keep &= points[:, 2] > ground_height(ground, points[:, :2]) + distance_m
    for placed in known:
        if not keep.any():
            break
        index = np.flatnonzero(keep)
        local = transform_points(invert_transform(placed.T_world_stone), points[index])
        (distance, _), = sample_together((placed.stone.distance_field,), local)
        keep[index[distance < distance_m]] = False
    return keep


def ground_height(ground: HeightField, xy: np.ndarray) -> np.ndarray:
    """Bilinear height of the ground at world (x, y) (N, 2), clamped to the grid (`HeightField.height_at`)."""
    return ground.height_at(xy)


@contextmanager
def _one_thread(o3d) -> Iterator[None]:
    """open3d sums ICP's normal equations over its threads in an order that depends on the
    schedule, so the same refinement differs in the last digits from run to run (up to 7e-16 over
    8 repeats under load, measured), and the closed loop's chaos grows that into another wall.
    With one thread it is the same every time (and about 6 % slower: 1.8 s against 1.7 s)."""
    threads = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(threads)


def refine_pose(
    stone: Stone,
    T_approximate: np.ndarray,
    map_points: np.ndarray,
    *,
    ground: HeightField | None,
    known: Sequence[PlacedStone] = (),
    rng: np.random.Generator,
    config: RefinementConfig = RefinementConfig(),
) -> Refinement:
    """Register ``stone`` to the map near ``T_approximate`` (module docstring); the same inputs
    give the same pose, to the last digit."""
    import open3d as o3d

    with _one_thread(o3d):
        return _refine_pose(o3d, stone, T_approximate, map_points, ground=ground, known=known, rng=rng, config=config)


def _refine_pose(o3d, stone: Stone, T_approximate: np.ndarray, map_points: np.ndarray, *, ground: HeightField | None,
                 known: Sequence[PlacedStone], rng: np.random.Generator, config: RefinementConfig) -> Refinement:
    T_approximate = np.asarray(T_approximate, dtype=float)
    points = np.asarray(map_points, dtype=float)
    radius = float(np.linalg.norm(stone.low_vertices, axis=1).max())
    near = np.linalg.norm(points - T_approximate[:3, 3], axis=1) <= radius + config.crop_margin_m
    points = points[near]
    points = points[segment_out_known(points, ground=ground, known=known, distance_m=config.exclude_distance_m)]
    if len(points) < config.min_points:
        return Refinement(T_world_stone=T_approximate, ok=False, points_used=len(points), rmse_m=float("nan"), fitness=0.0,
                          reason=f"only {len(points)} map points near the stone (need {config.min_points})")
    samples, _, _ = sample_surface_by_density(stone.vertices, stone.faces, config.sample_density_per_m2, rng=rng)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(samples))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.08, max_nn=30))
    target.orient_normals_towards_camera_location(T_approximate[:3, 3])
    # Normals pointed at the stone's centre face inward; ICP point-to-plane needs only the line.
    registration = o3d.pipelines.registration

    def icp(start: np.ndarray, distance: float):
        return registration.registration_icp(
            source, target, distance, start,
            registration.TransformationEstimationPointToPlane(registration.TukeyLoss(k=0.5 * distance)),
            registration.ICPConvergenceCriteria(max_iteration=config.iterations_per_stage))

    coarse = []  # (first-stage fitness, is the approximate pose, result)
    steps = (-config.start_offsets_m, 0.0, config.start_offsets_m) if config.start_offsets_m > 0 else (0.0,)
    for yaw in config.start_yaws_deg or (0.0,):
        R = rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.deg2rad(yaw))
        for dx in steps:
            for dy in steps:
                start = T_approximate.copy()
                start[:3, :3] = R @ start[:3, :3]
                start[:3, 3] += np.array([dx, dy, 0.0])
                first = icp(start, config.correspondence_m[0])
                coarse.append((first.fitness, yaw == 0.0 and dx == 0.0 and dy == 0.0, first))
    order = sorted(range(len(coarse)), key=lambda k: -coarse[k][0])  # stable: grid order on ties
    chosen = order[:config.fine_starts] + [k for k in order[config.fine_starts:] if coarse[k][1]]
    result, T = None, None
    for k in chosen:
        candidate = coarse[k][2]
        T_candidate = np.asarray(candidate.transformation, dtype=float).copy()
        for distance in config.correspondence_m[1:]:
            candidate = icp(T_candidate, distance)
            T_candidate = np.asarray(candidate.transformation, dtype=float).copy()
        if result is None or candidate.fitness > result.fitness + 1e-9:
            result, T = candidate, T_candidate
    assert result is not None and T is not None
    if result.fitness <= 0.0:
        return Refinement(T_world_stone=T_approximate, ok=False, points_used=len(points), rmse_m=float("nan"), fitness=0.0,
                          reason="ICP found no correspondences")
    T[:3, :3] = _orthonormal(T[:3, :3])
    return Refinement(T_world_stone=T, ok=True, reason="", points_used=len(points), rmse_m=float(result.inlier_rmse),
                      fitness=float(result.fitness))


def _orthonormal(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    if np.linalg.det(R) < 0:
        u[:, -1] *= -1
        R = u @ vt
    return R
