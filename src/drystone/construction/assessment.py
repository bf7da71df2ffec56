"""After a build: is every stone at rest, which stones give under a push, is the wall safe globally.

Three checks of a build in the twin, each recorded there as events, and then the report
(`drystone.report.build_report`):
- **at rest**: the whole as-built wall (the simulation's settled poses), every stone free, is let
  settle again; a stone that moves more than the physics check's thresholds (2 cm, 2 degrees)
  is not at rest;
- **stability probing** (paper, "Stability probing"; `drystone.construction.probing`): each stone
  is pushed in several directions with a threshold force;
- **global checks** (`drystone.construction.global_checks`): sliding, overturning and the middle
  third of the wall as the twin believes it is built.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from drystone.construction.global_checks import GlobalCheckConfig, check_wall
from drystone.construction.probing import ProbeConfig, probe_scene
from drystone.errors import InputError
from drystone.planning.physics_check import ConvexPartsCache
from drystone.planning.scene import PlacedStone, Scene
from drystone.planning.wall import parse_wall_design, wall_from_design
from drystone.sim.physics import WALL_NOSLIP_ITERATIONS, PhysicsConfig, PhysicsWorld, RigidBody
from drystone.twin.builds import json_ready
from drystone.twin.database import Inventory
from drystone.twin.records import EventRecord, PlacementRecord


def _build_scene(database: Inventory, build_id: int, *, truth: bool) -> tuple[Scene, list[PlacementRecord], dict]:
    build = database.build(build_id)
    records = [r for r in database.placements(build_id) if r.status in ("placed", "refined")]
    placed = tuple(PlacedStone(stone=database.get(r.stone_id),
                               T_world_stone=(r.T_settled if truth and r.T_settled is not None else r.T_believed))
                   for r in records)
    scene = Scene(ground_vertices=np.asarray(build["ground"]["vertices"], dtype=float),
                  ground_faces=np.asarray(build["ground"]["faces"]), placed=placed)
    return scene, records, build


def rest_check(database: Inventory, build_id: int, *, parts: ConvexPartsCache, settle_time_s: float = 3.0) -> dict[str, Any]:
    """Let the whole as-built wall settle, every stone free; report which stones moved past the thresholds."""
    scene, records, _ = _build_scene(database, build_id, truth=True)
    if not records:
        return {"stones": 0, "at_rest": True, "moved": [], "max_translation_m": 0.0, "max_rotation_deg": 0.0}
    thresholds = PhysicsConfig()
    bodies = [RigidBody.from_stone(p.stone, p.T_world_stone, convex_parts=parts(p.stone)) for p in scene.placed]
    config = PhysicsConfig(max_time_s=settle_time_s, noslip_iterations=WALL_NOSLIP_ITERATIONS)  # the loop's own physics
    with PhysicsWorld(scene.ground_vertices, scene.ground_faces, config=config) as world:
        settled = world.settle(bodies)
    moved = [{"stone_id": r.stone_id, "translation_m": float(t), "rotation_deg": float(a)}
             for r, t, a in zip(records, settled.translations_m, settled.rotations_deg)
             if t >= thresholds.survive_translation_m or a >= thresholds.survive_rotation_deg]
    result = {"stones": len(records), "at_rest": not moved, "moved": moved,
              "max_translation_m": float(np.max(settled.translations_m)), "max_rotation_deg": float(np.max(settled.rotations_deg)),
              "rested": settled.rested, "simulated_s": settled.simulated_s,
              "thresholds": {"translation_m": thresholds.survive_translation_m, "rotation_deg": thresholds.survive_rotation_deg}}
    database.commit_step(build_id, events=[EventRecord(step=len(database.placements(build_id)), kind="rest check", detail=result)])
    return result


def probe_build(database: Inventory, build_id: int, *, parts: ConvexPartsCache, config: ProbeConfig = ProbeConfig(),
                indices: list[int] | None = None) -> dict[str, Any]:
    """Probe the build's stones (default all) in physics; one "probe" event per stone that moved, and a summary."""
    scene, records, _ = _build_scene(database, build_id, truth=True)
    if not records:
        raise InputError(f"build {build_id} has no stone in its wall to probe")
    report = probe_scene(scene, parts, indices, config=config)
    step = len(database.placements(build_id))
    events = [EventRecord(step=step, kind="probe", stone_id=r.stone_id, detail=r.detail()) for r in report.moved]
    summary = {"probed": len(report.results), "moved": len(report.moved), "slip": sum(r.kind == "slip" for r in report.results),
               "rock": sum(r.kind == "rock" for r in report.results),
               "threshold_weight_fraction": config.threshold_weight_fraction, "directions": config.directions,
               "wall_s": report.wall_s, "stones": [r.detail() for r in report.moved]}
    events.append(EventRecord(step=step, kind="probe", detail={k: v for k, v in summary.items() if k != "stones"}))
    database.commit_step(build_id, events=events)
    return json_ready(summary)


def global_checks(database: Inventory, build_id: int, *, config: GlobalCheckConfig = GlobalCheckConfig()) -> dict[str, Any]:
    """Sliding, overturning and the middle third of the wall as the twin believes it is built."""
    scene, records, build = _build_scene(database, build_id, truth=False)
    if not records:
        raise InputError(f"build {build_id} has no stone in its wall to check")
    wall = wall_from_design(parse_wall_design(build["wall_design_toml"], name=build["name"] or "wall"))
    return json_ready(check_wall(scene, wall, config=config).summary())


def assess_and_report(database: Inventory, build_id: int, out_dir: str | os.PathLike, *, parts: ConvexPartsCache,
                      probe: bool = True) -> dict[str, Path]:
    """The three checks, then the report of the build in ``out_dir``."""
    from drystone.report.build_report import write_build_report_from_database

    at_rest = rest_check(database, build_id, parts=parts)
    probing = probe_build(database, build_id, parts=parts) if probe and at_rest["stones"] else None
    checks = global_checks(database, build_id) if at_rest["stones"] else None
    probing = {"rest_check": {k: v for k, v in at_rest.items() if k != "moved"}, "not_at_rest": at_rest["moved"],
               **(probing or {})}
    return write_build_report_from_database(database, out_dir, build_id=build_id, probing=probing, checks=checks)
