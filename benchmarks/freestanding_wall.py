"""Freestanding wall benchmark: the paper's wall built closed loop in simulation, in parts if need be.

    python benchmarks/freestanding_wall.py [--db freestanding.db] [--iterations 5] [--stones 300]
                                           [--workers 2] [--seeds 20000] [--top 5000] [--passes 2] [--core-seeds]

The paper's freestanding wall design (10 m x 1.7 m x 4 m, 3 deg rake on both faces;
`drystone/planning/walls/freestanding.toml`) built by `drystone.construction.loop` from generated
stones of the paper's size range (mean mass 997 +- 438 kg: intermediate axes 0.5-1.2 m), with the
planner at the paper's settings. It may run for hours: the twin database ``--db`` holds all
progress; each run does at most ``--iterations`` planner iterations and a later run with the same
``--db`` resumes the build (killing it is safe too). Once the build has finished (or with
``--report``; ``--iterations 0 --report`` for the report alone, the build left as it is) it
checks that every stone is at rest, probes the stones, runs the global checks and
writes the report, and prints the figures beside the paper's.

Paper (Results, freestanding wall): 109 stones, median positional error 0.108 m, mean pose error
(0.128 +- 0.088, 0.218 +- 0.172), void ratio 42.2 %, 17.4 min per placement. Goals: the full design
height reached with no stone out of equilibrium, void ratio below 42 %, compute time per placed
stone under 1 minute.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--db", default="freestanding.db", help="the twin database holding the build (resumed if running)")
    parser.add_argument("--iterations", type=int, default=5,
                        help="planner iterations in this run (0 with --report: only the report of the build as it stands)")
    parser.add_argument("--stones", type=int, default=300, help="generated stones on the site")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--seeds", type=int, default=20_000)
    parser.add_argument("--top", type=int, default=5_000)
    parser.add_argument("--passes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--core-seeds", action="store_true",
                        help="seed the hollows of the wall's core too (BuildConfig.core_seeds; a new build only)")
    parser.add_argument("--report", action="store_true", help="write the report now even if the build is not finished")
    parser.add_argument("--out", default="freestanding-report")
    args = parser.parse_args()

    from pathlib import Path

    from drystone.construction.assessment import assess_and_report
    from drystone.construction.loop import BuildConfig, build_wall, resume_build
    from drystone.planning.physics_check import ConvexPartsCache
    from drystone.planning.wall import example_design
    from drystone.twin.database import Inventory

    parts = ConvexPartsCache(Path(args.db).resolve().parent / ".drystone-cache" / "convex")
    start = time.perf_counter()

    def progress(what: str, figures: dict) -> None:
        if what in ("placed", "planned", "wall settled", "finished") or (what == "inventory" and "picking" in figures):
            shown = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in figures.items()}
            print(f"[{time.perf_counter() - start:7.0f} s] {what}: {shown}", flush=True)

    with Inventory(args.db) as database:
        builds = database.builds()
        if builds and builds[-1]["status"] == "running" and args.iterations == 0:
            outcome = None
            print(f"build {builds[-1]['id']} in {database.url} is running; --iterations 0: the report of it as it stands")
        elif builds and builds[-1]["status"] == "running":
            print(f"resuming build {builds[-1]['id']} in {database.url}")
            outcome = resume_build(database, int(builds[-1]["id"]), parts=parts, workers=args.workers, progress=progress,
                                   max_iterations=args.iterations)
        elif builds:
            outcome = None
            print(f"build {builds[-1]['id']} in {database.url} is {builds[-1]['status']}: {builds[-1]['reason']}")
        else:
            config = BuildConfig(site_stones=args.stones, stone_size_range_m=(0.5, 1.2), seed=args.seed, core_seeds=args.core_seeds,
                                 planner_seeds=args.seeds, planner_top=args.top, planner_passes=args.passes,
                                 max_iterations=args.iterations)
            outcome = build_wall(example_design("freestanding"), database=database, config=config, parts=parts,
                                 workers=args.workers, progress=progress)
        build = database.builds()[-1]
        if outcome is not None:
            print(f"this run: {outcome.status} ({outcome.reason}); {outcome.placed} stones in the wall")
        if build["status"] == "running" and not args.report:
            print(f"the build is still running: run again with --db {args.db} to continue")
            return
        paths = assess_and_report(database, int(build["id"]), args.out, parts=parts)
    report = json.loads(Path(paths["json"]).read_text())
    metrics, compute = report["metrics"], build["state"].get("compute_s", float("nan"))
    errors = metrics["errors"]["planned_vs_refined"]
    placed = max(metrics["stones_placed"], 1)
    rest = report["probing"]["rest_check"]
    rows = [
        ("stones placed", metrics["stones_placed"], 109),
        ("height reached, m (design 4.0)", round(metrics["height_reached_m"], 2), 4.0),
        ("stones not at rest at the end (of those in the wall)", f"{len(report['probing']['not_at_rest'])} of {rest['stones']}", 0),
        ("void ratio inside the design, %", round(100 * metrics["void_ratio_below_height"], 1), 42.2),
        ("median position error planned vs refined, m", round(errors["position_median_m"], 3), 0.108),
        ("mean pose error (m, sin)", (f"({errors['position_mean_m']:.3f} +- {errors['position_std_m']:.3f}, "
                                      f"{errors['orientation_mean']:.3f} +- {errors['orientation_std']:.3f})"),
         "(0.128 +- 0.088, 0.218 +- 0.172)"),
        ("stones taken out (fell / settled badly)", metrics["stones_removed"], "6 and ~25"),
        ("planner compute per placed stone, min (goal < 1)", round(metrics["compute_s_per_placed_stone"] / 60, 2),
         "~1.2 (4.8 min / ~4)"),
        ("planner compute per iteration, min", round(metrics["compute_s_per_iteration"] / 60, 2), "~4.8"),
        ("wall-clock per placed stone, min (the simulated site, scans and picks included)", round(compute / 60 / placed, 2), "-"),
    ]
    print(f"\n{'figure':48s} {'drystone':>34s} {'paper':>34s}")
    for name, ours, paper in rows:
        print(f"{name:48s} {ours!s:>34s} {paper!s:>34s}")
    print(f"\nreport: {paths['html']}")


if __name__ == "__main__":
    main()
