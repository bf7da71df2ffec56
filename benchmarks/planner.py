"""Planner benchmark: one full planner iteration on a 15 m straight wall.

    python benchmarks/planner.py [--stones 40] [--course 24] [--workers 2] [--seeds 20000] [--top 5000]
                                 [--spread-seeds] [--top-per-stone] [--core-seeds] [--volume-exponent P]

A 15 m straight freestanding wall (the paper's section: 1.7 m mean thickness, 3 deg batter) with a
partially built first course of ``--course`` generated stones, and ``--stones`` other generated
stones in the inventory (fixed seeds). One iteration of `drystone.planning.planner.plan`:
seeding, TICR on every seed, the top n_top through physics (twice), the subset, the approach
directions (the subset stage includes the robustness check's releases and re-solves,
PlannerConfig.robustness; ``--releases 0`` turns it off). Prints wall-clock time per stage,
candidates at each stage and the placements.
The paper: about 4.8 min per iteration and about 4 placements per iteration on 15 m walls;
goals: under 2.5 min per iteration on 2 cores and at least 4 compatible placements.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stones", type=int, default=40, help="stones in the inventory")
    parser.add_argument("--course", type=int, default=24, help="stones of the partial first course")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--seeds", type=int, default=20_000)
    parser.add_argument("--top", type=int, default=5_000)
    parser.add_argument("--releases", type=int, default=None, help="robustness check releases (0: off; default: the config's)")
    parser.add_argument("--spread-seeds", action="store_true",
                        help="seed every socket of the rim (SeedingConfig.spread_over_frames, 60 frame correspondences; "
                             "the construction loop's default, BuildConfig.spread_seeds)")
    parser.add_argument("--top-per-stone", action="store_true",
                        help="n_top shared over the stones instead of the paper's one ranking (PlannerConfig.top_per_stone)")
    parser.add_argument("--core-seeds", action="store_true",
                        help="seed the hollows of the wall's core too (RimConfig.core_frames; BuildConfig.core_seeds)")
    parser.add_argument("--volume-exponent", type=float, default=None,
                        help="fitness size term q_volume = (V / V_max)^P (SubsetConfig.volume_exponent; 0: off)")
    args = parser.parse_args()

    from drystone.construction.inventory import digitize_generated
    from drystone.planning.courses import lay_course
    from drystone.planning.executor import LocalExecutor
    from drystone.planning.physics_check import ConvexPartsCache
    from drystone.planning.planner import REJECTIONS, PlannerConfig, plan
    from drystone.planning.rim import RimConfig
    from drystone.planning.scene import Scene
    from drystone.planning.seeding import SeedingConfig
    from drystone.planning.wall import WallDesign, wall_from_design
    from drystone.sim.stones import StoneGeneratorConfig, generate_stones

    start = time.perf_counter()
    generated = generate_stones(args.course + args.stones, seed=5, config=StoneGeneratorConfig(intermediate_axis_range_m=(0.4, 1.0)))
    stones = digitize_generated(generated, id_prefix="p", workers=args.workers)
    wall = wall_from_design(WallDesign(name="straight-15m", path_xy_m=((0.0, 0.0), (15.0, 0.0)), height_m=2.0,
                                       mean_thickness_m=1.7, rake_deg=(3.0, 3.0)))
    scene, used = lay_course(wall, Scene.flat_ground((-3.0, -4.0), (18.0, 4.0)), stones[: args.course])
    used_ids = {s.id for s in used}
    inventory = [s for s in stones[args.course:] if s.id not in used_ids]
    parts = ConvexPartsCache()
    for stone in list(inventory) + [p.stone for p in scene.placed]:
        parts(stone)
    print(f"setup {time.perf_counter() - start:.0f} s: a course of {len(scene.placed)} stones on a 15 m wall, "
          f"{len(inventory)} stones in the inventory, convex parts made (once per stone, not part of an iteration)")

    seeding = SeedingConfig(max_seeds=args.seeds, frame_correspondences=60 if args.spread_seeds else 0,
                            spread_over_frames=args.spread_seeds)
    config = PlannerConfig(seeding=seeding, rim=RimConfig(core_frames=args.core_seeds), top=args.top,
                           top_per_stone=args.top_per_stone)
    if args.volume_exponent is not None:
        config = dataclasses.replace(config, subset=dataclasses.replace(config.subset, volume_exponent=args.volume_exponent))
    if args.releases is not None:
        config = dataclasses.replace(config, robustness=dataclasses.replace(config.robustness, releases=args.releases))
    children, main_cpu = _cpu_s()
    start = time.perf_counter()
    result = plan(scene, wall, inventory, config=config, parts=parts, executor=LocalExecutor(args.workers))
    total = time.perf_counter() - start
    print(f"one planner iteration on {args.workers} workers: {total:.0f} s (paper ~290 s; goal < 150 s)")
    children_after, main_after = _cpu_s()
    # CPU seconds compare runs on a machine whose speed changes from hour to hour better than wall-clock.
    print(f"  CPU: workers {children_after - children:.0f} s, this process {main_after - main_cpu:.0f} s")
    for stage, seconds in result.timings_s.items():
        print(f"  {stage:26s} {seconds:7.1f} s")
    print("  candidates: " + ", ".join(f"{name} {value}" for name, value in result.counts.items()))
    print("  rejected:   " + ", ".join(f"{name} {int((result.rejection == k).sum())}" for k, name in enumerate(REJECTIONS) if k))
    print(f"  subset by {result.subset_method} (gap {100 * result.subset_gap:.2f} %); {len(result.placements)} placements "
          f"(paper ~4; goal >= 4):")
    by_id = {s.id: s for s in inventory}
    chosen = [by_id[p.stone_id].mass for p in result.placements]
    print(f"  stone volume placed {sum(m.volume_m3 for m in chosen):.2f} m^3; mean mass placed "
          f"{np.mean([m.mass_kg for m in chosen]) if chosen else float('nan'):.0f} kg, "
          f"of the inventory {np.mean([s.mass.mass_kg for s in inventory]):.0f} kg")
    for p in result.placements:
        x, y, z = p.T_world_stone[:3, 3]
        print(f"    {p.stone_id}  at ({x:5.2f}, {y:5.2f}, {z:4.2f}) m  fitness {p.fitness:.2f}  rmse {100 * p.rmse_m:.1f} cm  "
              f"approach ({p.n_place[0]:+.2f}, {p.n_place[1]:+.2f}, {p.n_place[2]:+.2f})")
    if not result.ok:
        print(f"  no placement: {result.reason}")


def _cpu_s() -> tuple[float, float]:
    """(CPU seconds of the finished worker processes, of this process) so far."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime, time.process_time()


if __name__ == "__main__":
    main()
