"""Physics benchmark: cost of one candidate drop onto a scene of generated boulders.

    python benchmarks/physics.py [--static 20] [--drops 200] [--shapes 5] [--hulls] [--cores 1] [--seed 7]

Builds a scene of ``--static`` generated boulders (I = 0.3-0.8 m) lying in a tight grid on flat
ground, their convex parts from `drystone.sim.convex.convex_parts` of each mesh decimated to
~1,500 faces (the planning resolution of a `Stone`; ``--hulls``: each stone's hull instead), then
drops ``--drops`` candidates (``--shapes`` other generated stones, random yaw, up to 10 degrees of
tilt, random position over the structure) released 1 cm above the highest point beneath them.
Prints the decomposition time per stone, the model compile time per candidate shape, the time per
drop (goal: registration plus physics of 5x10^3 candidates under 2 minutes on 2 cores, i.e. well
under 24 ms of physics per candidate per core), steps per second and the survival counts.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--static", type=int, default=20)
    parser.add_argument("--drops", type=int, default=200)
    parser.add_argument("--shapes", type=int, default=5)
    parser.add_argument("--hulls", action="store_true", help="use each stone's hull, not coacd parts")
    parser.add_argument("--max-hull-vertices", type=int, default=None)
    parser.add_argument("--timestep", type=float, default=None)
    parser.add_argument("--noslip-iterations", type=int, default=None, help="PhysicsConfig.noslip_iterations (default: its default)")
    parser.add_argument("--cores", type=int, default=1)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    cores = sorted(os.sched_getaffinity(0))[: args.cores]
    os.sched_setaffinity(0, cores)
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[variable] = str(args.cores)

    import fast_simplification
    import mujoco
    import trimesh

    from drystone.geometry.transforms import make_transform, rotation_about_axis, transform_points
    from drystone.sim.convex import convex_parts
    from drystone.sim.physics import HeightField, PhysicsConfig, PhysicsWorld, RigidBody
    from drystone.sim.stones import StoneGeneratorConfig, generate_stones

    print(f"physics benchmark: mujoco {mujoco.__version__}, {args.static} static stones, {args.drops} drops of "
          f"{args.shapes} shapes, {'hulls' if args.hulls else 'coacd parts'}, pinned to cores {cores}")
    generator = StoneGeneratorConfig(intermediate_axis_range_m=(0.3, 0.8))
    stones = generate_stones(args.static + args.shapes, seed=args.seed, config=generator)

    def to_body(index: int, generated) -> tuple[RigidBody, float, int]:
        """A RigidBody in the stone frame (the generator's frame: centroid at the origin)."""
        vertices, faces = fast_simplification.simplify(np.array(generated.vertices), np.array(generated.faces), target_count=1500)
        start = time.perf_counter()
        if args.hulls:
            parts = (trimesh.Trimesh(generated.vertices).convex_hull.vertices,)
        else:
            parts = convex_parts(vertices, faces, seed=0)
        seconds = time.perf_counter() - start
        mesh = generated.to_trimesh()
        mesh.density = generated.density_kg_m3
        body = RigidBody(name=f"g{index}", convex_parts=parts, mass_kg=float(mesh.mass),
                         inertia_kg_m2=np.asarray(mesh.moment_inertia), T_world_body=np.eye(4))
        return body, seconds, len(faces)

    bodies, decomposition_s = [], []
    for index, generated in enumerate(stones):
        body, seconds, faces = to_body(index, generated)
        bodies.append(body)
        decomposition_s.append(seconds)
        print(f"  stone {index:2d} {generated.form:9s} L {generated.target_axes_m[0]:.2f} m  {faces:5d} faces  "
              f"{len(body.convex_parts):2d} parts  {seconds:6.2f} s", flush=True)
    decomposition_s = np.array(decomposition_s)
    print(f"decomposition per stone: median {np.median(decomposition_s):.2f} s, mean {decomposition_s.mean():.2f} s, "
          f"max {decomposition_s.max():.2f} s")

    # The structure: static stones in a tight grid, each lying on its flat side on the ground.
    static, placed_vertices = [], []
    columns = int(np.ceil(np.sqrt(args.static)))
    spacing = 1.05 * max(s.target_axes_m[0] for s in stones[: args.static])
    for index, (generated, body) in enumerate(zip(stones[: args.static], bodies[: args.static])):
        row, column = divmod(index, columns)
        T = make_transform(t=[column * spacing, row * spacing, -generated.vertices[:, 2].min()])
        static.append(body.with_pose(T))
        placed_vertices.append(transform_points(T, generated.vertices))
    placed_vertices = np.vstack(placed_vertices)
    lower, upper = placed_vertices[:, :2].min(axis=0) - 1.0, placed_vertices[:, :2].max(axis=0) + 1.0
    cells = np.ceil((upper - lower) / 0.5).astype(int) + 1
    ground = HeightField(heights_m=np.zeros(tuple(cells)), origin_xy_m=tuple(lower), cell_m=0.5)

    config = PhysicsConfig(max_hull_vertices=args.max_hull_vertices,
                           **({"timestep_s": args.timestep} if args.timestep else {}),
                           **({"noslip_iterations": args.noslip_iterations} if args.noslip_iterations is not None else {}))
    rng = np.random.default_rng(args.seed)
    candidates = []
    shapes = list(zip(stones[args.static:], bodies[args.static:]))
    for _ in range(args.drops):
        generated, body = shapes[int(rng.integers(len(shapes)))]
        azimuth = rng.uniform(0, 2 * np.pi)
        tilt = rotation_about_axis([np.cos(azimuth), np.sin(azimuth), 0.0], np.radians(rng.uniform(0, 10)))
        R = tilt @ rotation_about_axis([0, 0, 1], rng.uniform(0, 2 * np.pi))
        xy = rng.uniform(placed_vertices[:, :2].min(axis=0), placed_vertices[:, :2].max(axis=0))
        rotated = generated.vertices @ R.T
        footprint = np.all(np.abs(placed_vertices[:, :2] - xy) <= np.abs(rotated[:, :2]).max(axis=0), axis=1)
        beneath = max(0.0, placed_vertices[footprint, 2].max()) if footprint.any() else 0.0
        candidates.append(body.with_pose(make_transform(R, [*xy, beneath - rotated[:, 2].min() + 0.01])))

    with PhysicsWorld.from_height_field(ground, static, config=config) as world:
        compile_s = []
        for _, body in shapes:  # compile one model per shape up front (cached), timed apart from the drops
            start = time.perf_counter()
            world.drop(body.with_pose(make_transform(t=[lower[0] - 5.0, lower[1] - 5.0, 5.0])))
            compile_s.append(time.perf_counter() - start)
        times, results = [], []
        for body in candidates:
            start = time.perf_counter()
            results.append(world.drop(body))
            times.append(time.perf_counter() - start)
        # Stable candidates, the expensive path (they run until rest): let each candidate come to
        # rest first (no early stop), then release it again at that rest pose.
        settled = []
        with PhysicsWorld.from_height_field(ground, static, config=replace(config, stop_when_moved=False)) as free:
            for body in candidates:
                final = free.drop(body)
                if final.reason == "rested":
                    settled.append(body.with_pose(final.T_world_body_final))
        stable_times, stable_results = [], []
        for body in settled:
            start = time.perf_counter()
            stable_results.append(world.drop(body))
            stable_times.append(time.perf_counter() - start)

    print(f"\nmodel compile + first drop per candidate shape: mean {np.mean(compile_s) * 1e3:.1f} ms "
          f"({sum(len(b.convex_parts) for b in static)} static parts)")
    report("random poses 1 cm above the structure", times, results, config)
    report("the same candidates released at their rest poses", stable_times, stable_results, config)


def report(title: str, times, results, config) -> None:
    times = np.array(times)
    steps = np.array([r.simulated_s for r in results]) / config.timestep_s
    reasons = {reason: sum(r.reason == reason for r in results) for reason in ("rested", "moved", "time_limit", "unstable")}
    print(f"\n{title}: {len(results)} drops")
    print(f"  time per drop: mean {times.mean() * 1e3:.2f} ms, median {np.median(times) * 1e3:.2f} ms, "
          f"p90 {np.percentile(times, 90) * 1e3:.2f} ms, max {times.max() * 1e3:.2f} ms")
    print(f"  steps per drop: mean {steps.mean():.0f} (timestep {config.timestep_s * 1e3:.1f} ms); "
          f"{steps.sum() / times.sum():,.0f} steps/s")
    print(f"  survived {sum(r.survived for r in results)} of {len(results)}; stopped because: {reasons}")
    print(f"  5,000 candidates at this rate: {5000 * times.mean():.1f} s on one core, {2500 * times.mean():.1f} s on two")


if __name__ == "__main__":
    main()
