"""Truths of the gripper and arm model: box layout, the packaged machine file, reach limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drystone.errors import InputError
from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.grasping.gripper import (
    ArmConfig,
    GripperConfig,
    HeapConfig,
    gripper_boxes,
    gripper_clearance,
    load_heap_config,
    points_in_gripper,
    reach,
)


def test_jaw_inner_faces_are_the_opening_apart_and_the_palm_sits_on_the_jaws():
    gripper = GripperConfig()
    centres, half = gripper_boxes(gripper, 0.6)
    palm, minus, plus = zip(centres, half)
    assert minus[0][1] + minus[1][1] == pytest.approx(-0.3)  # inner face of the -y jaw
    assert plus[0][1] - plus[1][1] == pytest.approx(0.3)
    assert palm[0][2] - palm[1][2] == pytest.approx(0.5 * gripper.jaw_height_m)  # palm bottom on jaw tops
    assert minus[0][2] + minus[1][2] == pytest.approx(0.5 * gripper.jaw_height_m)


def test_points_between_the_jaws_are_free_and_points_in_a_jaw_are_not():
    gripper = GripperConfig()
    points = np.array([[0.0, 0.0, 0.0], [0.0, 0.3 + 0.04, 0.0], [0.0, 0.0, 0.5 * gripper.jaw_height_m + 0.1]])
    assert points_in_gripper(points, gripper, 0.6).tolist() == [False, True, True]
    # a point 5 cm outside the outer face of a jaw is 5 cm from the gripper
    outside = np.array([[0.0, 0.3 + gripper.jaw_thickness_m + 0.05, 0.0]])
    assert gripper_clearance(outside, gripper, 0.6) == pytest.approx(0.05)


def test_the_packaged_machine_file_holds_the_documented_defaults():
    assert load_heap_config() == HeapConfig()


def test_a_typo_in_a_machine_file_is_an_input_error(tmp_path):
    path = tmp_path / "machine.toml"
    path.write_text("[gripper]\nmax_opening = 1.0\n")
    with pytest.raises(InputError, match="max_opening"):
        load_heap_config(path)


def test_an_opening_range_upside_down_is_rejected():
    with pytest.raises(InputError, match="min_opening_m"):
        GripperConfig(min_opening_m=1.0, max_opening_m=0.5)


def test_reach_checks_distance_height_pitch_and_roll():
    arm = ArmConfig()
    base = np.eye(4)
    down = make_transform(None, [5.0, 0.0, 0.5])  # vertical gripper 5 m out
    assert reach(down, arm, base).ok
    far = make_transform(None, [arm.max_reach_m + 1.0, 0.0, 0.5])
    assert not reach(far, arm, base).ok and "slew axis" in reach(far, arm, base).reason
    # EE z horizontal and radial (wrist towards the cabin): pitch -90, within the range
    radial = make_transform(rotation_about_axis([0.0, 1.0, 0.0], -math.pi / 2), [5.0, 0.0, 0.5])
    result = reach(radial, arm, base)
    assert result.ok and result.pitch_deg == pytest.approx(-90.0) and result.roll_deg == pytest.approx(0.0, abs=1e-9)
    # EE z horizontal and sideways: roll 90, beyond the rotator's roll
    sideways = make_transform(rotation_about_axis([1.0, 0.0, 0.0], math.pi / 2), [5.0, 0.0, 0.5])
    result = reach(sideways, arm, base)
    # (the wrist point sits 0.6 m to the side, so the arm plane turns by atan(0.6 / 5) = 6.8 deg)
    assert not result.ok and abs(result.roll_deg) == pytest.approx(90.0 - math.degrees(math.atan(0.6 / 5.0)))
    assert "roll" in result.reason
    # upside down (approach from below) is outside the pitch range without a base pose too
    assert not reach(make_transform(rotation_about_axis([1.0, 0.0, 0.0], math.pi), [5.0, 0.0, 0.5]), arm).ok
