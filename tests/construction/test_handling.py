"""Grasping in the loop: a site stone is picked from its map segment; a wrong belief of where a
stored stone lies makes its grasps fail, each failure is counted and planned afresh; a stone the
site map does not find is left on the site and logged."""

import numpy as np
import pytest

from drystone.construction.finding import true_segment_finder
from drystone.construction.handling import (
    HandlingConfig,
    pick_for_placement,
    pick_from_site,
    placement_graspable,
)
from drystone.construction.site import site_batch, store_stones
from drystone.geometry.transforms import make_transform, rotation_about_axis, transform_points
from drystone.planning.scene import PlacedStone, Scene
from drystone.planning.wall import example_wall
from drystone.sim.physics import HeightField, PhysicsWorld, RigidBody
from drystone.sim.stones import StoneGeneratorConfig


@pytest.fixture(scope="module")
def flat():
    scene = Scene.flat_ground((-3.0, -3.0), (3.0, 3.0), cell_m=0.25)
    return scene, HeightField.from_mesh(scene.ground_vertices, scene.ground_faces)


def _resting(world: PhysicsWorld, stone, parts, xy) -> np.ndarray:
    lowest = float(stone.low_vertices[:, 2].min())
    return world.drop(RigidBody.from_stone(stone, make_transform(None, [xy[0], xy[1], 0.02 - lowest]),
                                           convex_parts=parts)).T_world_body_final


def test_a_site_stone_is_picked_from_its_map_segment(flat, make_stone):
    scene, ground = flat
    stone = make_stone("site", extents_m=(0.6, 0.4, 0.3))
    parts = (stone.low_vertices,)
    with PhysicsWorld(scene.ground_vertices, scene.ground_faces) as world:
        T = _resting(world, stone, parts, (0.5, 0.0))
    meshes = [(scene.ground_vertices, scene.ground_faces), (transform_points(T, stone.vertices), stone.faces)]
    found = true_segment_finder()(meshes, 1, np.random.default_rng(0))
    # the segment is the stone's own surface: every point within the box (plus noise)
    local = transform_points(np.linalg.inv(T), found.segment_world)
    assert np.all(np.abs(local) <= np.array([0.3, 0.2, 0.15]) + 0.05)
    result = pick_from_site(found.segment_world, found.obstacles_world, RigidBody.from_stone(stone, T, convex_parts=parts),
                            ground, rng=np.random.default_rng(1))
    assert result.ok and result.plans >= 1 and result.failed_grasps == result.plans - 1


def test_grasps_planned_on_a_wrong_belief_fail_and_are_counted(flat, make_stone):
    scene, ground = flat
    stone = make_stone("stored", extents_m=(0.5, 0.35, 0.25))
    parts = (stone.low_vertices,)
    with PhysicsWorld(scene.ground_vertices, scene.ground_faces) as world:
        T_target = _resting(world, stone, parts, (-1.0, 0.0))
        T_true = _resting(world, stone, parts, (1.5, 0.0))
    common = dict(T_world_true=T_true, T_world_target=T_target, n_place=np.array([0.0, 0.0, 1.0]), scene=scene,
                  ground=ground, convex_parts=lambda _stone: parts, config=HandlingConfig(attempts=2))
    right = pick_for_placement(stone, T_world_believed=T_true, rng=np.random.default_rng(2), **common)
    assert right.ok and right.failed_grasps == 0
    # believed 0.6 m off to the side: the jaws close on nothing (or hit the stone)
    wrong = T_true.copy()
    wrong[1, 3] += 0.6
    missed = pick_for_placement(stone, T_world_believed=wrong, rng=np.random.default_rng(2), **common)
    assert not missed.ok and missed.failed_grasps == 2 and len(missed.failures) == 2
    assert missed.reason == "2 grasps failed in 2 plans"


def test_a_placement_is_graspable_from_above_and_not_through_its_neighbour(flat, make_stone):
    """`placement_graspable` (what the planner asks of the loop's placements): a stone set beside a
    placed block can be lowered in from above; arriving sideways through the block it cannot, and
    then `pick_for_placement` finds no plan for the same reason, wherever the stone lies."""
    scene, ground = flat
    stone = make_stone("stored", extents_m=(0.5, 0.35, 0.25))
    block = make_stone("block", extents_m=(1.2, 0.8, 0.6))
    parts = (stone.low_vertices,)
    with PhysicsWorld(scene.ground_vertices, scene.ground_faces) as world:
        T_target = _resting(world, stone, parts, (0.0, 0.0))
        T_stored = _resting(world, stone, parts, (1.5, 1.5))
    beside = Scene(ground_vertices=scene.ground_vertices, ground_faces=scene.ground_faces,
                   placed=(PlacedStone(stone=block, T_world_stone=make_transform(rotation_about_axis([0.0, 0.0, 1.0], np.pi / 2),
                                                                           [0.7, 0.0, 0.3])),))
    up, through_block = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    assert placement_graspable(stone, T_target, up, beside, rng=np.random.default_rng(3))
    assert not placement_graspable(stone, T_target, through_block, beside, rng=np.random.default_rng(3))
    blocked = pick_for_placement(stone, T_world_believed=T_stored, T_world_true=T_stored, T_world_target=T_target,
                                 n_place=through_block, scene=beside, ground=ground, convex_parts=lambda _stone: parts,
                                 rng=np.random.default_rng(3))
    assert not blocked.ok and "no collision-free, force-closed, reachable grasp at the target" in blocked.reason


def test_a_stone_the_map_does_not_find_stays_on_the_site():
    wall = example_wall("demo")
    scene = Scene.flat_ground((-4.0, -8.0), (8.0, 4.0), cell_m=0.5)
    ground = HeightField.from_mesh(scene.ground_vertices, scene.ground_faces)
    config = StoneGeneratorConfig(intermediate_axis_range_m=(0.35, 0.4), grid_nodes_longest_axis=24, target_faces=600)
    (site_stone,) = site_batch(0, seed=1, config=config)[:1]
    given_up = []
    stored = store_stones([(0, "s-000", site_stone)], wall=wall, ground=ground,
                          ground_mesh=(scene.ground_vertices, scene.ground_faces), seed=1, workers=1,
                          simulated_scan=False, handling=HandlingConfig(), finder=lambda meshes, target, rng: None,
                          on_not_picked=lambda index, detail: given_up.append((index, detail)))
    assert stored == [] and given_up == [(0, {"reason": "not found on the site"})]
