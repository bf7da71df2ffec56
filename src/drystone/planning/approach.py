"""The placement (approach) direction n_place of a chosen candidate (paper, "Pick and place").

"To avoid unwanted collisions during placement, we computed the direction of a 1-m linear motion
trajectory to be tracked during object placement. This desired placement direction (n_place)
was determined by casting rays in all directions from the stone centroid at the desired pose
O_i. Rays that did not hit the ground or surrounding objects were averaged to obtain the
placement direction with the highest margin to obstacles."

n_place points from the placed pose outward: over the last metre the stone moves along -n_place
into its pose. Rays come from a Fibonacci sphere, are cast all in one call against the obstacle
mesh (the scene's M_r plus the other chosen placements, never the stone itself) with trimesh's
ray engine (Embree through embreex when installed), and a ray is free when nothing is hit within
the stone's own extent along it plus the approach length.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drystone.errors import InputError
from drystone.geometry.transforms import check_transform, transform_points
from drystone.planning.scene import Scene
from drystone.stones.record import Stone


@dataclass(frozen=True, kw_only=True)
class ApproachConfig:
    """Parameters of the approach direction; the paper gives only the 1 m length."""

    ray_count: int = 400
    """Rays on the whole sphere (Fibonacci lattice, about 10 degrees apart); with ``upward_only``
    about half of them are cast."""
    approach_length_m: float = 1.0
    """Length of the linear placement motion (paper: "a 1-m linear motion trajectory")."""
    upward_only: bool = True
    """Cast only rays with a positive vertical component. The stone hangs from the excavator's
    gripper, which reaches it from above (and from outside the wall): an approach from below the
    horizon would need the arm under the ground or under the stone's neighbours. It also keeps
    rays that pass under a finite ground mesh's edge from counting as free."""
    min_margin_rad: float = 0.0
    """n_place must be at least this far (angle) from every blocked ray; the default accepts any
    free direction. The margin found is reported in `ApproachResult.margin_rad`."""

    def __post_init__(self) -> None:
        if self.ray_count < 8:
            raise InputError(f"ray_count must be >= 8, got {self.ray_count}")
        if not (np.isfinite(self.approach_length_m) and self.approach_length_m > 0):
            raise InputError(f"approach_length_m must be finite and > 0, got {self.approach_length_m}")
        if not (0.0 <= self.min_margin_rad < np.pi):
            raise InputError(f"min_margin_rad must be in [0, pi), got {self.min_margin_rad}")


@dataclass(frozen=True, kw_only=True)
class ApproachResult:
    """The placement direction of one candidate, or why there is none."""

    ok: bool
    """A free placement direction was found."""
    reason: str
    """"" when ok; otherwise why not (no free ray; averaged direction blocked and no free ray
    with the required margin)."""
    n_place: np.ndarray
    """(3,) unit vector, world frame: the stone arrives along -n_place over the last
    approach_length_m. NaN when not ok."""
    free_fraction: float
    """Free rays over rays cast, in [0, 1]."""
    clearance_m: float
    """Distance along n_place from the stone's surface to the first obstacle (inf if none is
    hit): at least approach_length_m when ok."""
    margin_rad: float
    """Angle from n_place to the nearest blocked ray, and with ``upward_only`` to the horizon
    (pi, or pi/2, if nothing bounds it; rays are about sqrt(4 pi / ray_count) apart, so this is
    accurate to about that)."""
    ray_directions: np.ndarray
    """(R, 3) unit directions cast, world frame."""
    ray_free: np.ndarray
    """(R,) bool: which of them are free."""


def fibonacci_sphere(count: int) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the sphere (golden-angle spiral)."""
    k = np.arange(count) + 0.5
    z = 1.0 - 2.0 * k / count
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def approach_direction(
    stone: Stone,
    T_world_stone: np.ndarray,
    obstacles_vertices: np.ndarray,
    obstacles_faces: np.ndarray,
    *,
    config: ApproachConfig = ApproachConfig(),
) -> ApproachResult:
    """n_place of ``stone`` at ``T_world_stone`` (4, 4) among obstacles (V, 3) metres, world
    frame, and (F, 3) int triangles (e.g. `Scene.rigid_mesh` plus the other chosen placements).

    A ray d from the centroid is free when the first obstacle hit lies farther than
    h(d) + approach_length_m, where h(d) = max_v d . (v - c) over the stone's low-resolution
    vertices is its extent along d (support function; at least the distance at which the ray
    leaves the stone's body). n_place is the mean of the free rays (paper), checked with one
    more ray; if the mean is blocked (free rays in separate cones) or too close to a blocked ray,
    the free ray farthest (in angle) from every blocked ray (and from the horizon, with
    ``upward_only``) is taken instead.
    """
    T = check_transform(T_world_stone, name="T_world_stone")
    vertices, faces = _check_obstacles(obstacles_vertices, obstacles_faces)
    directions = fibonacci_sphere(config.ray_count)
    if config.upward_only:
        directions = directions[directions[:, 2] > 0.0]
    centroid = T[:3, 3]
    low_world = transform_points(T, stone.low_vertices)

    mesh = None
    if len(faces):
        import trimesh

        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    free, hit_m, extent_m = _cast(centroid, low_world, directions, mesh, config.approach_length_m)
    fraction = float(free.mean())
    nan3 = np.full(3, np.nan)
    if not free.any():
        return ApproachResult(ok=False, reason=f"no free ray: all {len(directions)} rays hit an obstacle within "
                              f"{config.approach_length_m} m of the stone", n_place=nan3, free_fraction=0.0,
                              clearance_m=float(np.max(hit_m - extent_m)), margin_rad=0.0,
                              ray_directions=directions, ray_free=free)

    blocked = directions[~free]

    def margin(d: np.ndarray) -> np.ndarray:
        # Angle to the nearest blocked ray; with upward_only the horizon bounds it too (the rays
        # below it were never cast, so a direction hugging it has no known margin).
        out = np.full(len(d), np.pi)
        if len(blocked):
            out = np.arccos(np.clip(d @ blocked.T, -1.0, 1.0)).min(axis=1)
        if config.upward_only:
            out = np.minimum(out, np.arcsin(np.clip(d[:, 2], -1.0, 1.0)))
        return out

    mean = directions[free].sum(axis=0)
    norm = float(np.linalg.norm(mean))
    candidate = mean / norm if norm > 1e-9 else directions[free][0]
    ok_mean, hit_mean, extent_mean = _cast(centroid, low_world, candidate[None], mesh, config.approach_length_m)
    if ok_mean[0] and margin(candidate[None])[0] >= config.min_margin_rad:
        n_place, clearance = candidate, float(hit_mean[0] - extent_mean[0])
    else:
        free_dirs = directions[free]
        margins = margin(free_dirs)
        best = int(np.argmax(margins))
        if margins[best] < config.min_margin_rad:
            return ApproachResult(ok=False, reason=f"no free ray has {config.min_margin_rad:.3f} rad margin to the "
                                  f"blocked ones (best {margins[best]:.3f} rad)", n_place=nan3, free_fraction=fraction,
                                  clearance_m=float(np.max(hit_m - extent_m)), margin_rad=float(margins[best]),
                                  ray_directions=directions, ray_free=free)
        n_place = free_dirs[best]
        clearance = float((hit_m - extent_m)[free][best])
    return ApproachResult(ok=True, reason="", n_place=n_place, free_fraction=fraction, clearance_m=clearance,
                          margin_rad=float(margin(n_place[None])[0]), ray_directions=directions, ray_free=free)


def approach_directions(
    scene: Scene,
    stones: Sequence[Stone],
    T_world_stone: np.ndarray,
    *,
    config: ApproachConfig = ApproachConfig(),
) -> list[ApproachResult]:
    """`approach_direction` of each chosen placement (``stones[k]`` at ``T_world_stone[k]``,
    (K, 4, 4)) among the scene's rigid objects and the other chosen placements (all of them,
    whatever order they are built in: a direction free of them is free of any subset)."""
    T_world_stone = np.asarray(T_world_stone, dtype=float)
    if T_world_stone.shape != (len(stones), 4, 4):
        raise InputError(f"T_world_stone must be (K, 4, 4) with K = len(stones) = {len(stones)}, got {T_world_stone.shape}")
    rigid_v, rigid_f, _ = scene.rigid_mesh()
    parts_v = [transform_points(T, s.low_vertices) for s, T in zip(stones, T_world_stone)]
    results = []
    for k, stone in enumerate(stones):
        vertices, faces, offset = [rigid_v], [rigid_f], len(rigid_v)
        for j, (s, v) in enumerate(zip(stones, parts_v)):
            if j != k:
                vertices.append(v)
                faces.append(s.low_faces + offset)
                offset += len(v)
        results.append(approach_direction(stone, T_world_stone[k], np.vstack(vertices), np.vstack(faces), config=config))
    return results


def _check_obstacles(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise InputError(f"obstacles_vertices must be (V, 3), got {vertices.shape}")
    if faces.size == 0:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise InputError(f"obstacles_faces must be (F, 3) integers, got {faces.shape} {faces.dtype}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(f"obstacles_faces must index obstacles_vertices in [0, {len(vertices)}), got "
                         f"[{faces.min()}, {faces.max()}]")
    if not np.all(np.isfinite(vertices)):
        raise InputError("obstacles_vertices must be finite")
    return vertices, faces.astype(np.int64)


def _cast(centroid: np.ndarray, low_world: np.ndarray, directions: np.ndarray, mesh,
          length_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast ``directions`` (R, 3) from ``centroid`` at the obstacle ``mesh`` (a trimesh.Trimesh,
    or None for no obstacles), all in one call: (free (R,) bool, first hit distance (R,) metres
    or inf, the stone's extent h(d) (R,) metres)."""
    extent = (low_world - centroid) @ directions.T  # (V, R)
    extent = np.maximum(extent.max(axis=0), 0.0)
    hit = np.full(len(directions), np.inf)
    if mesh is not None:
        origins = np.broadcast_to(centroid, directions.shape)
        locations, index_ray, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
        if len(index_ray):
            distance = np.linalg.norm(locations - centroid, axis=1)
            np.minimum.at(hit, index_ray, distance)
    return hit > extent + length_m, hit, extent


__all__ = ["ApproachConfig", "ApproachResult", "approach_direction", "approach_directions", "fibonacci_sphere"]
