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
import multiprocessing
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial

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


@dataclass(frozen=True, kw_only=True, eq=False)
class _Storing:
    """What storing one site stone needs, the same in the caller and in a worker process."""

    wall: WallTarget
    ground: HeightField
    ground_mesh: tuple[np.ndarray, np.ndarray]
    seed: int
    scan: InHandScanConfig
    digitize: DigitizeConfig
    lidar: SiteLidarConfig
    refinement: RefinementConfig
    physics: PhysicsConfig
    simulated_scan: bool
    handling: HandlingConfig | None


class _SiteStorer:
    """Stores site stones one by one with its own physics world and finder: in the caller, or one
    per worker process (`_start_worker`). Each stone depends only on its site index and the seed."""

    def __init__(self, storing: _Storing, finder: SiteFinder | Callable[[], SiteFinder] | None, *,
                 is_factory: bool) -> None:
        self.storing = storing
        self._finder = None if is_factory else finder
        self._factory = finder if is_factory else None
        self.world = PhysicsWorld(*storing.ground_mesh, config=storing.physics)

    def close(self) -> None:
        self.world.close()

    def finder(self) -> SiteFinder:
        """Made on the first pick (the perception network is loaded only when a stone is found)."""
        if self._finder is None:
            self._finder = (self._factory or partial(true_segment_finder, self.storing.lidar))()
        return self._finder

    def pick(self, index: int, site_stone: SiteStone, body: RigidBody, rng: np.random.Generator) -> tuple[dict, bool]:
        """Find and grasp the stone lying at ``body``'s pose: (its provenance detail, picked)."""
        storing = self.storing
        meshes = [storing.ground_mesh, (transform_points(body.T_world_body, site_stone.vertices), site_stone.faces)]
        finder = self.finder()  # first, so that the network it may load runs on one thread too
        with _one_torch_thread():
            found = finder(meshes, 1, rng)
        if found is None:
            return {"reason": "not found on the site"}, False
        result = pick_from_site(found.segment_world, found.obstacles_world, body, storing.ground, rng=rng,
                                config=storing.handling)
        detail = {**found.detail, "grasp": "planned on the map segment, executed in MuJoCo (drystone.construction.handling)",
                  "site_pick": result.detail()}
        return detail, result.ok

    def store(self, index: int, stone_id: str, site_stone: SiteStone) -> StoredStone | tuple[int, dict]:
        """The stone lying at site index ``index``: picked (with handling), scanned in hand, digitized
        and set down in its stock slot; or ``(index, detail)`` when it stays on the site."""
        storing = self.storing
        ground, wall, world = storing.ground, storing.wall, self.world
        rng = np.random.default_rng([storing.seed, index, 2])
        site_xy = stock_slot(index, wall) + np.array([0.0, -1.2])
        mesh = site_stone.mesh
        mesh.density = site_stone.density_kg_m3
        site_start = _resting_start(site_stone.vertices, site_xy, rng.uniform(0, 2 * np.pi), float(ground.heights_m.min()))
        site_body = _hull_body(f"site-{index}", site_stone.vertices, float(mesh.mass),
                               np.asarray(mesh.moment_inertia, dtype=float), site_start)
        T_site = world.drop(site_body).T_world_body_final
        picked = {}
        if storing.handling is not None:
            picked, ok = self.pick(index, site_stone, site_body.with_pose(T_site), rng)
            if not ok:
                return index, picked
        # the in-hand scan, once the stone is in the gripper
        digitize_seed = int(np.random.SeedSequence([storing.seed, index, 1]).generate_state(1)[0])
        stone, truth = _digitize_site_stone((stone_id, site_stone, digitize_seed, storing.scan, storing.digitize,
                                             storing.simulated_scan))
        if stone is None:
            return index, {**picked, "reason": f"the in-hand scan could not be digitized ({truth})"}
        if picked:
            stone = dataclasses.replace(stone, provenance={**stone.provenance, **picked})
        release = _resting_start(stone.low_vertices, stock_slot(index, wall), rng.uniform(0, 2 * np.pi),
                                 float(ground.heights_m.min()))
        settled = world.drop(_hull_body(stone.id, stone.low_vertices, stone.mass.mass_kg, stone.mass.inertia_kg_m2,
                                        release)).T_world_body_final
        centre = settled[:3, 3]
        sensors = sensor_positions(centre, across=np.array([0.0, -1.0, 0.0]), config=storing.lidar)
        scan_result = scan_region([storing.ground_mesh, (transform_points(settled, stone.vertices), stone.faces)], sensors,
                                  centre, float(np.linalg.norm(stone.low_vertices, axis=1).max()) + 0.3, rng=rng,
                                  config=storing.lidar)
        refined = refine_pose(stone, release, scan_result.points, ground=ground, rng=rng, config=storing.refinement)
        error = pose_error(refined.T_world_stone, settled)
        digitization = {} if truth is None else {"volume_error": truth.volume_error, "chamfer_m": truth.chamfer_m,
                                                  "centroid_error_m": truth.centroid_error_m}
        return StoredStone(stone=stone, site_index=index, T_site=T_site, T_stored_settled=settled,
                           T_stored_refined=refined.T_world_stone,
                           digitization={**digitization, "refinement_error": [error[0], error[1]], "refined": refined.ok})


@contextmanager
def _one_torch_thread() -> Iterator[None]:
    """The perception network on one thread, wherever it runs: its results do not depend on how
    the stones were shared among processes, and a forked worker needs no OpenMP thread pool
    (libgomp's is not fork-safe: `drystone.sim.convex`). Without torch loaded, nothing to do."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


_worker_storer: _SiteStorer | None = None


def _start_worker(storing: _Storing, finder_factory: Callable[[], SiteFinder] | None) -> None:
    global _worker_storer
    _worker_storer = _SiteStorer(storing, finder_factory, is_factory=True)


def _store_in_worker(job: tuple[int, str, SiteStone]) -> StoredStone | tuple[int, dict]:
    return _worker_storer.store(*job)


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
    finder_factory: Callable[[], SiteFinder] | None = None,
    on_stored: Callable[[StoredStone], None] | None = None,
    on_not_picked: Callable[[int, dict], None] | None = None,
) -> list[StoredStone]:
    """Find, pick, scan, digitize and store each ``(site_index, stone_id, generated)``; ``on_stored``
    is called as each is done (to commit it), in input order. Without ``simulated_scan`` each stone
    is digitized from its true mesh (a perfect scan: faster, for tests). With ``handling`` the pick
    is planned on the stone's map segment (from ``finder``, default `true_segment_finder`) and
    executed in MuJoCo; a stone that is not found, that no grasp holds, or whose scan cannot be
    digitized stays on the site and ``on_not_picked(site_index, detail)`` is called instead.

    Each stone lies alone on the site and depends only on its index and ``seed``, so with
    ``workers`` > 1 the stones are stored in that many worker processes (each with its own finder
    from the picklable ``finder_factory``, default `true_segment_finder`) and the results are the
    same; a ``finder`` given without a factory runs in this process, one stone after another. The
    workers are forks of this process, as the planner's (`drystone.planning.executor`), and the
    perception network runs on one thread in them and in this process (`_one_torch_thread`).
    Multiprocessing's forkserver would avoid forking but runs the caller's main script again in
    every worker."""
    if not generated:
        return []
    storing = _Storing(wall=wall, ground=ground, ground_mesh=ground_mesh, seed=seed, scan=scan, digitize=digitize,
                       lidar=lidar, refinement=refinement, physics=physics, simulated_scan=simulated_scan, handling=handling)
    workers = min(workers or os.cpu_count() or 1, len(generated))
    if finder is not None and finder_factory is None:
        workers = 1
    stored = []

    def deliver(outcome: StoredStone | tuple[int, dict]) -> None:
        if isinstance(outcome, StoredStone):
            stored.append(outcome)
            if on_stored is not None:
                on_stored(outcome)
        elif on_not_picked is not None:
            on_not_picked(*outcome)

    if workers <= 1:
        storer = (_SiteStorer(storing, finder, is_factory=False) if finder is not None
                  else _SiteStorer(storing, finder_factory, is_factory=True))
        try:
            for job in generated:
                deliver(storer.store(*job))
        finally:
            storer.close()
        return stored
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                             initializer=_start_worker, initargs=(storing, finder_factory)) as pool:
        for outcome in pool.map(_store_in_worker, generated):
            deliver(outcome)
    return stored
