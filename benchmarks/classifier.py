"""Placeability classifier benchmark: held-out accuracy, inference cost, and walls planned with and
without it.

    python benchmarks/classifier.py [--dataset DIR] [--model FILE] [--iterations 2] [--inventory 10]
                                    [--stone-seed 2024] [--skip-walls | --only-walls]

1. Accuracy, precision and recall on the held-out walls of a dataset made by
   `drystone.planning.training.generate_dataset` (their stones were never seen in training; the
   walls are the model's ``test_walls``). Paper: 87 % accuracy on its hand-labelled test set of
   unseen stones. The class balance and the "always the majority class" baseline are printed
   beside it, and for each labelling rule how many test candidates fail it and how many of those
   the classifier calls not placeable.
2. Milliseconds per candidate on one CPU thread: the three SDF channels and the network.
   Goal: a few ms (a 1.4M-parameter 3D U-Net took about 35 ms here).
3. Side by side: the same small wall (5 m, first course laid, a fresh inventory of generated
   stones) planned for ``--iterations`` planner iterations without and with the classifier, each
   iteration's placements added to the scene. Then every planned stone is released together in
   the physics engine (the first course fixed): how many stay within the physics check's
   thresholds (2 cm, 2 deg), how high the wall got, and how many placements pass the masonry rules
   of `drystone.planning.labels` (rules 1-3) when they were placed.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import numpy as np


def accuracy(args) -> None:
    from drystone.planning.classifier import load_classifier
    from drystone.planning.training import evaluate_predictions, read_dataset

    classifier = load_classifier(args.model)
    dataset = read_dataset(args.dataset)
    walls = classifier.metadata.get("test_walls")
    if walls is None:
        print("1. the model names no test walls; evaluating on every wall of the dataset")
        test = dataset
    else:
        test = dataset.subset(np.isin(dataset.groups, walls))
    trained_stones = set(dataset.subset(~np.isin(dataset.groups, walls or [])).stone_ids) if walls else set()
    unseen = not trained_stones & set(test.stone_ids)
    probabilities = classifier.predict(test.features)
    evaluation = evaluate_predictions(test.labels, probabilities)
    placeable = float(test.labels.mean())
    print(f"1. held-out walls {walls}: stones unseen in training: {unseen}; trained on "
          f"{classifier.metadata.get('train_candidates', '?')} candidates (validation walls "
          f"{classifier.metadata.get('validation_walls', '-')}, best epoch {classifier.metadata.get('best_epoch', '-')})")
    print(f"   classifier:        {evaluation.summary()}  (paper: 87 % accuracy)")
    print(f"   always majority:   accuracy {100 * max(placeable, 1 - placeable):.1f} % (placeable {100 * placeable:.1f} % "
          f"of {len(test)})")
    from drystone.planning.labels import RULES

    for r, rule in enumerate(RULES):
        failing = test.failed[:, r]
        if failing.any():
            caught = float((probabilities[failing] < 0.5).mean())
            print(f"   candidates failing '{rule}': {int(failing.sum())}, predicted not placeable: {100 * caught:.0f} %")


def inference_cost(args) -> None:
    import torch

    from drystone.construction.inventory import digitize_generated
    from drystone.planning.classifier import candidate_features, load_classifier
    from drystone.planning.registration import search_space
    from drystone.planning.scene import Scene
    from drystone.planning.wall import WallDesign, wall_from_design
    from drystone.sim.stones import StoneGeneratorConfig, generate_stones

    torch.set_num_threads(1)
    classifier = load_classifier(args.model)
    stones = digitize_generated(generate_stones(4, seed=91, config=StoneGeneratorConfig(intermediate_axis_range_m=(0.4, 0.9))),
                                id_prefix="cost", workers=1)
    wall = wall_from_design(WallDesign(name="cost", path_xy_m=((0.0, 0.0), (5.0, 0.0)), height_m=2.0, mean_thickness_m=1.5,
                                       rake_deg=(3.0, 3.0)))
    space = search_space(wall, Scene.flat_ground((-2.0, -3.0), (7.0, 3.0)))
    rng = np.random.default_rng(0)
    count = 256
    stone_index = rng.integers(0, len(stones), count)
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, 3] = np.column_stack([rng.uniform(0.5, 4.5, count), rng.uniform(-0.5, 0.5, count), rng.uniform(0.2, 1.0, count)])
    start = time.perf_counter()
    features = candidate_features(stones, stone_index, poses, space)
    featurise = (time.perf_counter() - start) / count
    classifier.predict(features[:64])
    start = time.perf_counter()
    classifier.predict(features)
    network = (time.perf_counter() - start) / count
    weights = sum(p.numel() for p in classifier.network.parameters())
    print(f"2. per candidate on 1 thread: features {1000 * featurise:.2f} ms + network {1000 * network:.2f} ms = "
          f"{1000 * (featurise + network):.2f} ms ({weights} weights; 3D U-Net of 1.4M: about 35 ms)")


def walls(args) -> None:
    from drystone.construction.inventory import digitize_generated
    from drystone.planning.classifier import load_classifier
    from drystone.planning.courses import lay_course
    from drystone.planning.executor import LocalExecutor
    from drystone.planning.labels import label_candidates
    from drystone.planning.physics_check import ConvexPartsCache, physics_world
    from drystone.planning.planner import PlannerConfig, plan
    from drystone.planning.scene import Scene
    from drystone.planning.seeding import SeedingConfig
    from drystone.planning.wall import WallDesign, wall_from_design
    from drystone.sim.physics import RigidBody
    from drystone.sim.stones import StoneGeneratorConfig, generate_stones

    generated = generate_stones(8 + args.inventory, seed=args.stone_seed, config=StoneGeneratorConfig(intermediate_axis_range_m=(0.35, 0.9)))
    stones = digitize_generated(generated, id_prefix="side", workers=1)
    wall = wall_from_design(WallDesign(name="side-by-side", path_xy_m=((0.0, 0.0), (5.0, 0.0)), height_m=2.0,
                                       mean_thickness_m=1.5, rake_deg=(3.0, 3.0)))
    course, _ = lay_course(wall, Scene.flat_ground((-2.0, -3.0), (7.0, 3.0)), stones[:8], gap_m=0.1)
    parts = ConvexPartsCache(args.parts)
    config = PlannerConfig(seeding=SeedingConfig(max_seeds=args.seeds), top=args.top, passes=1)
    print(f"3. a 5 m wall, course of {len(course.placed)}, inventory {args.inventory}, {args.iterations} iterations "
          f"({args.seeds} seeds, top {args.top}, 1 pass)")
    print(f"   {'':18s} {'placed':>6s} {'stable':>6s} {'rules ok':>8s} {'height m':>8s} {'time s':>6s}")
    arms = {"without": ("without classifier", None), "with": ("with classifier", "model")}
    for name, used in [arms[a] for a in (("without", "with") if args.arm == "both" else (args.arm,))]:
        used = load_classifier(args.model) if used else None
        start = time.perf_counter()
        scene, inventory, rules_ok = course, list(stones[8:]), 0
        for iteration in range(args.iterations):
            result = plan(scene, wall, inventory, config=replace(config, seed=iteration),
                          classifier=used, parts=parts, executor=LocalExecutor(1))
            by_id = {s.id: s for s in inventory}
            if result.placements:
                placed = [by_id[p.stone_id] for p in result.placements]
                poses = np.stack([p.T_world_stone for p in result.placements])
                verdict = label_candidates(wall, scene, placed, np.arange(len(placed)), poses)
                rules_ok += int(verdict.placeable.sum())
            for p in result.placements:
                scene = scene.with_stone(by_id[p.stone_id], p.T_world_stone)
            inventory = [s for s in inventory if s.id not in {p.stone_id for p in result.placements}]
        planned = scene.placed[len(course.placed):]
        stable, height = 0, 0.0
        if planned:
            world = physics_world(course, parts)
            bodies = [RigidBody.from_stone(p.stone, p.T_world_stone, convex_parts=parts(p.stone)) for p in planned]
            settled = world.settle(bodies)
            world.close()
            keep = (settled.translations_m <= 0.02) & (settled.rotations_deg <= 2.0)
            stable = int(keep.sum())
            height = max(float(p.low_vertices_world()[:, 2].max()) for p, k in zip(planned, keep) if k) if keep.any() else 0.0
        print(f"   {name:18s} {len(planned):6d} {stable:6d} {rules_ok:8d} {height:8.2f} {time.perf_counter() - start:6.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="/tmp/classifier-cache/dataset", help="dataset directory (generate_dataset)")
    parser.add_argument("--model", default=None, help="model file (default: the shipped model)")
    parser.add_argument("--parts", default="/tmp/classifier-cache/parts", help="convex parts cache directory")
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--stone-seed", type=int, default=2024, help="seed of part 3's generated stones")
    parser.add_argument("--inventory", type=int, default=10)
    parser.add_argument("--seeds", type=int, default=1500)
    parser.add_argument("--top", type=int, default=250)
    parser.add_argument("--arm", choices=("both", "without", "with"), default="both", help="which walls of part 3")
    parser.add_argument("--skip-walls", action="store_true", help="only parts 1 and 2")
    parser.add_argument("--only-walls", action="store_true", help="only part 3")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if args.only_walls:
        pass
    elif os.path.isdir(args.dataset):
        accuracy(args)
    else:
        print(f"1. no dataset at {args.dataset}: skipped (drystone classifier dataset makes one)")
    if not args.only_walls:
        inference_cost(args)
    if not args.skip_walls:
        walls(args)


if __name__ == "__main__":
    main()
