"""Truths of simulated grasp execution: a box squeezed hard enough is lifted and spun, one
squeezed too weakly (2 mu F < m g) drops, jaws driven into the ground collide; a box released
on its edge is waited for until it lies still on a face; a ball pinched at two points resists a
twist up to its torsional friction 2 mu_t F and slips past it."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from drystone.errors import InputError
from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.sim.grasp_sim import (
    GraspSimConfig,
    SimGripper,
    settle_stone,
    simulate_grasp,
)
from drystone.sim.physics import GRAVITY_M_S2, HeightField, RigidBody

HALF = np.array([0.4, 0.25, 0.2])
MASS_KG = 2700.0 * float(np.prod(2 * HALF))
SHORT = GraspSimConfig(spin_angle_rad=0.5)  # a quarter of a minute of spinning is enough here


def ground() -> HeightField:
    return HeightField(heights_m=np.zeros((41, 41)), origin_xy_m=(-3.0, -3.0), cell_m=0.15)


def box() -> RigidBody:
    return RigidBody.box("box", HALF, mass_kg=MASS_KG, T_world_body=make_transform(None, [0.0, 0.0, HALF[2]]))


def top_grasp(z_lift_m: float = 0.02) -> np.ndarray:
    """EE from above, closing across the box's 0.5 m width, jaw tips z_lift_m over the ground."""
    return make_transform(None, [0.0, 0.0, 0.5 * SimGripper().jaw_height_m + z_lift_m])


def test_a_box_squeezed_across_its_faces_is_lifted_tilted_and_spun():
    outcome = simulate_grasp(box(), top_grasp(), 0.7, ground(), config=SHORT)
    assert outcome.success and outcome.failure == "" and outcome.phase == "done"
    assert outcome.closed_width_m == pytest.approx(2 * HALF[1], abs=0.01)
    assert outcome.slip_m < 0.01
    # it ends up in the air, lifted by the lift height (the tilt turns about the EE origin)
    assert outcome.T_world_stone_final[2, 3] > HALF[2] + 0.5 * SHORT.lift_height_m


@pytest.mark.parametrize("ratio, holds", [(0.5, False), (3.0, True)])
def test_friction_of_the_squeeze_must_carry_the_weight(ratio, holds):
    # the two jaws carry at most 2 mu F of the weight m g by friction
    mu = 0.6
    force = ratio * MASS_KG * GRAVITY_M_S2 / (2 * mu)
    gripper = SimGripper(closing_force_n=force, friction_coefficient=mu)
    outcome = simulate_grasp(box(), top_grasp(), 0.7, ground(), gripper=gripper, config=SHORT)
    assert outcome.success is holds
    if not holds:
        assert outcome.failure in ("dropped", "slip_in_hold")


def test_jaws_driven_into_the_ground_collide():
    outcome = simulate_grasp(box(), top_grasp(z_lift_m=-0.05), 0.7, ground(), config=SHORT)
    assert not outcome.success and outcome.failure == "collision" and outcome.phase == "approach"


def test_jaws_too_narrow_for_the_stone_push_it_and_fail():
    # open 0.4 m over a 0.5 m wide box: the jaw tips land on its top during the approach
    outcome = simulate_grasp(box(), make_transform(None, [0.0, 0.0, 0.55]), 0.4, ground(), config=SHORT)
    assert not outcome.success and outcome.failure == "collision"


def test_bad_inputs_are_input_errors():
    with pytest.raises(InputError, match="opening_m"):
        simulate_grasp(box(), top_grasp(), -1.0, ground())
    with pytest.raises(InputError, match="tilt_deg"):
        GraspSimConfig(tilt_deg=95.0)


def test_a_box_released_on_its_edge_is_settled_until_it_lies_still_on_a_face():
    # tipped 55 deg onto its long bottom edge: it topples onto its side, still moving after the
    # minimum settle time of 0.5 s (18 deg off a face then)
    R = rotation_about_axis([1.0, 0.0, 0.0], np.radians(55.0))
    lowest = float((np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * HALF @ R.T)[:, 2].min())
    released = box().with_pose(make_transform(R, [0.0, 0.0, 0.005 - lowest]))
    T = settle_stone(released, ground())
    up = np.abs(T[:3, :3].T @ [0.0, 0.0, 1.0])
    face = int(np.argmax(up))
    assert up[face] > np.cos(np.radians(1.0))  # a face down, not resting on an edge
    assert T[2, 3] == pytest.approx(HALF[face], abs=0.01)
    # settled again from there, it does not move: the pose is still in this model
    again = settle_stone(box().with_pose(T), ground())
    assert np.linalg.norm(again[:3, 3] - T[:3, 3]) < 0.005


@pytest.mark.parametrize("offset_m, holds", [(0.1, True), (0.25, False)])
def test_a_ball_pinched_at_two_points_turns_in_the_jaws_only_past_its_torsional_friction(offset_m, holds):
    # a ball of radius 0.3 m with its centroid offset_m straight below its centre, squeezed at its
    # equator (one point contact per jaw): tilted 40 deg, gravity twists it about the closing axis
    # by m g d sin(40 deg) against 2 mu_t F (mu_t the torsional friction length). At 2/3 of that
    # limit it must stick (with MuJoCo's impratio at 10 it crept 11 deg in this short spin)
    radius = 0.3
    gripper = SimGripper()
    mass = 0.35 * 2 * gripper.friction_coefficient * gripper.closing_force_n / GRAVITY_M_S2  # the weight is held
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    ball = RigidBody(name="ball", convex_parts=(np.asarray(sphere.vertices) + [0.0, 0.0, offset_m],), mass_kg=mass,
                     inertia_kg_m2=0.4 * mass * radius**2 * np.eye(3),
                     T_world_body=make_transform(None, [0.0, 0.0, radius - offset_m]))
    torque = mass * GRAVITY_M_S2 * offset_m * np.sin(np.radians(SHORT.tilt_deg))
    capacity = 2 * gripper.torsional_friction_m * gripper.closing_force_n
    assert bool(torque < 0.7 * capacity) is holds and bool(torque > 1.5 * capacity) is not holds
    T_ee = make_transform(None, [0.0, 0.0, radius + 0.5 * gripper.palm_height_m - 0.03])  # palm just over the top
    outcome = simulate_grasp(ball, T_ee, 0.7, ground(), config=SHORT)
    assert outcome.success is holds
    if holds:
        assert outcome.slip_deg < 3.0
    else:
        assert outcome.failure == "slip_in_hold" and outcome.slip_deg > SHORT.slip_rotation_deg
