"""Refining a released stone's pose from the LiDAR map (paper, "Refinement").

Points belonging to the ground or to previously refined stones are segmented out of the map
first (here: every point within ``exclude_distance_m`` of the ground height field or of a known
stone, by that stone's own distance field at its believed pose). A point cloud sampled on the
stone's mesh is then registered to what is left near its approximate pose by point-to-plane ICP
(open3d, legacy API: ARCHITECTURE.md), coarse to fine, with a robust (Tukey) loss so that map
points of a neighbour whose twin pose is a little off do not drag the stone.
"""

from __future__ import annotations

from collections.abc import Sequence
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
    """... and turned by these about the vertical; the start whose first stage fits the most
    sample points is refined to the end."""
    sample_density_per_m2: float = 1500.0
    """Points sampled on the stone mesh for ICP (per m^2 of surface)."""
    min_points: int = 60
    """Fewer map points near the stone than this: no refinement (the approximate pose is kept)."""

    def __post_init__(self) -> None:
        if not self.correspondence_m or min(self.correspondence_m) <= 0:
            raise InputError(f"correspondence_m must be positive distances, got {self.correspondence_m}")
        if self.crop_margin_m < 0 or self.exclude_distance_m < 0 or self.min_points < 3:
            raise InputError("crop_margin_m and exclude_distance_m must be >= 0 and min_points >= 3")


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
    """Register ``stone`` to the map near ``T_approximate`` (module docstring)."""
    import open3d as o3d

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

    best = None
    steps = (-config.start_offsets_m, 0.0, config.start_offsets_m) if config.start_offsets_m > 0 else (0.0,)
    for yaw in config.start_yaws_deg or (0.0,):
        R = rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.deg2rad(yaw))
        for dx in steps:
            for dy in steps:
                start = T_approximate.copy()
                start[:3, :3] = R @ start[:3, :3]
                start[:3, 3] += np.array([dx, dy, 0.0])
                coarse = icp(start, config.correspondence_m[0])
                if best is None or coarse.fitness > best.fitness + 1e-9:
                    best = coarse
    result = best
    T = np.asarray(result.transformation, dtype=float).copy()
    for distance in config.correspondence_m[1:]:
        result = icp(T, distance)
        T = np.asarray(result.transformation, dtype=float).copy()
    assert result is not None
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
