"""Truths of simulated grasp execution: a box squeezed hard enough is lifted and spun, one
squeezed too weakly (2 mu F < m g) drops, jaws driven into the ground collide."""

from __future__ import annotations

import numpy as np
import pytest

from drystone.errors import InputError
from drystone.geometry.transforms import make_transform
from drystone.sim.grasp_sim import GraspSimConfig, SimGripper, simulate_grasp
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
