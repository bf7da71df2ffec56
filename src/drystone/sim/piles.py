"""Simulated stone piles and scatters on uneven terrain: the scenes the perception data is made of.

Paper, "Mapping and segmentation" and Fig. 6A: the segmentation network was trained on
"automatically masked, rendered images of photorealistic 3D stone models that were randomly
aggregated in simulation". Here stones (procedural boulders from `drystone.sim.stones`, or
imported meshes such as scans of real stones) are released above a terrain of smooth random
relief and settled together by the physics engine (`drystone.sim.physics`, MuJoCo), either as a
heap ("pile": released over a small disc, so they land on each other, touch and occlude) or
spread out ("scatter"). The settled world-frame meshes and the terrain mesh are the truth that
the simulated camera and LiDAR render.

Physics collides each stone as its convex hull (as `drystone.construction.site` does for stones
lying on the ground): convex decomposition would cost about a second per stone, and a hull holds
the true surface inside it, so the true meshes never interpenetrate more than their hulls and a
concave stone may rest a little proud of what it lies on.

Timing (CPU time on one of 2 shared cores): a 30-stone pile with the default config builds in
2.1-2.9 s (three seeds; stone generation about 70 ms a stone, the rest the three settles).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drystone.errors import InputError
from drystone.geometry.transforms import (
    make_transform,
    random_rotation,
    transform_points,
)
from drystone.sim.physics import HeightField, PhysicsConfig, PhysicsWorld, RigidBody
from drystone.sim.stones import (
    MATERIAL_DENSITY_KG_M3,
    StoneGeneratorConfig,
    generate_stones,
)

LAYOUTS = ("pile", "scatter")
"""How stones are released: over a small disc so they heap up, or spread over a wide one."""


@dataclass(frozen=True, kw_only=True)
class TerrainConfig:
    """Uneven ground: a sum of random plane waves (smooth noise) on a square grid centred on the origin."""

    size_m: float = 24.0
    """Side of the square terrain; large enough that a cabin camera 3-8 m away sees ground to the horizon's edge."""
    cell_m: float = 0.12
    """Grid spacing of the height field (and of the rendered terrain mesh)."""
    amplitude_m: float = 0.15
    """Largest height above or below the mean (issue: ~0.1-0.2 m)."""
    wavelength_range_m: tuple[float, float] = (1.0, 3.0)
    """Wavelengths of the plane waves, drawn uniformly (issue: ~1-3 m)."""
    n_waves: int = 12
    """Plane waves summed; a dozen looks irregular, not periodic."""
    roughness_m: float = 0.01
    """Standard deviation of an extra short-wavelength (about 3 cells) roughness."""

    def __post_init__(self) -> None:
        for name in ("size_m", "cell_m"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.size_m >= 4 * self.cell_m:
            raise InputError(f"size_m must be at least 4 cells, got {self.size_m} with cell_m {self.cell_m}")
        if not self.amplitude_m >= 0 or not self.roughness_m >= 0:
            raise InputError(f"amplitude_m and roughness_m must be >= 0, got {self.amplitude_m}, {self.roughness_m}")
        low, high = self.wavelength_range_m
        if not 0 < low <= high:
            raise InputError(f"wavelength_range_m must be 0 < low <= high, got {self.wavelength_range_m}")
        if self.n_waves < 1:
            raise InputError(f"n_waves must be >= 1, got {self.n_waves}")


@dataclass(frozen=True, kw_only=True)
class PileConfig:
    """A simulated heap or scatter of stones; the paper gives no numbers, these follow the issue."""

    n_stones: int = 30
    """Stones in the scene (imported meshes: drawn from them, cycling if fewer)."""
    layout: str = "pile"
    """One of LAYOUTS."""
    long_axis_range_m: tuple[float, float] = (0.3, 0.9)
    """Long axis L of each stone, drawn uniformly; every stone is scaled uniformly to it (boulders)."""
    pile_radius_m: float | None = None
    """Radius of the release disc of a pile; None: 0.35 m times sqrt(n_stones / 4), so stones heap."""
    scatter_radius_m: float = 3.0
    """Radius of the release disc of a scatter."""
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    generator: StoneGeneratorConfig = field(default_factory=lambda: StoneGeneratorConfig(
        grid_nodes_longest_axis=32, target_faces=800, random_orientation=True))
    """Procedural stones; a coarse grid and 800 faces: about 70 ms a stone, detailed enough at image scale."""
    density_kg_m3: float = MATERIAL_DENSITY_KG_M3["gneiss"]
    """Density of imported stones (generated stones carry their material's)."""
    physics: PhysicsConfig = field(default_factory=lambda: PhysicsConfig(
        max_time_s=2.0, rest_time_s=0.1, rest_speed_m_s=0.02, rest_angular_speed_rad_s=0.1))
    """Settling of each drop group: two simulated seconds let a group released up to ~1.5 m above
    the stones before it land and stop; looser rest speeds than a placement check (a picture needs
    no millimetres), so a settle costs about 40 % less."""
    drop_group_size: int = 13
    """Stones released together; each group falls onto the settled stones of the groups before it."""
    release_gap_m: float = 0.05
    """Clearance between the bounding spheres of stones at release (and above the terrain)."""

    def __post_init__(self) -> None:
        if isinstance(self.n_stones, bool) or not isinstance(self.n_stones, (int, np.integer)) or self.n_stones < 1:
            raise InputError(f"n_stones must be a positive integer, got {self.n_stones!r}")
        if self.layout not in LAYOUTS:
            raise InputError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        low, high = self.long_axis_range_m
        if not 0 < low <= high:
            raise InputError(f"long_axis_range_m must be 0 < low <= high, got {self.long_axis_range_m}")
        if self.pile_radius_m is not None and not self.pile_radius_m > 0:
            raise InputError(f"pile_radius_m must be None or positive, got {self.pile_radius_m}")
        if self.drop_group_size < 1:
            raise InputError(f"drop_group_size must be >= 1, got {self.drop_group_size}")
        if not self.scatter_radius_m > 0 or not self.density_kg_m3 > 0 or not self.release_gap_m >= 0:
            raise InputError("scatter_radius_m and density_kg_m3 must be positive and release_gap_m >= 0")

    @property
    def release_radius_m(self) -> float:
        """Radius of the disc over which stone centres are released."""
        if self.layout == "scatter":
            return self.scatter_radius_m
        return self.pile_radius_m if self.pile_radius_m is not None else 0.35 * float(np.sqrt(self.n_stones / 4.0))


@dataclass(frozen=True, kw_only=True, eq=False)
class PileStone:
    """One settled stone of a simulated pile."""

    index: int
    """Its instance id in images and scans (0 .. K-1)."""
    vertices: np.ndarray
    """(V, 3) float64, metres, world frame, at its settled pose."""
    faces: np.ndarray
    """(F, 3) int64, outward-wound."""
    source: dict
    """Where it came from: generator form, material and seed, or the mesh file and scale."""
    T_world_stone: np.ndarray = field(default_factory=lambda: np.eye(4))
    """(4, 4) settled pose of its body frame (origin at the centroid); vertices = T_world_stone x body vertices."""

    def __post_init__(self) -> None:
        vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 4 or not np.all(np.isfinite(vertices)):
            raise InputError(f"vertices of stone {self.index} must be finite (V >= 4, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 4 or faces.min() < 0 or faces.max() >= len(vertices):
            raise InputError(f"faces of stone {self.index} must be (F >= 4, 3) indices into vertices, got {faces.shape}")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "T_world_stone", np.array(self.T_world_stone, dtype=np.float64))


@dataclass(frozen=True, kw_only=True, eq=False)
class SimulatedPile:
    """Settled stones on a terrain, world frame z up, the pile centred on ``centre_xy_m``."""

    terrain_vertices: np.ndarray
    """(Vt, 3) float64, metres, world frame: the terrain surface (a regular grid, z up)."""
    terrain_faces: np.ndarray
    """(Ft, 3) int64, upward-wound."""
    stones: list[PileStone]
    """The stones; ``stones[k].index == k``."""
    centre_xy_m: tuple[float, float] = (0.0, 0.0)
    """Centre of the release disc."""
    seed: int = 0
    """The seed it was made with (per-stone colours in renders derive from it)."""
    settled: bool = True
    """The physics reported rest before its time limit (contact jitter of one stone can keep this
    False although nothing moves visibly; the poses are those at the limit)."""

    def __post_init__(self) -> None:
        vertices = np.ascontiguousarray(self.terrain_vertices, dtype=np.float64)
        faces = np.ascontiguousarray(self.terrain_faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3:
            raise InputError(f"terrain_vertices must be (V >= 3, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 1 or faces.min() < 0 or faces.max() >= len(vertices):
            raise InputError(f"terrain_faces must be (F >= 1, 3) indices into terrain_vertices, got {faces.shape}")
        for k, stone in enumerate(self.stones):
            if not isinstance(stone, PileStone) or stone.index != k:
                raise InputError(f"stones[{k}] must be a PileStone with index {k}")
        object.__setattr__(self, "terrain_vertices", vertices)
        object.__setattr__(self, "terrain_faces", faces)
        object.__setattr__(self, "stones", list(self.stones))

    @property
    def centre_m(self) -> np.ndarray:
        """(3,) world point at the pile's centre, on the terrain."""
        x, y = self.centre_xy_m
        return np.array([x, y, float(terrain_height(self, np.array([[x, y]]))[0])])

    def meshes(self) -> list[tuple[np.ndarray, np.ndarray, int]]:
        """[(vertices, faces, instance id)]: the terrain (-1) and every stone (its index)."""
        return [(self.terrain_vertices, self.terrain_faces, -1)] + [(s.vertices, s.faces, s.index) for s in self.stones]


def terrain_height(pile: SimulatedPile, xy: np.ndarray) -> np.ndarray:
    """(N,) terrain z under world points ``xy`` (N, 2) by bilinear interpolation of the grid
    (clamped at its border); the terrain must be a regular grid as `make_pile` makes."""
    ground = HeightField.from_mesh(pile.terrain_vertices, pile.terrain_faces)
    return _height_at(ground, np.asarray(xy, dtype=float).reshape(-1, 2))


def make_terrain(rng: np.random.Generator, config: TerrainConfig = TerrainConfig()) -> HeightField:
    """A height field of smooth random relief, centred on the world origin, mean height zero."""
    n = round(config.size_m / config.cell_m) + 1
    half = 0.5 * (n - 1) * config.cell_m
    axis = np.arange(n) * config.cell_m - half
    x, y = np.meshgrid(axis, axis, indexing="ij")
    heights = np.zeros((n, n))
    for _ in range(config.n_waves):
        wavelength = rng.uniform(*config.wavelength_range_m)
        angle = rng.uniform(0.0, 2 * np.pi)
        heights += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi / wavelength * (np.cos(angle) * x + np.sin(angle) * y)
                                                  + rng.uniform(0, 2 * np.pi))
    heights -= heights.mean()
    peak = np.abs(heights).max()
    heights *= config.amplitude_m / peak if peak > 0 else 0.0
    if config.roughness_m > 0:
        from scipy.ndimage import gaussian_filter

        rough = gaussian_filter(rng.normal(size=(n, n)), sigma=1.5)
        heights += config.roughness_m * rough / max(rough.std(), 1e-12)
    return HeightField(heights_m=heights, origin_xy_m=(-half, -half), cell_m=config.cell_m)


def height_field_mesh(ground: HeightField) -> tuple[np.ndarray, np.ndarray]:
    """The height field as a triangle mesh: one vertex per node, two upward-wound triangles per cell."""
    nx, ny = ground.heights_m.shape
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    vertices = np.column_stack([ground.origin_xy_m[0] + ground.cell_m * i.ravel(),
                                ground.origin_xy_m[1] + ground.cell_m * j.ravel(), ground.heights_m.ravel()])
    node = (i[:-1, :-1] * ny + j[:-1, :-1]).ravel()
    a, b, c, d = node, node + ny, node + ny + 1, node + 1  # (i,j), (i+1,j), (i+1,j+1), (i,j+1)
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return vertices, faces.astype(np.int64)


def load_stone_meshes(folder: str | os.PathLike, *, units: str | None = "cm", scale: float = 5.0,
                      limit: int | None = None) -> list[tuple[np.ndarray, np.ndarray, dict]]:
    """Closed meshes from ``folder`` (by file name) in metres, scaled by ``scale``: [(V, F, source)].

    The default suits /work/shared/data/stones-stonepacking3d (centimetres, lab-scale stones of
    10-35 cm): x5 makes excavator-scale boulders. Meshes that are not closed solids are skipped.
    """
    import trimesh

    from drystone.geometry.io import MESH_SUFFIXES, read_mesh

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"the mesh folder {str(folder)!r} does not exist")
    if not scale > 0:
        raise InputError(f"scale must be positive, got {scale}")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    meshes = []
    for path in paths:
        vertices, faces, read_units = read_mesh(path, units=units)
        mesh = trimesh.Trimesh(vertices * scale, faces, process=True)
        if not (mesh.is_watertight and mesh.volume > 0):
            continue
        meshes.append((np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64),
                       {"source": str(path), "units": read_units, "scale": scale}))
        if limit is not None and len(meshes) >= limit:
            break
    if not meshes:
        raise InputError(f"no closed meshes ({', '.join(MESH_SUFFIXES)}) in {str(folder)!r}")
    return meshes


def make_pile(*, seed: int, config: PileConfig = PileConfig(),
              meshes: Sequence[tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, dict]] | None = None
              ) -> SimulatedPile:
    """Stones dropped by physics onto a random terrain as a heap or a scatter; the same for the same seed.

    meshes: closed stone meshes [(V (metres, any frame), F[, source])] to drop instead of generated
    stones (drawn at random, each scaled uniformly so its long axis lies in
    ``config.long_axis_range_m``); None: ``config.n_stones`` procedural stones.
    Stones are released with random orientations at non-overlapping heights over a disc
    (``config.release_radius_m``) in groups of ``config.drop_group_size``, each
    group onto the settled stones before it, all stones so far settled together.
    """
    import trimesh

    if not isinstance(config, PileConfig):
        raise InputError(f"config must be a PileConfig, got {type(config).__name__}")
    rng = np.random.default_rng(seed)
    ground = make_terrain(rng, config.terrain)
    shapes = _stone_shapes(rng, config, meshes)

    bodies, body_vertices, radii = [], [], []
    for k, (vertices, faces, source, density) in enumerate(shapes):
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        centred = mesh.vertices - mesh.vertices.mean(axis=0)
        extent = float(np.ptp(centred @ np.linalg.svd(centred, full_matrices=False)[2].T, axis=0).max())  # long axis L
        mesh.apply_scale(rng.uniform(*config.long_axis_range_m) / extent)
        mesh.apply_translation(-mesh.center_mass)
        mesh.density = density
        hull = trimesh.convex.convex_hull(mesh.vertices)
        bodies.append((f"stone-{k}", np.asarray(hull.vertices), float(mesh.mass), np.asarray(mesh.moment_inertia, dtype=float)))
        body_vertices.append((np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64), source))
        radii.append(float(np.linalg.norm(mesh.vertices, axis=1).max()))

    # Drop in groups, each released just above the stones settled before it, and settle all so
    # far together: a tall release column would land hard and spray stones far from the heap.
    poses: list[np.ndarray] = []
    rested = True
    with PhysicsWorld.from_height_field(ground, config=config.physics) as world:
        for start in range(0, len(bodies), config.drop_group_size):
            group = range(start, min(start + config.drop_group_size, len(bodies)))
            placed = [(T[:3, 3].copy(), radii[k]) for k, T in enumerate(poses)]
            poses += _release_poses(rng, ground, np.array([radii[k] for k in group]), config, placed)
            rigid = [RigidBody(name=bodies[k][0], convex_parts=(bodies[k][1],), mass_kg=bodies[k][2],
                               inertia_kg_m2=bodies[k][3], T_world_body=T) for k, T in enumerate(poses)]
            result = world.settle(rigid)
            poses = [np.asarray(T) for T in result.T_world_body_final]
            rested = bool(result.rested)
    vertices, faces = height_field_mesh(ground)
    stones = [PileStone(index=k, vertices=transform_points(T, v), faces=f, source=source, T_world_stone=T)
              for k, ((v, f, source), T) in enumerate(zip(body_vertices, poses))]
    return SimulatedPile(terrain_vertices=vertices, terrain_faces=faces, stones=stones, centre_xy_m=(0.0, 0.0),
                         seed=int(seed), settled=rested)


# --- helpers ---------------------------------------------------------------------------------
def _stone_shapes(rng: np.random.Generator, config: PileConfig, meshes) -> list[tuple[np.ndarray, np.ndarray, dict, float]]:
    """(vertices, faces, source, density) of each stone to drop."""
    if meshes is None:
        generated = generate_stones(config.n_stones, seed=int(rng.integers(2**63)), config=config.generator)
        return [(g.vertices, g.faces, {"source": "generated stone", "form": g.form, "material": g.material, "seed": g.seed},
                 g.density_kg_m3) for g in generated]
    meshes = list(meshes)
    if not meshes:
        raise InputError("meshes must hold at least one mesh (or be None for generated stones)")
    order = np.concatenate([rng.permutation(len(meshes)) for _ in range(-(-config.n_stones // len(meshes)))])[:config.n_stones]
    shapes = []
    for i in order:
        item = meshes[int(i)]
        if len(item) not in (2, 3):
            raise InputError(f"meshes[{i}] must be (vertices, faces) or (vertices, faces, source)")
        vertices, faces = np.asarray(item[0], dtype=float), np.asarray(item[1], dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
            raise InputError(f"meshes[{i}] must hold (V, 3) vertices and (F, 3) faces, got {vertices.shape}, {faces.shape}")
        source = dict(item[2]) if len(item) == 3 else {"source": f"imported mesh {int(i)}"}
        shapes.append((vertices, faces, source, config.density_kg_m3))
    return shapes


def _release_poses(rng: np.random.Generator, ground: HeightField, radii: np.ndarray, config: PileConfig,
                   placed: list[tuple[np.ndarray, float]]) -> list[np.ndarray]:
    """Random orientations; centres uniform over the release disc, each as low as its bounding
    sphere allows above the terrain, the ``placed`` (centre, radius) spheres and the stones of this
    group released before it."""
    placed = list(placed)
    poses = []
    disc = config.release_radius_m
    gap = config.release_gap_m
    for radius in radii:
        r, angle = disc * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
        xy = np.array([r * np.cos(angle), r * np.sin(angle)])
        z = float(_height_at(ground, xy[None])[0]) + config.terrain.amplitude_m + radius + gap
        for centre, other in placed:  # rest above every sphere it would overlap
            horizontal = float(np.linalg.norm(centre[:2] - xy))
            reach = radius + other + gap
            if horizontal < reach:
                z = max(z, centre[2] + np.sqrt(reach**2 - horizontal**2))
        placed.append((np.array([*xy, z]), float(radius)))
        poses.append(make_transform(random_rotation(rng), [xy[0], xy[1], z]))
    return poses


def _height_at(ground: HeightField, xy: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of the height field at (N, 2) points, clamped to the grid."""
    h = ground.heights_m
    f = (xy - np.asarray(ground.origin_xy_m)) / ground.cell_m
    f = np.clip(f, 0.0, np.array(h.shape) - 1 - 1e-9)
    i0 = np.floor(f).astype(int)
    t = f - i0
    i, j = i0[:, 0], i0[:, 1]
    tx, ty = t[:, 0], t[:, 1]
    return ((1 - tx) * (1 - ty) * h[i, j] + tx * (1 - ty) * h[i + 1, j]
            + (1 - tx) * ty * h[i, j + 1] + tx * ty * h[i + 1, j + 1])


__all__ = ["LAYOUTS", "PileConfig", "PileStone", "SimulatedPile", "TerrainConfig", "height_field_mesh", "load_stone_meshes",
           "make_pile", "make_terrain", "terrain_height"]
