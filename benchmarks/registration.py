"""Registration benchmark: physics survival of TICR- versus ICP-registered candidates, and the time
of one planner iteration's registration plus physics check.

    python benchmarks/registration.py [--seeds 10000] [--timing-seeds 20000] [--top 5000] [--workers 2]
                                      [--release-seeds 0] [--release-top 600] [--releases 4]

On a partially built freestanding wall (generated stones, fixed seed: a first course laid from
``--course`` of them, ``--stones`` others in the inventory) the rim and the seeds are computed once.
Then:

1. the paper's comparison: the same ``--seeds`` seeds are registered by TICR and by plain ICP and
   every result is dropped in the physics engine (paper: 24.6 % versus 15.0 % survive, 1.6x);
2. the planner's sequence on ``--timing-seeds`` seeds: TICR on all, sorted by foot-point RMSE, the
   top ``--top`` through physics, then the second pass (the paper ran the sequence twice per
   planner iteration; goal for one pass: under 2 min on 2 cores; the paper took ~4.8 min for its
   whole solver iteration);
3. with ``--release-seeds`` > 0 (off by default): the survivors of the planner's sequence on that
   many seeds (top ``--release-top``, one pass: ``drystone run``'s demo sizes) are each released
   ``--releases`` times under the demo's execution error (3 cm, 3 deg; vertical back-off, 3 s),
   and the share of releases that end 30 cm / 30 deg away (the loop's "fell" / "settled badly")
   is printed, with what the robustness check (PlannerConfig.robustness: 30 cm / 30 deg in any of
   the first 3 releases) would reject and the falls left in the held-out last release.

Prints candidates registered per second per core, where registration stopped and why, and the
survival rates. Run it on an otherwise idle machine: the timings use every worker given.
"""

from __future__ import annotations

import argparse
import collections
import os
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=10_000, help="seeds of the TICR/ICP survival comparison")
    parser.add_argument("--timing-seeds", type=int, default=20_000, help="seeds of the timed planner sequence (0: skip)")
    parser.add_argument("--top", type=int, default=5_000, help="n_top: registered candidates sent to physics")
    parser.add_argument("--stones", type=int, default=40, help="stones in the inventory (paper: 20 to 40)")
    parser.add_argument("--course", type=int, default=20, help="stones the first course is laid from")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--release-seeds", type=int, default=0, help="seeds of the release-error test (0: skip)")
    parser.add_argument("--release-top", type=int, default=600, help="n_top of the release-error test")
    parser.add_argument("--releases", type=int, default=4, help="releases per survivor in the release-error test")
    args = parser.parse_args()

    from drystone.construction.inventory import digitize_generated
    from drystone.planning.courses import lay_course
    from drystone.planning.physics_check import (
        ConvexPartsCache,
        RobustnessConfig,
        check_candidates,
        physics_world,
        register_and_check,
    )
    from drystone.planning.registration import STOP_REASONS, register_batch, search_space, stone_samples
    from drystone.planning.rim import find_rim
    from drystone.planning.scene import Scene
    from drystone.planning.seeding import SeedingConfig, seed_candidates
    from drystone.planning.wall import example_wall
    from drystone.sim.stones import StoneGeneratorConfig, generate_stones

    start = time.perf_counter()
    generated = generate_stones(args.course + args.stones, seed=3, config=StoneGeneratorConfig(intermediate_axis_range_m=(0.4, 1.0)))
    stones = digitize_generated(generated, id_prefix="w", workers=args.workers)
    wall = example_wall("freestanding")
    scene, used = lay_course(wall, Scene.flat_ground((-3.0, -4.0), (13.0, 4.0)), stones[: args.course])
    inventory = stones[args.course:]
    parts = ConvexPartsCache()
    for stone in stones:
        parts(stone)
    print(f"setup: {len(stones)} stones digitized and decomposed in {time.perf_counter() - start:.0f} s; "
          f"a course of {len(used)}, {len(inventory)} in the inventory; {args.workers} workers")

    start = time.perf_counter()
    rim = find_rim(wall, scene)
    seeds = seed_candidates(wall, rim, inventory, config=SeedingConfig(max_seeds=max(args.seeds, args.timing_seeds)))
    seeding = time.perf_counter() - start
    start = time.perf_counter()
    space = search_space(wall, scene)
    world = physics_world(scene, parts)
    samples = [stone_samples(s) for s in inventory]
    fields = time.perf_counter() - start
    print(f"rim and {len(seeds)} seeds in {seeding:.1f} s; search-space fields and physics world in {fields:.1f} s")

    count = min(args.seeds, len(seeds))
    survival = {}
    if count:
        print(f"\n1. survival of {count} seeds, every registered candidate dropped")
    for method in ("ticr", "icp") if count else ():
        start = time.perf_counter()
        result = register_batch(inventory, seeds.stone_index[:count], seeds.T_world_stone[:count], space, method=method,
                                samples=samples, workers=args.workers)
        registered = time.perf_counter() - start
        start = time.perf_counter()
        drops = check_candidates(world, inventory, seeds.stone_index[:count], result.T_world_stone, parts, workers=args.workers)
        simulated = time.perf_counter() - start
        survived = np.array([d.survived for d in drops])
        survival[method] = survived.mean()
        stops = collections.Counter(STOP_REASONS[k] for k in result.stop_reason)
        print(f"  {method.upper():4s}: survival {100 * survived.mean():5.1f} %  (of those penetrating < 1 cm: "
              f"{100 * survived[result.penetration_m < 0.01].mean() if (result.penetration_m < 0.01).any() else 0:.1f} %)")
        print(f"        registration {count / registered / args.workers:.0f} candidates/s/core ({registered:.1f} s), "
              f"mean {result.iterations.mean():.1f} iterations; stops: "
              + ", ".join(f"{name} {stops[name]}" for name in STOP_REASONS if stops[name]))
        print(f"        physics {simulated:.1f} s ({1000 * simulated * args.workers / count:.2f} ms/drop/core)")
        balanced = result.in_equilibrium
        turned = np.array([d.rotation_deg >= world.config.survive_rotation_deg for d in drops])
        if method == "ticr":  # why TICR results fail physics (ICP's "contacts" include its penetrations)
            print(f"        in equilibrium (Eq. 7) at the end: {100 * balanced.mean():.1f} %, of which "
                  f"{100 * survived[balanced].mean() if balanced.any() else 0:.1f} % survive; the others "
                  f"{100 * survived[~balanced].mean() if (~balanced).any() else 0:.1f} %; failures: "
                  f"{int((~survived & turned).sum())} turned past the threshold, {int((~survived & ~turned).sum())} moved only")
    if count:
        ratio = survival["ticr"] / survival["icp"] if survival["icp"] > 0 else float("inf")
        print(f"  ratio TICR/ICP {ratio:.2f} (paper 24.6 % / 15.0 % = 1.64; goals: ratio >= 1.6, TICR >= 25 %)")

    if args.timing_seeds:
        count = min(args.timing_seeds, len(seeds))
        print(f"\n2. the planner's sequence: {count} seeds, TICR, top {args.top} by RMSE through physics, twice")
        marks: dict[str, float] = {}
        start = time.perf_counter()

        def progress(stage: str, done: int, total: int) -> None:
            marks[stage] = time.perf_counter() - start

        checked = register_and_check(inventory, seeds.stone_index[:count], seeds.T_world_stone[:count], space, world, parts,
                                     top=args.top, passes=2, samples=samples, workers=args.workers, progress=progress)
        total = time.perf_counter() - start
        first = marks.get("physics 1", total)
        print(f"  pass 1: registration {marks.get('registration 1', 0):.0f} s, physics {first - marks.get('registration 1', 0):.0f} s, "
              f"together {first:.0f} s (goal < 120 s on 2 cores)")
        print(f"  pass 2: {int((checked.passes == 2).sum())} candidates again, {total - first:.0f} s; whole sequence {total:.0f} s")
        once = checked.survived & (checked.passes == 1)
        print(f"  survived: {int(once.sum())} after pass 1, {int(checked.survived.sum())} after pass 2 "
              f"({100 * checked.survived.mean():.1f} % of the top {len(checked)})")

    if args.release_seeds:
        _release_test(args, inventory, scene, seeds, space, world, parts, samples)


def _release_test(args, inventory, scene, seeds, space, world, parts, samples) -> None:
    """Part 3 (module docstring)."""
    from drystone.planning.physics_check import RobustnessConfig, check_candidates, register_and_check
    from drystone.planning.physics_check import physics_world as make_world
    from drystone.sim.execution import back_off, perturbed_pose
    from drystone.sim.physics import PhysicsConfig

    count, releases = min(args.release_seeds, len(seeds)), args.releases
    print(f"\n3. release error: {count} seeds, top {args.release_top} through physics, each survivor released {releases} times")
    checked = register_and_check(inventory, seeds.stone_index[:count], seeds.T_world_stone[:count], space, world, parts,
                                 top=args.release_top, passes=1, samples=samples, workers=args.workers)
    survivors = np.flatnonzero(checked.survived)
    error = RobustnessConfig().execution
    loose = make_world(scene, parts, config=PhysicsConfig(survive_translation_m=0.3, survive_rotation_deg=30.0, max_time_s=3.0))
    obstacles = [(p.stone.distance_field, p.T_world_stone) for p in scene.placed]
    rng = np.random.default_rng(7)
    index, poses = [], []
    for k in survivors:
        stone = inventory[int(checked.stone_index[k])]
        for _ in range(releases):
            T = perturbed_pose(checked.T_world_stone[k], rng=rng, config=error)
            T, _ = back_off(stone.low_vertices, T, np.array([0.0, 0.0, 1.0]), obstacles, lambda xy: np.zeros(len(xy)), config=error)
            index.append(int(checked.stone_index[k]))
            poses.append(T)
    start = time.perf_counter()
    drops = check_candidates(loose, inventory, np.array(index, dtype=np.int64), np.array(poses), parts, workers=args.workers)
    moved = np.array([d.translation_m for d in drops]).reshape(-1, releases)
    turned = np.array([d.rotation_deg for d in drops]).reshape(-1, releases)
    fell = (moved > 0.3) | (turned > 30.0)
    print(f"  {len(survivors)} survivors of {len(checked)}; releases that fell (30 cm / 30 deg): {100 * fell.mean():.1f} % "
          f"({time.perf_counter() - start:.0f} s)")
    if releases >= 2:
        shown = min(3, releases - 1)
        check = RobustnessConfig()
        fragile = ((moved[:, :shown] > check.fail_distance_m) | (turned[:, :shown] > check.fail_rotation_deg)).any(axis=1)
        print(f"  failing ({100 * check.fail_distance_m:.0f} cm / {check.fail_rotation_deg:.0f} deg) any of the first {shown}: {100 * fragile.mean():.1f} % of the survivors; falls in the "
              f"other releases: {100 * fell[~fragile, shown:].mean() if (~fragile).any() else 0:.1f} % of the others, "
              f"{100 * fell[fragile, shown:].mean() if fragile.any() else 0:.1f} % of those")


if __name__ == "__main__":
    main()
