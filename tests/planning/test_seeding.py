import numpy as np
import pytest

from drystone.planning.courses import lay_course
from drystone.planning.rim import find_rim
from drystone.planning.scene import Scene
from drystone.planning.seeding import seed_candidates
from drystone.planning.wall import example_wall


@pytest.fixture(scope="module")
def wall():
    return example_wall("freestanding")


@pytest.fixture(scope="module")
def ground():
    return Scene.flat_ground((-3.0, -4.0), (13.0, 4.0))


def _check_seeds(wall, scene, stones):
    import igl

    rim = find_rim(wall, scene)
    seeds = seed_candidates(wall, rim, stones)
    assert len(seeds) >= 10_000
    # Every seed's edge frame, carried by the seed pose, coincides with its rim frame.
    T_stone_edge = np.stack([stones[s].edges.T_stone_edge[e, side]
                             for s, e, side in zip(seeds.stone_index, seeds.edge_index, seeds.edge_side)])
    np.testing.assert_allclose(seeds.T_world_stone @ T_stone_edge, rim.T_world_rim[seeds.rim_index], atol=1e-9)
    # Centroids inside M_b grown by 0.5 m.
    distance, _, _, _ = igl.signed_distance(seeds.T_world_stone[:, :3, 3], wall.volume_vertices, wall.volume_faces)
    assert distance.max() <= 0.5
    assert np.all(rim.is_seed[seeds.rim_index])
    assert np.all(seeds.depth_to_height >= 0.6)
    assert np.all(np.diff(seeds.descriptor_distance) >= 0)
    return rim, seeds


def test_seeds_on_the_empty_freestanding_wall(wall, ground, wall_inventory):
    _check_seeds(wall, ground, wall_inventory)


def test_seeds_with_a_first_course(wall, ground, wall_inventory):
    scene, used = lay_course(wall, ground, wall_inventory[:24])
    assert len(used) >= 10
    rim, _ = _check_seeds(wall, scene, wall_inventory)
    # The rim runs over the course (much of it on stones, above the ground), with joints.
    on_stones = rim.closest_object > 0
    assert on_stones.mean() > 0.4 and np.median(rim.points[on_stones, 2]) > 0.1
    seen = set(rim.closest_object[on_stones].tolist())
    assert len(seen) >= 0.75 * len(used)
    assert rim.is_joint.sum() >= len(seen)


def test_seeding_is_deterministic(wall, ground, wall_inventory):
    rim = find_rim(wall, ground)
    a = seed_candidates(wall, rim, wall_inventory[:10], seed=4)
    b = seed_candidates(wall, rim, wall_inventory[:10], seed=4)
    np.testing.assert_array_equal(a.T_world_stone, b.T_world_stone)
    np.testing.assert_array_equal(a.stone_index, b.stone_index)


def test_no_seeds_without_a_rim(wall, wall_inventory):
    rim = find_rim(wall, Scene.flat_ground((-3.0, -4.0), (13.0, 4.0), z_m=5.0))
    assert len(seed_candidates(wall, rim, wall_inventory[:5])) == 0


def test_seeds_spread_over_the_seed_frames(wall, ground, wall_inventory):
    """SeedingConfig.frame_correspondences and spread_over_frames: each frame's seeds come closest
    first, every frame's k-th seed before any frame's (k + 1)-th, and nearly every seed frame of
    the rim over a first course gets seeds (with the paper's pairing alone, far fewer do)."""
    from drystone.planning.seeding import SeedingConfig

    scene, _ = lay_course(wall, ground, wall_inventory[:24])
    rim = find_rim(wall, scene)
    config = SeedingConfig(max_seeds=3000, frame_correspondences=60, spread_over_frames=True)
    seeds = seed_candidates(wall, rim, wall_inventory, config=config)
    paper = seed_candidates(wall, rim, wall_inventory, config=SeedingConfig(max_seeds=3000))
    assert len(seeds) == 3000
    rank = np.zeros(len(seeds), dtype=np.int64)
    count: dict[int, int] = {}
    for i, frame in enumerate(seeds.rim_index.tolist()):
        rank[i] = count.get(frame, 0)
        count[frame] = rank[i] + 1
    assert np.all(np.diff(rank) >= 0)
    for frame in count:
        assert np.all(np.diff(seeds.descriptor_distance[seeds.rim_index == frame]) >= 0)
    assert len(count) >= 0.9 * rim.is_seed.sum() > len(np.unique(paper.rim_index))


def test_core_frames_seed_stones_into_the_core_behind_a_first_course(wall, ground, wall_inventory):
    """RimConfig.core_frames: the hollows behind a first course get seeds of their own, each pose
    carrying its edge frame onto its core frame, with the stone's centroid inside the wall."""
    import igl

    from drystone.planning.rim import RimConfig
    from drystone.planning.seeding import SeedingConfig

    scene, _ = lay_course(wall, ground, wall_inventory[:24])
    rim = find_rim(wall, scene, config=RimConfig(core_frames=True))
    assert len(rim.core_points) > 0
    config = SeedingConfig(max_seeds=3000, frame_correspondences=60, spread_over_frames=True)
    seeds = seed_candidates(wall, rim, wall_inventory, config=config)
    core = seeds.rim_index >= len(rim.points)
    assert core.sum() > 0 and (~core).sum() > 0
    T_stone_edge = np.stack([wall_inventory[s].edges.T_stone_edge[e, side]
                             for s, e, side in zip(seeds.stone_index, seeds.edge_index, seeds.edge_side)])
    np.testing.assert_allclose(seeds.T_world_stone @ T_stone_edge, rim.frames[seeds.rim_index], atol=1e-9)
    distance, _, _, _ = igl.signed_distance(seeds.T_world_stone[core, :3, 3], wall.volume_vertices, wall.volume_faces)
    assert distance.max() <= 0.0
    # The core's seeds lie deeper inside than the rim's: their centroids nearer the centre plane.
    assert np.median(np.abs(seeds.T_world_stone[core, 1, 3])) < np.median(np.abs(seeds.T_world_stone[~core, 1, 3]))
