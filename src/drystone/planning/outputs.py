"""Files a person can look at after seeding and registration: the wall, the rim, its key frames,
sample seeds, and the registered candidates that passed the physics check."""

from __future__ import annotations

import json
from pathlib import Path
from collections.abc import Sequence

import numpy as np

from drystone.geometry.io import atomic_write_bytes
from drystone.geometry.transforms import transform_points
from drystone.planning.physics_check import CheckedCandidates
from drystone.planning.planner import REJECTIONS, PlanResult
from drystone.planning.rim import Rim
from drystone.planning.scene import Scene
from drystone.planning.seeding import Seeds
from drystone.planning.wall import WallTarget
from drystone.stones.record import Stone

COLOURS = {"rim": (90, 90, 90, 255), "seed": (40, 120, 220, 255), "key": (230, 60, 40, 255), "wall": (200, 200, 120, 60),
           "ground": (150, 130, 100, 255), "stone": (170, 170, 170, 255), "survivor": (60, 170, 80, 255)}


def write_wall(wall: WallTarget, out_dir: str | Path) -> dict:
    """Write M_b (PLY) and the centre surface (PLY); return a summary of the wall."""

    out = Path(out_dir)
    volume = wall.to_trimesh()
    atomic_write_bytes(out / "bounding_volume.ply", volume.export(file_type="ply"))
    atomic_write_bytes(out / "centre_surface.ply", wall.centre_trimesh().export(file_type="ply"))
    border = wall.bottom_border()
    summary = {
        "name": wall.name,
        "length_m": float(np.linalg.norm(np.diff(border[:, :2], axis=0), axis=1).sum()),
        "height_m": float(wall.volume_vertices[:, 2].max() - wall.foundation_z_m),
        "foundation_z_m": wall.foundation_z_m,
        "rake_deg": list(wall.rake_deg),
        "free_faces": list(wall.free_faces),
        "volume_m3": float(volume.volume),
        "watertight": bool(volume.is_watertight),
        "faces": int(len(wall.volume_faces)),
    }
    atomic_write_bytes(out / "wall.json", json.dumps(summary, indent=2).encode())
    return summary


def _wall_scene(wall: WallTarget, scene: Scene):
    """A trimesh scene of M_b (transparent), the ground and the placed stones, to add to."""
    import trimesh

    glb = trimesh.Scene()
    volume = wall.to_trimesh()
    volume.visual.face_colors = COLOURS["wall"]
    glb.add_geometry(volume, geom_name="bounding_volume")
    ground = trimesh.Trimesh(scene.ground_vertices, scene.ground_faces, process=False)
    ground.visual.face_colors = COLOURS["ground"]
    glb.add_geometry(ground, geom_name="ground")
    for index, placed in enumerate(scene.placed, start=1):
        mesh = trimesh.Trimesh(placed.low_vertices_world(), placed.stone.low_faces, process=False)
        mesh.visual.face_colors = COLOURS["stone"]
        glb.add_geometry(mesh, geom_name=f"placed_{index}_{placed.stone.id}")
    return glb


def write_seeding(
    out_dir: str | Path, wall: WallTarget, scene: Scene, rim: Rim, seeds: Seeds, stones: Sequence[Stone], *, sample: int = 20
) -> list[Path]:
    """Write seeds.npz (every seed; with the rim's frames and the core's, `Rim.core_points`),
    rim.ply (rim points coloured: grey, seed blue, key red; then the core's seed points, blue) and
    seeding.glb (the wall, the ground, placed stones, the rim and ``sample`` best seeded stones)."""
    import trimesh

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    import io

    buffer = io.BytesIO()
    np.savez_compressed(buffer, stone_ids=np.array(seeds.stone_ids), stone_index=seeds.stone_index, edge_index=seeds.edge_index,
                        edge_side=seeds.edge_side, rim_index=seeds.rim_index, T_world_stone=seeds.T_world_stone,
                        descriptor_distance=seeds.descriptor_distance, depth_to_height=seeds.depth_to_height,
                        rim_points=rim.points, T_world_rim=rim.T_world_rim, is_key=rim.is_key, is_seed=rim.is_seed,
                        core_points=rim.core_points, T_world_core=rim.T_world_core)
    paths = [atomic_write_bytes(out / "seeds.npz", buffer.getvalue())]
    colours = np.tile(COLOURS["rim"], (len(rim.points), 1))
    colours[rim.is_seed] = COLOURS["seed"]
    colours[rim.is_key] = COLOURS["key"]
    colours = np.vstack([colours, np.tile(COLOURS["seed"], (len(rim.core_points), 1))])
    cloud = trimesh.PointCloud(np.vstack([rim.points, rim.core_points]), colors=colours)
    paths.append(atomic_write_bytes(out / "rim.ply", cloud.export(file_type="ply")))

    glb = _wall_scene(wall, scene)
    if len(rim.points):
        glb.add_geometry(trimesh.load_path(np.vstack([rim.points, rim.points[:1]])), geom_name="rim_path")
        for k in np.flatnonzero(rim.is_key):
            marker = trimesh.creation.axis(origin_size=0.03, axis_length=0.25, transform=rim.T_world_rim[k])
            glb.add_geometry(marker, geom_name=f"key_frame_{k}")
    for rank in range(min(sample, len(seeds))):
        stone = stones[int(seeds.stone_index[rank])]
        mesh = trimesh.Trimesh(transform_points(seeds.T_world_stone[rank], stone.low_vertices), stone.low_faces, process=False)
        mesh.visual.face_colors = COLOURS["seed"]
        glb.add_geometry(mesh, geom_name=f"seed_{rank}_{stone.id}")
    paths.append(atomic_write_bytes(out / "seeding.glb", glb.export(file_type="glb")))
    return paths


def write_candidates(out_dir: str | Path, wall: WallTarget, scene: Scene, checked: CheckedCandidates, stones: Sequence[Stone],
                     *, sample: int = 20) -> list[Path]:
    """Write candidates.npz (every physics-checked candidate: stone id, registered pose, RMSE,
    survived, pass, displacement in physics) and candidates.glb (the wall, the scene and the
    ``sample`` best-RMSE survivors, green)."""
    import io

    import trimesh

    out = Path(out_dir)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, stone_ids=np.array([stones[int(i)].id for i in checked.stone_index]),
                        seed_index=checked.seed_index, T_world_stone=checked.T_world_stone, rmse_m=checked.rmse_m,
                        survived=checked.survived, passes=checked.passes,
                        translation_m=np.array([d.translation_m for d in checked.drops]),
                        rotation_deg=np.array([d.rotation_deg for d in checked.drops]))
    paths = [atomic_write_bytes(out / "candidates.npz", buffer.getvalue())]
    glb = _wall_scene(wall, scene)
    survivors = np.flatnonzero(checked.survived)
    for rank, k in enumerate(survivors[np.argsort(checked.rmse_m[survivors], kind="stable")][:sample]):
        stone = stones[int(checked.stone_index[k])]
        mesh = trimesh.Trimesh(transform_points(checked.T_world_stone[k], stone.low_vertices), stone.low_faces, process=False)
        mesh.visual.face_colors = COLOURS["survivor"]
        glb.add_geometry(mesh, geom_name=f"candidate_{rank}_{stone.id}")
    paths.append(atomic_write_bytes(out / "candidates.glb", glb.export(file_type="glb")))
    return paths


def write_plan(out_dir: str | Path, wall: WallTarget, scene: Scene, result: PlanResult, stones: Sequence[Stone]) -> list[Path]:
    """Write placements.json (for a robot controller: each placement's stone id, pose as a 4x4
    matrix and as position + quaternion, fitness and approach direction, with the stage timings
    and counts) and plan.glb (the wall, the scene, the placements and a 1 m arrow along each
    approach direction)."""
    import trimesh

    out = Path(out_dir)
    record = {"ok": result.ok, "reason": result.reason, "placements": [p.to_dict() for p in result.placements],
              "timings_s": result.timings_s, "counts": result.counts, "subset": {"method": result.subset_method,
                                                                                "gap": result.subset_gap},
              "rejections": {name: int((result.rejection == k).sum()) for k, name in enumerate(REJECTIONS)}}
    paths = [atomic_write_bytes(out / "placements.json", json.dumps(record, indent=2).encode())]
    glb = _wall_scene(wall, scene)
    by_id = {s.id: s for s in stones}
    for rank, placement in enumerate(result.placements):
        stone = by_id[placement.stone_id]
        mesh = trimesh.Trimesh(transform_points(placement.T_world_stone, stone.low_vertices), stone.low_faces, process=False)
        mesh.visual.face_colors = COLOURS["survivor"]
        glb.add_geometry(mesh, geom_name=f"placement_{rank}_{stone.id}")
        if np.all(np.isfinite(placement.n_place)):
            start = placement.T_world_stone[:3, 3]
            glb.add_geometry(trimesh.load_path(np.array([start, start + placement.n_place])), geom_name=f"approach_{rank}")
    paths.append(atomic_write_bytes(out / "plan.glb", glb.export(file_type="glb")))
    return paths
