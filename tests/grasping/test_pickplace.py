"""Pick and place: a direct plan when the stone lies as in the wall, a reorientation when it
lies upside down; grasps valid at both ends; a blocked placement motion gives no plan."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.grasping.grasp import GraspConfig
from drystone.grasping.pickplace import PickPlaceConfig, placement_grasps, plan_pick_and_place
from drystone.planning.scene import Scene
from drystone.stones.digitize import stone_from_mesh

SIZE = (0.8, 0.55, 0.5)
BASE = make_transform(None, [-1.0, -4.0, 0.0])  # the excavator's slew axis
FAST = PickPlaceConfig(grasp=GraspConfig(sample_count=50), place_candidates=20, settle_orientations=4,
                       max_intermediates=2, max_reorientation_grasps=3)


@pytest.fixture(scope="module")
def box_stone():
    mesh = trimesh.creation.box(SIZE).subdivide().subdivide()
    return stone_from_mesh(mesh.vertices, mesh.faces, stone_id="box").stone


@pytest.fixture(scope="module")
def pit_scene():
    """Flat ground with a raised block around a pit 5 cm wider than the box on each side and
    0.4 m deep: the box stands in it with 0.1 m showing, so only grasps from above fit."""
    cell = 0.05
    xs = np.arange(-3.0, 3.0 + 1e-9, cell)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    heights = np.zeros_like(X)
    pit = (np.abs(X) <= 0.5 * SIZE[0] + 0.05) & (np.abs(Y) <= 0.5 * SIZE[1] + 0.05)
    heights[(np.abs(X) <= 1.0) & (np.abs(Y) <= 1.0) & ~pit] = 0.4
    return Scene.from_height_map(heights, origin_xy=(-3.0, -3.0), cell_m=cell)


TARGET = make_transform(None, [0.0, 0.0, 0.5 * SIZE[2]])


def test_a_stone_lying_as_in_the_wall_is_placed_directly(box_stone, pit_scene):
    current = make_transform(rotation_about_axis([0.0, 0.0, 1.0], 1.0), [2.0, 0.0, 0.5 * SIZE[2]])
    plan = plan_pick_and_place(box_stone, current, TARGET, [0.0, 0.0, 1.0], pit_scene, rng=np.random.default_rng(1),
                               config=FAST, T_world_base=BASE)
    assert plan.ok and not plan.needs_reorientation and len(plan.legs) == 1
    leg = plan.placement
    # one grasp in the stone frame, moved with the stone from one end to the other
    assert np.allclose(current @ leg.T_stone_ee, leg.pick.T_world_ee, atol=1e-9)
    assert np.allclose(TARGET @ leg.T_stone_ee, leg.place.T_world_ee, atol=1e-9)
    assert leg.place.T_world_ee[2, 2] > 0.9  # from above: nothing else fits in the pit


def test_a_stone_lying_upside_down_gets_a_reorientation_plan(box_stone, pit_scene):
    current = make_transform(rotation_about_axis([1.0, 0.0, 0.0], math.pi), [2.0, 0.0, 0.5 * SIZE[2]])
    plan = plan_pick_and_place(box_stone, current, TARGET, [0.0, 0.0, 1.0], pit_scene, rng=np.random.default_rng(2),
                               config=FAST, T_world_base=BASE)
    assert plan.ok, plan.reason
    assert plan.needs_reorientation and len(plan.legs) == 2
    turn = plan.reorientation
    # the turn is a half revolution about a horizontal wrist axis, and it brings the stone's
    # top (its +z in the wall) back up
    assert abs(turn.yaw_rad) == pytest.approx(math.pi, abs=math.radians(10))
    assert abs(turn.leg.pick.T_world_ee[2, 2]) < math.sin(math.radians(FAST.midplane_tolerance_deg)) + 1e-9
    up_in_stone = turn.T_world_intermediate[:3, :3].T @ [0.0, 0.0, 1.0]
    assert up_in_stone[2] > 0.99
    # the placement leg starts where the stone settled after the turn
    assert np.allclose(plan.placement.T_world_pick, turn.T_world_intermediate)


def test_a_placement_motion_into_a_wall_has_no_plan(box_stone, pit_scene):
    current = make_transform(None, [2.0, 0.0, 0.5 * SIZE[2]])
    sideways = [1.0, 0.0, 0.0]  # the stone would have to slide in through the pit's side
    plan = plan_pick_and_place(box_stone, current, TARGET, sideways, pit_scene, rng=np.random.default_rng(3),
                               config=FAST, T_world_base=BASE)
    assert not plan.ok and plan.place_grasps == 0 and "placement motion" in plan.reason


def test_the_target_end_alone_finds_grasps_from_above_into_the_pit_and_none_from_the_side(box_stone, pit_scene):
    """`placement_grasps`: what the planner asks before it returns a placement, whatever the pick."""
    grasps = placement_grasps(box_stone, TARGET, [0.0, 0.0, 1.0], pit_scene, rng=np.random.default_rng(4), config=FAST,
                              T_world_base=BASE)
    assert grasps and all(g.T_world_ee[2, 2] > 0.9 for g in grasps)  # from above: nothing else fits in the pit
    assert len(grasps) <= FAST.place_candidates
    assert placement_grasps(box_stone, TARGET, [1.0, 0.0, 0.0], pit_scene, rng=np.random.default_rng(4), config=FAST,
                            T_world_base=BASE) == []
    # whether there is one: the first found, one of the full search's (the same samples, in order)
    first = placement_grasps(box_stone, TARGET, [0.0, 0.0, 1.0], pit_scene, rng=np.random.default_rng(4), config=FAST,
                             T_world_base=BASE, first=True)
    assert len(first) == 1 and first[0].T_world_ee[2, 2] > 0.9
    assert placement_grasps(box_stone, TARGET, [1.0, 0.0, 0.0], pit_scene, rng=np.random.default_rng(4), config=FAST,
                            T_world_base=BASE, first=True) == []


def test_a_flat_slab_lying_upside_down_is_tipped_over_onto_its_other_side():
    # A side grasp on the yaw turn's mid-plane of a 12 cm slab reaches into the ground, so the
    # paper's turn finds nothing; a grasp from above tips it past its edge instead.
    size = (0.7, 0.45, 0.12)
    mesh = trimesh.creation.box(size).subdivide().subdivide()
    slab = stone_from_mesh(mesh.vertices, mesh.faces, stone_id="slab").stone
    flat = Scene.flat_ground((-3.0, -3.0), (4.0, 3.0), cell_m=0.25)
    R_wall = slab.T_source_stone[:3, :3].T  # the slab lying flat in the stone frame's terms
    target = make_transform(R_wall, [0.0, 0.0, 0.5 * size[2]])
    # straight ahead of the slew axis: the tip about a horizontal axis across the arm is a pitch
    current = make_transform(rotation_about_axis([1.0, 0.0, 0.0], math.pi) @ R_wall, [-1.0, -1.0, 0.5 * size[2]])
    plan = plan_pick_and_place(slab, current, target, [0.0, 0.0, 1.0], flat, rng=np.random.default_rng(4),
                               config=FAST, T_world_base=BASE)
    assert plan.ok, plan.reason
    turn = plan.reorientation
    assert turn is not None and turn.yaw_rad == 0.0 and abs(turn.tip_rad) == pytest.approx(math.radians(FAST.tip_angle_deg))
    assert turn.leg.pick.T_world_ee[2, 2] >= math.cos(math.radians(FAST.tip_from_above_deg))  # picked from above
    # it settled tipped (on its edge or its other side), and from there one grasp reaches the target
    up_before = current[:3, :3].T @ [0.0, 0.0, 1.0]
    up_after = turn.T_world_intermediate[:3, :3].T @ [0.0, 0.0, 1.0]
    assert up_before @ up_after < math.cos(math.radians(60))
    assert np.allclose(plan.placement.T_world_pick, turn.T_world_intermediate)
    assert np.allclose(target @ plan.placement.T_stone_ee, plan.placement.place.T_world_ee, atol=1e-9)


def test_a_target_a_few_centimetres_into_the_ground_still_has_a_placement(box_stone, pit_scene):
    # the registration's and the fields' errors leave planned poses slightly sunk into their
    # supports: the stone settles there; on the way in nothing is deeper than at the end
    sunk = TARGET.copy()
    sunk[2, 3] -= 0.03
    current = make_transform(rotation_about_axis([0.0, 0.0, 1.0], 1.0), [2.0, 0.0, 0.5 * SIZE[2]])
    plan = plan_pick_and_place(box_stone, current, sunk, [0.0, 0.0, 1.0], pit_scene, rng=np.random.default_rng(1),
                               config=FAST, T_world_base=BASE)
    assert plan.ok and plan.place_grasps > 0, plan.reason
