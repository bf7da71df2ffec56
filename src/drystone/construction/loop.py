"""The closed construction loop in simulation: inventory, plan, place, settle, refine, repeat.

Paper, "Robotic stone wall assembly" and "Refinement" (Fig. 2): stones are picked, scanned in hand
and stored until the inventory holds 20 to 40; the planner finds a compatible subset of stable,
well-aligned placements; each is executed, the stone settles, both LiDAR sensors map its
surroundings and its pose is refined by ICP (points of the ground and of previously refined
stones removed first) and updated in the twin; this repeats after all chosen stones are placed or
when the planner finds nothing with the inventory it has, which is then topped up.

Two worlds run side by side. The **twin** (what the planner sees) holds every stone at its
refined pose. The **simulation** (the truth a real site would not give) holds every stone at
the pose physics settled it in: execution error (`drystone.sim.execution`) and settling make the
two differ, and the refinement brings the twin back close to the truth. A supervisor (the
paper's: "6 and about 25 such events") watches the truth: a released stone that moves more than
``fell_distance_m`` or turns more than ``settled_badly_deg`` while settling is taken out again,
as is a stone already in the wall that is knocked that far; stones knocked less far but more than
``disturbed_m`` are mapped and refined again. Each placement settles the stones near it (the rest
held); after an iteration's placements the whole wall settles with every stone free
(`_Loop.settle_wall`) under the same supervisor. Where a placement fell, the planner's later
placements nearby must pass more releases (`_Loop.fall_spots`; not in the paper: one spot at the
wall's end took six fallen stones in a row). When the planner finds nothing even with a full
inventory, the supervisor takes out a stone beside the part of the top still short of the design
(one nothing rests on), sets it aside and the planner tries again (``max_take_outs``; not in the
paper: late in a build the sockets left are often narrower than every stone left).

Resumable: every step is one transaction in the twin (`drystone.twin.builds.BuildLog.commit_step`):
a planner iteration with its chosen placements; a placement with the new truth and twin poses of
every stone in the wall, its events and the stones' status changes; a stone stored in the
inventory. Random numbers come from (seed, step) alone, so a killed run that is resumed continues
from its last committed step as if it had never stopped.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from drystone.construction.finding import perception_finder, true_segment_finder
from drystone.construction.handling import (
    HandlingConfig,
    HandlingResult,
    GraspAtTarget,
    pick_for_placement,
)
from drystone.construction.refinement import (
    RefinementConfig,
    ground_height,
    refine_pose,
)
from drystone.construction.site import (
    SITE_BATCH,
    SiteStone,
    StoredStone,
    imported_site,
    site_batch,
    site_ground_extent,
    store_stones,
)
from drystone.errors import InputError
from drystone.geometry.distance_field import sample_together
from drystone.geometry.sampling import sample_surface
from drystone.geometry.transforms import (
    invert_transform,
    pose_error,
    rotation_angle,
    transform_points,
)
from drystone.planning.executor import LocalExecutor
from drystone.planning.physics_check import ConvexPartsCache, RobustnessConfig
from drystone.planning.planner import REJECTIONS, PlannerConfig, PlanResult, plan
from drystone.planning.rim import RimConfig, find_rim
from drystone.planning.scene import PlacedStone, Scene
from drystone.planning.seeding import SeedingConfig
from drystone.planning.wall import (
    WallDesign,
    parse_wall_design,
    wall_design_toml,
    wall_from_design,
)
from drystone.sim.execution import ExecutionErrorConfig, back_off, perturbed_pose
from drystone.sim.lidar import LidarScene, SiteLidarConfig, sensor_positions
from drystone.sim.physics import (
    WALL_NOSLIP_ITERATIONS,
    HeightField,
    PhysicsConfig,
    PhysicsWorld,
    RigidBody,
    SettleResult,
)
from drystone.sim.stones import StoneGeneratorConfig
from drystone.stones.record import Stone
from drystone.twin.database import Inventory
from drystone.twin.records import EventRecord, PlacementRecord

FINDINGS = ("perception", "truth")
"""How site stones are found (BuildConfig.finding)."""

Progress = Callable[[str, dict[str, Any]], None]
"""progress(what, figures): what in ("inventory", "reached", "planning", "planned", "placed", "wall settled",
"taken out", "finished")."""


@dataclass(frozen=True, kw_only=True)
class BuildConfig:
    """Settings of a build; every field is stored with the build so that a resumed run uses the same."""

    site_stones: int = 60
    """Stones lying on the site (the supply); the build stops when they run out."""
    site_folder: str | None = None
    """Meshes of real stones (a folder of OBJ/PLY/STL/...) to use as the site's stones instead of
    generated ones, in file-name order (at most site_stones of them)."""
    site_units: str | None = None
    """Units of the site meshes (None: inferred from their size, with a warning)."""
    site_scale: float = 1.0
    """Scale applied to the site meshes (e.g. 5 to make hand-sized scans boulder-sized)."""
    stone_size_range_m: tuple[float, float] = (0.4, 1.0)
    """Range of the stones' intermediate axis."""
    inventory_min: int = 20
    """Before each planner iteration the inventory is topped up to this many stones (paper: 20 to 40)."""
    inventory_max: int = 40
    """When the planner finds nothing, the inventory is topped up to this many and it plans again."""
    pick_batch: int = 2
    """A top-up picks at least this many site stones at once, room in the inventory (inventory_max)
    allowing: the site's picks run on the build's workers, and a top-up short by one stone (one
    pick had failed) left one of two idle. In the freestanding build, four one-stone top-ups in a
    row took 75 s before one stone was stored. A fixed number, not the worker count, so that a
    build's stones do not depend on the machine."""
    seed: int = 0
    planner_seeds: int = 20_000
    """n of the seeding step (paper ~2x10^4)."""
    planner_top: int = 5_000
    """n_top sent to the physics check (paper ~5x10^3)."""
    planner_passes: int = 2
    spread_seeds: bool = True
    """Seed every socket of the rim (SeedingConfig.spread_over_frames, with 60 frame
    correspondences) instead of the paper's n closest descriptor pairs overall. On the
    freestanding benchmark (10 m) after 37 stones, 71 % of the paper's 17,669 seeds lay on the
    last metre of the wall and none between 3 and 5 m, where the rim lay on bare ground: 8 planner
    iterations had chosen 57 of their 64 placements within 2.5 m of the ends (descriptor hubness,
    see SeedingConfig.frame_correspondences); the next, with the seeds spread, chose 16, 9 of them
    in the middle 5 m. The demo wall (2 m) completes either way, but faster without (cli.DEMO)."""
    core_seeds: bool = False
    """Seed the hollows of the wall's core too (RimConfig.core_frames; not in the paper). Off: it
    did not fill the core. The freestanding benchmark built with it (fs6) against the build
    without it (fs5), from the same site: after 53 placements 8.8 m^3 of stone in the design
    against 6.6 m^3 and 1.91 m high against 1.72 m, but at about the same height (1.91 m and
    1.99 m) the same void below it (74.5 % and 74.6 %) and the same core (stone in 8-16 % of the
    cells within 0.2 m of the centre plane below 1.75 m, against 11 %). The core's candidates
    passed physics and, being low, were chosen first, then most failed the robustness release
    (156 of one iteration's 224 "fragile" candidates lay in the core) or had no grasp in the
    narrow hollow (14 of its 24), and the rounds ran out: 4.2 placements per iteration
    (iterations 1-10) instead of 7.6 (1-9), 36 s of planner per placed stone instead of 21 s."""
    execution: ExecutionErrorConfig = field(default_factory=ExecutionErrorConfig)
    simulated_scan: bool = True
    """Digitize each stone from a simulated in-hand scan (else from its true mesh, as a perfect scan)."""
    release_lift_m: float = 0.05
    """A release whose first contact is higher than this above the planned pose is tried again."""
    release_attempts: int = 4
    """Approaches per placement (the lowest first contact is released when none is low enough)."""
    fell_distance_m: float = 0.3
    """A stone that moves this far while the wall settles has fallen: it is taken out."""
    settled_badly_deg: float = 30.0
    """A released stone that turns this far while settling settled badly: it is taken out."""
    disturbed_m: float = 0.03
    """A wall stone knocked this far (less than fell_distance_m) is mapped and refined again."""
    max_planned_penetration_m: float = 0.03
    """A planned placement whose pose runs this deep into a stone placed (as refined) since it was
    planned is skipped: the as-built wall differs from the one it was planned on."""
    max_attempts_per_stone: int = 2
    """A stone taken out this many times is retired (status "removed")."""
    max_take_outs: int = 4
    """When the planner finds nothing even with a full inventory, the supervisor takes out a wall
    stone beside the part of the top still short of the design, one nothing rests on, sets it
    aside and plans again, at most this many times per build (a mason's "take it out and try
    another"; not in the paper). Late in a build the remaining sockets are often narrower than
    every stone left (the planner used the flat stones first); taking out the stone beside one
    widens it. 0: stop instead."""
    take_out_candidates: int = 16
    """Wall stones tried (by physics, nearest the unreached top first) for one take-out. In the
    demo's stopped walls the 4 nearest were all load-bearing (a neighbour moved 0.1-0.8 m without
    them) and 4 of 15 were free."""
    complete_within_m: float = 0.2
    """The wall is complete when its top lies within this of the design's top over complete_fraction
    of it (irregular stones leave a ragged top: about half a course of the paper's stones)."""
    complete_fraction: float = 0.8
    """Share of the design's top surface that must be reached."""
    max_iterations: int = 200
    settle_time_s: float = 3.0
    """Simulated seconds the wall may take to come to rest after each placement."""
    grasp_planning: bool = True
    """Plan every pick's grasps and execute them in MuJoCo (`drystone.construction.handling`): at
    the site on the stone's map segment, and from the stock area into the wall with pick and place
    (reorientation when needed). Off: the stand-in grasp, which always holds (faster, for tests)."""
    graspable_plans: bool = True
    """With grasp_planning: the planner returns only placements with a grasp at the target
    (`drystone.construction.handling.placement_graspable`; the planner's stage 6); the others are
    excluded and the subset solved again. Off, such a placement is chosen and then skipped
    here: in the freestanding build, 46 of the first 169 planned placements."""
    finding: str = "perception"
    """How a site stone's map segment is found for its grasp (`drystone.construction.finding`):
    "perception" (the learned camera masks fused into a 3D instance map) or "truth" (the site
    LiDAR's returns labelled by the simulation: faster, the upper bound). Used with grasp_planning."""
    grasp_attempts: int = 3
    """Grasp plans tried per pick; each failed execution starts a fresh plan (paper: "the grasp
    planner started afresh"). A stone none holds stays on the site, or in the inventory."""
    settle_reach_m: float = 0.5
    """Wall stones within this gap of the new stone's bounding sphere move with it while it settles; the
    rest of the wall is held still (it was at rest before, and soft contacts would make it creep)."""
    settle_whole_wall: bool = True
    """After each planner iteration's placements, settle the whole wall with every stone free
    (`_Loop.settle_wall`): stones that fall are taken out, disturbed ones refined."""
    whole_wall_settle_time_s: float = 12.0
    """Simulated seconds the whole wall may take to come to rest (it stops as soon as every stone
    rests). On the freestanding build at 83 stones a settle of 3 s ended with a collapse under way
    (a stone 0.4 m from where it started, still moving), and the final rest check moved six stones
    up to 0.8 m further."""

    def __post_init__(self) -> None:
        if self.site_stones < 1 or not 1 <= self.inventory_min <= self.inventory_max:
            raise InputError(f"site_stones must be >= 1 and 1 <= inventory_min <= inventory_max, got {self.site_stones}, "
                             f"{self.inventory_min}, {self.inventory_max}")
        low, high = self.stone_size_range_m
        if not 0 < low <= high:
            raise InputError(f"stone_size_range_m must be 0 < low <= high, got {self.stone_size_range_m}")
        if self.planner_passes not in (1, 2) or self.planner_seeds < 1 or self.planner_top < 1:
            raise InputError("planner_passes must be 1 or 2, planner_seeds and planner_top >= 1")
        if self.finding not in FINDINGS:
            raise InputError(f"finding must be one of {FINDINGS}, got {self.finding!r}")
        if (self.max_attempts_per_stone < 1 or self.max_iterations < 1 or self.release_attempts < 1 or self.grasp_attempts < 1
                or self.pick_batch < 1):
            raise InputError("max_attempts_per_stone, max_iterations, release_attempts, grasp_attempts and pick_batch must be >= 1")
        if not (np.isfinite(self.whole_wall_settle_time_s) and self.whole_wall_settle_time_s > 0):
            raise InputError(f"whole_wall_settle_time_s must be positive, got {self.whole_wall_settle_time_s}")
        if self.max_take_outs < 0 or self.take_out_candidates < 1:
            raise InputError(f"max_take_outs must be >= 0 and take_out_candidates >= 1, got {self.max_take_outs}, "
                             f"{self.take_out_candidates}")

    def to_dict(self) -> dict[str, Any]:
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data["execution"] = self.execution.to_dict()
        data["stone_size_range_m"] = list(self.stone_size_range_m)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BuildConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"unknown build settings {unknown}; known: {sorted(known)}")
        values = dict(data)
        # A build stored before core seeding existed resumes without it, as it began.
        values.setdefault("core_seeds", False)
        if "execution" in values and isinstance(values["execution"], dict):
            values["execution"] = ExecutionErrorConfig(**values["execution"])
        if "stone_size_range_m" in values:
            values["stone_size_range_m"] = tuple(values["stone_size_range_m"])
        return cls(**values)

    def planner(self) -> PlannerConfig:
        # the robustness check releases the chosen placements with this build's own execution error
        # and fails a release where the supervisor would take the stone out
        robustness = RobustnessConfig(execution=self.execution, fail_distance_m=self.fell_distance_m,
                                      fail_rotation_deg=self.settled_badly_deg)
        seeding = SeedingConfig(max_seeds=self.planner_seeds, frame_correspondences=60 if self.spread_seeds else 0,
                                spread_over_frames=self.spread_seeds)
        return PlannerConfig(seeding=seeding, rim=RimConfig(core_frames=self.core_seeds), top=self.planner_top,
                             passes=self.planner_passes, physics=PhysicsConfig(), seed=self.seed, robustness=robustness)


@dataclass(frozen=True, kw_only=True)
class BuildOutcome:
    """How a build run ended."""

    build_id: int
    status: str
    """"finished", "stopped" or "running" (max_iterations of this run reached)."""
    reason: str
    placed: int
    """Stones in the wall at the end."""
    iterations: int
    compute_s: float
    """Wall-clock seconds of this run."""


def build_wall(
    design: WallDesign,
    *,
    database: Inventory,
    config: BuildConfig = BuildConfig(),
    parts: ConvexPartsCache | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
) -> BuildOutcome:
    """Start a build of ``design`` in ``database`` and run it to the end (module docstring)."""
    wall = wall_from_design(design)
    lower, upper = site_ground_extent(wall, config.site_stones)
    ground = Scene.flat_ground(lower, upper, cell_m=0.5)
    build_id = database.start_build(name=design.name, wall_design_toml=wall_design_toml(design), config=config.to_dict(),
                                    ground_vertices=ground.ground_vertices, ground_faces=ground.ground_faces)
    return _Loop(database, build_id, parts=parts, workers=workers, progress=progress).run()


def resume_build(
    database: Inventory,
    build_id: int | None = None,
    *,
    parts: ConvexPartsCache | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
    max_iterations: int | None = None,
) -> BuildOutcome:
    """Continue a build that was interrupted (default: the latest one still "running"), for at
    most ``max_iterations`` more planner iterations (default: the build's own setting)."""
    if build_id is None:
        running = [b for b in database.builds() if b["status"] == "running"]
        if not running:
            raise InputError(f"no build is running in {database.url}: nothing to resume")
        build_id = int(running[-1]["id"])
    build = database.build(build_id)
    if build["status"] != "running":
        raise InputError(f"build {build_id} is {build['status']} ({build['reason']}): nothing to resume")
    loop = _Loop(database, build_id, parts=parts, workers=workers, progress=progress)
    if max_iterations is not None:
        if max_iterations < 1:
            raise InputError(f"max_iterations must be >= 1, got {max_iterations}")
        loop.config = dataclasses.replace(loop.config, max_iterations=max_iterations)
    loop.commit(events=[EventRecord(step=loop.step, kind="resume", detail={"placements": loop.step})])
    return loop.run()


class _Loop:
    """The state of one build between steps, rebuilt from the twin on every start."""

    def __init__(self, database: Inventory, build_id: int, *, parts: ConvexPartsCache | None, workers: int | None,
                 progress: Progress | None) -> None:
        self.database = database
        self.build_id = build_id
        build = database.build(build_id)
        self.config = BuildConfig.from_dict(build["config"])
        self.design = parse_wall_design(build["wall_design_toml"], name=build["name"])
        self.wall = wall_from_design(self.design)
        self.ground_mesh = (np.asarray(build["ground"]["vertices"], dtype=float), np.asarray(build["ground"]["faces"]))
        self.ground = HeightField.from_mesh(*self.ground_mesh)
        self.parts = parts if parts is not None else ConvexPartsCache()
        self.workers = workers
        self.executor = LocalExecutor(workers)
        self.progress = progress
        self.state = dict(build["state"])
        self.state.setdefault("iteration", 0)
        self.state.setdefault("attempts", {})
        self.state.setdefault("compute_s", 0.0)
        prefix = self.id_prefix
        self.stones: dict[str, Stone] = {s.id: s for s in database.get_all() if s.id.startswith(prefix)}
        self.records: dict[int, PlacementRecord] = {r.step: r for r in database.placements(build_id)}
        self.planner_config = self.config.planner()
        self._imported: list[SiteStone] | None = None
        events = database.events(build_id)
        self.not_picked = sum(e.kind == "not picked" for e in events)
        self.stored_poses: dict[str, tuple[np.ndarray, np.ndarray]] = {
            e.stone_id: (np.asarray(e.detail["T_stored_refined"]), np.asarray(e.detail["T_stored_settled"]))
            for e in events if e.kind == "inventory" and e.stone_id and "T_stored_refined" in e.detail}
        self.handling = HandlingConfig(attempts=self.config.grasp_attempts) if self.config.grasp_planning else None
        self.lidar = SiteLidarConfig()
        self.refinement = RefinementConfig()
        self.started = time.perf_counter()

    # --- the twin ---------------------------------------------------------------------------
    @property
    def id_prefix(self) -> str:
        return f"b{self.build_id}-"

    @property
    def step(self) -> int:
        return len(self.records)

    def in_wall(self) -> list[PlacementRecord]:
        return [r for _, r in sorted(self.records.items()) if r.status in ("placed", "refined")]

    def inventory(self) -> list[Stone]:
        waiting = {row["id"] for row in self.database.list(status="in_inventory")}
        planned = {r.stone_id for r in self.records.values() if r.status == "planned"}
        return [s for s in self.stones.values() if s.id in waiting and s.id not in planned]

    def commit(self, **changes) -> None:
        self.state["compute_s"] = float(self.state["compute_s"]) + time.perf_counter() - self.started
        self.started = time.perf_counter()
        self.database.commit_step(self.build_id, state=self.state, **changes)

    def report(self, what: str, **figures) -> None:
        if self.progress is not None:
            self.progress(what, figures)

    # --- the run ----------------------------------------------------------------------------
    def run(self) -> BuildOutcome:
        iterations_this_run = 0
        topped_up_to_max = False
        while True:
            for record in [r for _, r in sorted(self.records.items()) if r.status == "planned"]:
                self.execute(record)
            self.settle_wall()
            if iterations_this_run >= self.config.max_iterations:
                return self.outcome("running", f"max_iterations ({self.config.max_iterations}) reached in this run")
            inventory = self.inventory()
            if len(inventory) < self.config.inventory_min:
                self.top_up(self.config.inventory_min - len(inventory))
                inventory = self.inventory()
            reached = self.top_reached()
            self.report("reached", fraction=reached, target=self.config.complete_fraction, placed=len(self.in_wall()))
            if reached >= self.config.complete_fraction:
                return self.finish("finished", f"the wall is complete: its top is within {self.config.complete_within_m:g} m "
                                               f"of the design over {100 * reached:.0f} % of it")
            if not inventory:
                return self.finish("stopped", "the site has no stones left and the inventory is empty")
            result = self.plan(inventory)
            iterations_this_run += 1
            if result.ok:
                topped_up_to_max = False
                continue
            if result.reason.startswith("no rim: the wall is complete"):
                return self.finish("finished", "the wall is complete: the structure reaches the top of the design")
            if not topped_up_to_max and len(inventory) < self.config.inventory_max and self.site_left() > 0:
                self.top_up(self.config.inventory_max - len(inventory))
                topped_up_to_max = True
                continue
            if self.take_out_beside_unreached_top():
                continue
            return self.finish("stopped", f"no placement found with {len(inventory)} stones in the inventory: {result.reason}")

    def outcome(self, status: str, reason: str) -> BuildOutcome:
        return BuildOutcome(build_id=self.build_id, status=status, reason=reason, placed=len(self.in_wall()),
                            iterations=int(self.state["iteration"]), compute_s=float(self.state["compute_s"]))

    def finish(self, status: str, reason: str) -> BuildOutcome:
        self.commit(events=[EventRecord(step=self.step, kind="finished", detail={"status": status, "reason": reason})])
        self.database.update_build(self.build_id, status=status, reason=reason)
        self.report("finished", status=status, reason=reason, placed=len(self.in_wall()))
        return self.outcome(status, reason)

    def top_reached(self) -> float:
        """Share of the design's top surface (M_b faces facing up) that the structure's top (M~_r of
        the rim step, Eq. 1) reaches within complete_within_m."""
        reached = self.design_top_reached()
        return float(np.mean(reached[1])) if reached is not None else 0.0

    def design_top_reached(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(1000, 3) points on the design's top surface and whether the structure's top reaches
        each within complete_within_m; None before the first stone (or without a top)."""
        if not self.in_wall():
            return None
        rim = find_rim(self.wall, self.twin_scene(), config=self.planner_config.rim)
        if rim.top is None:
            return None
        v, f = self.wall.volume_vertices, self.wall.volume_faces
        normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        up = normals[:, 2] > 0.7 * np.linalg.norm(normals, axis=1)
        if not up.any():
            return None
        top, _, _ = sample_surface(v, f[up], 1000, rng=np.random.default_rng(0))
        return top, rim.top.height(top[:, :2]) >= top[:, 2] - self.config.complete_within_m

    # --- inventory --------------------------------------------------------------------------
    def site_taken(self) -> int:
        """Site stones dealt with: stored, or given up on (not found, or no grasp held)."""
        return len(self.stones) + self.not_picked

    def site_size(self) -> int:
        if self.config.site_folder is None:
            return self.config.site_stones
        return min(self.config.site_stones, len(self.imported_site()))

    def imported_site(self) -> list[SiteStone]:
        if self._imported is None:
            self._imported = imported_site(self.config.site_folder, units=self.config.site_units, scale=self.config.site_scale)
        return self._imported

    def site_left(self) -> int:
        return self.site_size() - self.site_taken()

    def site_stones(self, first: int, last: int) -> list[tuple[int, SiteStone]]:
        """Site stones ``first`` to ``last - 1``."""
        if self.config.site_folder is not None:
            return list(enumerate(self.imported_site()))[first:last]
        generator = StoneGeneratorConfig(intermediate_axis_range_m=tuple(self.config.stone_size_range_m))
        stones = []
        for batch in range(first // SITE_BATCH, (last - 1) // SITE_BATCH + 1):
            for offset, site_stone in enumerate(site_batch(batch, seed=self.config.seed, config=generator)):
                if first <= batch * SITE_BATCH + offset < last:
                    stones.append((batch * SITE_BATCH + offset, site_stone))
        return stones

    def top_up(self, count: int) -> None:
        """Find, pick, scan, digitize and store ``count`` more site stones (fewer when the site runs
        out), one transaction each; stones given up on are logged and the next ones tried."""
        wanted = len(self.inventory()) + count
        while len(self.inventory()) < wanted and self.site_left() > 0:
            first = self.site_taken()
            short = wanted - len(self.inventory())
            batch = max(short, min(self.config.pick_batch, self.config.inventory_max - len(self.inventory())))
            last = min(first + batch, self.site_size())
            jobs = [(index, f"{self.id_prefix}{index:03d}", site_stone) for index, site_stone in self.site_stones(first, last)]
            self.report("inventory", picking=len(jobs), inventory=len(self.inventory()))
            store_stones(jobs, wall=self.wall, ground=self.ground, ground_mesh=self.ground_mesh, seed=self.config.seed,
                         lidar=self.lidar, refinement=self.refinement, workers=self.workers,
                         simulated_scan=self.config.simulated_scan, handling=self.handling, finder_factory=self.finder_factory(),
                         on_stored=self.stored, on_not_picked=self.not_picked_at)

    def finder_factory(self):
        """How the site's workers make their finder (`store_stones`; picklable); None without grasp planning."""
        if self.handling is None:
            return None
        if self.config.finding == "perception":
            return perception_finder
        return partial(true_segment_finder, self.lidar)

    def stored(self, item: StoredStone) -> None:
        stone = item.stone
        stone = dataclasses.replace(stone, provenance={**stone.provenance, "build": self.build_id,
                                                       "site_index": item.site_index})
        site_pick = stone.provenance.get("site_pick", {})
        self.commit(new_stones=[(stone, str(stone.provenance.get("source", "site")))],
                    events=[EventRecord(step=self.step, kind="inventory", stone_id=stone.id, detail={
            "site_index": item.site_index, "T_site": item.T_site.tolist(), "T_stored_settled": item.T_stored_settled.tolist(),
            "T_stored_refined": item.T_stored_refined.tolist(), "digitization": item.digitization,
            "failed_grasps": int(site_pick.get("failed_grasps", 0))})])
        self.stones[stone.id] = stone
        self.stored_poses[stone.id] = (item.T_stored_refined, item.T_stored_settled)
        self.report("inventory", stored=stone.id, inventory=len(self.inventory()))

    def not_picked_at(self, site_index: int, detail: dict) -> None:
        failed = int(detail.get("site_pick", {}).get("failed_grasps", 0))
        self.commit(events=[EventRecord(step=self.step, kind="not picked", detail={
            "site_index": site_index, "failed_grasps": failed, **detail})])
        self.not_picked += 1
        self.report("inventory", not_picked=site_index, reason=detail.get("reason") or detail.get("site_pick", {}).get("reason", ""))

    # --- planning ---------------------------------------------------------------------------
    def twin_scene(self) -> Scene:
        placed = tuple(PlacedStone(stone=self.stones[r.stone_id], T_world_stone=r.T_believed) for r in self.in_wall())
        return Scene(ground_vertices=self.ground_mesh[0], ground_faces=self.ground_mesh[1], placed=placed)

    def plan(self, inventory: list[Stone]) -> PlanResult:
        iteration = int(self.state["iteration"])
        self.report("planning", iteration=iteration, inventory=len(inventory), placed=len(self.in_wall()))

        def stage(name: str, done: int, total: int) -> None:
            self.report("planning", iteration=iteration, stage=name, done=done, total=total)

        config = self.planner_config
        if spots := self.fall_spots():
            config = dataclasses.replace(config, robustness=dataclasses.replace(config.robustness, confirm_at=spots))
        scene = self.twin_scene()
        graspable = None
        if self.handling is not None and self.config.graspable_plans:
            graspable = GraspAtTarget(scene, rng=np.random.default_rng([self.config.seed, iteration, 6]))
        result = plan(scene, self.wall, inventory, config=config, parts=self.parts, executor=self.executor,
                      progress=stage, graspable=graspable)
        step = self.step
        records = [PlacementRecord(step=step + k, iteration=iteration, stone_id=p.stone_id, status="planned",
                                   T_planned=p.T_world_stone, fitness=p.fitness, n_place=p.n_place)
                   for k, p in enumerate(result.placements)]
        self.state["iteration"] = iteration + 1
        self.commit(placements=records, iteration={
            "iteration": iteration, "step": step, "timings_s": result.timings_s, "counts": result.counts,
            "reason": result.reason, "arrays": _iteration_arrays(result)},
            events=[EventRecord(step=step, kind="iteration", detail={
                "iteration": iteration, "placements": len(records), "reason": result.reason,
                "timings_s": result.timings_s, "counts": result.counts, "subset_method": result.subset_method,
                "subset_gap": result.subset_gap})])
        for record in records:
            self.records[record.step] = record
        self.report("planned", iteration=iteration, placements=len(records), reason=result.reason,
                    seconds=sum(result.timings_s.values()))
        return result

    def fall_spots(self) -> tuple[tuple[float, float, float], ...]:
        """The planned centroids of this build's placements that fell or settled badly when
        released (not those they knocked off): the planner confirms its placements near them with
        more releases (RobustnessConfig.confirm_at)."""
        spots = []
        for event in self.database.events(self.build_id):
            record = self.records.get(event.step)
            if (event.kind in ("fell", "settled badly") and "knocked_by" not in event.detail
                    and record is not None and record.stone_id == event.stone_id):
                spots.append(tuple(float(v) for v in record.T_planned[:3, 3]))
        return tuple(spots)

    def take_out_beside_unreached_top(self) -> bool:
        """Take out one wall stone that borders the part of the design's top not yet reached and
        that nothing rests on, set it aside, and commit; False when none qualifies (or the build's
        max_take_outs are spent). Candidates are the stones with the most unreached top points
        within 0.2 m of their horizontal footprint, the higher first on a tie; one qualifies when
        the wall settles without it (its neighbours free to move) with no stone moving more than
        disturbed_m."""
        config = self.config
        taken = int(self.state.get("taken_out", 0))
        reached = self.design_top_reached()
        if taken >= config.max_take_outs or reached is None or reached[1].all():
            return False
        unreached = reached[0][~reached[1], :2]
        wall_records = self.in_wall()
        ranking = []
        for r in wall_records:
            v = transform_points(r.T_settled, self.stones[r.stone_id].low_vertices)
            centre = v[:, :2].mean(axis=0)
            radius = float(np.linalg.norm(v[:, :2] - centre, axis=1).max())
            near = int(np.sum(np.linalg.norm(unreached - centre, axis=1) <= radius + 0.2))
            if near:
                ranking.append((-near, -float(v[:, 2].min()), r.step))
        for minus_count, _, step in sorted(ranking)[:config.take_out_candidates]:
            record = self.records[step]
            others = [r for r in wall_records if r.step != step]
            near, _, settled = self.settle_around(self.stones[record.stone_id], record.T_settled, others, released=False)
            moved = [float(np.linalg.norm(T[:3, 3] - r.T_settled[:3, 3])) for r, T in zip(near, settled.T_world_body_final)]
            if max(moved, default=0.0) > config.disturbed_m:
                continue  # something rests on it
            changed = [dataclasses.replace(r, T_settled=T) for r, T in zip(near, settled.T_world_body_final)]
            changed.append(dataclasses.replace(record, status="removed", note="taken out to widen the socket beside it"))
            self.state["taken_out"] = taken + 1
            self.commit(placements=changed, events=[EventRecord(step=self.step, kind="removed", stone_id=record.stone_id,
                                                                detail={"retired": True, "reason": "taken out to widen a socket",
                                                                        "unreached_top_points_near": -minus_count})],
                        statuses=[(record.stone_id, "removed", f"set aside from build {self.build_id}: taken out to widen a socket")])
            for r in changed:
                self.records[r.step] = r
            self.report("taken out", stone=record.stone_id, step=step, placed=len(self.in_wall()))
            return True
        return False

    # --- execution --------------------------------------------------------------------------
    def settle_around(self, stone: Stone, T: np.ndarray, wall_records: list[PlacementRecord], *,
                      released: bool) -> tuple[list[PlacementRecord], list[PlacementRecord], SettleResult]:
        """Settle the wall around ``stone`` at pose ``T``: the wall stones within settle_reach_m of
        its bounding sphere move (and the stone itself last, when ``released``); the rest of the
        wall is held (it was at rest, and soft contacts would make it creep). Returns the moving
        records, the held ones and the result (final poses in that order)."""
        reach = float(np.linalg.norm(stone.low_vertices, axis=1).max()) + self.config.settle_reach_m
        near = [r for r in wall_records if np.linalg.norm(r.T_settled[:3, 3] - T[:3, 3])
                <= reach + float(np.linalg.norm(self.stones[r.stone_id].low_vertices, axis=1).max())]
        near_steps = {r.step for r in near}
        far = [r for r in wall_records if r.step not in near_steps]
        moving = [self.body(self.stones[r.stone_id], r.T_settled) for r in near] + ([self.body(stone, T)] if released else [])
        with PhysicsWorld(*self.ground_mesh, [self.body(self.stones[r.stone_id], r.T_settled) for r in far],
                          config=PhysicsConfig(max_time_s=self.config.settle_time_s,
                                              noslip_iterations=WALL_NOSLIP_ITERATIONS)) as world:
            return near, far, world.settle(moving)

    def body(self, stone: Stone, T: np.ndarray) -> RigidBody:
        return RigidBody.from_stone(stone, T, convex_parts=self.parts(stone))

    def skip_if_invalid(self, record: PlacementRecord, wall_records: list[PlacementRecord]) -> bool:
        """Skip a planned placement that now runs into a stone placed after it was planned (as refined)."""
        stone = self.stones[record.stone_id]
        since = [r for r in wall_records if r.iteration == record.iteration]
        points = transform_points(record.T_planned, stone.low_vertices)
        deepest = 0.0
        for other in since:
            local = transform_points(invert_transform(other.T_believed), points)
            (distance, _), = sample_together((self.stones[other.stone_id].distance_field,), local)
            deepest = max(deepest, float(-distance.min()))
        if deepest <= self.config.max_planned_penetration_m:
            return False
        skipped = dataclasses.replace(record, status="removed", note="skipped: its planned pose runs into an earlier placement")
        self.commit(placements=[skipped], events=[EventRecord(step=record.step, kind="skipped", stone_id=stone.id,
                                                             detail={"penetration_m": deepest})])
        self.records[record.step] = skipped
        self.report("placed", step=record.step, stone=stone.id, removed=1, placed=len(self.in_wall()),
                    top_m=self.top_m(), design_height_m=self.design.max_height_m, error_m=float("nan"), skipped=True,
                    reason="its planned pose runs into a stone placed before it, as built")
        return True

    def pick(self, record: PlacementRecord) -> HandlingResult:
        """Plan the pick and place of a planned stone from where it is stored and execute its grasps;
        when none holds, the placement is skipped (the stone stays in the inventory)."""
        stone = self.stones[record.stone_id]
        T_believed, T_true = self.stored_poses[stone.id]
        result = pick_for_placement(stone, T_world_believed=T_believed, T_world_true=T_true, T_world_target=record.T_planned,
                                    n_place=record.n_place, scene=self.twin_scene(), ground=self.ground,
                                    convex_parts=self.parts, rng=np.random.default_rng([self.config.seed, record.step, 4]),
                                    config=self.handling)
        if result.ok:
            return result
        attempts = self.state["attempts"]
        attempts[stone.id] = int(attempts.get(stone.id, 0)) + 1
        retire = attempts[stone.id] >= self.config.max_attempts_per_stone
        skipped = dataclasses.replace(record, status="removed", note=f"skipped: {result.reason}")
        self.commit(placements=[skipped], statuses=[(stone.id, "removed", f"no grasp held in build {self.build_id}")] if retire else [],
                    events=[EventRecord(step=record.step, kind="skipped", stone_id=stone.id, detail={
                        "grasp": result.detail(), "failed_grasps": result.failed_grasps, "retired": retire})])
        self.records[record.step] = skipped
        self.report("placed", step=record.step, stone=stone.id, removed=1, placed=len(self.in_wall()),
                    top_m=self.top_m(), design_height_m=self.design.max_height_m, error_m=float("nan"), skipped=True,
                    reason=result.reason[:200])
        return result

    def knocked(self, wall_records: list[PlacementRecord], truth: dict[int, np.ndarray], *, step: int,
                events: list[EventRecord], cause: dict) -> tuple[dict[int, PlacementRecord], list[int], list[int]]:
        """The wall stones at their new true poses ``truth`` (by step); a "fell" event for each
        that moved past fell_distance_m. Returns the updated records, the fallen steps and the
        disturbed ones (moved past disturbed_m, to be mapped and refined again)."""
        changed: dict[int, PlacementRecord] = {}
        fallen, disturbed = [], []
        for r in wall_records:
            moved = float(np.linalg.norm(truth[r.step][:3, 3] - r.T_settled[:3, 3]))
            if moved > self.config.fell_distance_m:
                events.append(EventRecord(step=step, kind="fell", stone_id=r.stone_id, detail={"moved_m": moved, **cause}))
                fallen.append(r.step)
            elif moved > self.config.disturbed_m:
                disturbed.append(r.step)
            changed[r.step] = dataclasses.replace(r, T_settled=truth[r.step])
        return changed, fallen, disturbed

    def take_out(self, removed_steps: list[int], changed: dict[int, PlacementRecord], *, step: int,
                 events: list[EventRecord], statuses: list[tuple[str, str, str]], released_step: int | None = None) -> None:
        """The supervisor takes the stones of ``removed_steps`` out of the wall (events at ``step``):
        back to the inventory, or retired after max_attempts_per_stone. The stone just released at
        ``released_step`` keeps its status (it never left the inventory) unless retired."""
        attempts = self.state["attempts"]
        for removed in removed_steps:
            gone = changed[removed]
            attempts[gone.stone_id] = int(attempts.get(gone.stone_id, 0)) + 1
            retire = attempts[gone.stone_id] >= self.config.max_attempts_per_stone
            changed[removed] = dataclasses.replace(gone, status="removed", note="taken out by the supervisor")
            events.append(EventRecord(step=step, kind="removed", stone_id=gone.stone_id,
                                      detail={"retired": retire, "attempts": attempts[gone.stone_id]}))
            if removed != released_step or retire:
                statuses.append((gone.stone_id, "removed" if retire else "in_inventory",
                                 f"taken out of build {self.build_id} at step {step}"))

    def refine(self, changed: dict[int, PlacementRecord], steps: list[int], *, rng: np.random.Generator,
               released_step: int | None = None) -> dict[str, dict]:
        """Map each stone of ``steps`` still in the wall with the simulated LiDAR (the truth of
        ``changed``) and refine its twin pose by ICP against that scan, the others at their twin
        poses; ICP starts from the executed pose for the stone released at ``released_step`` and
        from the believed pose for the others. Updates ``changed``; returns the details by stone."""
        in_wall_after = {step: r for step, r in changed.items() if r.status in ("placed", "refined")}
        to_map = [s for s in steps if s in in_wall_after]
        if not to_map:
            return {}
        truth = LidarScene([self.ground_mesh] + [(transform_points(r.T_settled, self.stones[r.stone_id].vertices),
                                                  self.stones[r.stone_id].faces) for r in in_wall_after.values()])
        detail = {}
        for step in to_map:
            target = in_wall_after[step]
            target_stone = self.stones[target.stone_id]
            centre = target.T_settled[:3, 3]
            across = self.wall.centre_vertex_normals()[np.argmin(np.linalg.norm(self.wall.centre_vertices - centre, axis=1))]
            sensors = sensor_positions(centre, across=across, config=self.lidar)
            radius = float(np.linalg.norm(target_stone.low_vertices, axis=1).max())
            scan = truth.scan(sensors, centre, radius + 0.3, rng=rng, config=self.lidar)
            known = [PlacedStone(stone=self.stones[r.stone_id], T_world_stone=r.T_believed)
                     for s, r in in_wall_after.items() if s != step]
            approximate = target.T_executed if step == released_step else target.T_believed
            refined = refine_pose(target_stone, approximate, scan.points, ground=self.ground, known=known, rng=rng,
                                  config=self.refinement)
            error = pose_error(refined.T_world_stone, target.T_settled)
            updated = dataclasses.replace(target, T_refined=refined.T_world_stone, status="refined")
            changed[step] = updated
            in_wall_after[step] = updated
            detail[target.stone_id] = {"ok": refined.ok, "reason": refined.reason, "points": refined.points_used,
                                       "rmse_m": refined.rmse_m, "error": [error[0], error[1]]}
        return detail

    def settle_wall(self) -> bool:
        """Let the whole wall settle with every stone free, once after each planner iteration's
        placements (the issue's "settle the whole wall"): each placement settles only the stones
        near it and holds the rest (cheaper, and soft contacts make a held wall creep less), so
        this is where a load that reached farther shows. Stones moved past fell_distance_m are
        taken out; those moved past disturbed_m, or moved at all (5 mm) while their twin pose is
        now off by more than disturbed_m (creep adding up), are mapped and refined again; all keep
        their new truth. The events are logged at the iteration's last step. Returns whether it
        ran: not when off, with an empty wall, or when no placement was executed since it last ran."""
        wall_records = self.in_wall()
        since = int(self.state.get("wall_settled_step", 0))
        if (not self.config.settle_whole_wall or not wall_records
                or not any(r.T_executed is not None for s, r in self.records.items() if s >= since)):
            return False
        step = self.step - 1
        bodies = [self.body(self.stones[r.stone_id], r.T_settled) for r in wall_records]
        limit = PhysicsConfig(max_time_s=self.config.whole_wall_settle_time_s, noslip_iterations=WALL_NOSLIP_ITERATIONS)
        with PhysicsWorld(*self.ground_mesh, config=limit) as world:
            settled = world.settle(bodies)
        truth = {r.step: T for r, T in zip(wall_records, settled.T_world_body_final)}
        events: list[EventRecord] = []
        statuses: list[tuple[str, str, str]] = []
        changed, fallen, disturbed = self.knocked(wall_records, truth, step=step, events=events,
                                                  cause={"knocked_by": None, "while": "the whole wall settled"})
        crept = [r.step for r in wall_records if r.step not in fallen and r.step not in disturbed
                 and np.linalg.norm(truth[r.step][:3, 3] - r.T_settled[:3, 3]) > 0.005
                 and np.linalg.norm(truth[r.step][:3, 3] - r.T_believed[:3, 3]) > self.config.disturbed_m]
        disturbed = sorted(disturbed + crept)
        self.take_out(fallen, changed, step=step, events=events, statuses=statuses)
        refinement = self.refine(changed, disturbed, rng=np.random.default_rng([self.config.seed, step, 5]))
        self.state["wall_settled_step"] = self.step
        events.insert(0, EventRecord(step=step, kind="wall settled", detail={
            "stones": len(wall_records), "rested": settled.rested, "simulated_s": settled.simulated_s,
            "reason": settled.reason, "max_translation_m": float(np.max(settled.translations_m)),
            "max_rotation_deg": float(np.max(settled.rotations_deg)),
            "fell": [changed[s].stone_id for s in fallen], "disturbed": [changed[s].stone_id for s in disturbed],
            "refinement": refinement}))
        self.commit(placements=list(changed.values()), events=events, statuses=statuses)
        self.records.update(changed)
        self.report("wall settled", stones=len(wall_records), fell=len(fallen), disturbed=len(disturbed),
                    max_translation_m=float(np.max(settled.translations_m)), placed=len(self.in_wall()))
        return True

    def top_m(self) -> float:
        return max((float(transform_points(r.T_believed, self.stones[r.stone_id].low_vertices)[:, 2].max())
                    for r in self.in_wall()), default=0.0)

    def execute(self, record: PlacementRecord) -> None:
        """Place one planned stone: release with error, settle the wall, map, refine, supervise, commit."""
        config = self.config
        rng = np.random.default_rng([config.seed, record.step, 3])
        stone = self.stones[record.stone_id]
        wall_records = self.in_wall()
        if self.skip_if_invalid(record, wall_records):
            return
        grasp = self.pick(record) if self.handling is not None else None
        if self.handling is not None and not grasp.ok:
            return
        # The machine lowers the stone along its approach to first contact. When first contact
        # comes far above the planned pose (the error wedged it on a neighbour), it lifts the stone
        # and approaches again, a few times, and then releases at the lowest contact it found.
        obstacles = [(self.stones[r.stone_id].distance_field, r.T_settled) for r in wall_records]
        tries = []
        for attempt in range(config.release_attempts):
            T_error = perturbed_pose(record.T_planned, rng=rng, config=config.execution)
            T_try, lift = back_off(stone.low_vertices, T_error, record.n_place, obstacles,
                                   lambda xy: ground_height(self.ground, xy), config=config.execution)
            tries.append((lift, T_try))
            if lift <= config.release_lift_m:
                break
        lift, T_release = min(tries, key=lambda t: t[0])
        near, far, settled = self.settle_around(stone, T_release, wall_records, released=True)
        truth = {r.step: r.T_settled for r in far}
        truth.update({r.step: T for r, T in zip(near, settled.T_world_body_final[:-1])})
        T_new = settled.T_world_body_final[-1]

        events: list[EventRecord] = []
        statuses: list[tuple[str, str, str]] = []
        new_moved = float(np.linalg.norm(T_new[:3, 3] - T_release[:3, 3]))
        new_turned = float(np.rad2deg(rotation_angle(T_new[:3, :3] @ T_release[:3, :3].T)))
        new = dataclasses.replace(record, T_executed=T_release, T_settled=T_new, status="placed")
        removed_steps = []
        if new_moved > config.fell_distance_m or new_turned > config.settled_badly_deg:
            kind = "fell" if new_moved > config.fell_distance_m else "settled badly"
            events.append(EventRecord(step=record.step, kind=kind, stone_id=stone.id,
                                      detail={"moved_m": new_moved, "turned_deg": new_turned}))
            removed_steps.append(record.step)
        changed, knocked_out, disturbed = self.knocked(wall_records, truth, step=record.step, events=events,
                                                       cause={"knocked_by": stone.id})
        removed_steps += knocked_out
        changed[record.step] = new
        self.take_out(removed_steps, changed, step=record.step, events=events, statuses=statuses,
                      released_step=record.step)
        if record.step not in removed_steps:
            statuses.append((stone.id, "placed", f"build {self.build_id}, step {record.step}"))
        # else: back in the inventory: its status never left "in_inventory" (or it was retired)

        # Map and refine: the new stone, then any disturbed ones, each against the others' twin poses.
        refinement_detail = self.refine(changed, [record.step] + disturbed, rng=rng, released_step=record.step)
        planned_vs_settled = pose_error(record.T_planned, T_new)
        events.insert(0, EventRecord(step=record.step, kind="placement", stone_id=stone.id, detail={
            "planned_vs_settled": list(planned_vs_settled), "released_moved_m": new_moved, "released_turned_deg": new_turned,
            "release_attempts": len(tries), "release_lift_m": lift,
            **({} if grasp is None else {"grasp": grasp.detail(), "failed_grasps": grasp.failed_grasps,
                                         "reoriented": grasp.reoriented}),
            "settle": {"rested": settled.rested, "simulated_s": settled.simulated_s, "reason": settled.reason},
            "refinement": refinement_detail, "disturbed": [changed[s].stone_id for s in disturbed]}))
        self.commit(placements=list(changed.values()), events=events, statuses=statuses)
        self.records.update(changed)
        self.report("placed", step=record.step, stone=stone.id, removed=len(removed_steps), placed=len(self.in_wall()),
                    top_m=self.top_m(), design_height_m=self.design.max_height_m, error_m=planned_vs_settled[0])


def _iteration_arrays(result: PlanResult) -> dict[str, np.ndarray]:
    """What the twin keeps of a planner iteration for the viewer (`Inventory.iterations`)."""
    arrays: dict[str, np.ndarray] = {}
    seeds = result.candidate_seed
    if len(seeds):
        stone_ids = np.array(result.stone_ids)[result.seed_stone[seeds]]
        n_place = np.full((len(seeds), 3), np.nan)
        chosen_by_seed = {}
        chosen = np.flatnonzero(result.rejection[seeds] == 0)
        for placement in result.placements:
            chosen_by_seed[placement.stone_id, tuple(np.round(placement.T_world_stone[:3, 3], 6))] = placement.n_place
        for k in chosen:
            key = (stone_ids[k], tuple(np.round(result.candidate_poses[k, :3, 3], 6)))
            if key in chosen_by_seed:
                n_place[k] = chosen_by_seed[key]
        arrays.update(candidate_stone_id=stone_ids.astype(str), candidate_T_world_stone=result.candidate_poses,
                      candidate_rejection=np.array(REJECTIONS)[result.rejection[seeds]].astype(str),
                      candidate_fitness=result.candidate_fitness, candidate_probability=result.candidate_probability,
                      candidate_n_place=n_place)
    if result.rim is not None and result.rim.ok:
        arrays.update(rim_points=result.rim.points, rim_seed=result.rim.is_seed, rim_key=result.rim.is_key,
                      rim_core=result.rim.core_points)
    return arrays
