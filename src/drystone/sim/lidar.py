"""A simulated site LiDAR: the cabin and arm sensors mapping the neighbourhood of a stone.

Paper, "Refinement": upon releasing a stone on the ground or in the wall, both cabin- and
arm-mounted LiDAR sensors map its surrounding area. Here rays are cast with Embree from each
sensor position towards a sphere around the region of interest (the map crop ICP works on); the
first hit of each ray is its return, displaced along the ray by Gaussian range noise. Every return
carries the index of the mesh it hit (the simulation's truth, for tests and metrics only).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drystone.errors import InputError


@dataclass(frozen=True, kw_only=True)
class SiteLidarConfig:
    """Sensor model; defaults match the in-hand scan's (1 cm range noise)."""

    range_noise_m: float = 0.01
    """Standard deviation of the range error of each return."""
    rays_per_sensor: int = 20_000
    """Rays each sensor casts into the region of interest."""
    cabin_offset_m: tuple[float, float] = (5.0, 3.0)
    """Cabin sensor: horizontal distance from the region and height above it."""
    arm_offset_m: tuple[float, float] = (1.5, 2.5)
    """Arm sensors (one on each side of the region, the arm reaching over the wall): horizontal
    distance and height above the region."""
    max_range_m: float = 30.0

    def __post_init__(self) -> None:
        if not self.range_noise_m >= 0 or self.rays_per_sensor < 1 or not self.max_range_m > 0:
            raise InputError("range_noise_m must be >= 0, rays_per_sensor >= 1 and max_range_m > 0")


@dataclass(frozen=True, kw_only=True, eq=False)
class LidarScan:
    """Returns of one mapping pass."""

    points: np.ndarray
    """(N, 3) world frame."""
    mesh_index: np.ndarray
    """(N,) int: which of the scanned meshes each return hit (truth)."""
    sensors: np.ndarray
    """(S, 3) sensor positions."""


def sensor_positions(centre: np.ndarray, *, across: np.ndarray, config: SiteLidarConfig = SiteLidarConfig()) -> np.ndarray:
    """The cabin sensor on one side of ``centre`` (along ``across``, horizontal) and the arm sensors on both sides."""
    centre = np.asarray(centre, dtype=float)
    across = np.asarray(across, dtype=float).copy()
    across[2] = 0.0
    norm = np.linalg.norm(across)
    if norm < 1e-9:
        raise InputError("across must have a horizontal component")
    across /= norm
    cabin = centre + config.cabin_offset_m[0] * across + np.array([0.0, 0.0, config.cabin_offset_m[1]])
    arms = [centre + side * config.arm_offset_m[0] * across + np.array([0.0, 0.0, config.arm_offset_m[1]]) for side in (1.0, -1.0)]
    return np.array([cabin, *arms])


def scan_region(
    meshes: Sequence[tuple[np.ndarray, np.ndarray]],
    sensors: np.ndarray,
    centre: np.ndarray,
    radius_m: float,
    *,
    rng: np.random.Generator,
    config: SiteLidarConfig = SiteLidarConfig(),
) -> LidarScan:
    """Cast ``config.rays_per_sensor`` rays from each sensor, uniformly over the cone that sees the
    sphere (centre, radius_m), against the world-frame ``meshes`` [(vertices, faces), ...]."""
    return LidarScene(meshes).scan(sensors, centre, radius_m, rng=rng, config=config)


class LidarScene:
    """World-frame meshes [(vertices, faces), ...] ready to be scanned, for several scans of the
    same scene: building Embree's hierarchy and the face normals took 5 of the 8 s of a scan
    of the freestanding build's 83-stone wall, and the loop maps several disturbed stones of one
    wall in a row. `scan_region` is one scan of a new scene."""

    def __init__(self, meshes: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        import trimesh

        if not trimesh.ray.has_embree:
            raise ImportError("the site LiDAR simulation casts rays with Embree, which is missing: pip install embreex")
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        if not meshes:
            raise InputError("meshes must hold at least one mesh")
        vertices, faces, owner, offset = [], [], [], 0
        for index, (v, f) in enumerate(meshes):
            v, f = np.asarray(v, dtype=float), np.asarray(f, dtype=np.int64)
            vertices.append(v)
            faces.append(f + offset)
            owner.append(np.full(len(f), index))
            offset += len(v)
        self._face_owner = np.concatenate(owner)
        self._intersector = RayMeshIntersector(trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False))

    def scan(self, sensors: np.ndarray, centre: np.ndarray, radius_m: float, *, rng: np.random.Generator,
             config: SiteLidarConfig = SiteLidarConfig()) -> LidarScan:
        """One scan: `scan_region` of this scene."""
        if not radius_m > 0:
            raise InputError(f"radius_m must be positive, got {radius_m}")
        centre = np.asarray(centre, dtype=float)
        sensors = np.atleast_2d(np.asarray(sensors, dtype=float))
        origins, directions = [], []
        for sensor in sensors:
            axis = centre - sensor
            distance = float(np.linalg.norm(axis))
            axis /= distance
            half_angle = np.arcsin(min(radius_m / distance, 1.0))
            # Uniform directions in the cone about axis of half-angle half_angle.
            cos_theta = rng.uniform(np.cos(half_angle), 1.0, size=config.rays_per_sensor)
            sin_theta = np.sqrt(1.0 - cos_theta**2)
            phi = rng.uniform(0.0, 2 * np.pi, size=config.rays_per_sensor)
            helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
            u = np.cross(axis, helper)
            u /= np.linalg.norm(u)
            w = np.cross(axis, u)
            d = (cos_theta[:, None] * axis + sin_theta[:, None] * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w))
            origins.append(np.broadcast_to(sensor, d.shape))
            directions.append(d)
        o, d = np.concatenate(origins), np.concatenate(directions)
        tri, hit, location = self._intersector.intersects_id(o, d, multiple_hits=False, return_locations=True)
        ranges = np.einsum("ni,ni->n", location - o[hit], d[hit])
        keep = ranges <= config.max_range_m
        tri, hit, ranges = tri[keep], hit[keep], ranges[keep]
        noisy = ranges + rng.normal(0.0, config.range_noise_m, size=len(ranges))
        points = o[hit] + noisy[:, None] * d[hit]
        return LidarScan(points=points, mesh_index=self._face_owner[tri], sensors=sensors)
