"""The rim of the wall in progress and the key and seed frames on it (paper, "Candidate seeding").

1. P_e (Eq. 1): the lowest border of the centre surface M_c, each point lifted to the top of the
   rigid objects within 1 m plus d_l = 0.2 m, projected back onto M_c;
2. rays cast in all directions from P_e strike the rigid objects M_r; the struck points are
   re-meshed into one simplified surface M~_r over the top of the structure;
3. the rim path P_rim, the loop where M~_r meets the bounding volume M_b, counter-clockwise from
   above, with a frame at each point: z the normal of M_b, x tangent to the path;
4. key frames (Eq. 2-5): joints (the closest rigid object changes), corners (the path turns by
   more than cos^-1 0.5), within the low band (band height b = 0.3 m, r_b = 0.5);
5. seed frames (Eq. 6): every rim frame within r_key = 0.75 m of a key frame;
6. optionally (not in the paper, `RimConfig.core_frames`) seed frames in the hollows of the
   wall's core, behind the face stones (`core_frames`).

The paper re-meshes the struck points by Poisson reconstruction. Here M~_r is a height field: the
upper envelope of the struck points on a grid, closed over gaps and smoothed, which lofts over
small irregularities the same way and is single-valued by construction (the top of a structure
seen from above), so the rim is the zero set of z - h(x, y) on M_b.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from drystone.errors import InputError
from drystone.planning.scene import Scene
from drystone.planning.wall import WallTarget

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, kw_only=True)
class RimConfig:
    """Parameters of the rim and its key frames; defaults are the paper's."""

    lift_m: float = 0.2
    """d_l of Eq. 1: P_e is lifted this far above the top of the nearby rigid geometry."""
    neighbourhood_m: float = 1.0
    """Eq. 1: the rigid vertices within this x and y distance of a border point count."""
    lift_points: int = 40
    """At most this many points of P_e cast rays (evenly spaced along the border)."""
    rays_per_point: int = 2048
    """Rays cast from each point of P_e, in directions spread evenly over the sphere."""
    top_cell_m: float = 0.05
    """Grid cell of the top surface M~_r."""
    top_loft_m: float = 0.15
    """Gaps narrower than this are lofted over (a grey closing of the upper envelope)."""
    top_smoothing_m: float = 0.05
    """Standard deviation of the Gaussian smoothing of M~_r."""
    rim_spacing_m: float = 0.1
    """Distance between consecutive rim points."""
    band_height_m: float = 0.3
    """b of Eq. 3: height of the horizontal bands of the rim."""
    band_ratio: float = 0.5
    """r_b of Eq. 3: only the lowest r_b of the bands counts as low."""
    corner_cosine: float = 0.5
    """Eq. 5: a turn with cosine below this is a corner (sharper than 60 degrees)."""
    corner_window_m: float = 0.2
    """Eq. 5 compares the directions to points this far before and after, so that a corner
    between two rim samples is not missed."""
    key_radius_m: float = 0.75
    """r_key of Eq. 6: rim frames this close to a key frame are seed frames."""
    core_frames: bool = False
    """Also seed the wall's core (not in the paper; `core_frames`): frames on the top surface in
    hollows inside the wall, behind the face stones. The paper's seeds all lie on the rim, where
    the top of the structure meets the faces, so every stone is set against a face and the core
    fills only as far as the face stones reach into it: in the freestanding build (51 stones of
    515 kg on average) stone filled 40 % of the design cells below 1.75 m that lie within 0.4 m of
    a face, and 11 % of those within 0.2 m of the centre plane. A core frame's descriptor
    (`seeding.seed_frame_descriptors`) sees only the floor of its hollow, no face of M_b, so its
    closest stone edges are those that fit the hollow's shape, not a face. Off by default (the
    paper), and in the construction loop too (BuildConfig.core_seeds, where it is measured)."""
    core_margin_m: float = 0.3
    """Core frames lie at least this far inside every vertical face of M_b."""
    core_spacing_m: float = 0.2
    """Grid spacing of the core frames."""
    core_hollow_m: float = 0.15
    """A core frame lies this far or more below the highest point of the top surface within
    ``core_window_m``: in a hollow, not on top of a stone."""
    core_window_m: float = 1.0
    """Width of the square window of the hollow test (a stone's size)."""

    def __post_init__(self) -> None:
        for name in ("core_spacing_m", "core_window_m"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"{name} must be finite and > 0, got {getattr(self, name)}")
        for name in ("core_margin_m", "core_hollow_m"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise InputError(f"{name} must be finite and >= 0, got {getattr(self, name)}")


@dataclass(frozen=True, kw_only=True)
class TopSurface:
    """M~_r as a height field: node (i, j) at origin + cell * (i, j)."""

    origin_xy: np.ndarray
    """(2,) metres."""
    cell_m: float
    heights_m: np.ndarray
    """(nx, ny) height of the top of the structure, metres."""

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bilinear height at (N, 2) points (clamped to the grid)."""
        u = (np.asarray(xy, dtype=float) - self.origin_xy) / self.cell_m
        return ndimage.map_coordinates(self.heights_m, u.T, order=1, mode="nearest")

    def normals(self, xy: np.ndarray) -> np.ndarray:
        """(N, 3) upward unit normals of the surface at (N, 2) points."""
        gx, gy = np.gradient(self.heights_m, self.cell_m)
        u = (np.asarray(xy, dtype=float) - self.origin_xy) / self.cell_m
        dx = ndimage.map_coordinates(gx, u.T, order=1, mode="nearest")
        dy = ndimage.map_coordinates(gy, u.T, order=1, mode="nearest")
        n = np.column_stack([-dx, -dy, np.ones_like(dx)])
        return n / np.linalg.norm(n, axis=1, keepdims=True)


@dataclass(frozen=True, kw_only=True)
class Rim:
    """The rim path with its frames and masks (arrays indexed by rim point k, but for the core
    frames ``core_points`` and ``T_world_core``, indexed by core frame c)."""

    ok: bool
    """False when there is no rim (the wall is complete, or the structure does not reach M_b)."""
    reason: str
    lift_points: np.ndarray
    """(P, 3) P_e of Eq. 1."""
    top: TopSurface | None
    points: np.ndarray
    """(K, 3) P_rim, counter-clockwise seen from above."""
    T_world_rim: np.ndarray
    """(K, 4, 4) rim frames: z the outward normal of M_b, x tangent to the path, y = z x x up."""
    face_side: np.ndarray
    """(K,) int8: the M_b face side each rim point lies on (-1, +1 outer faces, 0 border faces)."""
    closest_object: np.ndarray
    """(K,) int64: o_p, the closest rigid object (0 ground, i >= 1 the i-th placed stone)."""
    is_joint: np.ndarray
    is_corner: np.ndarray
    is_low: np.ndarray
    is_key: np.ndarray
    is_seed: np.ndarray
    """(K,) bool masks of Eq. 2, 5, 3, the key frames and the seed frames (Eq. 6)."""
    core_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(C, 3) seed points in hollows of the wall's core (RimConfig.core_frames; not in the paper)."""
    T_world_core: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    """(C, 4, 4) their frames, oriented as the nearest face's rim frames: z the outward normal of
    that face (horizontal), x along it, y up; a stone seeded there sits with a face toward it."""

    @property
    def seed_indices(self) -> np.ndarray:
        return np.flatnonzero(self.is_seed)

    @property
    def seed_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """(points (S, 3), frames (S, 4, 4)): the rim's seed frames, then the core frames. A seed's
        ``rim_index`` below K is a rim frame, K + c the c-th core frame."""
        return (np.vstack([self.points[self.is_seed], self.core_points]),
                np.concatenate([self.T_world_rim[self.is_seed], self.T_world_core]))

    @property
    def seed_frame_indices(self) -> np.ndarray:
        """(S,) the index of each of `seed_frames` among the rim frames, then K + c."""
        return np.concatenate([self.seed_indices, len(self.points) + np.arange(len(self.core_points))])

    @property
    def frames(self) -> np.ndarray:
        """(K + C, 4, 4) the rim frames, then the core frames: indexed by a seed's ``rim_index``."""
        return np.concatenate([self.T_world_rim, self.T_world_core])


def _fibonacci_sphere(count: int) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the sphere."""
    i = np.arange(count) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / count)
    azimuth = np.pi * (1.0 + 5.0**0.5) * i
    return np.column_stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)])


def lift_points(wall: WallTarget, rigid_vertices: np.ndarray, *, config: RimConfig = RimConfig()) -> np.ndarray:
    """P_e of Eq. 1: (P, 3) points on M_c above the lowest border, at the local top plus d_l."""
    import igl

    border = wall.bottom_border()
    tree = cKDTree(rigid_vertices[:, :2])
    neighbours = tree.query_ball_point(border[:, :2], config.neighbourhood_m, p=np.inf)
    tops = np.array([rigid_vertices[idx, 2].max() if idx else wall.foundation_z_m for idx in neighbours])
    lifted = np.column_stack([border[:, :2], tops + config.lift_m])
    _, _, projected = igl.point_mesh_squared_distance(lifted, np.asarray(wall.centre_vertices), np.asarray(wall.centre_faces))
    return projected


def top_surface(
    origins: np.ndarray, rigid_vertices: np.ndarray, rigid_faces: np.ndarray, lower_xy: np.ndarray, upper_xy: np.ndarray,
    *, config: RimConfig = RimConfig(),
) -> TopSurface:
    """M~_r: the upper envelope of the points where rays from ``origins`` strike M_r, on a grid."""
    import trimesh

    mesh = trimesh.Trimesh(rigid_vertices, rigid_faces, process=False)
    directions = _fibonacci_sphere(config.rays_per_point)
    ray_origins = np.repeat(origins, len(directions), axis=0)
    ray_directions = np.tile(directions, (len(origins), 1))
    hits, _, _ = mesh.ray.intersects_location(ray_origins, ray_directions, multiple_hits=False)
    cell = config.top_cell_m
    shape = tuple(np.ceil((upper_xy - lower_xy) / cell).astype(int) + 1)
    heights = np.full(shape, -np.inf)
    cells = np.floor((hits[:, :2] - lower_xy) / cell + 0.5).astype(int)
    inside = np.all((cells >= 0) & (cells < shape), axis=1)
    np.maximum.at(heights, tuple(cells[inside].T), hits[inside, 2])
    empty = ~np.isfinite(heights)
    if empty.all():
        heights[:] = float(rigid_vertices[:, 2].min())
    elif empty.any():
        _, (ii, jj) = ndimage.distance_transform_edt(empty, return_indices=True)
        heights = heights[ii, jj]
    loft = max(int(round(config.top_loft_m / cell)), 1)
    heights = ndimage.grey_closing(heights, size=(loft, loft), mode="nearest")
    heights = ndimage.gaussian_filter(heights, config.top_smoothing_m / cell, mode="nearest")
    return TopSurface(origin_xy=np.asarray(lower_xy, dtype=float), cell_m=cell, heights_m=heights)


def _zero_loops(vertices: np.ndarray, faces: np.ndarray, values: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Closed polylines where the per-vertex ``values`` cross zero on a triangle mesh.

    Returns (points (L, 3), face of each segment start (L,)) per loop. A crossing point is keyed
    by the mesh edge it lies on, so the segments of neighbouring triangles chain exactly.
    """
    sign = values > 0
    segments, segment_faces = [], []
    for face_index, tri in enumerate(faces):
        s = sign[tri]
        if s.all() or not s.any():
            continue
        crossing = [tuple(sorted((int(tri[a]), int(tri[b])))) for a, b in ((0, 1), (1, 2), (2, 0)) if s[a] != s[b]]
        segments.append(crossing)
        segment_faces.append(face_index)
    if not segments:
        return []

    def point(edge: tuple[int, int]) -> np.ndarray:
        a, b = edge
        t = values[a] / (values[a] - values[b])
        return vertices[a] + t * (vertices[b] - vertices[a])

    by_edge: dict[tuple[int, int], list[int]] = {}
    for index, (e0, e1) in enumerate(segments):
        by_edge.setdefault(e0, []).append(index)
        by_edge.setdefault(e1, []).append(index)
    used = np.zeros(len(segments), dtype=bool)
    loops = []
    for start in range(len(segments)):
        if used[start]:
            continue
        used[start] = True
        edges = [segments[start][0], segments[start][1]]
        owners = [segment_faces[start]]
        while True:
            following = [i for i in by_edge[edges[-1]] if not used[i]]
            if not following:
                break
            nxt = following[0]
            used[nxt] = True
            e0, e1 = segments[nxt]
            edges.append(e1 if e0 == edges[-1] else e0)
            owners.append(segment_faces[nxt])
        if len(edges) > 3 and edges[-1] == edges[0]:
            loops.append((np.array([point(e) for e in edges[:-1]]), np.array(owners)))
    return loops


def _resample_loop(points: np.ndarray, owners: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``spacing`` metres along a closed polyline, with the face under each."""
    closed = np.vstack([points, points[:1]])
    lengths = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    total = lengths.sum()
    count = max(int(round(total / spacing)), 8)
    stations = np.arange(count) * total / count
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    segment = np.clip(np.searchsorted(cumulative, stations, side="right") - 1, 0, len(lengths) - 1)
    t = np.divide(stations - cumulative[segment], lengths[segment], out=np.zeros(count), where=lengths[segment] > 0)
    resampled = closed[segment] + t[:, None] * (closed[segment + 1] - closed[segment])
    return resampled, owners[segment]


def rim_frames(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(K, 4, 4) frames: z the normal, x the loop's tangent made orthogonal to it, y = z x x.

    x is oriented so that y points upward (into the wall face above the rim); on a horizontal
    face, where up is the normal itself, x follows the loop.
    """
    tangent = np.roll(points, -1, axis=0) - np.roll(points, 1, axis=0)
    z = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    x = tangent - np.einsum("ij,ij->i", tangent, z)[:, None] * z
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    y = np.cross(z, x)
    flip = y @ UP < -1e-9
    x[flip], y[flip] = -x[flip], -y[flip]
    frames = np.tile(np.eye(4), (len(points), 1, 1))
    frames[:, :3, 0], frames[:, :3, 1], frames[:, :3, 2], frames[:, :3, 3] = x, y, z, points
    return frames


def key_masks(points: np.ndarray, closest_object: np.ndarray, *, config: RimConfig = RimConfig()) -> tuple[np.ndarray, ...]:
    """Joint (Eq. 2), corner (Eq. 5), low (Eq. 3-4), key and seed (Eq. 6) masks of a rim loop."""
    joint = closest_object != np.roll(closest_object, 1)
    window = max(int(round(config.corner_window_m / np.median(np.linalg.norm(np.diff(points, axis=0), axis=1)))), 1)
    before = points - np.roll(points, window, axis=0)
    after = np.roll(points, -window, axis=0) - points
    cosine = np.einsum("ij,ij->i", before, after) / np.maximum(
        np.linalg.norm(before, axis=1) * np.linalg.norm(after, axis=1), 1e-12
    )
    corner = cosine < config.corner_cosine
    z = points[:, 2]
    z_min, z_max = z.min(), z.max()
    b = config.band_height_m
    low = z <= z_min + b * np.ceil(config.band_ratio * np.ceil((z_max - z_min) / b)) + 1e-9
    key = (corner | joint) & low
    if key.any():
        distance, _ = cKDTree(points[key]).query(points)
        seed = distance <= config.key_radius_m
    else:  # no corner or joint in the low band (a closed ring on empty ground): the low band seeds
        seed = low.copy()
    return joint, corner, low, key, seed


def find_rim(wall: WallTarget, scene: Scene, *, config: RimConfig = RimConfig()) -> Rim:
    """The rim of the wall in ``scene`` with its frames, key frames and seed frames."""
    vertices, faces, objects = scene.rigid_mesh()
    origins = lift_points(wall, vertices, config=config)
    step = max(len(origins) // config.lift_points, 1)
    cast_from = origins[::step]
    box_lower = wall.volume_vertices[:, :2].min(axis=0) - 1.0
    box_upper = wall.volume_vertices[:, :2].max(axis=0) + 1.0
    top = top_surface(cast_from, vertices, faces, box_lower, box_upper, config=config)

    volume_v, volume_f = wall.volume_vertices, wall.volume_faces
    values = volume_v[:, 2] - top.height(volume_v[:, :2])
    loops = _zero_loops(volume_v, volume_f, values)
    empty = np.zeros(0, dtype=bool)
    if not loops:
        reason = "the wall is complete: the structure reaches above M_b" if (values < 0).all() else "the structure does not reach M_b"
        return Rim(ok=False, reason=reason, lift_points=origins, top=top, points=np.zeros((0, 3)),
                   T_world_rim=np.zeros((0, 4, 4)), face_side=np.zeros(0, np.int8), closest_object=np.zeros(0, np.int64),
                   is_joint=empty, is_corner=empty, is_low=empty, is_key=empty, is_seed=empty)
    # The rim is the longest loop (others are small islands of the top surface).
    lengths = [np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1).sum() for p, _ in loops]
    loop_points, loop_faces = loops[int(np.argmax(lengths))]
    x, y = loop_points[:, 0], loop_points[:, 1]
    if 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0:  # clockwise from above: reverse
        loop_points, loop_faces = loop_points[::-1], np.roll(loop_faces[::-1], -1)
    points, point_faces = _resample_loop(loop_points, loop_faces, config.rim_spacing_m)

    a, b, c = (volume_v[volume_f[point_faces, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    frames = rim_frames(points, normals)

    # o_p: the closest rigid object, from samples of M_r's surface labelled by object.
    from drystone.geometry.sampling import sample_surface

    samples, _, sample_faces = sample_surface(vertices, faces, max(20 * len(points), 20_000), rng=np.random.default_rng(0))
    sample_objects = objects[sample_faces]
    near = np.concatenate([samples, vertices])
    near_objects = np.concatenate([sample_objects, _vertex_objects(faces, objects, len(vertices))])
    _, nearest = cKDTree(near).query(points)
    closest = near_objects[nearest]
    joint, corner, low, key, seed = key_masks(points, closest, config=config)
    core_points, core_T = (core_frames(wall, top, float(points[low, 2].max()), config=config) if config.core_frames
                           else (np.zeros((0, 3)), np.zeros((0, 4, 4))))
    return Rim(ok=True, reason="", lift_points=origins, top=top, points=points, T_world_rim=frames,
               face_side=wall.volume_face_side[point_faces], closest_object=closest,
               is_joint=joint, is_corner=corner, is_low=low, is_key=key, is_seed=seed,
               core_points=core_points, T_world_core=core_T)


def core_frames(wall: WallTarget, top: TopSurface, low_z_m: float, *, config: RimConfig = RimConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Seed frames in the hollows of the wall's core (RimConfig.core_frames; not in the paper).

    Grid points of the top surface M~_r inside M_b, at least ``core_margin_m`` from every
    vertical face of M_b, no higher than the rim's low band (``low_z_m``, the highest low rim
    point), and ``core_hollow_m`` below the top surface's highest point within ``core_window_m``.
    Each frame is turned like the nearest outer face's rim frames (`rim_frames`): z that face's
    outward normal made horizontal, y up, x = y x z.
    Returns (points (C, 3), frames (C, 4, 4)).
    """
    import igl

    empty = (np.zeros((0, 3)), np.zeros((0, 4, 4)))
    vertices, faces = np.asarray(wall.volume_vertices), np.asarray(wall.volume_faces)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    vertical = np.abs(normals[:, 2]) < 0.5
    outer = vertical & (np.asarray(wall.volume_face_side) != 0)
    if not outer.any():
        return empty
    lower, upper = vertices[:, :2].min(axis=0), vertices[:, :2].max(axis=0)
    xs = np.arange(lower[0], upper[0] + 1e-9, config.core_spacing_m)
    ys = np.arange(lower[1], upper[1] + 1e-9, config.core_spacing_m)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    points = np.column_stack([grid, top.height(grid)])
    window = max(int(round(config.core_window_m / top.cell_m)), 1)
    crest = TopSurface(origin_xy=top.origin_xy, cell_m=top.cell_m,
                       heights_m=ndimage.maximum_filter(top.heights_m, size=window, mode="nearest"))
    keep = (points[:, 2] <= low_z_m + 1e-9) & (crest.height(grid) - points[:, 2] >= config.core_hollow_m)
    points = points[keep]
    if len(points) == 0:
        return empty
    inside = igl.fast_winding_number(vertices, faces, points) > 0.5
    points = points[inside]
    if len(points) == 0:
        return empty
    to_vertical, _, _ = igl.point_mesh_squared_distance(points, vertices, faces[vertical])
    points = points[to_vertical >= config.core_margin_m**2]
    if len(points) == 0:
        return empty
    _, nearest, _ = igl.point_mesh_squared_distance(points, vertices, faces[outer])
    z = normals[outer][nearest].copy()
    z[:, 2] = 0.0
    z /= np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    y = np.tile(UP, (len(points), 1))
    x = np.cross(y, z)
    frames = np.tile(np.eye(4), (len(points), 1, 1))
    frames[:, :3, 0], frames[:, :3, 1], frames[:, :3, 2], frames[:, :3, 3] = x, y, z, points
    return points, frames


def _vertex_objects(faces: np.ndarray, objects: np.ndarray, count: int) -> np.ndarray:
    """Object index of each vertex (from any face that uses it)."""
    result = np.zeros(count, dtype=np.int64)
    result[faces.ravel()] = np.repeat(objects, 3)
    return result
