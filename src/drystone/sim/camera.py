"""A simulated cabin camera: RGB images of simulated piles with the true instance of every pixel.

Paper, "Mapping and segmentation" and Fig. 6A: the stone segmentation network was trained on
"automatically masked, rendered images of ... 3D stone models that were randomly aggregated in
simulation". This module renders such images on the CPU by ray casting with Embree (as
`drystone.sim.lidar` does), one primary ray through every pixel centre and one shadow ray per hit:

- albedo: per-stone base colours (greys and browns with variation) modulated by a procedural 3D
  value-noise texture evaluated at the hit point (so the texture sticks to the surface), with
  darker patches; the terrain as soil, gravel or grass-ish ground (2D noise at the hit); the
  machine (instance -2) in excavator yellow with grime;
- shading: Lambert from a random sun with cast shadows (a shadow ray per hit), a sky ambient term
  weighted by how much the normal faces up, a sky gradient where nothing is hit;
- camera: exposure variation, sRGB gamma, Gaussian image noise.

Frames follow `drystone.geometry.camera` (OpenCV: x right, y down, z forward). The truth per pixel:
``instance`` (stone index k >= 0, -1 terrain or sky, -2 the machine) and ``depth`` along the
optical axis (inf where nothing is hit).

Speed (CPU time on one of 2 shared cores, a 30-stone pile): 0.15 s a 320 x 240 image, 0.65 s a
640 x 480 one. `render_dataset` (8 views per pile, physics included, about 0.5 s CPU an image) made
0.73-1.08 images/s wall-clock under ``nice`` on a machine loaded about 3x over its two cores.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drystone.errors import InputError
from drystone.geometry.camera import CameraIntrinsics, look_at, pixel_rays
from drystone.geometry.transforms import check_transform, rotation_about_axis

MACHINE_INSTANCE = -2
"""Instance id of the machine's own body (arm, cabin, legs) in images and scans."""
BACKGROUND_INSTANCE = -1
"""Instance id of the terrain and the sky."""
GROUND_STYLES = ("soil", "gravel", "grass")
"""Kinds of terrain texture."""
DATASET_SCHEMA_VERSION = 1
"""Version of the layout written by `render_dataset` (``dataset.json`` and the per-image ``.npz``)."""

_SHADOW_OFFSET_M = 2e-3  # shadow rays start this far off the surface so they do not hit it again


@dataclass(frozen=True, kw_only=True)
class RenderConfig:
    """Appearance of simulated images; the paper gives none, values were chosen by eye."""

    sun_elevation_deg_range: tuple[float, float] = (20.0, 70.0)
    """Elevation of the random sun above the horizon (azimuth uniform)."""
    sun_direction: tuple[float, float, float] | None = None
    """Fixed direction towards the sun (world frame, need not be unit); None: random from ``rng``."""
    ambient_range: tuple[float, float] = (0.18, 0.4)
    """Sky light relative to the sun's, drawn per image: low is a hard sunny day, high an overcast one."""
    exposure_range: tuple[float, float] = (0.75, 1.25)
    """Exposure factor per image."""
    noise_std_range: tuple[float, float] = (0.005, 0.03)
    """Standard deviation of Gaussian image noise per image, as a fraction of the full scale."""
    stone_texture_strength: float = 0.35
    """Relative albedo variation of the stone texture (0: flat colour)."""
    stone_texture_scale_m: float = 0.08
    """Feature size of the finest stone-texture octave."""
    ground_style: str | None = None
    """One of GROUND_STYLES; None: drawn per pile from its seed."""
    shadows: bool = True
    """Cast a shadow ray per hit."""

    def __post_init__(self) -> None:
        for name in ("sun_elevation_deg_range", "ambient_range", "exposure_range", "noise_std_range"):
            low, high = getattr(self, name)
            if not (np.isfinite(low) and np.isfinite(high) and 0 <= low <= high):
                raise InputError(f"{name} must be 0 <= low <= high, got {(low, high)}")
        if not 0 < self.sun_elevation_deg_range[1] <= 90:
            raise InputError(f"sun_elevation_deg_range must lie in (0, 90], got {self.sun_elevation_deg_range}")
        if self.sun_direction is not None:
            direction = np.asarray(self.sun_direction, dtype=float)
            if direction.shape != (3,) or not np.linalg.norm(direction) > 0:
                raise InputError(f"sun_direction must be None or a non-zero 3-vector, got {self.sun_direction}")
        if self.ground_style is not None and self.ground_style not in GROUND_STYLES:
            raise InputError(f"ground_style must be None or one of {GROUND_STYLES}, got {self.ground_style!r}")
        if not 0 <= self.stone_texture_strength <= 1 or not self.stone_texture_scale_m > 0:
            raise InputError("stone_texture_strength must lie in [0, 1] and stone_texture_scale_m be positive")


@dataclass(frozen=True, kw_only=True, eq=False)
class CameraImage:
    """One simulated camera image with its truth."""

    rgb: np.ndarray
    """(H, W, 3) uint8."""
    instance: np.ndarray
    """(H, W) int32: stone index k >= 0, -1 terrain or sky, -2 the machine itself."""
    depth: np.ndarray
    """(H, W) float32, metres along the optical axis, inf where nothing was hit."""
    T_world_camera: np.ndarray
    """(4, 4) the TRUE camera pose it was rendered from (OpenCV camera frame)."""
    intrinsics: CameraIntrinsics

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.rgb.shape != (h, w, 3) or self.rgb.dtype != np.uint8:
            raise InputError(f"rgb must be ({h}, {w}, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}")
        if self.instance.shape != (h, w) or self.depth.shape != (h, w):
            raise InputError(f"instance and depth must be ({h}, {w}), got {self.instance.shape}, {self.depth.shape}")
        check_transform(self.T_world_camera, name="T_world_camera")


class Renderer:
    """A ray-casting scene of a pile (and extra meshes such as the machine), reused for many views.

    Holds the Embree scene; building it costs about as much as one small image, so render several
    views of one scene through one Renderer.
    """

    def __init__(self, pile, *, extra_meshes: Sequence[tuple[np.ndarray, np.ndarray, int]] = (),
                 config: RenderConfig = RenderConfig()) -> None:
        """pile: a `drystone.sim.piles.SimulatedPile`; extra_meshes: [(vertices (V, 3) world,
        faces (F, 3), instance id)], e.g. the machine's body with id -2."""
        import trimesh

        if not trimesh.ray.has_embree:
            raise ImportError("the simulated camera casts rays with Embree, which is missing: pip install embreex")
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        if not isinstance(config, RenderConfig):
            raise InputError(f"config must be a RenderConfig, got {type(config).__name__}")
        self.config = config
        meshes = list(pile.meshes())
        for index, item in enumerate(extra_meshes):
            if len(item) != 3:
                raise InputError(f"extra_meshes[{index}] must be (vertices, faces, instance id)")
            meshes.append((np.asarray(item[0], dtype=float), np.asarray(item[1], dtype=np.int64), int(item[2])))
        vertices, faces, owner, offset = [], [], [], 0
        for v, f, instance in meshes:
            if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
                raise InputError(f"a mesh of instance {instance} must be (V, 3) vertices and (F >= 1, 3) faces")
            vertices.append(v)
            faces.append(f + offset)
            owner.append(np.full(len(f), instance, dtype=np.int32))
            offset += len(v)
        self._mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
        self._face_owner = np.concatenate(owner)
        # Terrain faces are told apart from extra meshes with id -1 by position in the list.
        self._is_terrain = np.zeros(len(self._face_owner), dtype=bool)
        self._is_terrain[:len(pile.terrain_faces)] = True
        self._vertex_normals = np.asarray(self._mesh.vertex_normals)
        self._intersector = RayMeshIntersector(self._mesh)
        palette = np.random.default_rng([int(pile.seed), 7])
        self._ground_style = config.ground_style or GROUND_STYLES[int(palette.integers(len(GROUND_STYLES)))]
        self._ground_colours = _ground_palette(self._ground_style, palette)
        n = len(pile.stones)
        self._stone_base, self._stone_patch = _stone_palette(n, palette)
        self._stone_seed = palette.integers(1, 2**31, size=max(n, 1))
        self._noise_seed = int(palette.integers(1, 2**31))

    def render(self, T_world_camera: np.ndarray, intrinsics: CameraIntrinsics, *, rng: np.random.Generator) -> CameraImage:
        """The image of the scene from ``T_world_camera`` (true pose, OpenCV frame)."""
        if not isinstance(intrinsics, CameraIntrinsics):
            raise InputError(f"intrinsics must be a CameraIntrinsics, got {type(intrinsics).__name__}")
        T = check_transform(np.asarray(T_world_camera, dtype=float), name="T_world_camera")
        cfg = self.config
        h, w = intrinsics.height, intrinsics.width
        origin, directions = pixel_rays(intrinsics, T)
        origins = np.broadcast_to(origin, directions.shape)
        tri, ray, location = self._intersector.intersects_id(origins, directions, multiple_hits=False, return_locations=True)

        instance = np.full(h * w, BACKGROUND_INSTANCE, dtype=np.int32)
        depth = np.full(h * w, np.inf, dtype=np.float32)
        instance[ray] = self._face_owner[tri]
        depth[ray] = (location - origin) @ T[:3, 2]

        sun = self._sun(rng)
        ambient = rng.uniform(*cfg.ambient_range)
        normals = self._normals(tri, location)
        facing = np.einsum("ij,ij->i", normals, directions[ray]) > 0
        normals[facing] *= -1.0  # seen from behind (terrain underside, thin parts): face the camera

        albedo = np.empty((len(ray), 3))
        owner = self._face_owner[tri]
        terrain = self._is_terrain[tri]
        stone = owner >= 0
        other = ~terrain & ~stone
        albedo[terrain] = self._ground_albedo(location[terrain])
        albedo[stone] = self._stone_albedo(location[stone], owner[stone])
        albedo[other] = _machine_albedo(location[other], owner[other], self._noise_seed)

        lambert = np.clip(normals @ sun, 0.0, None)
        if cfg.shadows:
            lit_candidates = np.flatnonzero(lambert > 0)
            if len(lit_candidates):
                start = location[lit_candidates] + _SHADOW_OFFSET_M * normals[lit_candidates]
                blocked = self._intersector.intersects_any(start, np.broadcast_to(sun, start.shape))
                lambert[lit_candidates[blocked]] = 0.0
        sky_light = ambient * (0.6 + 0.4 * np.clip(normals[:, 2], -1.0, 1.0))  # more sky above than below
        sun_colour = np.array([1.0, 0.96, 0.88])
        sky_colour = np.array([0.85, 0.92, 1.05])
        radiance_hit = albedo * (lambert[:, None] * sun_colour + sky_light[:, None] * sky_colour)

        radiance = np.empty((h * w, 3))
        radiance[:] = self._sky(directions, rng)
        radiance[ray] = radiance_hit
        radiance *= rng.uniform(*cfg.exposure_range) * 1.1
        # Linear light to sRGB-like gamma, then sensor noise on the encoded values.
        encoded = np.power(np.clip(radiance, 0.0, None), 1.0 / 2.2)
        encoded += rng.normal(0.0, rng.uniform(*cfg.noise_std_range), size=encoded.shape)
        rgb = np.clip(np.round(encoded * 255.0), 0, 255).astype(np.uint8).reshape(h, w, 3)
        return CameraImage(rgb=rgb, instance=instance.reshape(h, w), depth=depth.reshape(h, w),
                           T_world_camera=T.copy(), intrinsics=intrinsics)

    # --- shading helpers ---------------------------------------------------------------------
    def _sun(self, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config
        if cfg.sun_direction is not None:
            d = np.asarray(cfg.sun_direction, dtype=float)
            return d / np.linalg.norm(d)
        elevation = np.radians(rng.uniform(*cfg.sun_elevation_deg_range))
        azimuth = rng.uniform(0.0, 2 * np.pi)
        return np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])

    def _normals(self, tri: np.ndarray, location: np.ndarray) -> np.ndarray:
        """Unit normals at the hits: vertex normals interpolated by barycentric coordinates (smooth shading)."""
        import trimesh

        if len(tri) == 0:
            return np.zeros((0, 3))
        corners = self._mesh.faces[tri]
        bary = trimesh.triangles.points_to_barycentric(self._mesh.vertices[corners], location)
        normals = np.einsum("ni,nij->nj", bary, self._vertex_normals[corners])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        flat = self._mesh.face_normals[tri]
        # Extra meshes (the machine's boxes) are flat-shaded: averaged normals would round their edges.
        smooth = (length[:, 0] > 1e-9) & (self._is_terrain[tri] | (self._face_owner[tri] >= 0))
        return np.where(smooth[:, None], normals / np.maximum(length, 1e-12), flat)

    def _stone_albedo(self, points: np.ndarray, owner: np.ndarray) -> np.ndarray:
        cfg = self.config
        if len(points) == 0:
            return np.zeros((0, 3))
        seeds = self._stone_seed[owner]
        frequency = 1.0 / cfg.stone_texture_scale_m
        fine = _fbm(points, frequency, 3, seeds)  # grain and mottling, in [0, 1]
        coarse = _value_noise(points * (frequency / 6.0), seeds + 101)  # patches (dirt, lichen, weathering)
        speckle = _value_noise(points * (frequency * 5.0), seeds + 202)  # crystals
        base = self._stone_base[owner]
        patch = self._stone_patch[owner]
        mix = np.clip((coarse - 0.55) * 3.0, 0.0, 1.0)[:, None]
        colour = (1 - mix) * base + mix * patch
        modulation = 1.0 + cfg.stone_texture_strength * (fine - 0.5) * 2.0 + 0.12 * (speckle - 0.5)
        return np.clip(colour * modulation[:, None], 0.0, 1.0)

    def _ground_albedo(self, points: np.ndarray) -> np.ndarray:
        if len(points) == 0:
            return np.zeros((0, 3))
        primary, secondary, fine_frequency = self._ground_colours
        seed = np.full(len(points), self._noise_seed)
        xy = np.column_stack([points[:, 0], points[:, 1], np.zeros(len(points))])
        blotch = _fbm(xy, 0.6, 3, seed)
        mix = np.clip((blotch - 0.4) * 2.5, 0.0, 1.0)[:, None]
        colour = (1 - mix) * primary + mix * secondary
        grain = _fbm(xy, fine_frequency, 2, seed + 5)
        return np.clip(colour * (0.7 + 0.6 * grain)[:, None], 0.0, 1.0)

    def _sky(self, directions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        up = np.clip(directions[:, 2], 0.0, 1.0)[:, None]
        horizon = np.array([0.62, 0.66, 0.72]) * rng.uniform(0.85, 1.1)
        zenith = np.array([0.25, 0.42, 0.75]) * rng.uniform(0.8, 1.1)
        return (1 - up) * horizon + up * zenith


def render(pile, T_world_camera: np.ndarray, intrinsics: CameraIntrinsics, *, rng: np.random.Generator,
           config: RenderConfig = RenderConfig(),
           extra_meshes: Sequence[tuple[np.ndarray, np.ndarray, int]] = ()) -> CameraImage:
    """One-shot image of ``pile`` (a `SimulatedPile`) from the TRUE pose ``T_world_camera``; for
    several views of one scene keep a `Renderer`. extra_meshes: [(vertices world, faces, instance id)]."""
    return Renderer(pile, extra_meshes=extra_meshes, config=config).render(T_world_camera, intrinsics, rng=rng)


def cabin_camera_pose(centre_m: np.ndarray, rng: np.random.Generator, *, distance_range_m: tuple[float, float] = (3.0, 8.0),
                      height_range_m: tuple[float, float] = (2.0, 4.0), target_jitter_m: float = 0.6,
                      roll_deg: float = 5.0, pitch_deg: float = 3.0) -> np.ndarray:
    """A random ``T_world_camera`` like an excavator's cabin camera looking at a pile centred on
    ``centre_m``: ``distance_range_m`` away horizontally, ``height_range_m`` above the centre, aimed
    at a point within ``target_jitter_m`` of it, with uniform roll and pitch jitter of up to the given angles."""
    centre = np.asarray(centre_m, dtype=float)
    azimuth = rng.uniform(0.0, 2 * np.pi)
    distance = rng.uniform(*distance_range_m)
    eye = centre + np.array([distance * np.cos(azimuth), distance * np.sin(azimuth), rng.uniform(*height_range_m)])
    target = centre + np.array([*rng.uniform(-target_jitter_m, target_jitter_m, size=2), rng.uniform(0.0, 0.4)])
    T = look_at(eye, target)
    jitter = rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(rng.uniform(-roll_deg, roll_deg))) @ \
        rotation_about_axis(np.array([1.0, 0.0, 0.0]), np.radians(rng.uniform(-pitch_deg, pitch_deg)))
    T[:3, :3] = T[:3, :3] @ jitter  # camera-frame rotations: roll about z (optical axis), pitch about x
    return T


def render_dataset(out_dir: str | os.PathLike, n_images: int, *, seed: int, image_size: tuple[int, int] = (320, 240),
                   views_per_pile: int = 8, n_stones_range: tuple[int, int] = (15, 40), scatter_fraction: float = 0.2,
                   hfov_deg_range: tuple[float, float] = (55.0, 75.0), machine_fraction: float = 0.0, meshes=None,
                   config: RenderConfig = RenderConfig(), progress: bool = True) -> Path:
    """Write ``n_images`` simulated training images to ``out_dir``; returns its path.

    Each image is ``image_{i:06d}.npz`` (compressed) with ``rgb`` (H, W, 3) uint8, ``instance`` (H, W)
    int16 (-1 background, stones 0..K-1, -2 machine), ``depth`` (H, W) float16 metres (inf: nothing),
    ``K`` (3, 3), ``T_world_camera`` (4, 4) and ``n_stones``. Images come from random piles or
    scatters (`drystone.sim.piles.make_pile`, ``n_stones_range`` stones, or ``meshes`` when given),
    ``views_per_pile`` cabin-like views each (`cabin_camera_pose`). ``dataset.json`` records the
    settings. A share ``machine_fraction`` of the views is instead taken from the cabin camera of
    the simulated excavator (`drystone.sim.site_views.machine_view`), its arm and body in the scene
    and in the truth as -2. Resumable: images already written are kept, and a pile whose views all
    exist is not rebuilt; the same seed gives the same images whether or not the run was
    interrupted. Resuming a folder written with other settings raises InputError.
    """
    from drystone.sim.piles import PileConfig, make_pile

    if isinstance(n_images, bool) or not isinstance(n_images, (int, np.integer)) or n_images < 0:
        raise InputError(f"n_images must be a non-negative integer, got {n_images!r}")
    width, height = (int(v) for v in image_size)
    if width < 8 or height < 8:
        raise InputError(f"image_size must be at least 8 x 8, got {image_size}")
    if views_per_pile < 1:
        raise InputError(f"views_per_pile must be >= 1, got {views_per_pile}")
    low, high = n_stones_range
    if not 1 <= low <= high:
        raise InputError(f"n_stones_range must be 1 <= low <= high, got {n_stones_range}")
    if not 0 <= scatter_fraction <= 1:
        raise InputError(f"scatter_fraction must lie in [0, 1], got {scatter_fraction}")
    if not 0 <= machine_fraction <= 1:
        raise InputError(f"machine_fraction must lie in [0, 1], got {machine_fraction}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"schema_version": DATASET_SCHEMA_VERSION, "seed": int(seed), "count": int(n_images),
                "image_size": [width, height], "views_per_pile": int(views_per_pile),
                "n_stones_range": [int(low), int(high)], "scatter_fraction": float(scatter_fraction),
                "hfov_deg_range": list(hfov_deg_range), "stones": "imported meshes" if meshes is not None else "generated",
                "machine_fraction": float(machine_fraction),
                "instance": "-1 terrain/sky, -2 machine, k >= 0 stone index", "files": "image_{i:06d}.npz"}
    if (out / "dataset.json").exists():
        before = json.loads((out / "dataset.json").read_text())
        before.setdefault("machine_fraction", 0.0)  # sets written before the option existed
        changed = sorted(k for k in settings if k != "count" and before.get(k) != settings[k])
        if changed:
            raise InputError(f"{str(out)!r} holds a data set made with other settings ({', '.join(changed)}): "
                             "resume it with the same ones or write to another folder")
    _write_json(out / "dataset.json", {**settings, "complete": False})
    started, made = time.monotonic(), 0
    n_piles = -(-n_images // views_per_pile)
    for pile_index in range(n_piles):
        images = range(pile_index * views_per_pile, min((pile_index + 1) * views_per_pile, n_images))
        todo = [i for i in images if not (out / f"image_{i:06d}.npz").exists()]
        if not todo:
            continue
        pile_rng = np.random.default_rng([int(seed), pile_index])
        pile_config = PileConfig(n_stones=int(pile_rng.integers(low, high + 1)),
                                 layout="scatter" if pile_rng.uniform() < scatter_fraction else "pile")
        pile = make_pile(seed=int(pile_rng.integers(2**31)), config=pile_config, meshes=meshes)
        renderer = Renderer(pile, config=config)
        for i in todo:
            view_rng = np.random.default_rng([int(seed), pile_index, i, 1])
            intrinsics = CameraIntrinsics.from_fov(width, height, view_rng.uniform(*hfov_deg_range))
            if machine_fraction > 0 and np.random.default_rng([int(seed), pile_index, i, 2]).uniform() < machine_fraction:
                # Imported here: site_views builds on this module.
                from drystone.sim.site_views import machine_view

                T, machine = machine_view(pile, view_rng)
                image = Renderer(pile, extra_meshes=machine, config=config).render(T, intrinsics, rng=view_rng)
            else:
                T = cabin_camera_pose(pile.centre_m, view_rng)
                image = renderer.render(T, intrinsics, rng=view_rng)
            _write_npz(out / f"image_{i:06d}.npz", rgb=image.rgb, instance=image.instance.astype(np.int16),
                       depth=image.depth.astype(np.float16), K=intrinsics.matrix, T_world_camera=image.T_world_camera,
                       n_stones=np.int32(len(pile.stones)))
            made += 1
        if progress:
            done = sum(1 for i in range(n_images) if (out / f"image_{i:06d}.npz").exists()) if pile_index == n_piles - 1 \
                else min((pile_index + 1) * views_per_pile, n_images)
            rate = made / max(time.monotonic() - started, 1e-9)
            print(f"render_dataset {out}: {done}/{n_images} images ({rate:.2f} images/s)", file=sys.stderr, flush=True)
    _write_json(out / "dataset.json", {**settings, "complete": True})
    return out


# --- texture and colour helpers --------------------------------------------------------------
def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Pseudo-random values in [0, 1) of integer lattice points (a 64-bit integer mix, wrapping)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)) \
            ^ (iz.astype(np.uint64) * np.uint64(0x165667B19E3779F9)) ^ (seed.astype(np.uint64) * np.uint64(0x27D4EB2F165667C5))
        h ^= h >> np.uint64(31)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(29)
    return (h >> np.uint64(11)).astype(np.float64) / float(2**53)


def _value_noise(points: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Trilinear value noise in [0, 1] at (N, 3) points (lattice spacing 1), smoothstep-blended."""
    cell = np.floor(points)
    f = points - cell
    u = f * f * (3.0 - 2.0 * f)
    i = cell.astype(np.int64)
    seed = np.broadcast_to(np.asarray(seed, dtype=np.int64), (len(points),))
    total = np.zeros(len(points))
    for dx in (0, 1):
        wx = u[:, 0] if dx else 1 - u[:, 0]
        for dy in (0, 1):
            wy = u[:, 1] if dy else 1 - u[:, 1]
            for dz in (0, 1):
                wz = u[:, 2] if dz else 1 - u[:, 2]
                total += wx * wy * wz * _hash01(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return total


def _fbm(points: np.ndarray, frequency: float, octaves: int, seed: np.ndarray) -> np.ndarray:
    """Fractal sum of ``octaves`` value-noise octaves from ``frequency`` (1/m) up, normalised to [0, 1]."""
    total, weight, norm = np.zeros(len(points)), 1.0, 0.0
    for octave in range(octaves):
        total += weight * _value_noise(points * (frequency * 2.0**octave), np.asarray(seed) + 17 * octave)
        norm += weight
        weight *= 0.5
    return total / norm


def _stone_palette(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) linear-light base albedos (greys, blue-greys, browns, ochres) and (n, 3) patch colours."""
    families = np.array([[0.32, 0.32, 0.31], [0.26, 0.27, 0.29], [0.36, 0.30, 0.24], [0.40, 0.33, 0.22],
                         [0.20, 0.19, 0.18], [0.45, 0.43, 0.40], [0.33, 0.25, 0.20]])
    pick = rng.integers(len(families), size=n)
    base = families[pick] * rng.uniform(0.65, 1.35, size=(n, 1)) * rng.uniform(0.95, 1.05, size=(n, 3))
    patch = base * rng.uniform(0.55, 0.85, size=(n, 1)) + rng.uniform(-0.03, 0.05, size=(n, 3))
    return np.clip(base, 0.03, 0.9), np.clip(patch, 0.02, 0.9)


def _ground_palette(style: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Primary and secondary linear albedo of a ground style and its grain frequency (1/m)."""
    jitter = rng.uniform(0.8, 1.2, size=(2, 3)) * rng.uniform(0.8, 1.2)
    if style == "soil":
        colours, grain = np.array([[0.24, 0.17, 0.11], [0.32, 0.24, 0.16]]), 8.0
    elif style == "gravel":
        colours, grain = np.array([[0.30, 0.29, 0.27], [0.22, 0.20, 0.18]]), 30.0
    else:  # grass-ish: green with patches of bare soil
        colours, grain = np.array([[0.10, 0.18, 0.06], [0.26, 0.21, 0.13]]), 14.0
    colours = np.clip(colours * jitter, 0.02, 0.9)
    return colours[0], colours[1], grain


def _machine_albedo(points: np.ndarray, owner: np.ndarray, seed: int) -> np.ndarray:
    """Excavator yellow for the machine (-2) with grime; neutral grey for other extra meshes."""
    if len(points) == 0:
        return np.zeros((0, 3))
    grime = _fbm(points, 3.0, 2, np.full(len(points), seed + 9))
    colour = np.where((owner == MACHINE_INSTANCE)[:, None], np.array([0.75, 0.52, 0.06]), np.array([0.35, 0.35, 0.35]))
    return colour * (0.7 + 0.4 * grime)[:, None]


def _write_npz(path: Path, **arrays) -> None:
    """Compressed npz written to a temporary name and renamed into place (a crash leaves no half file)."""
    partial = path.with_name(path.name + ".partial")
    with open(partial, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    os.replace(partial, path)


def _write_json(path: Path, payload: dict) -> None:
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(payload, indent=2))
    os.replace(partial, path)


__all__ = [
    "BACKGROUND_INSTANCE",
    "DATASET_SCHEMA_VERSION",
    "GROUND_STYLES",
    "MACHINE_INSTANCE",
    "CameraImage",
    "RenderConfig",
    "Renderer",
    "cabin_camera_pose",
    "render",
    "render_dataset",
]
