"""How the construction loop finds a stone on the site: its segment of the map, and the map around it.

Paper, "Mapping and segmentation": the cabin camera's learned masks are projected into the LiDAR
map and fused into stone instances, on which grasps are planned. Two finders:

- `perception_finder`: the machine observes the site region (`drystone.sim.site_views`: camera
  images and cabin and arm LiDAR sweeps from a few poses, with odometry and calibration error),
  the learned segmenter (`drystone.perception.segment2d`) masks each image, and the 3D pipeline
  (`drystone.perception.pipeline.perceive`) builds the instance map. The machine picks the instance
  near the spot it drove to look at that could be a stone (not a flat patch of ground, no wider
  than the largest stone), most confident first; its points are the segment, every other map
  point near it an obstacle. Before the grasp the site LiDARs map that spot densely (as for a
  placement's refinement) and each return takes the label of the nearest map point. How well the instance matches the true stone (the share of
  its points within 5 cm of it) is logged, never used.
- `true_segment_finder`: the site LiDAR's returns labelled by the simulation's truth (no perception:
  faster, and the upper bound).

A finder is ``finder(meshes, target, rng) -> FoundStone | None``: the world meshes of the site
region (the ground first), the index of the stone the machine went to pick, and a generator.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from drystone.geometry.sampling import sample_surface
from drystone.sim.lidar import SiteLidarConfig, scan_region, sensor_positions


@dataclass(frozen=True, kw_only=True, eq=False)
class FoundStone:
    """A stone as the machine finds it on the site."""

    segment_world: np.ndarray
    """(N, 3) map points of the stone."""
    obstacles_world: np.ndarray
    """(M, 3) map points of everything else near it (ground, other stones)."""
    viewpoint: np.ndarray
    """(3,) a sensor position that saw the segment (normals are oriented toward it)."""
    detail: dict
    """How it was found (kept in the stone's provenance)."""


SiteFinder = Callable[[Sequence[tuple[np.ndarray, np.ndarray]], int, np.random.Generator], "FoundStone | None"]


def true_segment_finder(lidar: SiteLidarConfig = SiteLidarConfig()) -> SiteFinder:
    """Map the stone with the site LiDAR and take its returns by the simulation's truth (no perception)."""

    def find(meshes, target, rng):
        vertices = meshes[target][0]
        centre = vertices.mean(axis=0)
        sensors = sensor_positions(centre, across=np.array([0.0, -1.0, 0.0]), config=lidar)
        radius = float(np.linalg.norm(vertices - centre, axis=1).max()) + 0.5
        scan = scan_region(meshes, sensors, centre, radius, rng=rng, config=lidar)
        on_stone = scan.mesh_index == target
        if on_stone.sum() < 4:
            return None
        return FoundStone(segment_world=scan.points[on_stone], obstacles_world=scan.points[~on_stone],
                          viewpoint=sensors[0], detail={"finding": "true site segment of the LiDAR map (no perception)"})

    return find


def _grown_segment(points: np.ndarray, seed: np.ndarray, *, others: np.ndarray, step_m: float = 0.08,
                   above_ground_m: float = 0.04, rounds: int = 6) -> np.ndarray:
    """The instance's points grown by its unlabelled or background neighbours that stand above
    the ground: the parts of the stone its masks missed (a mask's rim, a side one view saw, the
    returns of the close look). Without
    this they would be obstacles on the stone itself, and every grasp would collide with them.
    The ground is the lowest tenth of the points around the instance; other instances never join."""
    from scipy.spatial import cKDTree

    ground_z = float(np.quantile(points[:, 2], 0.1))
    candidate = ~seed & ~others & (points[:, 2] > ground_z + above_ground_m)
    mine = seed.copy()
    tree = cKDTree(points)
    for _ in range(rounds):
        if not mine.any():
            break
        reached = np.zeros(len(points), dtype=bool)
        for neighbours in tree.query_ball_point(points[mine], step_m):
            reached[neighbours] = True
        grown = reached & candidate & ~mine
        if not grown.any():
            break
        mine |= grown
    return mine


def _stone_like(points: np.ndarray, max_extent_m: float) -> bool:
    """An instance a stone could be: standing out of the ground (not a flat patch of it) and no
    wider than the largest stone."""
    extent = np.ptp(points, axis=0)
    return bool(extent[2] >= 0.05 and extent[:2].max() <= max_extent_m)


def perception_finder(*, segmenter=None, n_views: int = 3, views=None, mapping=None, search_radius_m: float = 1.5,
                      obstacle_radius_m: float = 2.0, max_extent_m: float = 2.5) -> SiteFinder:
    """Find stones with the perception pipeline (module docstring).

    segmenter: a `drystone.perception.segment2d.StoneSegmenter` (default: the shipped model), or
    "oracle" for the simulation's truth masks (the upper bound of the 3D stage).
    n_views: machine poses per observation. views: a `drystone.sim.site_views.SiteViewConfig`.
    mapping: an `drystone.perception.instances.InstanceMapConfig`. search_radius_m: how far from
    the spot looked at an instance's centroid may lie. obstacle_radius_m: map points this close to
    the segment's centroid are its obstacles. max_extent_m: instances wider than this (or flat
    ones: patches of ground) are not stones."""
    from drystone.perception.instances import InstanceMapConfig
    from drystone.perception.pipeline import perceive
    from drystone.perception.segment2d import StoneSegmenter
    from drystone.sim.piles import PileStone, SimulatedPile
    from drystone.sim.site_views import SiteViewConfig, observe_site

    oracle = isinstance(segmenter, str) and segmenter == "oracle"
    model = None if oracle else segmenter if segmenter is not None else StoneSegmenter.load()
    lidar = SiteLidarConfig()
    views = views if views is not None else SiteViewConfig()
    mapping = mapping if mapping is not None else InstanceMapConfig()

    def find(meshes, target, rng):
        from scipy.spatial import cKDTree

        look_at = meshes[target][0].mean(axis=0)
        pile = SimulatedPile(terrain_vertices=meshes[0][0], terrain_faces=meshes[0][1],
                             stones=[PileStone(index=k, vertices=v, faces=f, source={}) for k, (v, f) in enumerate(meshes[1:])],
                             centre_xy_m=(float(look_at[0]), float(look_at[1])), seed=int(rng.integers(2**31)))
        frames = observe_site(pile, n_views=n_views, seed=int(rng.integers(2**31)), config=views)
        instance_map = perceive(frames, None if oracle else model.predict, config=mapping)
        near = [i for i in instance_map.instances()
                if len(i.points) >= 4 and np.linalg.norm(i.points.mean(axis=0)[:2] - look_at[:2]) <= search_radius_m
                and _stone_like(i.points, max_extent_m)]
        if not near:
            return None
        chosen = max(near, key=lambda i: (i.confidence, len(i.points)))
        all_points = instance_map.voxel_map.points
        labels = instance_map.voxel_labels[instance_map.voxel_map.point_voxels]
        centre = chosen.points.mean(axis=0)
        around = np.linalg.norm(all_points - centre, axis=1) <= obstacle_radius_m
        points, labels = all_points[around], labels[around]
        mine = _grown_segment(points, labels == chosen.id, others=(labels >= 1) & (labels != chosen.id))
        # A close look before the grasp: the site LiDARs map the spot densely; each return takes
        # the label of the nearest point of the instance map (no truth used).
        segment_centre = points[mine].mean(axis=0)
        sensors = sensor_positions(segment_centre, across=segment_centre - frames[-1].T_world_camera[:3, 3], config=lidar)
        radius = float(np.linalg.norm(points[mine] - segment_centre, axis=1).max()) + 0.5
        close = scan_region(meshes, sensors, segment_centre, radius, rng=rng, config=lidar).points
        distance, nearest = cKDTree(points).query(close)
        near_map = distance <= 0.1
        foreign = near_map & (labels[nearest] >= 1) & (labels[nearest] != chosen.id)
        on_stone = _grown_segment(close, mine[nearest] & near_map, others=foreign, step_m=0.05)
        segment = close[on_stone]
        others = np.vstack([close[~on_stone], points[~mine]])
        if len(segment) < 4:
            return None
        surface, _, _ = sample_surface(*meshes[target], 5000, rng=np.random.default_rng(0))
        truth = cKDTree(surface).query(segment)[0]
        seconds = sum(r.seconds.get("total", 0.0) for r in instance_map.reports)
        return FoundStone(segment_world=segment, obstacles_world=others, viewpoint=frames[-1].T_world_camera[:3, 3],
                          detail={"finding": "perception: learned 2D masks fused into a 3D instance map (drystone.perception)",
                                  "instance": {"confidence": chosen.confidence, "points": len(chosen.points), "segment_points": len(segment),
                                               "views": len(chosen.observations), "candidates": len(near),
                                               "on_the_stone": float(np.mean(truth <= 0.05)), "seconds": seconds}})

    return find
