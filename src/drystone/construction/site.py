"""The simulated site: generated stones lying on the ground, picked, scanned in hand and stored.

Paper, "Robotic stone wall assembly": stones are picked, laser-scanned in the gripper and returned
to the ground for storage, with their pose refined by the LiDAR map upon release, until the
inventory holds 20 to 40 stones.

What is simulated and what stands in (named so in every stone's provenance and in the report):
- **Finding stones** (`drystone.construction.finding`): the site LiDAR maps each stone where it
  lies; its segment of the map comes from the perception pipeline (camera masks projected into a
  3D instance map) or, for tests and as the upper bound, from the simulation's labels.
- **Picking**: with a `HandlingConfig`, grasps are planned on that segment and executed in MuJoCo
  (`drystone.construction.handling`), retried on failure; a stone no grasp holds stays on the
  site. Without one, the simple stand-in grasp of `drystone.sim.inhand_scan` (always holds).
- **Physics of a stone alone on flat ground** uses its convex hull: on a plane a stone rests on
  hull points only, so the rest pose is the same.
- **The physical stone** from digitization on is its digitized mesh: the simulated world and the
  twin share the stone's shape, and differ in its pose (execution error, settling, refinement).

Site stones are generated in batches (`site_batch`), each batch from its own seed, so a resumed
build regenerates exactly the stones it had; or they are a user's meshes (`imported_site`: scans
of real stones, in file-name order).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
import trimesh

from drystone.construction.finding import SiteFinder, true_segment_finder
from drystone.construction.handling import HandlingConfig, pick_from_site
from drystone.construction.refinement import RefinementConfig, refine_pose
from drystone.errors import DrystoneError, InputError
from drystone.geometry.io import MESH_SUFFIXES, read_mesh
from drystone.geometry.transforms import (
    make_transform,
    pose_error,
    rotation_about_axis,
    transform_points,
)
from drystone.planning.wall import WallTarget
from drystone.sim.inhand_scan import InHandScanConfig, simulate_inhand_scan
from drystone.sim.lidar import SiteLidarConfig, scan_region, sensor_positions
from drystone.sim.physics import HeightField, PhysicsConfig, PhysicsWorld, RigidBody
from drystone.sim.stones import (
    MATERIAL_DENSITY_KG_M3,
    StoneGeneratorConfig,
    generate_stones,
)
from drystone.stones.accuracy import digitization_error
from drystone.stones.digitize import DigitizeConfig, digitize_points, stone_from_mesh
from drystone.stones.record import Stone

SITE_BATCH = 10
"""Stones generated per site batch."""


@dataclass(frozen=True, kw_only=True)
class StoredStone:
    """A digitized stone set down in the stock area."""

    stone: Stone
    site_index: int
    T_site: np.ndarray
    """Where it lay on the site before it was picked (simulation truth)."""
    T_stored_settled: np.ndarray
    """Where it came to rest in the stock area (simulation truth)."""
    T_stored_refined: np.ndarray
    """Its pose refined from the LiDAR map (what the twin believes)."""
    digitization: dict
    """Errors of the digitized stone against its generated truth (`DigitizationError`)."""


@dataclass(frozen=True, kw_only=True, eq=False)
class SiteStone:
    """A stone lying on the site as the simulation knows it: its true shape (centred at its centroid)."""

    vertices: np.ndarray
    faces: np.ndarray
    density_kg_m3: float
    source: dict
    """Where it came from (generator settings or the mesh file), kept in the digitized stone's provenance."""

    @property
    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def site_batch(batch: int, *, seed: int, config: StoneGeneratorConfig) -> list[SiteStone]:
    """The ``batch``-th batch of SITE_BATCH generated site stones of a build with ``seed``."""
    generated = generate_stones(SITE_BATCH, seed=int(np.random.SeedSequence([seed, batch]).generate_state(1)[0]), config=config)
    return [SiteStone(vertices=g.vertices, faces=g.faces, density_kg_m3=g.density_kg_m3,
                      source={"source": "generated stone", "form": g.form, "material": g.material, "seed": g.seed})
            for g in generated]


def imported_site(folder: str | os.PathLike, *, units: str | None = None, scale: float = 1.0,
                  density_kg_m3: float = MATERIAL_DENSITY_KG_M3["gneiss"]) -> list[SiteStone]:
    """The meshes in ``folder`` (OBJ, PLY, STL, OFF, glTF; by file name) as site stones, scaled by ``scale``."""
    from pathlib import Path

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"the site folder {str(folder)!r} does not exist")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not paths:
        raise InputError(f"no meshes ({', '.join(MESH_SUFFIXES)}) in {str(folder)!r}")
    if not scale > 0:
        raise InputError(f"scale must be positive, got {scale}")
    stones = []
    for path in paths:
        vertices, faces, read_units = read_mesh(path, units=units)
        mesh = trimesh.Trimesh(vertices * scale, faces, process=True)
        if not mesh.is_watertight or not mesh.volume > 0:
            raise InputError(f"mesh {path.name!r} is not a closed, outward-facing solid: it cannot be a site stone")
        mesh.apply_translation(-mesh.center_mass)
        stones.append(SiteStone(vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces), density_kg_m3=density_kg_m3,
                                source={"source": str(path), "units": read_units, "scale": scale}))
    return stones


def _digitize_site_stone(job) -> tuple[Stone | None, object]:
    """Scan one site stone in hand and digitize it (or digitize its true mesh: a perfect scan);
    (None, why) when the scan cannot be digitized (the stone goes back to the site)."""
    try:
        return _digitize_site_stone_or_raise(job)
    except DrystoneError as error:  # a scan that cannot become a closed solid, an ambiguous scan
        return None, f"{type(error).__name__}: {error}"


def _digitize_site_stone_or_raise(job) -> tuple[Stone, object]:
    stone_id, site_stone, seed, scan_config, config, simulated = job
    provenance = {**site_stone.source, "grasp": "simple stand-in grasp across the intermediate axis (no grasp planner)",
                  "finding": "true site segments (no perception)"}
    if not simulated:
        stone = stone_from_mesh(site_stone.vertices, site_stone.faces, stone_id=stone_id, density_kg_m3=site_stone.density_kg_m3,
                                config=config, provenance={**provenance, "scan": "perfect (the true mesh)"}).stone
        return stone, None
    rng = np.random.default_rng(seed)
    scan = simulate_inhand_scan(site_stone.vertices, site_stone.faces, rng=rng, config=scan_config)
    result = digitize_points(scan.points_ee, stone_id=stone_id, jaws=scan.jaws, density_kg_m3=site_stone.density_kg_m3,
                             config=config, provenance={**provenance, "scan": "simulated in-hand scan",
                                                        "scan_duration_s": scan.duration_s})
    truth = digitization_error(result.stone, transform_points(scan.T_ee_stone, site_stone.vertices), site_stone.faces,
                               rng=np.random.default_rng(seed))
    return result.stone, truth


def stock_slot(index: int, wall: WallTarget, *, spacing_m: float = 2.5, per_row: int = 8) -> np.ndarray:
    """(x, y) of stock slot ``index``: rows behind the wall's side -1, ``spacing_m`` apart."""
    lower = wall.volume_vertices.min(axis=0)
    row, column = divmod(int(index), per_row)
    return np.array([lower[0] + column * spacing_m, lower[1] - 3.0 - row * spacing_m])


def site_ground_extent(wall: WallTarget, stock_slots: int, *, spacing_m: float = 2.5, per_row: int = 8,
                       margin_m: float = 4.0) -> tuple[tuple[float, float], tuple[float, float]]:
    """(lower_xy, upper_xy) of a flat ground holding the wall and ``stock_slots`` stock slots."""
    lower, upper = wall.volume_vertices.min(axis=0), wall.volume_vertices.max(axis=0)
    rows = -(-max(stock_slots, 1) // per_row)
    x_high = max(upper[0], lower[0] + (per_row - 1) * spacing_m)
    y_low = lower[1] - 3.0 - (rows - 1) * spacing_m
    return (float(lower[0] - margin_m), float(y_low - margin_m)), (float(x_high + margin_m), float(upper[1] + margin_m))


def _hull_body(name: str, vertices: np.ndarray, mass_kg: float, inertia: np.ndarray, T: np.ndarray) -> RigidBody:
    hull = trimesh.convex.convex_hull(vertices)
    return RigidBody(name=name, convex_parts=(np.asarray(hull.vertices),), mass_kg=mass_kg, inertia_kg_m2=inertia,
                     T_world_body=T)


def _resting_start(vertices: np.ndarray, xy: np.ndarray, yaw: float, ground_z: float) -> np.ndarray:
    R = rotation_about_axis(np.array([0.0, 0.0, 1.0]), yaw)
    lowest = float((vertices @ R.T)[:, 2].min())
    return make_transform(R, [xy[0], xy[1], ground_z - lowest + 0.02])


def store_stones(
    generated: Sequence[tuple[int, str, SiteStone]],
    *,
    wall: WallTarget,
    ground: HeightField,
    ground_mesh: tuple[np.ndarray, np.ndarray],
    seed: int,
    scan: InHandScanConfig = InHandScanConfig(),
    digitize: DigitizeConfig = DigitizeConfig(),
    lidar: SiteLidarConfig = SiteLidarConfig(),
    refinement: RefinementConfig = RefinementConfig(),
    physics: PhysicsConfig = PhysicsConfig(),
    workers: int | None = None,
    simulated_scan: bool = True,
    handling: HandlingConfig | None = None,
    finder: SiteFinder | None = None,
    on_stored: Callable[[StoredStone], None] | None = None,
    on_not_picked: Callable[[int, dict], None] | None = None,
) -> list[StoredStone]:
    """Find, pick, scan, digitize and store each ``(site_index, stone_id, generated)``; ``on_stored``
    is called as each is done (to commit it), in input order. Without ``simulated_scan`` each stone
    is digitized from its true mesh (a perfect scan: faster, for tests). With ``handling`` the pick
    is planned on the stone's map segment (from ``finder``, default `true_segment_finder`) and
    executed in MuJoCo; a stone that is not found, that no grasp holds, or whose scan cannot be
    digitized stays on the site and ``on_not_picked(site_index, detail)`` is called instead."""
    if not generated:
        return []
    jobs = [(stone_id, g, int(np.random.SeedSequence([seed, index, 1]).generate_state(1)[0]), scan, digitize, simulated_scan)
            for index, stone_id, g in generated]
    digitizer = _digitize_site_stone
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    world = PhysicsWorld(*ground_mesh, config=physics)
    finder = finder if finder is not None else true_segment_finder(lidar)
    stored = []

    def pick(index: int, site_stone: SiteStone, body: RigidBody, rng: np.random.Generator) -> dict | None:
        """Find and grasp the stone lying at ``body``'s pose; the detail for its provenance, or None (not picked)."""
        meshes = [ground_mesh, (transform_points(body.T_world_body, site_stone.vertices), site_stone.faces)]
        found = finder(meshes, 1, rng)
        if found is None:
            if on_not_picked is not None:
                on_not_picked(index, {"reason": "not found on the site"})
            return None
        result = pick_from_site(found.segment_world, found.obstacles_world, body, ground, rng=rng, config=handling)
        detail = {**found.detail, "grasp": "planned on the map segment, executed in MuJoCo (drystone.construction.handling)",
                  "site_pick": result.detail()}
        if not result.ok:
            if on_not_picked is not None:
                on_not_picked(index, detail)
            return None
        return detail

    def finish(index: int, site_stone: SiteStone, stone: Stone | None, truth) -> None:
        if stone is None:
            if on_not_picked is not None:
                on_not_picked(index, {"reason": f"the in-hand scan could not be digitized ({truth})"})
            return
        rng = np.random.default_rng([seed, index, 2])
        site_xy = stock_slot(index, wall) + np.array([0.0, -1.2])
        mesh = site_stone.mesh
        mesh.density = site_stone.density_kg_m3
        site_start = _resting_start(site_stone.vertices, site_xy, rng.uniform(0, 2 * np.pi), float(ground.heights_m.min()))
        site_body = _hull_body(f"site-{index}", site_stone.vertices, float(mesh.mass),
                               np.asarray(mesh.moment_inertia, dtype=float), site_start)
        T_site = world.drop(site_body).T_world_body_final
        if handling is not None:
            picked = pick(index, site_stone, site_body.with_pose(T_site), rng)
            if picked is None:
                return
            stone = dataclasses.replace(stone, provenance={**stone.provenance, **picked})
        release = _resting_start(stone.low_vertices, stock_slot(index, wall), rng.uniform(0, 2 * np.pi),
                                 float(ground.heights_m.min()))
        settled = world.drop(_hull_body(stone.id, stone.low_vertices, stone.mass.mass_kg, stone.mass.inertia_kg_m2,
                                        release)).T_world_body_final
        centre = settled[:3, 3]
        sensors = sensor_positions(centre, across=np.array([0.0, -1.0, 0.0]), config=lidar)
        scan_result = scan_region([ground_mesh, (transform_points(settled, stone.vertices), stone.faces)], sensors, centre,
                                  float(np.linalg.norm(stone.low_vertices, axis=1).max()) + 0.3, rng=rng, config=lidar)
        refined = refine_pose(stone, release, scan_result.points, ground=ground, rng=rng, config=refinement)
        error = pose_error(refined.T_world_stone, settled)
        digitization = {} if truth is None else {"volume_error": truth.volume_error, "chamfer_m": truth.chamfer_m,
                                                  "centroid_error_m": truth.centroid_error_m}
        item = StoredStone(stone=stone, site_index=index, T_site=T_site, T_stored_settled=settled,
                           T_stored_refined=refined.T_world_stone,
                           digitization={**digitization, "refinement_error": [error[0], error[1]], "refined": refined.ok})
        stored.append(item)
        if on_stored is not None:
            on_stored(item)

    try:
        if workers <= 1:
            for (index, _, g), (stone, truth) in zip(generated, map(digitizer, jobs)):
                finish(index, g, stone, truth)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for (index, _, g), (stone, truth) in zip(generated, pool.map(digitizer, jobs)):
                    finish(index, g, stone, truth)
    finally:
        world.close()
    return stored
