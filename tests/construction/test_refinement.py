"""ICP refinement recovers a stone's pose from the simulated LiDAR map, with known stones segmented out."""

import numpy as np
import pytest

from drystone.construction.refinement import (
    RefinementConfig,
    ground_height,
    refine_pose,
    segment_out_known,
)
from drystone.errors import InputError
from drystone.geometry.transforms import (
    make_transform,
    pose_error,
    rotation_about_axis,
    transform_points,
)
from drystone.planning.scene import PlacedStone, Scene
from drystone.sim.lidar import scan_region, sensor_positions
from drystone.sim.physics import HeightField


@pytest.fixture
def site():
    scene = Scene.flat_ground((-3.0, -3.0), (3.0, 3.0), cell_m=0.5)
    return scene, HeightField.from_mesh(scene.ground_vertices, scene.ground_faces)


def _scan(site, meshes, centre, rng):
    scene, _ = site
    sensors = sensor_positions(centre, across=np.array([0.0, 1.0, 0.0]))
    return scan_region([(scene.ground_vertices, scene.ground_faces), *meshes], sensors, centre, 0.8, rng=rng).points


def test_refinement_recovers_an_offset_of_several_centimetres_and_degrees(site, make_stone):
    stone = make_stone("s", extents_m=(0.6, 0.45, 0.3))
    rng = np.random.default_rng(3)
    R = rotation_about_axis(np.array([0.0, 0.0, 1.0]), 0.4)
    T_true = make_transform(R, [0.2, -0.1, 0.15])
    points = _scan(site, [(transform_points(T_true, stone.vertices), stone.faces)], T_true[:3, 3], rng)
    T_guess = make_transform(rotation_about_axis(np.array([0.3, 1.0, 0.2]), np.deg2rad(6.0)) @ R, [0.26, -0.05, 0.17])
    before = pose_error(T_guess, T_true)
    refined = refine_pose(stone, T_guess, points, ground=site[1], rng=rng)
    after = pose_error(refined.T_world_stone, T_true)
    assert refined.ok and before[0] > 0.07
    assert after[0] < 0.01 and after[1] < 0.03


def test_points_of_the_ground_and_of_known_stones_are_segmented_out(site, make_stone):
    stone = make_stone("known", extents_m=(0.5, 0.4, 0.3))
    T = make_transform(None, [0.0, 0.0, 0.15])
    points = _scan(site, [(transform_points(T, stone.vertices), stone.faces)], T[:3, 3], np.random.default_rng(4))
    keep = segment_out_known(points, ground=site[1], known=[PlacedStone(stone=stone, T_world_stone=T)], distance_m=0.04)
    assert keep.mean() < 0.01
    keep_ground_only = segment_out_known(points, ground=site[1], known=[], distance_m=0.04)
    # What is left without the stone known: its own points (above the ground band), all of them.
    assert keep_ground_only.sum() > 1000 and np.all(points[keep_ground_only][:, 2] > 0.04)
    on_stone = np.abs(points - T[:3, 3]).max(axis=1) < 0.26
    assert np.mean(keep_ground_only[on_stone & (points[:, 2] > 0.06)]) == 1.0
    assert ground_height(site[1], np.array([[0.3, 0.3]]))[0] == pytest.approx(0.0)


def test_too_few_points_keep_the_approximate_pose(site, make_stone):
    stone = make_stone("far", extents_m=(0.5, 0.4, 0.3))
    T = make_transform(None, [1.0, 1.0, 0.15])
    refined = refine_pose(stone, T, np.zeros((10, 3)), ground=site[1], rng=np.random.default_rng(0),
                          config=RefinementConfig())
    assert not refined.ok and "map points" in refined.reason
    np.testing.assert_array_equal(refined.T_world_stone, T)


def test_the_same_scan_refines_to_the_same_pose_to_the_last_digit(site, make_stone):
    """A build must be reproducible: open3d's threads would change the last digits run to run."""
    stone = make_stone("s", extents_m=(0.6, 0.45, 0.3))
    T_true = make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), 0.4), [0.2, -0.1, 0.15])
    points = _scan(site, [(transform_points(T_true, stone.vertices), stone.faces)], T_true[:3, 3], np.random.default_rng(3))
    T_guess = T_true.copy()
    T_guess[:3, 3] = [0.25, -0.05, 0.17]
    poses = [refine_pose(stone, T_guess, points, ground=site[1], rng=np.random.default_rng(5)).T_world_stone for _ in range(4)]
    for T in poses[1:]:
        np.testing.assert_array_equal(T, poses[0])
    assert pose_error(poses[0], T_true)[0] < 0.01
    with pytest.raises(InputError):
        RefinementConfig(fine_starts=0)
