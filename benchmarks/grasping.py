"""Grasping benchmark: grasps planned on partial views, executed in MuJoCo; pick-and-place plans.

    python benchmarks/grasping.py [--generated 30] [--real 10] [--pickplace 6] [--attempts 3]
                                  [--spin 6.283] [--hulls] [--cache DIR] [--seed 11]

Grasping (paper, "Grasp planning": physical success 82.2 %; goal here >= 90 % in simulation):
``--generated`` stones from `drystone.sim.stones.generate_stone` (I = 0.4-1.0 m, all forms) and
``--real`` scanned stones of /work/shared/data/stones-stonepacking3d (centimetres, scaled x5.5 to
boulders of 0.5-1.9 m; skipped when the folder is absent) are each dropped from a random
orientation onto flat ground and settled in MuJoCo (then held still in the grasp model: `settle_stone`). The map holds ``--views`` partial views (the cabin
LiDAR 5 m away and 3.5 m up at a random azimuth, the others 4 m away, 3 m up, spread around):
points on the surface visible from each (Embree rays), 5 mm range noise, 2.5 cm apart, with the
visible ground around; the underside stays unseen. As in the construction loop, the planner
gets only the merged map: `plan_segment_grasps` estimates the ground height, the centroid
(`estimate_centroid`: the stone is not scanned yet) and the normals (PCA, pointing away from the
centroid); ``--view-normals`` gives it each view's normals oriented toward its own sensor and the
true ground height instead (the setting of the first figures below). The best
grasp is executed by `simulate_grasp` (approach, close, lift 0.5 m, tilt 40 deg, one revolution
at 0.18 rad/s; the lift is 0.2 m more than the stone's length, so that the tilted stone clears the
ground). A failed grasp is retried from a fresh plan (new samples, the stone where it lies
now), up to ``--attempts``, as on the machine. Prints first-attempt success, success within the
attempts, failures by class, and planning time per grasp.

Pick and place: ``--pickplace`` generated stones digitized to `Stone` records; each has a
target on flat ground between two raised blocks 5 cm from its ends (a gap in a course), and lies
settled from a random orientation 3 m away. `plan_pick_and_place` plans (approach from above);
prints the share that needs a reorientation and how many plans were found, and executes every
grasp of a found plan in MuJoCo at its pick pose (for a reorientation: the turning grasp, then
the placement grasp at the settled intermediate pose).

Measured here (2 shared cores, seed 11, default arguments): before the changes of issue 10's
second pass 67.5 % first attempt, 85.0 % within 3 (failures over 62 grasps: slip_in_hold 16,
collision 9, dropped 3); after them 92.5 % and 97.5 % (over 45 grasps: slip_in_hold 4,
dropped 2); planning time per grasp median 2.3 s before, 3.3 s after (1.2x on the same views,
interleaved). Pick and place over this run and one with ``--generated 0 --real 0``: plans
11/12 before, 10/12 after; executed grasps held 11/16 before, 11/12 after. The changes: the
grasp simulation's impratio 10 -> 100 (torsional creep below the friction limit), the stone
held still in the grasp model before planning (rocking stones counted as collisions), the ground
hidden behind the stone filled in, grasps slid onto the centroid along the jaw width, the
collision test reaching as far as the centring moves the jaws (a jaw went 3 cm into the ground
on tilted grasps), the ``cannot_hold`` test and a heavier ``holding`` cost term. (Those runs gave
the planner each view's normals and the true ground: today's ``--view-normals``.)

Third pass (loaded machine, seed 11, ``--generated 20 --real 6``): planning on the merged map as
the loop does, 80.8 % first attempt (21/26), 100 % within 3, 74.3 % per executed grasp
(slip_in_hold 8, dropped 1 over 35), median 5.1 s planning; with ``--view-normals`` on the same
stones 84.6 %, 88.5 % and 69.7 % (slip_in_hold 9, dropped 1 over 33), median 5.6 s. Pick and
place (``--pickplace 4``): 3 of 4 planned (1 with a reorientation), 3 of 4 executed grasps held.

Fourth pass (loaded machine, 2 shared cores, seed 11, ``--generated 20 --real 6 --pickplace 4``):
the planner's hold test became the statics of two soft-finger contacts through the scan
(`drystone.grasping.grasp.grip_utilisation`: the squeeze sliding along a tilted contact, the
weight's share, the couple and the twist about the contact line, within elliptic limit
surfaces) and the two-finger condition was applied to the line between the jaws' contact
patches, not only to the closing axis. Before, the same run: 80.8 % first attempt (21/26),
100 % within 3, 74.3 % per executed grasp (slip_in_hold 8, dropped 1 over 35), median planning
2.4 s; after: 96.2 % (25/26), 100 %, 96.3 % (slip_in_hold 1 over 27), median 2.2-2.4 s (two
runs). The slips removed were jaws touching a slope at a pad's lower edge (light slabs and real
stones) and heavy stones twisting about the contact line; the line test with the former torque
test (x2) instead of the new statics: 88.5 % (slip_in_hold 4, dropped 1, mostly on the heavy
elongated stones). Pick and place draws its stones from the generator after the grasping trials
and between its own plans, so its 4 stones differ between the two runs (before 3 of 4 planned,
3 of 4 grasps held; after 1 of 4, 1 of 1; the first, the same slab, unplanned by both); on the
same 8 stones (``--generated 0 --real 0 --pickplace 8``) before and after alike: 7 of 8 planned
(2 with a reorientation), 8 of 9 executed grasps held. Other seeds (``--pickplace 0``), before
-> after: seed 12 96.2 % -> 92.3 % first attempt, seed 13 88.5 % -> 92.3 %; what fails after is
mostly no plan at all for the heaviest stones (a 2.1 m slab of 1.45 t, a 1.6 m real stone of
1.17 t that had none before either), which the test says 60 kN jaws cannot hold, and one
collision per seed.

Convex parts for MuJoCo: coacd of each mesh decimated to 1,500 faces (cached under ``--cache``,
default ~/.cache/drystone/grasping), or with ``--hulls`` each stone's hull.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import os
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stones-stonepacking3d"
HEAP = None
"""The machine model (`load_heap_config`, with --closing-force applied)."""
REAL_SCALE = 5.5
"""Lab stones (long axis 10-35 cm) times this: excavator-scale boulders (issue: x5 to x6)."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--generated", type=int, default=30)
    parser.add_argument("--real", type=int, default=10)
    parser.add_argument("--pickplace", type=int, default=6)
    parser.add_argument("--attempts", type=int, default=3)
    parser.add_argument("--views", type=int, default=3, help="LiDAR views merged into the map")
    parser.add_argument("--spin", type=float, default=2 * np.pi, help="spin angle, rad (default one revolution)")
    parser.add_argument("--hulls", action="store_true")
    parser.add_argument("--closing-force", type=float, default=None, help="N per jaw (default: heap.toml's)")
    parser.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "drystone" / "grasping")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--view-normals", action="store_true",
                        help="give the planner each view's normals (toward its own sensor) and the true ground height, "
                             "instead of estimating both from the merged map as the construction loop does")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from drystone.grasping.gripper import load_heap_config

    global HEAP
    HEAP = load_heap_config()

    import trimesh

    from drystone.geometry.io import read_mesh
    from drystone.sim.grasp_sim import GraspSimConfig
    from drystone.sim.stones import generate_stone

    rng = np.random.default_rng(args.seed)
    if args.closing_force is not None:
        HEAP = replace(HEAP, gripper=replace(HEAP.gripper, closing_force_n=args.closing_force))
    sim_config = GraspSimConfig(spin_angle_rad=args.spin)
    shapes = []
    for i in range(args.generated):
        stone = generate_stone(rng, intermediate_axis_m=float(rng.uniform(0.4, 1.0)))
        shapes.append((f"gen{i:02d}-{stone.form}", np.array(stone.vertices), np.array(stone.faces), stone.density_kg_m3))
    if args.real:
        if DATA.is_dir():
            files = sorted(DATA.glob("*.obj"))
            for path in [files[k] for k in rng.choice(len(files), size=min(args.real, len(files)), replace=False)]:
                vertices, faces, _ = read_mesh(path, units="cm")
                shapes.append((f"real-{path.stem}", vertices * REAL_SCALE, faces, 2700.0))
        else:
            print(f"real stones skipped: {DATA} is absent")

    print(f"grasping benchmark: {len(shapes)} stones, up to {args.attempts} attempts each, spin {args.spin:.2f} rad")
    first, within, failures, plan_times, no_plan = [], [], Counter(), [], 0
    for name, vertices, faces, density in shapes:
        mesh = trimesh.Trimesh(vertices, faces, process=True)
        mesh.density = density
        vertices = np.asarray(mesh.vertices) - mesh.center_mass
        body = _body(name, vertices, np.asarray(mesh.faces), mesh, args)
        # lift clear of the ground before tilting: the scan holds the stone high enough that its
        # far end does not touch down (a 2 m stone tilted 40 deg reaches 0.65 m below the jaws)
        lift = max(sim_config.lift_height_m, 0.2 + float(np.ptp(vertices, axis=0).max()))
        outcome = _grasp_trials(body, vertices, np.asarray(mesh.faces), rng, replace(sim_config, lift_height_m=lift),
                                args.attempts, args.views, args.view_normals)
        first.append(outcome["first"])
        within.append(outcome["success"])
        failures.update(outcome["failures"])
        plan_times.extend(outcome["plan_times"])
        no_plan += outcome["no_plan"]
        size = np.ptp(vertices, axis=0)
        print(f"  {name:22s} {size.max():.2f} m {body.mass_kg:6.0f} kg  attempts {outcome['attempts']}  "
              f"{'ok' if outcome['success'] else 'FAILED'}  {' '.join(outcome['failures'])}", flush=True)
    if not shapes:
        first = []
    attempts = sum(failures.values()) + sum(within)
    if first:
        print(f"first-attempt success {np.mean(first):.1%} ({sum(first)}/{len(first)}); within {args.attempts} "
          f"attempts {np.mean(within):.1%}; paper (physical): 82.2 %")
        print(f"per executed grasp {sum(within) / max(attempts, 1):.1%}; failures over {attempts} executed grasps: "
              f"{dict(failures)}; planning found nothing {no_plan} times")
        times = np.array(plan_times)
        print(f"planning time per grasp: median {np.median(times):.2f} s, mean {times.mean():.2f} s, "
              f"max {times.max():.2f} s")

    if args.pickplace:
        _pick_and_place(args, rng, sim_config)


def _body(name, vertices, faces, mesh, args):
    from drystone.sim.physics import RigidBody

    if args.hulls:
        parts = (np.asarray(trimesh_hull(vertices)),)
    else:
        parts = _cached_parts(vertices, faces, args.cache)
    return RigidBody(name=name, convex_parts=parts, mass_kg=float(mesh.mass),
                     inertia_kg_m2=np.asarray(mesh.moment_inertia), T_world_body=np.eye(4))


def trimesh_hull(vertices):
    import trimesh

    return trimesh.Trimesh(vertices).convex_hull.vertices


def _cached_parts(vertices, faces, directory: Path):
    import fast_simplification

    from drystone.geometry.io import atomic_write_bytes
    from drystone.sim.convex import convex_parts

    key = hashlib.blake2b(np.ascontiguousarray(vertices).tobytes() + np.ascontiguousarray(faces).tobytes(),
                          digest_size=10).hexdigest()
    path = directory / f"{key}.npz"
    if path.exists():
        with np.load(path) as archive:
            return tuple(archive[f"part_{i}"] for i in range(len(archive.files)))
    low_v, low_f = (vertices, faces) if len(faces) <= 1500 else fast_simplification.simplify(
        np.array(vertices, dtype=np.float64), np.array(faces, dtype=np.int64), target_count=1500)
    parts = convex_parts(np.asarray(low_v, dtype=float), np.asarray(low_f), seed=0)
    directory.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez(buffer, **{f"part_{i}": part for i, part in enumerate(parts)})
    atomic_write_bytes(path, buffer.getvalue())
    return parts


def _flat_ground():
    from drystone.sim.physics import HeightField

    return HeightField(heights_m=np.zeros((61, 61)), origin_xy_m=(-4.5, -4.5), cell_m=0.15)


def _settle(body, rng, ground, xy=(0.0, 0.0)):
    from drystone.geometry.transforms import (
        make_transform,
        random_rotation,
        transform_points,
    )
    from drystone.sim.physics import PhysicsConfig, PhysicsWorld

    R = random_rotation(rng)
    lowest = min(float(transform_points(make_transform(R), part)[:, 2].min()) for part in body.convex_parts)
    T = make_transform(R, [xy[0], xy[1], 0.02 - lowest])
    with PhysicsWorld.from_height_field(ground, [], config=PhysicsConfig(max_time_s=5.0)) as world:
        T = world.settle([body.with_pose(T)]).T_world_body_final[0]
    return _still(body, T, ground)


def _still(body, T, ground):
    """Where the stone is still in the grasp model (a stone at rest for the settling engine may
    still rock there: planned on the rocking pose, a grasp misses)."""
    from drystone.sim.grasp_sim import SimGripper, settle_stone

    return settle_stone(body.with_pose(T), ground, gripper=SimGripper.from_config(HEAP.gripper))


def partial_view(vertices_world, faces, sensor, rng, *, spacing_m=0.025, noise_m=0.005, ground_radius_m=2.0):
    """Visible stone points (N, 3) and visible ground points (M, 3) seen from ``sensor`` (3,)."""
    import trimesh

    from drystone.geometry.sampling import sample_surface_by_density

    mesh = trimesh.Trimesh(vertices_world, faces, process=False)
    points, _, _ = sample_surface_by_density(vertices_world, faces, 2.0 / spacing_m**2, rng=rng)
    centre = vertices_world.mean(axis=0)
    xs = np.arange(-ground_radius_m, ground_radius_m + 1e-9, 0.04)
    grid = np.stack(np.meshgrid(xs, xs, indexing="ij"), axis=-1).reshape(-1, 2) + centre[:2]
    ground = np.column_stack([grid, np.zeros(len(grid))])

    def visible(targets, own):
        directions = targets - sensor
        distance = np.linalg.norm(directions, axis=1)
        directions /= distance[:, None]
        locations, index, _ = mesh.ray.intersects_location(np.tile(sensor, (len(targets), 1)), directions,
                                                           multiple_hits=False)
        first = np.full(len(targets), np.inf)
        first[index] = np.linalg.norm(locations - sensor, axis=1)
        keep = first >= distance - 0.005 if own else first > distance
        noisy = targets + rng.normal(scale=noise_m, size=(len(targets), 1)) * directions
        return noisy[keep]

    stone_points = visible(points, True)
    # thin to about spacing_m (one point per voxel)
    voxels = np.floor(stone_points / spacing_m).astype(np.int64)
    _, keep = np.unique(voxels, axis=0, return_index=True)
    return stone_points[np.sort(keep)], visible(ground, False)


def _sensors(centre, azimuth, views):
    """The cabin LiDAR 5 m away and 3.5 m up, then views from the machine's other positions
    around the stone (4 m away, 3 m up, spread evenly in azimuth)."""
    sensors = []
    for k in range(views):
        angle = azimuth + 2 * np.pi * k / views
        distance, height = (5.0, 3.5) if k == 0 else (4.0, 3.0)
        sensors.append(np.array([centre[0] + distance * np.cos(angle), centre[1] + distance * np.sin(angle), height]))
    return sensors


def _views(vertices_world, faces, sensors, rng, spacing_m=0.025):
    """The map of several partial views: points, ground points and normals (each view's normals
    oriented toward its own sensor), thinned to one point per spacing_m voxel."""
    from drystone.grasping.grasp import estimate_normals

    clouds, grounds, normals = [], [], []
    for sensor in sensors:
        points, ground = partial_view(vertices_world, faces, sensor, rng, spacing_m=spacing_m)
        if len(points) >= 3:
            clouds.append(points)
            normals.append(estimate_normals(points, viewpoint=sensor))
        grounds.append(ground)
    if not clouds:
        return np.zeros((0, 3)), np.vstack(grounds), np.zeros((0, 3))
    points, normals = np.vstack(clouds), np.vstack(normals)
    _, keep = np.unique(np.floor(points / spacing_m).astype(np.int64), axis=0, return_index=True)
    ground = np.vstack(grounds)
    _, keep_ground = np.unique(np.floor(ground / 0.04).astype(np.int64), axis=0, return_index=True)
    return points[keep], ground[keep_ground], normals[keep]


def _grasp_trials(body, vertices, faces, rng, sim_config, attempts, views, view_normals=False):
    from drystone.geometry.transforms import make_transform, transform_points
    from drystone.grasping.grasp import plan_segment_grasps
    from drystone.sim.grasp_sim import SimGripper, simulate_grasp

    heap = HEAP
    ground = _flat_ground()
    T_stone = _settle(body, rng, ground)
    result = {"first": False, "success": False, "failures": [], "plan_times": [], "no_plan": 0, "attempts": 0}
    for attempt in range(attempts):
        azimuth = rng.uniform(0, 2 * np.pi)
        sensors = _sensors(T_stone[:3, 3], azimuth, views)
        base = make_transform(None, [sensors[0][0], sensors[0][1], 0.0])
        points, ground_points, normals = _views(transform_points(T_stone, vertices), faces, sensors, rng)
        if len(points) < 20:
            result["no_plan"] += 1
            continue
        start = time.perf_counter()
        centroid = None
        if os.environ.get("GRASP_CENTROID") == "mean":  # A/B: the plain mean of the points
            centroid = np.append(points[:, :2].mean(axis=0), 0.5 * points[:, 2].max())
        known = {"normals_world": normals, "ground_z_m": 0.0} if view_normals else {}
        found = plan_segment_grasps(points, ground_points, rng=rng, centroid_world=centroid, **known,
                                    gripper=heap.gripper, arm=heap.arm, T_world_base=base, keep=1)
        result["plan_times"].append(time.perf_counter() - start)
        result["attempts"] += 1
        if not found.ok:
            result["no_plan"] += 1
            result["failures"].append("no_plan")
            continue
        grasp = found.best
        outcome = simulate_grasp(body.with_pose(T_stone), grasp.T_world_ee, grasp.opening_m, ground,
                                 gripper=SimGripper.from_config(heap.gripper), config=sim_config)
        if outcome.success:
            result["success"] = True
            result["first"] = attempt == 0
            return result
        result["failures"].append(outcome.failure)
        if os.environ.get("GRASP_DEBUG"):
            print(f"    {outcome.failure}: slip {outcome.slip_m:.3f} m {outcome.slip_deg:.1f} deg, closed "
                  f"{outcome.closed_width_m:.2f} m (planned {grasp.width_m:.2f}), terms "
                  f"{ {k: round(v, 2) for k, v in grasp.cost_terms.items()} }, z_ee {grasp.T_world_ee[:3, 2].round(2)}")
        # the stone lies where the failed grasp left it: settle it there before the next plan
        T_stone = _settle_at(body, outcome.T_world_stone_final, ground)
    return result


def _settle_at(body, T, ground):
    from drystone.geometry.transforms import transform_points
    from drystone.sim.physics import PhysicsConfig, PhysicsWorld

    T = T.copy()
    lowest = min(float(transform_points(T, part)[:, 2].min()) for part in body.convex_parts)
    T[2, 3] += 0.02 - lowest
    with PhysicsWorld.from_height_field(ground, [], config=PhysicsConfig(max_time_s=5.0)) as world:
        T = world.settle([body.with_pose(T)]).T_world_body_final[0]
    return _still(body, T, ground)


def _pick_and_place(args, rng, sim_config):
    from drystone.geometry.transforms import (
        make_transform,
        transform_points,
    )
    from drystone.grasping.pickplace import PickPlaceConfig, plan_pick_and_place
    from drystone.planning.scene import Scene
    from drystone.sim.grasp_sim import SimGripper, simulate_grasp
    from drystone.sim.physics import HeightField, RigidBody
    from drystone.sim.stones import generate_stone
    from drystone.stones.digitize import stone_from_mesh

    heap = HEAP
    print(f"pick and place: {args.pickplace} stones, target in a course gap, current pose 3 m away")
    needs, planned, planned_reoriented, executed, executed_ok, times = 0, 0, 0, 0, 0, []
    for i in range(args.pickplace):
        generated = generate_stone(rng, intermediate_axis_m=float(rng.uniform(0.4, 0.9)))
        stone = stone_from_mesh(generated.vertices, generated.faces, stone_id=f"pp{i}",
                                density_kg_m3=generated.density_kg_m3).stone
        parts = (trimesh_hull(stone.low_vertices),) if args.hulls else _cached_parts(stone.low_vertices, stone.low_faces, args.cache)
        body = RigidBody.from_stone(stone, np.eye(4), convex_parts=parts)
        flat = _flat_ground()
        # target: settled on flat ground at the origin from a random orientation, yawed so that its
        # longest horizontal extent lies along x, then two blocks 0.3 m high 5 cm from its ends
        T_target = _settle(body, rng, flat)
        world_vertices = transform_points(T_target, stone.low_vertices)
        cell = 0.05
        xs = np.arange(-4.5, 4.5 + 1e-9, cell)
        X, Y = np.meshgrid(xs, xs, indexing="ij")
        heights = np.zeros_like(X)
        x_low, x_high = world_vertices[:, 0].min() - 0.05, world_vertices[:, 0].max() + 0.05
        block = ((X < x_low) & (X > x_low - 1.0) | (X > x_high) & (X < x_high + 1.0)) & (np.abs(Y - T_target[1, 3]) < 1.0)
        heights[block] = 0.3
        scene = Scene.from_height_map(heights, origin_xy=(-4.5, -4.5), cell_m=cell)
        T_current = _settle(body, rng, flat, xy=(3.0, 0.0))
        base = make_transform(None, [1.5, -4.5, 0.0])
        start = time.perf_counter()
        plan = plan_pick_and_place(stone, T_current, T_target, [0.0, 0.0, 1.0], scene, rng=rng, heap=heap,
                                   config=PickPlaceConfig(), T_world_base=base,
                                   convex_parts=lambda _stone, parts=parts: parts)
        times.append(time.perf_counter() - start)
        reoriented = plan.needs_reorientation or (not plan.ok and plan.place_grasps > 0)
        needs += reoriented
        planned += plan.ok
        planned_reoriented += plan.ok and plan.needs_reorientation
        results = []
        if plan.ok:
            sim_ground = HeightField.from_mesh(scene.ground_vertices, scene.ground_faces, cell_m=0.15)
            lift = max(sim_config.lift_height_m, 0.2 + float(np.ptp(stone.vertices, axis=0).max()))
            for leg in plan.legs:
                outcome = simulate_grasp(body.with_pose(leg.T_world_pick), leg.pick.T_world_ee, leg.pick.opening_m,
                                         sim_ground, gripper=SimGripper.from_config(heap.gripper),
                                         config=replace(sim_config, lift_height_m=lift))
                executed += 1
                executed_ok += outcome.success
                results.append(outcome.failure or "ok")
        print(f"  stone {i} {generated.form:9s} {'reorient' if plan.needs_reorientation else 'direct  '} "
              f"{'planned' if plan.ok else 'NO PLAN: ' + plan.reason}  {times[-1]:5.1f} s  grasps: {results}",
              flush=True)
    print(f"needing a reorientation {needs}/{args.pickplace}; plans found {planned}/{args.pickplace} "
          f"({planned_reoriented} with a reorientation); executed grasps {executed_ok}/{executed} held; "
          f"planning time median {np.median(times):.1f} s")


if __name__ == "__main__":
    main()
