"""Truths of grasp sampling: boxes are held across opposite faces, never across an edge pair;
no grasp reaches into the ground; force closure of point contacts; partial-view estimates; the
gravity torque the jaws must resist through the scan; the friction two jaw contacts need to hold
a stone (squeeze along a tilted contact, weight, twist); jaws on a slope at different heights are
not antipodal; a heavy bar held off its centroid cannot be held; grasps centred on the centroid;
the ground hidden behind a stone is not planned into; a boulder whose upper faces slope past the
friction cone is held from above only by jaws that reach below them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from drystone.errors import InputError
from drystone.geometry.sampling import sample_surface
from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.grasping.grasp import (
    GraspConfig,
    GraspTarget,
    descend,
    estimate_centroid,
    estimate_normals,
    evaluate_grasp,
    force_closure,
    grasp_distance,
    grip_utilisation,
    hidden_ground,
    hold_torque_nm,
    plan_segment_grasps,
    sample_grasps,
    scan_gravity_ee,
    segment_ground_z,
)
from drystone.grasping.gripper import GripperConfig, gripper_boxes

SIZE = np.array([0.8, 0.5, 0.4])  # a box lying on flat ground at z = 0
MU = GripperConfig().friction_coefficient
SHORT_JAWS = GripperConfig(jaw_height_m=0.4)
"""Jaws as tall as the box: the tests that put the palm 3 cm above a 0.4 m top (the jaws then end
3 cm above the ground) are drawn for them; the packaged jaws are longer and would reach into it."""


def box_target(rng, *, ground=True) -> GraspTarget:
    mesh = trimesh.creation.box(SIZE)
    mesh.apply_translation([0.0, 0.0, 0.5 * SIZE[2]])
    points, normals, _ = sample_surface(mesh.vertices, mesh.faces, 3000, rng=rng)
    xs = np.arange(-1.5, 1.5, 0.04)
    grid = np.stack(np.meshgrid(xs, xs, indexing="ij"), axis=-1).reshape(-1, 2)
    obstacles = np.column_stack([grid, np.zeros(len(grid))]) if ground else np.zeros((0, 3))
    return GraspTarget(points_world=points, normals_world=normals, centroid_world=[0.0, 0.0, 0.5 * SIZE[2]],
                       obstacles_world=obstacles)


@pytest.fixture(scope="module")
def box_grasps():
    rng = np.random.default_rng(3)
    target = box_target(rng)
    return target, sample_grasps(target, rng=rng, config=GraspConfig(sample_count=60))


def test_a_box_is_grasped_across_opposite_faces(box_grasps):
    target, found = box_grasps
    assert found.ok and len(found.grasps) >= 5
    cone = math.cos(math.atan(MU))
    for grasp in found.grasps:
        closing = grasp.T_world_ee[:3, 1]
        face_axis = int(np.argmax(np.abs(closing)))
        assert abs(closing[face_axis]) >= cone  # the jaws push within the friction cone of a face normal
        # every contact lies on one of the two faces normal to that axis, one face per jaw
        coordinate = grasp.contacts_world[:, face_axis] - target.centroid_world[face_axis]
        assert np.allclose(np.abs(coordinate), 0.5 * SIZE[face_axis], atol=1e-6)
        assert set(np.sign(coordinate[grasp.contact_jaw == 0])) != set(np.sign(coordinate[grasp.contact_jaw == 1]))
        assert grasp.width_m == pytest.approx(SIZE[face_axis], abs=0.01)
    costs = [grasp.cost for grasp in found.grasps]
    assert costs == sorted(costs)


def test_sampling_stops_at_the_first_grasp_accepted():
    """``accept``: the same hypotheses in the same order, stopping at the first valid grasp it
    accepts; accepting none evaluates them all and returns none."""
    target = box_target(np.random.default_rng(3))
    config = GraspConfig(sample_count=60)
    every = sample_grasps(target, rng=np.random.default_rng(5), config=config)
    seen = []
    across_y = sample_grasps(target, rng=np.random.default_rng(5), config=config,
                             accept=lambda grasp: seen.append(grasp) or abs(grasp.T_world_ee[1, 1]) > 0.9)
    assert len(across_y.grasps) == 1 and abs(across_y.grasps[0].T_world_ee[1, 1]) > 0.9
    assert across_y.hypotheses < every.hypotheses and all(abs(g.T_world_ee[1, 1]) <= 0.9 for g in seen[:-1])
    assert any(np.array_equal(across_y.grasps[0].T_world_ee, g.T_world_ee) for g in every.grasps)
    none = sample_grasps(target, rng=np.random.default_rng(5), config=config, accept=lambda grasp: False)
    assert none.grasps == () and none.hypotheses == every.hypotheses


def test_the_best_box_grasp_comes_from_above_near_the_centroid(box_grasps):
    _, found = box_grasps
    best = found.best
    assert best.T_world_ee[2, 2] > 0.95
    half_size = 0.5 * SIZE.max()
    assert best.cost_terms["centring"] * half_size < 0.15  # closing line within 15 cm of the centroid


def test_no_sampled_grasp_reaches_into_the_ground(box_grasps):
    _, found = box_grasps
    margin = GraspConfig().collision_margin_m
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    for grasp in found.grasps:
        centres, half = gripper_boxes(GripperConfig(), grasp.opening_m)
        for centre, h in zip(centres, half):
            corners = (centre + signs * h) @ grasp.T_world_ee[:3, :3].T + grasp.T_world_ee[:3, 3]
            assert corners[:, 2].min() >= margin - 1e-6


def test_a_pinch_across_an_edge_pair_fails_force_closure(rng):
    target = box_target(rng)
    # jaws closing along the diagonal of the box's footprint touch two opposite vertical edges,
    # whose faces are 58 deg off the closing line: outside a friction cone of atan(0.6) = 31 deg
    diagonal = math.atan2(SIZE[1], SIZE[0])
    R = rotation_about_axis([0.0, 0.0, 1.0], diagonal - math.pi / 2)  # EE y along the diagonal
    T = make_transform(R, [0.0, 0.0, SIZE[2] - 0.5 * SHORT_JAWS.jaw_height_m + 0.03])
    check = evaluate_grasp(T, 1.2, target, gripper=SHORT_JAWS)
    assert not check.ok and check.reason == "not_antipodal"
    # the same gripper turned to close across the long faces holds
    across = evaluate_grasp(make_transform(rotation_about_axis([0.0, 0.0, 1.0], math.pi / 2), T[:3, 3]), 1.2, target,
                            gripper=SHORT_JAWS)
    assert across.ok and across.grasp.width_m == pytest.approx(SIZE[0], abs=0.01)


def test_a_grasp_that_collides_with_the_ground_is_rejected(rng):
    target = box_target(rng)
    gripper = GripperConfig()
    # across the short width from above, jaw tips level with the ground: within the margin
    T = make_transform(None, [0.0, 0.0, 0.5 * gripper.jaw_height_m + 0.005])
    assert evaluate_grasp(T, 0.7, target).reason == "collision"
    # the same grasp 5 cm higher is clear of the ground and valid
    T[2, 3] += 0.05
    assert evaluate_grasp(T, 0.7, target).ok
    # without the ground nothing is in the way
    assert evaluate_grasp(make_transform(None, [0.0, 0.0, 0.205]), 0.7, box_target(rng, ground=False)).ok


def test_two_point_contacts_cannot_resist_a_twist_about_their_line_but_patches_can():
    centroid = np.zeros(3)
    points = np.array([[0.0, -0.25, 0.0], [0.0, 0.25, 0.0]])
    normals = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    assert force_closure(points, normals, centroid, friction_coefficient=MU) == 0.0
    square = np.array([[x, 0.0, z] for x in (-0.1, 0.1) for z in (-0.1, 0.1)])
    patches = np.vstack([square + [0.0, -0.25, 0.0], square + [0.0, 0.25, 0.0]])
    patch_normals = np.repeat(normals, 4, axis=0)
    assert force_closure(patches, patch_normals, centroid, friction_coefficient=MU) > 0.0
    # without friction, parallel jaws cannot hold anything against a sideways push
    assert force_closure(patches, patch_normals, centroid, friction_coefficient=0.0) == 0.0


def test_the_descent_stops_with_the_palm_one_margin_above_a_flat_top():
    gripper = GripperConfig()
    xs = np.linspace(-1.0, 1.0, 41)
    plane = np.column_stack([np.repeat(xs, 41), np.tile(xs, 41), np.zeros(41 * 41)])
    # the jaws (open 0.6) land on the plane first: EE origin half a jaw height plus the margin above it
    assert descend(plane, gripper, 0.6, margin_m=0.02) == pytest.approx(0.5 * gripper.jaw_height_m + 0.02, abs=1e-6)
    # a 0.3 m wide strip fits between the jaws: the palm lands on it
    strip = plane[np.abs(plane[:, 1]) <= 0.15]
    assert descend(strip, gripper, 0.6, margin_m=0.02) == pytest.approx(-0.5 * gripper.jaw_height_m + 0.02, abs=1e-6)


def test_partial_view_centroid_and_normals(rng):
    radius = 0.5
    direction = rng.normal(size=(4000, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    top = direction[direction[:, 2] > 0]  # the upper half of a sphere resting on z = 0
    points = radius * top + [1.0, 2.0, radius]
    centroid = estimate_centroid(points, ground_z_m=0.0)
    assert centroid == pytest.approx([1.0, 2.0, radius], abs=0.02)
    normals = estimate_normals(points, viewpoint=[1.0, 2.0, 10.0])
    assert np.median(np.einsum("ij,ij->i", normals, top)) > 0.99  # outward, like the sphere's own


def test_a_stone_seen_from_both_sides_gets_outward_normals_on_both(rng):
    # the site map sees a stone from sensors on either side: no single viewpoint saw every point
    radius = 0.4
    direction = rng.normal(size=(4000, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    seen = direction[direction[:, 2] > -0.2]
    points = radius * seen + [0.0, 0.0, radius]
    inside = estimate_centroid(points, ground_z_m=0.0)
    outward = np.einsum("ij,ij->i", estimate_normals(points, interior=inside), seen)
    assert np.mean(outward > 0.9) > 0.97
    # one of the sensors as the viewpoint flips the far side's normals inward
    toward_one = np.einsum("ij,ij->i", estimate_normals(points, viewpoint=[0.0, -3.0, 2.0]), seen)
    assert np.mean(toward_one < -0.9) > 0.2
    with pytest.raises(InputError, match="not both"):
        estimate_normals(points, viewpoint=[0.0, -3.0, 2.0], interior=inside)


def test_the_ground_under_a_segment_is_its_median_height_not_its_noisiest_point(rng):
    ground = np.column_stack([rng.uniform(-1.0, 1.0, (3000, 2)), rng.normal(0.0, 0.01, 3000)])
    neighbour = np.column_stack([rng.uniform(0.5, 0.9, (500, 2)), rng.uniform(0.0, 0.4, 500)])  # a stone beside it
    stone = np.column_stack([rng.uniform(-0.2, 0.2, (800, 2)), rng.uniform(0.005, 0.3, 800)])
    obstacles = np.vstack([ground, neighbour])
    assert segment_ground_z(stone, obstacles) == pytest.approx(0.0, abs=0.003)
    assert obstacles[:, 2].min() < -0.025  # what the lowest point would have said


def test_grasp_distance_counts_the_half_turn_as_the_same_grasp():
    T = make_transform(None, [0.1, 0.0, 0.3])
    turned = T.copy()
    turned[:3, :3] = rotation_about_axis([0.0, 0.0, 1.0], math.pi)
    assert grasp_distance(T, turned) == pytest.approx(0.0, abs=1e-9)
    quarter = T.copy()
    quarter[:3, :3] = rotation_about_axis([0.0, 0.0, 1.0], math.pi / 2)
    assert grasp_distance(T, quarter) == pytest.approx(math.pi / 2)


def test_a_target_with_mismatched_normals_is_an_input_error():
    with pytest.raises(InputError, match="normals_world"):
        GraspTarget(points_world=np.zeros((5, 3)), normals_world=np.ones((4, 3)), centroid_world=np.zeros(3),
                    obstacles_world=np.zeros((0, 3)))


def test_a_segment_needs_both_sides_seen_and_is_then_grasped_from_above(rng):
    target = box_target(rng)
    normals = target.normals_world
    # one LiDAR view from (+x, +y, up) sees the top and two sides: no face has its opposite seen,
    # so no pair of jaw contacts is antipodal and no grasp is planned on guesswork
    one_view = (normals[:, 2] > 0.9) | (normals[:, 0] > 0.9) | (normals[:, 1] > 0.9)
    found = plan_segment_grasps(target.points_world[one_view], target.obstacles_world, rng=rng,
                                viewpoint=[4.0, 4.0, 3.0], config=GraspConfig(sample_count=60))
    assert not found.ok and found.rejected["no_contact"] + found.rejected["not_antipodal"] > 0
    # a second view from the opposite side completes the sides (the bottom stays unseen)
    two_views = normals[:, 2] > -0.9
    found = plan_segment_grasps(target.points_world[two_views], target.obstacles_world, rng=rng,
                                normals_world=normals[two_views], config=GraspConfig(sample_count=60))
    assert found.ok and found.best.T_world_ee[2, 2] > 0.9
    # the centroid was estimated from the ground up, so the best grasp is centred on the true one
    assert found.best.cost_terms["centring"] * 0.5 * SIZE.max() < 0.15


def test_the_centroid_estimate_is_not_pulled_toward_a_densely_seen_side(rng):
    # the top of a box at (0, 0) seen sparsely, its +x side seen densely (a sensor close to it)
    top = np.column_stack([rng.uniform(-0.4, 0.4, 300), rng.uniform(-0.25, 0.25, 300), np.full(300, 0.4)])
    side = np.column_stack([np.full(3000, 0.4), rng.uniform(-0.25, 0.25, 3000), rng.uniform(0.0, 0.4, 3000)])
    points = np.vstack([top, side])
    assert points.mean(axis=0)[0] > 0.3  # the plain mean leans toward the dense side
    assert estimate_centroid(points, ground_z_m=0.0) == pytest.approx([0.0, 0.0, 0.2], abs=0.01)


def test_the_hold_torque_is_the_closed_form_of_the_tilted_spin():
    m, g = 1000.0, 9.81
    T = make_transform(None, [0.0, 0.0, 1.0])  # from above, closing along world y
    # the centroid straight below the closing line: no torque at the grasp, m g d sin(40) tilted
    below = [0.0, 0.0, 0.8]
    assert hold_torque_nm(T, np.zeros(3), below, m) == pytest.approx(m * g * 0.2 * math.sin(math.radians(40.0)))
    assert hold_torque_nm(T, np.zeros(3), below, m, scan_tilt_deg=0.0) == pytest.approx(0.0, abs=1e-9)
    # beside it along the jaw width: the full lever m g d already at the grasp
    assert hold_torque_nm(T, np.zeros(3), [0.1, 0.0, 1.0], m) == pytest.approx(m * g * 0.1)
    # an offset at 63 deg from EE x: the worst tilt is the largest one
    d = np.array([0.1, 0.0, -0.2])
    worst = m * g * (0.1 * math.cos(math.radians(40.0)) + 0.2 * math.sin(math.radians(40.0)))
    assert hold_torque_nm(T, np.zeros(3), T[:3, 3] + d, m) == pytest.approx(worst)
    # an offset along the closing axis itself twists nothing
    assert hold_torque_nm(T, np.zeros(3), [0.0, 0.3, 1.0], m) == pytest.approx(0.0, abs=1e-9)


def test_a_heavy_stone_held_far_from_its_centroid_cannot_be_held(rng):
    gripper, config = SHORT_JAWS, GraspConfig()
    base = box_target(rng)
    # from above across the short width, the jaws 0.3 m along x from the centroid
    T = make_transform(None, [0.3, 0.0, SIZE[2] - 0.5 * gripper.jaw_height_m + 0.03])
    capacity = 2 * (2 / 3) * MU * gripper.closing_force_n * config.holding_radius_m
    for mass, holds in ((0.3 * capacity / (9.81 * 0.3), True), (2.0 * capacity / (9.81 * 0.3), False)):
        target = GraspTarget(points_world=base.points_world, normals_world=base.normals_world,
                             centroid_world=base.centroid_world, obstacles_world=base.obstacles_world, mass_kg=mass)
        check = evaluate_grasp(T, 0.7, target, gripper=gripper)
        assert check.ok is holds and check.reason == ("" if holds else "cannot_hold")
    # the same heavy stone held across its centroid is fine
    centred = make_transform(None, [0.0, 0.0, T[2, 3]])
    assert evaluate_grasp(centred, 0.7, target, gripper=gripper).ok


def test_grasps_slide_along_the_jaw_width_onto_the_centroid(rng):
    target = box_target(rng)
    found = sample_grasps(target, rng=rng, config=GraspConfig(sample_count=40))
    from_above = [grasp for grasp in found.grasps if grasp.T_world_ee[2, 2] > 0.99]
    assert from_above
    for grasp in from_above:  # the pads' middle, EE x = 0, lies on the centroid
        offset = (target.centroid_world - grasp.T_world_ee[:3, 3]) @ grasp.T_world_ee[:3, 0]
        assert abs(offset) < 1e-6
    # without the slide they lie wherever the sample points were
    spread = sample_grasps(target, rng=rng, config=GraspConfig(sample_count=40, centre_on_centroid=False))
    offsets = [abs((target.centroid_world - g.T_world_ee[:3, 3]) @ g.T_world_ee[:3, 0]) for g in spread.grasps
               if g.T_world_ee[2, 2] > 0.99]
    assert max(offsets) > 0.05


def test_the_ground_hidden_behind_a_stone_is_filled_in_and_seen_ground_is_not(rng):
    target = box_target(rng)
    ground = target.obstacles_world
    shadow = (ground[:, 0] > 0.4) & (ground[:, 0] < 1.0) & (np.abs(ground[:, 1]) < 0.5)  # behind the box along +x
    filled = hidden_ground(target.points_world, ground[~shadow], ground_z_m=0.0, spacing_m=0.05)
    assert len(filled) and np.all(filled[:, 2] == 0.0)
    inside = (filled[:, 0] > 0.5) & (filled[:, 0] < 0.9) & (np.abs(filled[:, 1]) < 0.4)
    assert np.count_nonzero(inside) >= 0.8 * (0.4 / 0.05) * (0.8 / 0.05)  # the shadow is covered
    # nothing is added where the ground or the stone was seen
    assert not np.any((np.abs(filled[:, 0]) < 0.3) & (np.abs(filled[:, 1]) < 0.2))
    assert not np.any(filled[:, 0] < -0.5)
    with pytest.raises(InputError, match="spacing_m"):
        hidden_ground(target.points_world, ground, ground_z_m=0.0, spacing_m=0.0)



def test_no_grasp_on_a_tilted_slab_reaches_into_the_ground(rng):
    # a 1.0 x 0.6 x 0.3 m slab leaning 25 deg with its low edge on the ground: grasps from its top
    # face are tilted, and centring them on the slab along a tilted closing axis moves a jaw
    # toward the ground after the descent: it must stay clear all the same
    size = np.array([1.0, 0.6, 0.3])
    mesh = trimesh.creation.box(size)
    mesh.apply_transform(make_transform(rotation_about_axis([0.0, 1.0, 0.0], math.radians(25.0))))
    mesh.apply_translation([0.0, 0.0, -mesh.vertices[:, 2].min()])
    points, normals, _ = sample_surface(mesh.vertices, mesh.faces, 4000, rng=rng)
    seen = normals[:, 2] > -0.5
    xs = np.arange(-2.0, 2.0, 0.04)
    grid = np.stack(np.meshgrid(xs, xs, indexing="ij"), axis=-1).reshape(-1, 2)
    target = GraspTarget(points_world=points[seen], normals_world=normals[seen], centroid_world=mesh.centroid,
                         obstacles_world=np.column_stack([grid, np.zeros(len(grid))]))
    found = sample_grasps(target, rng=rng, config=GraspConfig(sample_count=40))
    assert sum(grasp.T_world_ee[2, 2] < 0.95 for grasp in found.grasps) >= 5  # tilted grasps exist
    margin = GraspConfig().collision_margin_m
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    for grasp in found.grasps:
        centres, half = gripper_boxes(GripperConfig(), grasp.opening_m)
        for centre, h in zip(centres, half):
            corners = (centre + signs * h) @ grasp.T_world_ee[:3, :3].T + grasp.T_world_ee[:3, 3]
            assert corners[:, 2].min() >= margin - 0.02  # the ground grid is 4 cm: within half a cell


def _prism(section_yz, length_m, rng, count=6000):
    """Points and normals of a prism along x with the convex cross-section ``section_yz`` (K, 2)."""
    section = np.asarray(section_yz, dtype=float)
    ends = (-0.5 * length_m, 0.5 * length_m)
    vertices = np.vstack([np.column_stack([np.full(len(section), x), section]) for x in ends])
    mesh = trimesh.Trimesh(vertices).convex_hull
    points, normals, _ = sample_surface(mesh.vertices, mesh.faces, count, rng=rng)
    return points, normals, np.asarray(mesh.center_mass)


def test_the_grip_utilisation_is_the_closed_form_of_a_squeeze_holding_a_weight_and_a_twist():
    F, W, d, rho = 60_000.0, 10_000.0, 0.1, 0.03
    contacts = np.array([[0.0, -0.4, 0.0], [0.0, 0.4, 0.0]])
    normals = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])  # outward: faces square to the jaws
    down = np.array([[0.0, 0.0, -1.0]])
    # the centroid d along the jaw width: each jaw carries W / 2 and half the twist W d
    use = grip_utilisation(contacts, normals, [d, 0.0, 0.0], W, down, squeeze_n=F, friction_coefficient=MU,
                           torsion_radius_m=rho)
    expected = math.hypot(0.5 * W / (MU * F), 0.5 * W * d / (MU * rho * F))
    assert use == pytest.approx([expected])
    # no weight: nothing to hold on square faces
    assert grip_utilisation(contacts, normals, [d, 0.0, 0.0], 0.0, down, squeeze_n=F, friction_coefficient=MU,
                            torsion_radius_m=rho) == pytest.approx([0.0], abs=1e-12)
    # both faces tilted by a: the squeeze alone slides along them, tan(a) / mu of the friction,
    # more than all of it past the friction cone
    for angle_deg in (20.0, 35.0):
        a = math.radians(angle_deg)
        tilted = np.array([[0.0, -math.cos(a), math.sin(a)], [0.0, math.cos(a), math.sin(a)]])
        use = grip_utilisation(contacts, tilted, np.zeros(3), 0.0, down, squeeze_n=F, friction_coefficient=MU,
                               torsion_radius_m=rho)
        assert use == pytest.approx([math.tan(a) / MU])
        assert bool(use[0] <= 1.0) is (angle_deg < math.degrees(math.atan(MU)))


def test_the_twist_the_grip_resists_through_the_scan_is_the_hold_torque():
    # contacts so small that the twist outweighs the weight's share a thousandfold
    m, g, F, rho = 1000.0, 9.81, 60_000.0, 1e-4
    T = make_transform(None, [0.0, 0.0, 1.0])
    contacts = np.array([[0.0, -0.4, 0.0], [0.0, 0.4, 0.0]])
    normals = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    gravity = scan_gravity_ee(T[:3, :3])
    assert np.allclose(np.linalg.norm(gravity, axis=1), 1.0) and np.allclose(gravity[0], [0.0, 0.0, -1.0])
    assert np.all(-gravity[:, 2] >= math.cos(math.radians(40.0)) - 1e-12)
    for offset in ([0.1, 0.0, 0.0], [0.0, 0.0, -0.2], [0.1, 0.0, -0.2]):
        use = grip_utilisation(contacts, normals, offset, m * g, gravity, squeeze_n=F, friction_coefficient=MU,
                               torsion_radius_m=rho).max()
        twist = use * 2 * MU * rho * F
        assert twist == pytest.approx(hold_torque_nm(T, np.zeros(3), T[:3, 3] + offset, m), rel=1e-5)


def test_jaws_on_a_slope_at_different_heights_are_not_antipodal(rng):
    gripper = SHORT_JAWS  # ending 0.37 m below the top, above the prism's foot
    height, slope = 0.4, math.radians(25.0)  # 25 deg: within the friction cone of atan(0.6) = 31 deg
    foot = 0.3 + height * math.tan(slope)
    T = make_transform(None, [0.0, 0.0, height - 0.5 * gripper.jaw_height_m + 0.03])
    # one vertical side, one sloped: the jaw on the vertical side touches it along its whole
    # height, the other only at its lower edge, where the slope bulges out most: the line between
    # them rises 13 deg where the slope's normal pushes 25 deg down, 38 deg apart
    points, normals, centroid = _prism([[-0.3, 0.0], [foot, 0.0], [0.3, height], [-0.3, height]], 0.8, rng)
    target = GraspTarget(points_world=points, normals_world=normals, centroid_world=centroid,
                         obstacles_world=np.zeros((0, 3)))
    check = evaluate_grasp(T, 1.0, target, gripper=gripper)
    assert not check.ok and check.reason == "not_antipodal"
    # both sides sloped alike: the jaws touch both at their lower edges, the line between them
    # lies 25 deg from each normal, within the cones
    points, normals, centroid = _prism([[-foot, 0.0], [foot, 0.0], [0.3, height], [-0.3, height]], 0.8, rng)
    target = GraspTarget(points_world=points, normals_world=normals, centroid_world=centroid,
                         obstacles_world=np.zeros((0, 3)))
    assert evaluate_grasp(T, 1.2, target, gripper=gripper).ok


def test_a_heavy_bar_is_held_near_its_centroid_and_not_far_from_it(rng):
    gripper = GripperConfig()
    bar = np.array([2.0, 0.4, 0.4])
    mesh = trimesh.creation.box(bar)
    mesh.apply_translation([0.0, 0.0, 0.5 * bar[2]])
    points, normals, _ = sample_surface(mesh.vertices, mesh.faces, 4000, rng=rng)
    mass = 1500.0
    target = GraspTarget(points_world=points, normals_world=normals, centroid_world=[0.0, 0.0, 0.5 * bar[2]],
                         obstacles_world=np.zeros((0, 3)), mass_kg=mass)
    z = bar[2] - 0.5 * gripper.jaw_height_m + 0.03
    # across the bar from above: centred, the jaws carry its weight; 0.5 m along it, its weight
    # twists them by 7.4 kN m, three times what two 5 cm contacts resist at 60 kN
    assert evaluate_grasp(make_transform(None, [0.0, 0.0, z]), 0.7, target).ok
    assert evaluate_grasp(make_transform(None, [0.5, 0.0, z]), 0.7, target).reason == "cannot_hold"
    found = sample_grasps(target, rng=rng, config=GraspConfig(sample_count=60, centre_on_centroid=False))
    assert found.ok
    offsets = np.array([abs(grasp.T_world_ee[0, 3]) for grasp in found.grasps])
    holding = np.array([grasp.cost_terms["holding"] for grasp in found.grasps])
    # every valid grasp lies within the lever the twist allows, and the farther the higher its cost
    lever = 2 * MU * (2 / 3) * GraspConfig().holding_radius_m * gripper.closing_force_n / (mass * 9.81)
    assert offsets.max() < lever + 0.05
    assert np.corrcoef(offsets, holding)[0, 1] > 0.8


def test_the_grip_utilisation_checks_its_inputs():
    contacts = np.array([[0.0, -0.4, 0.0], [0.0, 0.4, 0.0]])
    normals = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    down = np.array([[0.0, 0.0, -1.0]])
    options = dict(squeeze_n=60_000.0, friction_coefficient=MU, torsion_radius_m=0.03)
    with pytest.raises(InputError, match=r"contacts_ee must be \(2, 3\), got \(3, 3\)"):
        grip_utilisation(np.zeros((3, 3)), normals, np.zeros(3), 1.0, down, **options)
    with pytest.raises(InputError, match="squeeze_n must be positive"):
        grip_utilisation(contacts, normals, np.zeros(3), 1.0, down, **{**options, "squeeze_n": 0.0})
    with pytest.raises(InputError, match="spins must be a positive integer"):
        scan_gravity_ee(np.eye(3), spins=0)


def test_the_compiled_box_test_and_first_cut_agree_with_the_gripper_boxes(rng):
    """`_evaluate`'s compiled collision test finds a point exactly when `points_in_gripper` does
    (points on the box faces count), and `sample_grasps`' first cut keeps every point of the
    footprint, for every rotation and slide."""
    from drystone.grasping import grasp
    from drystone.grasping.gripper import points_in_gripper

    gripper = GripperConfig()
    centres, half = gripper_boxes(gripper, 0.6)
    corners = centres[:, None, :] + half[:, None, :] * np.array([[1, 1, 1], [-1, 1, -1], [1, -1, 1]])  # on the faces
    for _ in range(200):
        points = rng.uniform(-0.6, 0.6, (int(rng.integers(0, 6)), 3))
        if rng.random() < 0.2:
            points = np.vstack([points, corners.reshape(-1, 3)[rng.integers(0, 9, 1)]])
        expected = bool(points_in_gripper(points, gripper, 0.6, margin_m=0.02).any()) if len(points) else False
        assert grasp._any_in_boxes(points, centres, half + 0.02) == expected

    points = rng.uniform(-2.0, 2.0, (5000, 3))
    near = rng.choice(len(points), 3000, replace=False)
    frames = np.array([rotation_about_axis(rng.normal(size=3), rng.uniform(0, np.pi)) for _ in range(4)])
    slides = rng.uniform(-0.5, 0.5, 4)
    point = np.array([0.1, -0.2, 0.3])
    cut = grasp._footprint_first_cut(points, near, point, frames, slides, 0.3, 0.9)
    for r, R in enumerate(frames):
        local = (points[near] - (point + slides[r] * R[:, 0])) @ R
        inside = (np.abs(local[:, 0]) <= 0.3 - 1e-9) & (np.abs(local[:, 1]) <= 0.9 - 1e-9)
        assert inside.any() and np.all(cut[r][inside])
        assert np.all(np.abs(local[cut[r], 0]) <= 0.3 + 1e-9) and np.all(np.abs(local[cut[r], 1]) <= 0.9 + 1e-9)


def _hip_roofed_boulder(rng, *, side_m=0.9, eaves_m=0.45, count=8000) -> GraspTarget:
    """A boulder of the paper's size (1.3 t): a square block, walls vertical up to ``eaves_m``,
    then four 45 deg faces up to a point, on flat ground."""
    half = 0.5 * side_m
    corners = [[sx * half, sy * half, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, eaves_m)]
    mesh = trimesh.convex.convex_hull(np.array(corners + [[0.0, 0.0, eaves_m + half]]))
    points, normals, _ = sample_surface(mesh.vertices, mesh.faces, count, rng=rng)
    keep = normals[:, 2] > -0.5  # the bottom lies on the ground, unseen
    xs = np.arange(-1.5, 1.5, 0.04)
    grid = np.stack(np.meshgrid(xs, xs, indexing="ij"), axis=-1).reshape(-1, 2)
    return GraspTarget(points_world=points[keep], normals_world=normals[keep], centroid_world=mesh.center_mass,
                       obstacles_world=np.column_stack([grid, np.zeros(len(grid))]), mass_kg=2700.0 * mesh.volume)


def test_a_boulder_whose_upper_faces_slope_past_the_friction_cone_is_held_from_above_only_below_them(rng):
    """Jaws that end above the eaves touch only the 45 deg faces (outside the 31 deg cone) and slip
    off; jaws that reach below them close on the vertical walls. The packaged gripper's do
    (heap.toml): the paper's gripper held stones of 997 +- 438 kg, this one weighs 1.3 t."""
    from drystone.grasping.gripper import load_heap_config

    target = _hip_roofed_boulder(rng)
    top = np.array([0.0, 0.0, 0.9])

    def from_above(gripper: GripperConfig, yaw_deg: float):
        R = rotation_about_axis([0.0, 0.0, 1.0], math.radians(yaw_deg))
        local = (np.vstack([target.points_world, target.obstacles_world]) - top) @ R
        height = descend(local, gripper, 1.3, margin_m=GraspConfig().collision_margin_m)
        return evaluate_grasp(make_transform(R, top + [0.0, 0.0, height]), 1.3, target, gripper=gripper)

    for yaw_deg in range(0, 90, 15):
        assert not from_above(SHORT_JAWS, yaw_deg).ok
    assert from_above(SHORT_JAWS, 0.0).reason == "not_antipodal"
    held = from_above(load_heap_config().gripper, 0.0)
    assert held.ok and held.grasp.contacts_world[:, 2].max() <= 0.45 + 1e-6  # on the walls, below the eaves
