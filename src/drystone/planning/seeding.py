"""Candidate seeding: stone edge frames registered onto rim seed frames (paper, "Candidate seeding").

FPFH descriptors are computed at every seed frame on the surface of the active search volume
M^_b (the part of M_b above the top surface M~_r: the wall faces above the rim and the floor
inside it), the same way as at the stones' edge midpoints, so that a stone edge and the socket
it fits have alike descriptors. Each stone edge frame is paired with its k closest seed frames in
descriptor space (k = 10); each pair registers the edge frame onto the rim frame, which gives a
candidate pose T_world_stone = T_world_rim inv(T_stone_edge). Poses with a low depth-to-height
ratio (a stone standing on end, likely to topple; ref. 41) or a centroid outside M_b are dropped
and the n = 2x10^4 pairs with the closest descriptors are kept. Optionally (not in the paper;
SeedingConfig.frame_correspondences, spread_over_frames) each seed frame is also paired with its
closest edges and the n are kept round robin over the seed frames, so that every socket of the
rim gets candidates, not only the frames whose descriptors happen to be near many edges. The
core frames of the rim (RimConfig.core_frames, not in the paper) are seed frames like the rim's,
after them: a seed's ``rim_index`` K + c is the c-th core frame (`Rim.frames`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from drystone.geometry.sampling import sample_surface
from drystone.planning.rim import Rim, TopSurface
from drystone.planning.wall import WallTarget
from drystone.stones.fpfh import FPFH_BINS, FPFHConfig
from drystone.stones.record import Stone


@dataclass(frozen=True, kw_only=True)
class SeedingConfig:
    """Parameters of seeding; defaults from the paper where it gives them."""

    correspondences: int = 10
    """k: seed frames paired with each stone edge frame (paper: k about 10)."""
    max_seeds: int = 20_000
    """n: candidates kept (paper: about 2x10^4)."""
    frame_correspondences: int = 0
    """Each seed frame is also paired with its this many closest stone edge frames in descriptor
    space (0: only the paper's edge-to-frame pairs). Not in the paper. The edges' k nearest frames
    are a few "hub" frames (nearest-neighbour hubness): on the demo wall at 14 stones, 1000-1150
    of the 6000 edge-to-frame pairs went to each of five frames on its high end and none to the 24
    frames of its low end, where stones were needed. With 60 and ``spread_over_frames`` every seed
    frame of that rim got about 46 of the 3000 seeds, but the closed loop did not do better
    (`drystone run`, loaded, one worker each): seed 0 stopped at 16 stones with the top over 78 %
    of the design (17 stones and complete without), seed 1 completed with 13 stones, 2 taken out
    and a smallest sliding safety factor of 0.98 (14 stones and 66 % without): late in the build
    the low sockets' candidates still ended penetrating their neighbours. Off by default."""
    spread_over_frames: bool = False
    """Keep the n seeds round robin over the seed frames (each frame's closest pair first, then
    each frame's second, ...) instead of the n closest pairs overall (the paper), so that every
    socket of the rim gets candidates. Not in the paper; see ``frame_correspondences``."""
    min_depth_to_height: float = 0.6
    """Candidates whose extent into the wall is less than this times their height are dropped.
    The paper prefilters "a low depth-to-height ratio" without a number; masons set stones with
    their length into the wall, never standing on end."""
    max_centroid_outside_m: float = 0.0
    """Seeds lie within the bounding volume M_b (paper): candidates whose centroid is outside M_b
    by more than this are dropped (at the wall's ends a stone registered on a rim frame can
    reach out past the end)."""
    fpfh: FPFHConfig = field(default_factory=FPFHConfig)
    """Descriptor settings; the same as for the stones' edges (radius 0.2 m)."""
    volume_samples_per_m2: float = 800.0
    """Surface sample density of M^_b around the seed frames (as for the stones)."""


@dataclass(frozen=True, kw_only=True)
class Seeds:
    """The seeded candidates S: round robin over the seed frames, each frame's best descriptor match
    first (SeedingConfig.spread_over_frames; else best match first overall)."""

    stone_ids: tuple[str, ...]
    """The inventory's stone ids; stone_index indexes this."""
    stone_index: np.ndarray
    """(N,) int64 stone of each candidate."""
    edge_index: np.ndarray
    """(N,) int64 edge of that stone."""
    edge_side: np.ndarray
    """(N,) int8: which of the edge's two frames (0: meta-face a on the wall face, 1: b)."""
    rim_index: np.ndarray
    """(N,) int64 rim frame the edge frame is registered onto (K + c: the c-th core frame, `Rim.frames`)."""
    T_world_stone: np.ndarray
    """(N, 4, 4) candidate poses."""
    descriptor_distance: np.ndarray
    """(N,) Euclidean distance between the edge's and the rim frame's FPFH."""
    depth_to_height: np.ndarray
    """(N,) the stone's extent into the wall over its height, in the candidate pose."""

    def __len__(self) -> int:
        return int(len(self.stone_index))


def search_volume_samples(
    wall: WallTarget, top: TopSurface, near_points: np.ndarray, radius_m: float, *, density_per_m2: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on the surface of M^_b within ``radius_m`` of ``near_points``.

    The wall faces above the top surface keep the normals of M_b; the floor (the top surface
    inside M_b) has downward normals, outward from the volume above it.
    """
    import igl

    lower = near_points.min(axis=0) - radius_m
    upper = near_points.max(axis=0) + radius_m
    tree = cKDTree(near_points)
    # Faces of M_b: sample, keep those above the floor and near a seed frame.
    vertices, faces = np.asarray(wall.volume_vertices), np.asarray(wall.volume_faces)
    centres = vertices[faces].mean(axis=1)
    extent = np.linalg.norm(vertices[faces] - centres[:, None], axis=2).max(axis=1)
    nearby = np.all((centres + extent[:, None] >= lower) & (centres - extent[:, None] <= upper), axis=1)
    area_faces = faces[nearby]
    points, normals = np.zeros((0, 3)), np.zeros((0, 3))
    if len(area_faces):
        area = 0.5 * np.linalg.norm(np.cross(vertices[area_faces[:, 1]] - vertices[area_faces[:, 0]],
                                             vertices[area_faces[:, 2]] - vertices[area_faces[:, 0]]), axis=1).sum()
        count = int(np.ceil(density_per_m2 * area))
        if count:
            points, normals, _ = sample_surface(vertices, area_faces, count, rng=rng)
            keep = (points[:, 2] >= top.height(points[:, :2])) & (tree.query(points)[0] <= radius_m)
            points, normals = points[keep], normals[keep]
    # The floor: a grid on the top surface, kept where it is inside M_b.
    spacing = 1.0 / np.sqrt(density_per_m2)
    xs = np.arange(lower[0], upper[0] + spacing, spacing)
    ys = np.arange(lower[1], upper[1] + spacing, spacing)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    floor = np.column_stack([grid, top.height(grid)])
    floor = floor[tree.query(floor)[0] <= radius_m]
    if len(floor):
        inside = igl.fast_winding_number(vertices, faces, floor) > 0.5
        floor = floor[inside]
    return np.vstack([points, floor]), np.vstack([normals, -top.normals(floor[:, :2])])


def seed_frame_descriptors(wall: WallTarget, rim: Rim, *, config: SeedingConfig = SeedingConfig(), rng: np.random.Generator) -> np.ndarray:
    """(S, 33) FPFH at the seed frames of ``rim`` (`Rim.seed_frames`: the rim's, then the core's),
    on the surface of the active search volume."""
    import open3d as o3d

    seed_points, seed_T = rim.seed_frames
    seed_normals = seed_T[:, :3, 2]
    if len(seed_points) == 0:
        return np.zeros((0, FPFH_BINS))
    radius = config.fpfh.radius_m
    points, normals = search_volume_samples(
        wall, rim.top, seed_points, 1.5 * radius, density_per_m2=config.volume_samples_per_m2, rng=rng
    )
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([points, seed_points])))
    cloud.normals = o3d.utility.Vector3dVector(np.vstack([normals, seed_normals]))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=config.fpfh.max_neighbours)
    )
    return np.asarray(feature.data).T[len(points):].copy()


def _hull_points(stone: Stone) -> np.ndarray:
    """Vertices of the convex hull of the stone's low-resolution mesh (stone frame)."""
    return stone.low_vertices[ConvexHull(stone.low_vertices).vertices]


def seed_candidates(
    wall: WallTarget, rim: Rim, stones: Sequence[Stone], *, config: SeedingConfig = SeedingConfig(), seed: int = 0
) -> Seeds:
    """The seeded candidate set S for ``stones`` on ``rim`` (see the module docstring)."""
    if not rim.ok or not (rim.is_seed.any() or len(rim.core_points)) or not stones:
        return _empty(stones)
    rng = np.random.default_rng(seed)
    seed_rims = rim.seed_frame_indices
    frames = rim.frames
    rim_descriptors = seed_frame_descriptors(wall, rim, config=config, rng=rng)

    edge_stone = np.concatenate([np.full(s.edges.count, i) for i, s in enumerate(stones)]).astype(np.int64)
    edge_local = np.concatenate([np.arange(s.edges.count) for s in stones]).astype(np.int64)
    edge_descriptors = np.vstack([s.edges.fpfh for s in stones]) if len(edge_stone) else np.zeros((0, FPFH_BINS))
    if len(edge_stone) == 0:
        return _empty(stones)
    k = min(config.correspondences, len(seed_rims))
    distance, nearest = cKDTree(rim_descriptors).query(edge_descriptors, k=k)
    distance, nearest = distance.reshape(len(edge_stone), k), nearest.reshape(len(edge_stone), k)
    edge_of, frame_of, pair_distance = np.repeat(np.arange(len(edge_stone)), k), nearest.ravel(), distance.ravel()
    k_frame = min(config.frame_correspondences, len(edge_stone))
    if k_frame:
        # each seed frame with its closest edges as well (SeedingConfig.frame_correspondences)
        back_distance, back_nearest = cKDTree(edge_descriptors).query(rim_descriptors, k=k_frame)
        back_distance, back_nearest = back_distance.reshape(len(seed_rims), k_frame), back_nearest.reshape(len(seed_rims), k_frame)
        edge_of = np.concatenate([edge_of, back_nearest.ravel()])
        frame_of = np.concatenate([frame_of, np.repeat(np.arange(len(seed_rims)), k_frame)])
        pair_distance = np.concatenate([pair_distance, back_distance.ravel()])
        _, unique = np.unique(edge_of * len(seed_rims) + frame_of, return_index=True)
        edge_of, frame_of, pair_distance = edge_of[unique], frame_of[unique], pair_distance[unique]

    # Every (edge, side, rim) triple: both frames of each edge go onto each rim frame it is paired
    # with; per edge, its side-0 pairs and then its side-1 pairs (the order breaks ties below).
    by_edge = np.argsort(edge_of, kind="stable")
    edge_of, frame_of, pair_distance = edge_of[by_edge], frame_of[by_edge], pair_distance[by_edge]
    first = np.searchsorted(edge_of, edge_of, side="left")
    size = np.searchsorted(edge_of, edge_of, side="right") - first
    side_0 = first + np.arange(len(edge_of))  # 2 first + (position within the edge's pairs)
    side_1 = side_0 + size
    pairs_edge = np.empty(2 * len(edge_of), dtype=np.int64)
    pairs_side = np.empty(2 * len(edge_of), dtype=np.int8)
    pairs_rim = np.empty(2 * len(edge_of), dtype=np.int64)
    pairs_distance = np.empty(2 * len(edge_of))
    for slots, side in ((side_0, 0), (side_1, 1)):
        pairs_edge[slots], pairs_side[slots] = edge_of, side
        pairs_rim[slots], pairs_distance[slots] = seed_rims[frame_of], pair_distance
    T_stone_edge = np.stack([stones[s].edges.T_stone_edge[e] for s, e in zip(edge_stone, edge_local)])  # (E, 2, 4, 4)
    T_edge_stone = np.linalg.inv(T_stone_edge[pairs_edge, pairs_side])
    T_world_stone = frames[pairs_rim] @ T_edge_stone

    # Depth-to-height prefilter on the convex hull of each stone in its candidate pose.
    ratio = np.empty(len(pairs_edge))
    into_wall = -frames[pairs_rim, :3, 2]
    into_wall[:, 2] = 0.0
    into_wall /= np.maximum(np.linalg.norm(into_wall, axis=1, keepdims=True), 1e-12)
    for index, stone in enumerate(stones):
        rows = np.flatnonzero(edge_stone[pairs_edge] == index)
        if len(rows) == 0:
            continue
        hull = _hull_points(stone)
        world = np.einsum("nij,hj->nhi", T_world_stone[rows, :3, :3], hull)  # (n, H, 3), rotation only
        height = np.ptp(world[:, :, 2], axis=1)
        depth = np.ptp(np.einsum("nhi,ni->nh", world, into_wall[rows]), axis=1)
        ratio[rows] = depth / np.maximum(height, 1e-9)
    import igl

    outside, _, _, _ = igl.signed_distance(
        T_world_stone[:, :3, 3], np.asarray(wall.volume_vertices), np.asarray(wall.volume_faces),
        sign_type=igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER,
    )
    keep = np.flatnonzero((ratio >= config.min_depth_to_height) & (outside <= config.max_centroid_outside_m))
    order = keep[np.lexsort((keep, pairs_distance[keep]))]
    if config.spread_over_frames and len(order):
        # round robin over the seed frames: every frame's closest pair, then every frame's second, ...
        rank = np.empty(len(order), dtype=np.int64)
        frame = pairs_rim[order]
        by_frame = np.argsort(frame, kind="stable")
        starts = np.flatnonzero(np.r_[True, frame[by_frame][1:] != frame[by_frame][:-1]])
        rank[by_frame] = np.arange(len(order)) - np.repeat(starts, np.diff(np.r_[starts, len(order)]))
        order = order[np.lexsort((np.arange(len(order)), rank))]
    order = order[: config.max_seeds]
    return Seeds(
        stone_ids=tuple(s.id for s in stones),
        stone_index=edge_stone[pairs_edge[order]],
        edge_index=edge_local[pairs_edge[order]],
        edge_side=pairs_side[order],
        rim_index=pairs_rim[order],
        T_world_stone=T_world_stone[order],
        descriptor_distance=pairs_distance[order],
        depth_to_height=ratio[order],
    )


def _empty(stones: Sequence[Stone]) -> Seeds:
    return Seeds(stone_ids=tuple(s.id for s in stones), stone_index=np.zeros(0, np.int64), edge_index=np.zeros(0, np.int64),
                 edge_side=np.zeros(0, np.int8), rim_index=np.zeros(0, np.int64), T_world_stone=np.zeros((0, 4, 4)),
                 descriptor_distance=np.zeros(0), depth_to_height=np.zeros(0))
